"""A plan member expands into jobs with dependencies:

(collect) -> prepare data (decode frames) -> train module 1 -> cache features of encoder 1 -> train
module 2 -> cache features of encoders 1..2 -> ... -> train module K -> (end-to-end fine-tune) ->
(evaluations). With `stages.mode: end-to-end` the greedy chain is one job, `train-e2e`, training all K
modules from scratch. Each job is one process. A job's key hashes its spec and its dependencies' keys, so two
runs that share a prefix of stages share those jobs' work (and their output directories).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ghvae.config import ModelConfig
from ghvae.specs import CollectSpec
from orchestrator.plan import EvalSpec, Plan, model_config

# (job kind, spec field) pairs that say how a job runs, not what it writes: left out of its key
UNKEYED = {("collect", "workers")}


@dataclass
class Job:
    id: str  # unique within a run, e.g. "train-2"
    kind: str  # collect | prepare | train | cache | finetune | eval-video | eval-plan
    spec: dict[str, Any]  # what the worker needs; {"$output": job_id} is resolved at launch
    deps: list[str] = field(default_factory=list)
    module: int | None = None
    processes: int = 1
    key: str = ""

    def compute_key(self, dep_keys: list[str]) -> None:
        """The key names what determines the job's output, so two plans share a job exactly when it would
        write the same thing: a collection's worker count does not (episode i depends on (seed, i) only)."""
        spec = {k: v for k, v in self.spec.items() if (self.kind, k) not in UNKEYED}
        material = json.dumps(
            {"kind": self.kind, "spec": spec, "deps": dep_keys}, sort_keys=True, default=str
        )
        self.key = f"{self.kind}-{hashlib.sha256(material.encode()).hexdigest()[:16]}"


def data_spec(plan: Plan) -> dict[str, Any]:
    d = plan.dataset
    common = {"context": d.context, "horizon": d.horizon, "resolution": d.resolution}
    if d.synthetic is not None:
        return {"kind": "synthetic", **d.synthetic.model_dump(), **common}
    source = d.root if d.root is not None else d.repo_id
    spec = {
        "kind": "lerobot",
        "source": str(source),
        "image_key": d.image_key,
        "action_key": d.action_key,
        **common,
    }
    spec.update({"stride": d.stride, "val_fraction": d.val_fraction, "split_seed": plan.seed})
    return spec


def collect_spec(spec: CollectSpec, out: str) -> dict[str, Any]:
    return {**spec.model_dump(), "out": out}


def train_spec(
    plan: Plan,
    data: dict[str, Any],
    mode: str,
    model: ModelConfig,
    stage: dict[str, Any],
    init: str | None = None,
    cache: str | None = None,
) -> dict[str, Any]:
    """A stage job's spec (greedy stage, end-to-end training or fine-tuning): `init` and `cache` name the
    jobs whose model and feature cache it starts from."""
    return {
        "mode": mode,
        "model": model.to_dict(),
        "data": data,
        "init": {"$output": init, "path": "model"} if init else None,
        "feature_cache": {"$output": cache, "path": "features"} if cache else None,
        "seed": plan.seed,
        "device": plan.resources.device,
        **stage,
    }


def expand(plan: Plan) -> list[Job]:
    """The plan's jobs in dependency order: data, the stages (with their feature caches), fine-tuning,
    then the evaluations of the final model; each job's key covers its spec and its dependencies' keys."""
    data = data_spec(plan)
    jobs: list[Job] = []
    start: list[str] = []
    if plan.dataset.collect is not None:
        jobs.append(Job("collect", "collect", collect_spec(plan.dataset.collect, str(plan.dataset.root))))
        start = ["collect"]
    jobs.append(Job("prepare", "prepare", {"data": data}, deps=start))
    final = _training_jobs(plan, data, jobs)
    for i, evaluation in enumerate(plan.evaluations, start=1):
        if evaluation.kind == "video":
            _video_jobs(i, evaluation, data, final, jobs)
        else:
            _plan_jobs(i, evaluation, data, final, jobs)
    keys: dict[str, str] = {}
    for job in jobs:  # dependencies always come first
        job.compute_key([keys[d] for d in job.deps])
        keys[job.id] = job.key
    return jobs


def _training_jobs(plan: Plan, data: dict[str, Any], jobs: list[Job]) -> str:
    """Greedy stages 1..K (stage k > 1 on the cache of encoders 1..k-1) or one end-to-end stage, then
    fine-tuning; appended to `jobs`. Returns the job whose model is final."""
    model = model_config(plan)
    processes = plan.resources.processes_per_stage
    if plan.stages.mode == "end-to-end":
        spec = train_spec(plan, data, "e2e", model, plan.stages.for_module(plan.model.modules).model_dump())
        jobs.append(
            Job("train-e2e", "train", spec, deps=["prepare"], module=plan.model.modules, processes=processes)
        )
        previous = "train-e2e"
    else:
        previous = None
        for k in range(1, plan.model.modules + 1):
            stage = plan.stages.for_module(k)
            cache = None
            if k > 1 and plan.stages.feature_cache:
                cache = f"cache-{k - 1}"
                jobs.append(
                    Job(
                        cache,
                        "cache",
                        {
                            "checkpoint": {"$output": previous, "path": "model"},
                            "levels": k - 1,
                            "data": data,
                            "dtype": plan.stages.cache_dtype,
                        },
                        deps=[previous],
                        module=k - 1,
                    )
                )
            spec = train_spec(
                plan, data, "greedy", model.truncated(k), stage.model_dump(), init=previous, cache=cache
            )
            deps = ["prepare"] + ([previous] if previous else []) + ([cache] if cache else [])
            jobs.append(Job(f"train-{k}", "train", spec, deps=deps, module=k, processes=processes))
            previous = f"train-{k}"
    if plan.finetune is None:
        return previous
    spec = train_spec(plan, data, "e2e", model, plan.finetune.model_dump(), init=previous)
    jobs.append(
        Job("finetune", "finetune", spec, deps=[previous], module=plan.model.modules, processes=processes)
    )
    return "finetune"


def _video_jobs(i: int, evaluation: EvalSpec, data: dict[str, Any], final: str, jobs: list[Job]) -> None:
    """Video metrics of the final model, or of every stage's (`per_stage`)."""
    scored = [j.id for j in jobs if j.kind in ("train", "finetune")] if evaluation.per_stage else [final]
    for model_job in scored:
        spec = {
            "checkpoint": {"$output": model_job, "path": "model"},
            "data": data,
            "samples": evaluation.samples,
            "windows": evaluation.windows,
            "seed": evaluation.seed,
        }
        suffix = f"-{model_job}" if evaluation.per_stage else ""
        jobs.append(Job(f"eval-video-{i}{suffix}", "eval-video", spec, deps=[model_job]))


def _plan_jobs(i: int, evaluation: EvalSpec, data: dict[str, Any], final: str, jobs: list[Job]) -> None:
    """Planning with the final model and each reference (after the goal tasks, collected if asked)."""
    deps = [final]
    if evaluation.collect_tasks is not None:
        jobs.append(
            Job(f"tasks-{i}", "collect", collect_spec(evaluation.collect_tasks, str(evaluation.tasks)))
        )
        deps.append(f"tasks-{i}")
    for model_name in ["checkpoint", *evaluation.references]:
        spec = {
            "model": {"$output": final, "path": "model"} if model_name == "checkpoint" else model_name,
            "env": evaluation.env,
            "tasks": evaluation.tasks,
            "trials": evaluation.trials,
            "planner": evaluation.planner,
            "sequences": evaluation.sequences,
            "seed": evaluation.seed,
            "action_stats": data.get("source"),
            **({"hold": True} if evaluation.hold else {}),  # absent when off: older runs' keys hold
            **({"min_prefix": evaluation.min_prefix} if evaluation.min_prefix != 1 else {}),
            # absent when not set: `eval plan` takes the task set's calibration
            **({"max_steps": evaluation.max_steps} if evaluation.max_steps is not None else {}),
        }
        # a reference needs no model, only the training data's action statistics
        job_deps = deps if model_name == "checkpoint" else ["prepare", *deps[1:]]
        jobs.append(Job(f"eval-plan-{i}-{model_name}", "eval-plan", spec, deps=job_deps))


def final_job(jobs: list[Job]) -> str:
    trained = [j.id for j in jobs if j.kind in ("train", "finetune")]
    return trained[-1]


def resolve(spec: Any, output_dir: dict[str, Path]) -> Any:
    """Replace {"$output": job_id, "path": p} with the path of that job's output."""
    if isinstance(spec, dict):
        if "$output" in spec:
            return str(output_dir[spec["$output"]] / spec.get("path", ""))
        return {k: resolve(v, output_dir) for k, v in spec.items()}
    if isinstance(spec, list):
        return [resolve(v, output_dir) for v in spec]
    return spec
