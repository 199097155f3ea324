"""`ghvae finetune RUN`: add an end-to-end fine-tuning job after a run's greedy stages.

A run may be fine-tuned any number of times: each request is a job keyed by its settings (the plan's
fine-tuning recipe, or the defaults, with the steps, lr, ... asked for), started from the greedy stages'
model. Only a request identical to a job the run already has is refused, with what to do instead.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

from ghvae.errors import GhvaeError
from ghvae.fileio import atomic_write_json
from orchestrator.jobs import expand
from orchestrator.plan import FinetuneSpec, PlanError
from orchestrator.scheduler import _job_rows, refuse_if_driven, run_plan, work_dir
from orchestrator.store import Store


def finetune_settings(base: FinetuneSpec | None, changes: dict[str, Any]) -> FinetuneSpec:
    """The plan's fine-tuning recipe (or the defaults) with `changes` (None values: unchanged)."""
    fields = base.model_dump() if base is not None else {}
    fields.update({k: v for k, v in changes.items() if v is not None})
    try:
        return FinetuneSpec(**fields)
    except ValueError as error:
        raise PlanError(f"fine-tuning settings: {error}") from None


def add_finetune(store: Store, run_id: str, changes: dict[str, Any]) -> str:
    """Append a fine-tuning job to `run_id` and point run.json's final model at it; returns its id."""
    plan = run_plan(store, run_id)
    refuse_if_driven(store, run_id)
    plan.finetune = finetune_settings(plan.finetune, changes)
    [job] = [j for j in expand(plan) if j.kind == "finetune"]
    jobs = store.jobs(run_id)
    same = next((j for j in jobs if j["key"] == job.key), None)
    if same is not None:
        if same["state"] == "done":
            raise GhvaeError(
                f"run {run_id} already fine-tuned with these settings (job {same['id']}, done; its model: "
                f"{Path(same['work_dir']) / 'model'}); ask for other settings (--steps, --lr, ...) to "
                "fine-tune again"
            )
        raise GhvaeError(
            f"run {run_id} already has this fine-tuning job ({same['id']}, {same['state']}); "
            f"`ghvae resume {run_id}` continues it"
        )
    taken = {j["id"] for j in jobs}
    names = itertools.chain(["finetune"], (f"finetune-{n}" for n in itertools.count(2)))
    job.id = next(name for name in names if name not in taken)
    store.add_jobs(run_id, _job_rows([job], store.runs_dir, plan.resources.retries))
    work = work_dir(store.runs_dir, job.key).resolve()
    run_json = store.runs_dir / run_id / "run.json"
    info = json.loads(run_json.read_text())
    info["final_model"] = str(work / "model")
    info["jobs"][job.id] = str(work)
    atomic_write_json(run_json, info)
    for report in (j for j in jobs if j["kind"] == "report"):  # the report covers the new job too
        Path(report["work_dir"], "result.json").unlink(missing_ok=True)
        deps = json.dumps([*report["deps"], job.id])
        store.set_job(run_id, report["id"], state="pending", attempts=0, exit_code=None, deps=deps)
    store.set_run(run_id, state="pending", ended=None)
    return job.id
