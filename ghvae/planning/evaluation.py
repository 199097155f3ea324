"""Planning evaluation: trials over goal tasks with a checkpoint or a reference, aggregated with errors.

Trials run in worker processes (spawned, each with its own environment and model) when there are cores
to spare; each trial seeds its own generators from (seed, episode), so results do not depend on the
split. The result is a JSON-ready mapping: success rate ± binomial standard error, distances, timings.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ghvae.checkpoint import checkpoint_context, load_model
from ghvae.cores import available_cores
from ghvae.errors import GhvaeError
from ghvae.metrics import mean_and_stderr, stderr_of_rate
from ghvae.planning.actions import distribution_from_model, distribution_from_stats, uniform_distribution
from ghvae.planning.models import CheckpointPredictor, ForesightController, RandomController, SimulatorOracle
from ghvae.planning.planners import PlannerConfig
from ghvae.planning.record import write_trial_record
from ghvae.planning.trial import run_trial
from ghvae.progress import StepProgress

REFERENCES = ("oracle", "random")


def model_label(model: str) -> str:
    """A short name for progress and summaries: the reference, or the checkpoint's directory (run/stage)."""
    if model in REFERENCES:
        return model
    path = Path(model)
    return f"{path.parent.name}/{path.name}" if path.name == "model" and path.parent.name else path.name


@dataclass
class PlanSpec:
    """Everything a worker needs to build its controller and run trials (plain data: it is pickled)."""

    model: str  # a checkpoint directory, or "oracle" / "random"
    env: str
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    seed: int = 0
    max_steps: int = 50
    tolerance: float = 0.03
    context: int | None = None  # checkpoint models: context frames (default: from training, else 2)
    resolution: int | None = None  # references: the planning resolution (default: the goal images')
    action_stats: dict[str, list[float]] | None = None  # references: {"mean", "std"} of the training data
    record_dir: str | None = None
    threads: int = 1
    goal: str = "stored"  # "stored": the dataset's last frame; "render": re-rendered from its physics state

    def describe(self) -> dict[str, Any]:
        out = asdict(self)
        out["planner"] = self.planner.to_dict()
        return out


# -- one worker's trials ----------------------------------------------------------------------------
class _Worker:
    """A worker's controllers and environments, made once per environment configuration."""

    def __init__(self, spec: PlanSpec) -> None:
        self.spec = spec
        self.model = None
        self.manifest: dict[str, Any] = {}
        if spec.model not in REFERENCES:
            self.model, self.manifest = load_model(Path(spec.model))
        self._built: dict[str, tuple[Any, Any]] = {}

    def planning_resolution(self, task: Any) -> int:
        if self.model is not None:
            return int(self.model.config.resolution)
        if self.spec.resolution is not None:
            return int(self.spec.resolution)
        return int(np.asarray(task.goal_image).shape[0])

    def distribution(self, env: Any) -> Any:
        """The actions to sample: the model's training statistics, the data's given, else uniform."""
        if self.model is not None:
            return distribution_from_model(self.model, env)
        stats = self.spec.action_stats
        if stats is not None:
            return distribution_from_stats(
                stats["mean"],
                stats["std"],
                env.action_low,
                env.action_high,
                action_names=env.action_names,
                source="dataset",
            )
        return uniform_distribution(env.action_low, env.action_high, action_names=env.action_names)

    def build(self, task: Any) -> tuple[Any, Any]:
        from ghvae.envs import make_env  # mujoco

        spec = self.spec
        resolution = self.planning_resolution(task)
        kwargs = {k: v for k, v in dict(task.env_kwargs or {}).items() if k not in ("resolution", "seed")}
        key = json.dumps([task.env, kwargs, resolution], sort_keys=True, default=str)
        if key in self._built:
            return self._built[key]
        env = make_env(task.env, resolution=resolution, seed=spec.seed, **kwargs)
        distribution = self.distribution(env)
        if spec.model == "random":
            controller: Any = RandomController(spec.planner.horizon, distribution, resolution)
        elif spec.model == "oracle":
            sim = make_env(task.env, resolution=resolution, seed=spec.seed, **kwargs)
            controller = ForesightController("oracle", SimulatorOracle(sim), spec.planner, distribution)
        else:
            context = checkpoint_context(self.manifest, spec.context)
            predictor = CheckpointPredictor(self.model, context)
            controller = ForesightController(spec.model, predictor, spec.planner, distribution)
        self._built[key] = (controller, env)
        return controller, env

    def run(self, index: int, task: Any, seed: int) -> dict[str, Any]:
        controller, env = self.build(task)
        record = self.spec.record_dir is not None
        result, frames = run_trial(
            task,
            controller,
            env,
            seed=seed,
            max_steps=self.spec.max_steps,
            tolerance=self.spec.tolerance,
            keep_frames=record,
            goal_source=self.spec.goal,
        )
        if record and frames is not None:
            result.record = write_trial_record(Path(self.spec.record_dir), index, task, result, frames, env)
        out = result.to_dict()
        out["trial"] = index
        out["distribution"] = controller.distribution.to_dict()
        return out

    def close(self) -> None:
        for controller, env in self._built.values():
            controller.close()
            env.close()
        self._built.clear()


# -- worker processes -------------------------------------------------------------------------------
_WORKER: _Worker | None = None


def die_with_parent() -> None:
    """Make this process end when the one that started it does (killed, out of memory): a trial worker
    left behind would go on burning a core for nobody. Linux only (prctl PR_SET_PDEATHSIG)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


def _init_worker(spec: PlanSpec) -> None:
    global _WORKER
    die_with_parent()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one software-rasteriser thread per trial process
    torch.set_num_threads(max(1, spec.threads))
    _WORKER = _Worker(spec)


def _run_in_worker(index: int, task: Any, seed: int) -> dict[str, Any]:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(index, task, seed)


def _run_trials(
    spec: PlanSpec,
    schedule: list[tuple[int, Any, int]],
    workers: int,
    done: Callable[[dict[str, Any]], None],
) -> None:
    """Each scheduled trial's result to `done`: in this process for one worker, else in a spawned pool."""
    if workers == 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(spec.threads)
        worker = _Worker(spec)
        try:
            for index, task, seed in schedule:
                done(worker.run(index, task, seed))
        finally:
            worker.close()
            torch.set_num_threads(threads)
        return
    context = multiprocessing.get_context("spawn")  # MuJoCo GL and torch threads do not survive fork
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=(spec,)) as pool:
        futures = [pool.submit(_run_in_worker, index, task, seed) for index, task, seed in schedule]
        for future in as_completed(futures):
            done(future.result())


# -- the evaluation ---------------------------------------------------------------------------------
def trial_schedule(tasks: Sequence[Any], trials: int | None, seed: int) -> list[tuple[int, Any, int]]:
    """(trial index, task, seed): the tasks in order, cycled with the next seed when trials exceed them."""
    if not tasks:
        raise GhvaeError("no planning tasks: the task dataset holds no goal episode")
    n = len(tasks) if trials is None else int(trials)
    if n < 1:
        raise GhvaeError(f"--trials must be at least 1, got {n}")
    return [(i, tasks[i % len(tasks)], seed + i // len(tasks)) for i in range(n)]


def aggregate_trials(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate ± binomial standard error, mean final distance ± s.e., mean seconds per re-plan."""
    n = len(results)
    successes = sum(bool(r["success"]) for r in results)
    final, final_se = mean_and_stderr([r["final_distance"] for r in results])
    initial, _ = mean_and_stderr([r["initial_distance"] for r in results])
    replans = [s for r in results for s in r["replan_seconds"]]
    env_flags = [r["env_success"] for r in results if r["env_success"] is not None]
    return {
        "trials": n,
        "successes": successes,
        "success_rate": successes / n if n else float("nan"),
        "stderr": stderr_of_rate(successes, n),
        "mean_final_distance": final,
        "final_distance_stderr": final_se,
        "mean_initial_distance": initial,
        "replan_seconds": float(np.mean(replans)) if replans else 0.0,
        "replans": len(replans),
        "env_success_rate": (sum(env_flags) / len(env_flags)) if env_flags else None,
        "env_success_stderr": stderr_of_rate(sum(env_flags), len(env_flags)) if env_flags else None,
    }


def evaluate_planning(
    spec: PlanSpec,
    tasks: Sequence[Any],
    *,
    trials: int | None = None,
    workers: int | None = None,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the trials (in parallel processes where cores allow) and aggregate them."""
    for task in tasks:
        if task.env != spec.env:
            raise GhvaeError(
                f"the tasks were collected in {task.env!r} but --env is {spec.env!r}; pass --env {task.env}"
            )
    schedule = trial_schedule(tasks, trials, spec.seed)
    cores = available_cores()
    workers = max(1, min(len(schedule), cores if workers is None else int(workers)))
    spec.threads = max(1, cores // workers)
    if spec.record_dir is not None:
        Path(spec.record_dir).mkdir(parents=True, exist_ok=True)
    bar = StepProgress(
        len(schedule), description=f"plan {model_label(spec.model)} on {spec.env}", enabled=progress
    )
    results: list[dict[str, Any]] = []
    started = time.time()

    def done(result: dict[str, Any]) -> None:
        results.append(result)
        if on_result is not None:
            on_result(result)
        rate = sum(r["success"] for r in results) / len(results)
        bar.update(len(results), {"success": rate})

    try:
        _run_trials(spec, schedule, workers, done)
    finally:
        bar.close()
    results.sort(key=lambda r: r["trial"])
    return {
        **aggregate_trials(results),
        "model": spec.model,
        "env": spec.env,
        "planner": spec.planner.to_dict(),
        "seed": spec.seed,
        "max_steps": spec.max_steps,
        "tolerance": spec.tolerance,
        "goal": spec.goal,
        "workers": workers,
        "seconds": time.time() - started,
        "distribution": results[0]["distribution"] if results else None,
        "results": [{k: v for k, v in r.items() if k != "distribution"} for r in results],
    }
