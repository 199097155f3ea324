"""What to profile when it is not a preset: a plan's model and data, or a run's finished stages.

A plan's target is made by the command line from the orchestrator's translation (`PlanTarget`). A run
directory holds one directory per stage job
with `result.json` (the measured peak), `job.json` (the orchestrator's job: its spec is the StageConfig)
and `model/manifest.json`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from ghvae.config import ModelConfig
from ghvae.errors import GhvaeError
from ghvae.video_model import StepOptions
from profiling.step import PAPER_CONDITIONS, Conditions, StepProfile, Variant, profile_step

GB = 1e9


@dataclass(frozen=True)
class PlanTarget:
    """A plan's model (at its full K) and the conditions its last training stage (or its fine-tuning)
    trains under.

    Made by `ghvae_cli.cmd_memory.plan_target` from the orchestrator's own jobs for the plan, so a
    plan profiles as the orchestrator trains it; this package never reads plans itself.
    """

    preset: str
    config: ModelConfig
    conditions: Conditions
    sweep_ignored: bool


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise GhvaeError(f"{where} must be a mapping, got {type(value).__name__}")
    return value


# -- a run's stages ------------------------------------------------------------------------------------
@dataclass
class StageRecord:
    """One finished stage of a run: what it measured, and how it was configured."""

    directory: Path
    mode: str
    stage: int
    measured_bytes: int  # the process's peak (result.json peak_memory_bytes: RSS with the interpreter)
    measured_source: str
    step_growth_bytes: int | None  # the steps' peak over the stage's baseline after setup (ghvae.memory)
    step_source: str | None  # process_rss_anon | cuda_allocator; None: a result from before it was recorded
    config: ModelConfig
    batch_size: int | None
    context: int | None
    horizon: int | None
    cached: bool
    options: StepOptions
    world_size: int
    autocast: torch.dtype | None  # the stage's autocast dtype (None: fp32)
    rollout: bool  # trained on its own rollouts (a rollout step holds more than a teacher-forced one)
    ssim_weight: float
    ema_decay: float


def _stage_options(options: dict[str, Any]) -> StepOptions:
    options = dict(options or {})
    if options.get("frozen_dtype") is not None:
        options["frozen_dtype"] = getattr(torch, options["frozen_dtype"])
    try:
        return StepOptions(**options)
    except TypeError as error:
        raise GhvaeError(f"stage options {options}: {error}") from None


def find_stages(run_dir: Path) -> list[StageRecord]:
    """Every stage under `run_dir` whose result.json records a peak (other jobs' results are skipped)."""
    run_dir = Path(run_dir)
    records = []
    run_json = run_dir / "run.json"
    if run_json.is_file():  # an orchestrator run: its jobs' directories live in the shared work area
        jobs = json.loads(run_json.read_text()).get("jobs", {})
        results = [Path(d) / "result.json" for d in jobs.values() if (Path(d) / "result.json").is_file()]
    else:
        results = sorted(run_dir.glob("**/result.json"))
    for result_path in results:
        try:
            result = json.loads(result_path.read_text())
        except json.JSONDecodeError as error:
            raise GhvaeError(f"{result_path}: not valid JSON: {error}") from None
        if not isinstance(result, dict) or not {"mode", "stage", "peak_memory_bytes"} <= set(result):
            continue
        stage_dir = result_path.parent
        manifest_path = stage_dir / "model" / "manifest.json"
        if not manifest_path.is_file():
            raise GhvaeError(f"{stage_dir}: result.json without model/manifest.json; the stage is incomplete")
        config = ModelConfig.from_dict(json.loads(manifest_path.read_text())["config"])
        job_json = stage_dir / "job.json"
        spec: dict[str, Any] = {}
        if job_json.is_file():
            spec = _mapping(json.loads(job_json.read_text()).get("spec"), f"{job_json}: spec")
        data = _mapping(spec.get("data"), f"{job_json}: spec.data")
        records.append(
            StageRecord(
                directory=stage_dir,
                mode=str(result["mode"]),
                stage=int(result["stage"]),
                measured_bytes=int(result["peak_memory_bytes"]),
                measured_source=str(result.get("peak_memory_source", "unknown")),
                step_growth_bytes=result.get("step_peak_growth_bytes"),
                step_source=result.get("step_peak_source"),
                config=config,
                batch_size=spec.get("batch_size"),
                context=data.get("context"),
                horizon=data.get("horizon"),
                cached=bool(spec.get("feature_cache")),
                options=_stage_options(spec.get("options") or {}),
                world_size=int(result.get("world_size", 1)),
                autocast=_recorded_autocast(result, stage_dir),
                rollout=bool(spec.get("rollout", False)),
                ssim_weight=float(spec.get("ssim_weight", 0.0)),
                ema_decay=float(spec.get("ema_decay", 0.0)),
            )
        )
    if not records:
        raise GhvaeError(f"{run_dir}: no finished stage (no result.json with a measured peak) under it")
    return records


def _recorded_autocast(result: dict[str, Any], stage_dir: Path) -> torch.dtype | None:
    """The autocast dtype a stage trained under; results from before it was recorded ran bfloat16 on
    CUDA only."""
    if "autocast" not in result:
        return torch.bfloat16 if result.get("peak_memory_source") == "cuda_allocator" else None
    name = result["autocast"]
    if name is None:
        return None
    dtype = getattr(torch, str(name), None)
    if not isinstance(dtype, torch.dtype):
        raise GhvaeError(f"{stage_dir}/result.json: autocast {name!r} is not a torch dtype")
    return dtype


def estimate_stage(record: StageRecord, defaults: Conditions = PAPER_CONDITIONS) -> StepProfile:
    """The estimate for a stage's own configuration, on the device it measured on.

    Under the autocast the stage recorded (bfloat16 on CUDA and on CPUs that have it natively).
    """
    cuda = record.measured_source == "cuda_allocator"
    conditions = replace(
        defaults,
        batch_size=record.batch_size or defaults.batch_size,
        context=record.context or defaults.context,
        horizon=record.horizon or defaults.horizon,
        device="cuda" if cuda else "cpu",
        autocast=record.autocast,
        rollout=record.rollout,
        ssim_weight=record.ssim_weight,
        ema_decay=record.ema_decay,
    )
    variant = Variant(
        name=f"{record.mode}-stage-{record.stage}",
        mode=record.mode,
        cache=record.cached and record.mode == "greedy",
        options=record.options,
        label=f"{record.mode} stage {record.stage}",
    )
    return profile_step(record.config, variant, conditions, "estimate")


def _unit(values: list[int]) -> tuple[str, float]:
    return ("GB", GB) if max(values, default=0) >= 1e9 else ("MB", 1e6)


def format_stages(records: list[StageRecord], estimates: list[StepProfile]) -> str:
    """Each stage's estimated step growth beside the growth it measured (like with like), one unit."""
    unit, scale = _unit([e.peak_bytes for e in estimates] + [r.measured_bytes for r in records])
    lines = [
        f"estimated vs measured memory of each stage's training steps ({unit} = 10^{len(str(int(scale))) - 1} "
        "bytes). growth: the step's peak over what it starts with (parameters, gradients, optimizer "
        "state); measured over the stage process's own baseline after its first step (ghvae.memory."
        "StepPeak), estimated as the estimate's peak minus what it counts live at the step's start",
        f"{'stage':<28} {'mode':<6} {'K':>2} {'batch':>5} {'device':<5} {'est peak':>9} {'est grow':>9} "
        f"{'meas grow':>9} {'est/meas':>8} {'process':>8}  measured by",
    ]
    lines.append("-" * len(lines[-1]))
    for record, estimate in zip(records, estimates, strict=True):
        grow = estimate.peak_bytes - estimate.start_bytes
        measured = record.step_growth_bytes
        ratio = f"{grow / measured:>8.2f}" if measured else f"{'-':>8}"
        lines.append(
            f"{record.directory.name[:28]:<28} {record.mode:<6} {record.stage:>2} "
            f"{record.batch_size or '-':>5} {estimate.device:<5} {estimate.peak_bytes / scale:>9.3f} "
            f"{grow / scale:>9.3f} {(f'{measured / scale:.3f}' if measured else '-'):>9} {ratio} "
            f"{record.measured_bytes / scale:>8.3f}  {record.step_source or 'not recorded'}"
            + (f" (rank 0 of {record.world_size})" if record.world_size > 1 else "")
        )
    lines.append("")
    lines.append(
        "process: the stage process's own peak (result.json peak_memory_bytes; on CPU its resident set with "
        "the interpreter, libraries and data), for scale, not for comparison. On CPU stages train with "
        "glibc's default allocator, whose heap keeps freed activations: their measured growth includes "
        "that retention (`ghvae memory --mode measure` shows it per configuration as 'retained')."
    )
    if any(r.step_source is None for r in records):
        lines.append(
            "not recorded: the stage ran before stages recorded their steps' peak (or ran one step only)."
        )
    if any(r.world_size > 1 for r in records):
        lines.append(
            "Under DDP each rank also holds a flat copy of the gradients while they are averaged; the "
            "estimate is of one process."
        )
    return "\n".join(lines)


def stage_dict(record: StageRecord, estimate: StepProfile) -> dict[str, Any]:
    grow = estimate.peak_bytes - estimate.start_bytes
    return {
        "directory": str(record.directory),
        "mode": record.mode,
        "modules": record.stage,
        "batch_size": record.batch_size,
        "device": estimate.device,
        "estimate_gb": estimate.peak_bytes / GB,
        "estimate_growth_gb": grow / GB,
        "measured_growth_gb": record.step_growth_bytes / GB if record.step_growth_bytes else None,
        "estimate_over_measured": grow / record.step_growth_bytes if record.step_growth_bytes else None,
        "measured_source": record.step_source,
        "process_peak_gb": record.measured_bytes / GB,
        "process_peak_source": record.measured_source,
        "params": estimate.params,
        "breakdown_gb": {k: v / GB for k, v in estimate.breakdown.items()},
        "peak_phase": estimate.peak_phase,
    }
