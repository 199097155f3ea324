"""`ghvae submit PLAN --dry-run`: what a plan would do, before it takes a machine for days.

Validates every sweep member, lists the jobs each would run with their dependencies, says which would
be reused by key (a finished job of the same key in the runs directory) and estimates each training
stage's peak memory at the plan's batch and device. It writes nothing: not the store, not a work
directory. It lives in the command line because it ties the orchestrator to the profiler.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import torch


def _device(choice: str) -> str:
    return ("cuda" if torch.cuda.is_available() else "cpu") if choice == "auto" else choice


def stage_estimate(spec: dict[str, Any], device: str) -> float:
    """Peak bytes of one step of the stage a train/finetune job spec describes (FakeTensorMode)."""
    from ghvae.config import ModelConfig
    from ghvae.precision import autocast_dtype
    from ghvae.train import StageConfig
    from profiling.step import PAPER_CONDITIONS, Variant, profile_step

    stage = StageConfig.from_dict({**spec, "init": None, "feature_cache": None, "output": "-"})
    mode = spec["mode"]
    conditions = replace(
        PAPER_CONDITIONS,
        batch_size=spec["batch_size"],
        context=spec["data"]["context"],
        horizon=spec["data"]["horizon"],
        device=device,
        autocast=autocast_dtype(device),
    )
    variant = Variant(
        name=f"{mode}-stage",
        mode=mode,
        cache=bool(spec.get("feature_cache")) and mode == "greedy",
        options=stage.step_options(),
        label=f"{mode} stage",
    )
    return profile_step(ModelConfig.from_dict(spec["model"]), variant, conditions, "estimate").peak_bytes


def describe(plan_path: Path, runs_dir: Path) -> tuple[str, bool]:
    """The dry run's text, and whether `ghvae submit` would refuse the plan on this machine (its dataset
    or tasks are not here: the jobs and estimates are still listed, for sizing a plan before its data)."""
    from orchestrator.jobs import expand
    from orchestrator.plan import PlanError, check_against_dataset, load_plan
    from orchestrator.scheduler import work_dir

    _, members = load_plan(plan_path, on_disk=False)
    refusals = []
    for overrides, plan in members:
        try:
            check_against_dataset(
                plan, f"{plan_path} (sweep member {overrides})" if overrides else str(plan_path)
            )
        except PlanError as error:
            refusals.append(str(error))
    estimates: dict[str, float] = {}  # by job key: sweep members share stages
    lines = [f"{plan_path}: valid; {len(members)} run(s) would be created (dry run: nothing written)"]
    for overrides, plan in members:
        device = _device(plan.resources.device)
        lines += ["", f"run {plan.name}" + (f" (sweep member {overrides})" if overrides else "")]
        jobs = expand(plan)
        for job in jobs:
            done = (work_dir(runs_dir, job.key) / "result.json").is_file()
            state = f"reused (done in {work_dir(runs_dir, job.key)})" if done else "new"
            text = f"  {job.id:<24} {job.kind:<10} after {', '.join(job.deps) or '-':<28} {state}"
            if job.kind in ("train", "finetune"):
                if job.key not in estimates:
                    estimates[job.key] = stage_estimate(job.spec, device)
                peak = estimates[job.key]
                text += f"; peak memory ~{peak / 1e9:.3f} GB (batch {job.spec['batch_size']}, {device})"
            lines.append(text)
        if plan.report:
            lines.append(f"  {'report':<24} {'report':<10} after every job above")
    lines += [f"on this machine `ghvae submit` would refuse it: {message}" for message in refusals]
    return "\n".join(lines), bool(refusals)
