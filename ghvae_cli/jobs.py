"""The one door every job goes through: `ghvae run-job --job JOB.json` (what the scheduler launches).

A job file holds the job's kind, its spec and its work directory. `KINDS` maps each kind to its spec
(`ghvae.specs`, validated here, so a hand-edited job.json with a bad value is refused by name) and the
library call it makes; each returns what goes to `result.json` (a training stage writes its own). This module is
the composition root of jobs: the one place that knows both the orchestrator's job files and the
library's functions. Exit codes (orchestrator.backends): 0 done, 3 cancelled, 4 an input it depends on
is invalid (the scheduler rebuilds it), 2 a user-facing error, anything else a crash.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ghvae.errors import GhvaeError
from ghvae.features import FeatureCache, FeatureCacheError, build_feature_cache, cache_key
from ghvae.fileio import atomic_write_json
from ghvae.planning.evaluation import REFERENCES
from ghvae.planning.planners import PlannerConfig
from ghvae.specs import CacheJob, CollectJob, PlanEvalJob, PrepareJob, ReportJob, Spec, VideoEvalJob
from ghvae.train import StageCancelled, StageConfig, train_stage
from ghvae_cli.cmd_eval import (
    PlanEvaluation,
    evaluate_plan,
    evaluate_video_checkpoint,
    plan_summary,
    video_summary,
)
from orchestrator.backends import EXIT_CANCELLED, EXIT_INVALID_INPUT


def run_job(job_file: Path) -> int:
    def body() -> None:
        try:
            job = json.loads(Path(job_file).read_text())
            kind, spec, work = job["kind"], job["spec"], Path(job["work_dir"])
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise GhvaeError(f"{job_file}: not a readable job file ({error})") from None
        if kind not in KINDS:
            raise GhvaeError(f"{job_file}: unknown job kind {kind!r} (one of {sorted(KINDS)})")
        spec_class, call = KINDS[kind]
        if spec_class is StageConfig:
            spec = {**spec, "output": str(work)}
        result = call(spec_class.parse(spec, f"{job_file}: {kind} spec"), work)
        if result is not None:
            atomic_write_json(work / "result.json", result)

    return exit_code(body)


def exit_code(body: Callable[[], None]) -> int:
    """Run a job's body; the library's exceptions become the exit codes the scheduler reads."""
    try:
        body()
    except StageCancelled as error:
        print(f"cancelled: {error}", file=sys.stderr)
        return EXIT_CANCELLED
    except FeatureCacheError as error:
        print(f"feature cache invalid: {error}", file=sys.stderr)
        return EXIT_INVALID_INPUT
    except GhvaeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


def train(config: StageConfig, work: Path) -> None:
    """A training or fine-tuning stage; it writes its own result.json (and checkpoints as it goes)."""
    train_stage(config)


def prepare(spec: PrepareJob, work: Path) -> dict[str, Any]:
    """Open the dataset once: decodes its frames into the memory-mapped frame cache."""
    from ghvae.sources import open_dataset

    dataset = open_dataset(spec.data, "all")
    return {"fingerprint": dataset.fingerprint, "frames": int(dataset.num_frames), "windows": len(dataset)}


def cache(spec: CacheJob, work: Path) -> dict[str, Any]:
    """Features of encoders 1..levels for every frame; an existing cache is reused only if exactly valid."""
    from ghvae.sources import open_dataset

    dataset = open_dataset(spec.data, "all")
    checkpoint, levels, dtype = Path(spec.checkpoint), spec.levels, spec.dtype
    out = work / "features"
    if out.exists():
        try:
            existing = FeatureCache.open(out, levels)
            if existing.manifest["key"] == (key := cache_key(checkpoint, levels, dataset.fingerprint, dtype)):
                return {"path": str(out), "key": key, "reused": True}
            print(f"feature cache {out} is for other weights or data; rebuilding", file=sys.stderr)
        except (FeatureCacheError, json.JSONDecodeError, ValueError) as error:
            print(f"feature cache {out} is unusable ({error}); rebuilding", file=sys.stderr)
        shutil.rmtree(out)
    built = build_feature_cache(
        checkpoint, dataset.frames_array(), levels, out, dataset_fingerprint=dataset.fingerprint, dtype=dtype
    )
    return {"path": str(out), "key": built.manifest["key"], "reused": False}


def collect(spec: CollectJob, work: Path) -> dict[str, Any]:
    from ghvae.data.collect import collect_dataset, report_dict

    out = Path(spec.out)
    info = out / "meta" / "info.json"
    if info.is_file() and json.loads(info.read_text()).get("total_episodes", 0) >= spec.episodes:
        print(f"{out} already holds the episodes asked for; not collecting again", file=sys.stderr)
        return {"out": str(out), "reused": True}
    report = collect_dataset(
        env=spec.env,
        out=out,
        episodes=spec.episodes,
        steps=spec.steps,
        workers=spec.workers,
        seed=spec.seed,
        policy=spec.policy,
        env_kwargs=spec.env_kwargs or None,
    )
    return {
        "out": str(out),
        **{k: v for k, v in report_dict(report).items() if isinstance(v, int | float | str)},
    }


def eval_video(spec: VideoEvalJob, work: Path) -> dict[str, Any]:
    """Held-out windows of the training data, opened from its spec exactly as the stages opened it (the
    same split seed, stride, keys and validation share), so no training window is scored."""
    from ghvae.sources import open_dataset

    result = evaluate_video_checkpoint(
        spec.checkpoint,
        lambda resolution, context: open_dataset(spec.data, "val"),  # the spec fixes both, as trained
        label=str(spec.data.get("source", spec.data.get("kind"))),
        split="val",
        samples=spec.samples,
        windows=spec.windows,
        context=spec.data["context"],
        seed=spec.seed,
        grid_dir=work,
    )
    print(video_summary(result))
    return result


def plan_evaluation(spec: PlanEvalJob, work: Path) -> PlanEvaluation:
    """An `eval-plan` job's spec as the evaluation it asks for (a reference samples from the training
    data's action distribution when the plan names it; a checkpoint uses its own)."""
    planner = {
        "kind": spec.planner,
        "samples": spec.sequences,
        "min_prefix": spec.min_prefix,
        "hold": spec.hold,
    }
    reference = spec.model in REFERENCES
    return PlanEvaluation(
        tasks=spec.tasks,
        planner=PlannerConfig.from_dict(planner),
        checkpoint=None if reference else spec.model,
        model=spec.model if reference else None,
        env=spec.env,
        trials=spec.trials,
        seed=spec.seed,
        max_steps=spec.max_steps,
        action_stats=spec.action_stats if reference else None,
        record=work / "record",
    )


def eval_plan(spec: PlanEvalJob, work: Path) -> dict[str, Any]:
    result, settings = evaluate_plan(plan_evaluation(spec, work))
    print(f"{plan_summary(result)}\n{settings.summary()}")
    return result


def report(spec: ReportJob, work: Path) -> dict[str, Any]:
    from ghvae_cli.cmd_report import build_report

    path = build_report(spec.run, Path(spec.runs_dir))
    print(f"report: {path}")
    return {"report": str(path)}


KINDS: dict[str, tuple[type[Spec], Callable[[Any, Path], dict[str, Any] | None]]] = {
    "collect": (CollectJob, collect),
    "prepare": (PrepareJob, prepare),
    "train": (StageConfig, train),
    "finetune": (StageConfig, train),
    "cache": (CacheJob, cache),
    "eval-video": (VideoEvalJob, eval_video),
    "eval-plan": (PlanEvalJob, eval_plan),
    "report": (ReportJob, report),
}
