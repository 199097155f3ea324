"""Runs the jobs of one or more runs in dependency order, each job in its own process.

The store is the truth: a scheduler claims a job key before launching it, so runs that share work (or
two plans submitted at once) never run the same job twice; finished jobs are never redone.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ghvae.cores import available_cores
from ghvae.errors import GhvaeError
from ghvae.fileio import atomic_write_json
from orchestrator.backends import (
    EXIT_CANCELLED,
    EXIT_INVALID_INPUT,
    Backend,
    Handle,
    check_backend,
    job_argv,
    make_backend,
)
from orchestrator.jobs import Job, expand, final_job, resolve
from orchestrator.plan import Plan, load_plan, validate_plan_mapping
from orchestrator.store import (
    ENDED,
    LEASE_SECONDS,
    Store,
    find_job_process,
    job_process_alive,
    lease_holder,
)

EXIT_UNKNOWN = -1  # an adopted process ended; not our child, so its exit status is not known
CANCEL_WAIT_SECONDS = 120.0  # how long `ghvae cancel` waits for a scheduler-less run's stages to stop


def work_dir(runs_dir: Path, key: str) -> Path:
    return Path(runs_dir) / "work" / key


def _job_rows(jobs: list[Job], runs_dir: Path, retries: int) -> list[dict[str, Any]]:
    rows = []
    for job in jobs:
        work = work_dir(runs_dir, job.key)
        rows.append(
            {
                "id": job.id,
                "kind": job.kind,
                "module": job.module,
                "key": job.key,
                "deps": job.deps,
                "spec": job.spec,
                "processes": job.processes,
                "max_attempts": retries + 1,
                "work_dir": str(work),
                "log_path": str(work / "log.txt"),
            }
        )
    return rows


def create_runs(
    plan_path: Path, runs_dir: Path, backend: str | None = None, address: str | None = None
) -> list[str]:
    """Validate the whole plan (every sweep member) and its backend, then record one run per member.
    Nothing runs yet, and nothing is written when anything is refused."""
    raw, members = load_plan(plan_path)
    for _, plan in members:
        try:
            check_backend(backend or plan.resources.backend, address or plan.resources.address)
        except GhvaeError as error:
            raise GhvaeError(f"{plan_path}: resources: {error}") from None
    store = Store(runs_dir, create=True)
    run_ids = []
    for overrides, plan in members:
        jobs = expand(plan)
        run_id = f"{plan.name}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"
        if plan.report:
            report = Job(
                "report",
                "report",
                {"run": run_id, "runs_dir": str(Path(runs_dir).resolve())},
                deps=[j.id for j in jobs],
            )
            report.compute_key([j.key for j in jobs])
            jobs.append(report)
        chosen = backend or plan.resources.backend
        store.create_run(
            run_id,
            plan.name,
            str(plan_path),
            yaml.safe_dump(raw),
            overrides,
            chosen,
            _job_rows(jobs, runs_dir, plan.resources.retries),
        )
        final = work_dir(runs_dir, next(j.key for j in jobs if j.id == final_job(jobs))) / "model"
        run_dir = Path(runs_dir) / run_id
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(
            run_dir / "run.json",
            {
                "id": run_id,
                "plan": str(plan_path),
                "overrides": overrides,
                "final_model": str(final.resolve()),
                "jobs": {j.id: str(work_dir(runs_dir, j.key).resolve()) for j in jobs},
            },
        )
        run_ids.append(run_id)
    return run_ids


def run_plan(store: Store, run_id: str) -> Plan:
    run = store.run(run_id)
    if run is None:
        raise GhvaeError(f"no run {run_id!r} in {store.runs_dir}; `ghvae status` lists the runs")
    raw = yaml.safe_load(run["plan_yaml"])
    overrides = json.loads(run["overrides"])
    from orchestrator.plan import sweep_members

    # the store keeps a member's overrides as JSON, whose keys are text: `per_module: {1: ...}` is {"1": ...}
    data = next(d for o, d in sweep_members(raw, run["plan_path"]) if json.loads(json.dumps(o)) == overrides)
    return validate_plan_mapping(data, run["plan_path"])


def refuse_if_driven(store: Store, run_id: str) -> None:
    """Refuse to touch a run another live scheduler drives (a second resume would launch its jobs twice)."""
    run = store.run(run_id)
    if run is None:
        raise GhvaeError(f"no run {run_id!r} in {store.runs_dir}; `ghvae status` lists the runs")
    holder = lease_holder(run)
    if holder is not None and holder != os.getpid():
        raise GhvaeError(
            f"run {run_id} is driven by a live scheduler (pid {holder}); follow it with `ghvae status "
            f"{run_id}`, or stop it with `ghvae cancel {run_id}` and resume after"
        )


def reset_for_resume(store: Store, run_id: str) -> None:
    """Every job that is not done, and whose process is gone, goes back to pending with a fresh budget of
    retries; its attempt count is kept (it is history). Done jobs are kept as they are. Call it holding
    the run's lease."""
    retries = run_plan(store, run_id).resources.retries
    for job in store.jobs(run_id):
        if job["state"] == "done" or (job["state"] == "running" and job_process_alive(job)):
            continue  # a live orphan is adopted by the scheduler, not relaunched
        store.set_job(
            run_id,
            job["id"],
            state="pending",
            exit_code=None,
            max_attempts=job["attempts"] + retries + 1,
        )
    store.set_run(run_id, state="pending", ended=None)


def cancel_run(store: Store, run_id: str) -> str:
    """Ask the run's scheduler to stop its jobs at their next checkpoint; without one, signal them
    directly. A run that has ended is left as it is. Returns what was done, for the user."""
    store.mark_lost()
    run = store.run(run_id)
    if run is None:
        raise GhvaeError(f"no run {run_id!r} in {store.runs_dir}; `ghvae status` lists the runs")
    if run["state"] in ENDED:
        ended = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(run["ended"])) if run["ended"] else "?"
        raise GhvaeError(
            f"run {run_id} has already ended ({run['state']} at {ended}); there is nothing to cancel"
        )
    if lease_holder(run) is not None:
        store.set_run(run_id, state="cancelling")
        return "cancelling (jobs stop at their next step and keep a checkpoint)"
    stopping = [j for j in store.jobs(run_id) if j["state"] == "running" and job_process_alive(j)]
    for job in stopping:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(job["pid"], signal.SIGTERM)  # a stage checkpoints and exits
    # Wait for them: once cancel returns, their checkpoints are on disk and a resume cannot meet them.
    deadline = time.time() + CANCEL_WAIT_SECONDS
    while any(job_process_alive(j) for j in stopping) and time.time() < deadline:
        time.sleep(0.2)
    still = [j["id"] for j in stopping if job_process_alive(j)]
    if still:
        raise GhvaeError(
            f"run {run_id}: jobs {still} were asked to stop but still run after {CANCEL_WAIT_SECONDS:.0f} s; "
            f"run `ghvae cancel {run_id}` again once they have checkpointed"
        )
    for job in store.jobs(run_id):
        if job["state"] in ("running", "pending", "lost"):
            store.set_job(run_id, job["id"], state="cancelled", ended=job["ended"] or time.time())
    store.set_run(run_id, state="cancelled", ended=time.time())
    return "cancelled (it had no scheduler; running jobs stopped at a checkpoint)"


@dataclass
class Adopted:
    """A job process left running by a scheduler that died: not our child, so it is watched, not waited
    for. It is done if it wrote its result; otherwise its exit status is unknown."""

    job: dict[str, Any]

    @property
    def pid(self) -> int:
        return self.job["pid"]

    def poll(self) -> int | None:
        if job_process_alive(self.job):
            return None
        return 0 if (Path(self.job["work_dir"]) / "result.json").is_file() else EXIT_UNKNOWN

    def terminate(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.job["pid"], signal.SIGTERM)


@dataclass
class Running:
    run_id: str
    job: dict[str, Any]
    handle: Handle
    terminated: bool = False


class Scheduler:
    def __init__(
        self,
        store: Store,
        run_ids: list[str],
        backend: Backend,
        max_parallel: int,
        quiet: bool = False,
        resume: bool = False,
    ) -> None:
        self.store, self.run_ids, self.backend = store, run_ids, backend
        self.max_parallel = max_parallel
        self.running: dict[tuple[str, str], Running] = {}
        self.quiet = quiet
        self.resume = resume
        self.signal: int | None = None  # SIGINT or SIGTERM received: stop the jobs, record them cancelled
        self._plans: dict[str, Plan] = {}  # validated once per run, not at every launch
        self._last_report = 0.0
        self._last_beat = 0.0
        self.states: dict[str, str] = {}

    def say(self, message: str) -> None:
        if not self.quiet:
            with contextlib.suppress(OSError):  # a closed terminal or pipe must not stop the scheduler
                print(message, file=sys.stderr, flush=True)

    def run(self) -> dict[str, str]:
        held: list[str] = []
        try:
            for run_id in self.run_ids:
                self.store.acquire_lease(run_id)
                held.append(run_id)
            for run_id in self.run_ids:
                if self.resume:
                    reset_for_resume(self.store, run_id)
                elif self.store.run(run_id)["state"] == "cancelled":
                    continue  # cancelled before its (background) scheduler started: left as it is
                self.store.set_run(run_id, state="running", ended=None)
                self._adopt(run_id)
            with _stop_on_signals(self):
                self._loop()
        finally:
            for running in self.running.values():
                running.handle.terminate()
            self.backend.close()
            self.store.release_lease(held)
        return {r: self.store.run(r)["state"] for r in self.run_ids}

    def _loop(self) -> None:
        while True:
            if self.signal is not None:
                for run_id in self.run_ids:
                    if self.store.run(run_id)["state"] == "running":
                        self.store.set_run(run_id, state="cancelling")
                        name = signal.Signals(self.signal).name
                        self.say(f"[{run_id}] {name}: stopping its jobs at their next checkpoint")
            active = [r for r in self.run_ids if self.store.run(r)["state"] in ("running", "cancelling")]
            self._reap()
            if not active and not self.running:
                break
            for run_id in active:
                self._advance(run_id)
            self._report()
            if time.time() - self._last_beat > LEASE_SECONDS / 10:
                self.store.beat(self.run_ids)
                self._last_beat = time.time()
            time.sleep(0.3)

    def _adopt(self, run_id: str) -> None:
        """Jobs a dead scheduler left behind: a live process of one (recorded, or launched just before its
        scheduler died) is watched to its end as if this scheduler had launched it (unless another live
        scheduler claims that job); a job left `running` or `lost` without one is pending again (a stage
        continues from its checkpoint)."""
        for job in self.store.jobs(run_id):
            if job["state"] not in ("running", "lost", "pending"):
                continue
            pid = job["pid"] if job["state"] == "running" and job_process_alive(job) else None
            pid = pid or find_job_process(job["work_dir"])
            if pid is not None and self.store.claim(job["key"], run_id, job["id"]):
                job.update(state="running", pid=pid, ended=None)
                self.store.set_job(run_id, job["id"], state="running", pid=pid, ended=None)
                self.running[(run_id, job["id"])] = Running(run_id, job, Adopted(job))
                self.say(f"[{run_id}] {job['id']}: adopted its running process (pid {pid})")
            elif job["state"] != "pending":
                self.store.set_job(run_id, job["id"], state="pending", exit_code=None)

    # -- one pass over a run ---------------------------------------------------------------------------
    def _advance(self, run_id: str) -> None:
        run = self.store.run(run_id)
        jobs = {j["id"]: j for j in self.store.jobs(run_id)}
        if run["state"] == "cancelling":
            for (rid, _), running in self.running.items():
                if rid == run_id and not running.terminated:
                    running.handle.terminate()  # once: a second SIGTERM would kill the stage mid-checkpoint
                    running.terminated = True
            if not any(rid == run_id for rid, _ in self.running):
                for job in jobs.values():
                    if job["state"] == "pending":
                        self.store.set_job(run_id, job["id"], state="cancelled")
                self.store.set_run(run_id, state="cancelled", ended=time.time())
                self.say(f"[{run_id}] cancelled")
            return
        failed = [j for j in jobs.values() if j["state"] == "failed"]
        if failed:
            if not any(rid == run_id for rid, _ in self.running):
                self.store.set_run(run_id, state="failed", ended=time.time())
                self.say(f"[{run_id}] failed: job {failed[0]['id']}")
            return
        if all(j["state"] == "done" for j in jobs.values()):
            self.store.set_run(run_id, state="done", ended=time.time())
            self.say(f"[{run_id}] done")
            return
        for job in jobs.values():
            if job["state"] != "pending" or any(jobs[d]["state"] != "done" for d in job["deps"]):
                continue
            work = Path(job["work_dir"])
            if (work / "result.json").is_file():
                self._finish(run_id, job, 0, reused=True)
                continue
            if self._slots_used() + job["processes"] > self.max_parallel and self.running:
                return
            if not self.store.claim(job["key"], run_id, job["id"]):
                continue  # another run or scheduler is working on this very job: wait for its result
            self._launch(run_id, job, jobs)

    def _slots_used(self) -> int:
        return sum(r.job["processes"] for r in self.running.values())

    def _launch(self, run_id: str, job: dict[str, Any], jobs: dict[str, dict[str, Any]]) -> None:
        work = Path(job["work_dir"])
        work.mkdir(parents=True, exist_ok=True)
        outputs = {dep_id: Path(dep["work_dir"]) for dep_id, dep in jobs.items()}
        spec = resolve(job["spec"], outputs)
        if job["kind"] == "cache":
            spec["checkpoint"] = str(Path(spec["checkpoint"]))
        if job["kind"] in ("train", "finetune") and spec.get("feature_cache"):
            spec["feature_cache"] = str(Path(spec["feature_cache"]))
        job_file = work / "job.json"
        atomic_write_json(
            job_file,
            {"kind": job["kind"], "spec": spec, "work_dir": str(work), "run_id": run_id, "job_id": job["id"]},
        )
        argv = job_argv(job["kind"], job_file, job["processes"])
        if run_id not in self._plans:
            self._plans[run_id] = run_plan(self.store, run_id)
        plan = self._plans[run_id]
        cpus = plan.resources.cpus_per_job * job["processes"]
        gpus = plan.resources.gpus_per_stage if job["kind"] in ("train", "finetune") else 0
        handle = self.backend.launch(argv, work / "log.txt", cpus, gpus)
        attempts = job["attempts"] + 1
        self.store.set_job(
            run_id,
            job["id"],
            state="running",
            attempts=attempts,
            pid=handle.pid,
            started=time.time(),
            ended=None,
            exit_code=None,
        )
        self.running[(run_id, job["id"])] = Running(run_id, job, handle)
        self.say(
            f"[{run_id}] {job['id']}: started (attempt {attempts}/{job['max_attempts']}, pid {handle.pid})"
        )

    # -- finished processes ----------------------------------------------------------------------------
    def _reap(self) -> None:
        for ident, running in list(self.running.items()):
            code = running.handle.poll()
            if code is None:
                continue
            del self.running[ident]
            job = next(j for j in self.store.jobs(running.run_id) if j["id"] == running.job["id"])
            self._finish(running.run_id, job, code)

    def _finish(self, run_id: str, job: dict[str, Any], code: int, reused: bool = False) -> None:
        work = Path(job["work_dir"])
        fields: dict[str, Any] = {"ended": time.time(), "exit_code": code, "pid": job["pid"]}
        if code == 0 and (work / "result.json").is_file():
            result = json.loads((work / "result.json").read_text())
            flat = {**result.get("train", {}), **result}
            fields.update(
                state="done",
                peak_memory=result.get("peak_memory_bytes"),
                reused=int(reused),
                last_metrics={k: v for k, v in flat.items() if isinstance(v, int | float)} or None,
            )
            self.say(f"[{run_id}] {job['id']}: {'reused' if reused else 'done'}")
        elif code == EXIT_CANCELLED or self.store.run(run_id)["state"] == "cancelling":
            fields["state"] = "cancelled"
            self.say(f"[{run_id}] {job['id']}: cancelled at a checkpoint")
        elif code == EXIT_UNKNOWN and job["attempts"] < job["max_attempts"]:
            fields["state"] = "pending"
            self.say(f"[{run_id}] {job['id']}: its adopted process ended without a result; retrying")
        elif code == EXIT_INVALID_INPUT:
            fields.update(state="pending", attempts=job["attempts"] - 1)
            for dep in self.store.jobs(run_id):
                if dep["id"] in job["deps"] and dep["kind"] == "cache":
                    Path(dep["work_dir"], "result.json").unlink(missing_ok=True)
                    self.store.set_job(run_id, dep["id"], state="pending", attempts=0)
            self.say(f"[{run_id}] {job['id']}: its feature cache is invalid; rebuilding it")
        elif job["attempts"] < job["max_attempts"] and self.store.run(run_id)["state"] != "cancelling":
            fields["state"] = "pending"
            self.say(f"[{run_id}] {job['id']}: exited {code}; retrying")
        else:
            fields["state"] = "failed"
            self.say(
                f"[{run_id}] {job['id']}: FAILED (exit {code}); last lines of {job['log_path']}:\n{tail(Path(job['log_path']))}"
            )
        self.store.set_job(run_id, job["id"], **fields)
        self.store.release(job["key"])

    def _report(self) -> None:
        now = time.time()
        if now - self._last_report < 15 or not self.running:
            return
        self._last_report = now
        for running in self.running.values():
            metrics = last_metrics(Path(running.job["work_dir"]))
            if metrics:
                self.store.set_job(running.run_id, running.job["id"], last_metrics=metrics)
                shown = " ".join(f"{k}={v:.4g}" for k, v in metrics.items() if k in ("step", "loss", "mse"))
                self.say(f"[{running.run_id}] {running.job['id']}: {shown}")


def last_metrics(work: Path) -> dict[str, Any] | None:
    path = work / "metrics.jsonl"
    if not path.is_file():
        return None
    lines = path.read_text().strip().splitlines()
    return json.loads(lines[-1]) if lines else None


def tail(path: Path, lines: int = 15) -> str:
    if not path.is_file():
        return "(no log)"
    return "\n".join("    " + line for line in path.read_text(errors="replace").splitlines()[-lines:])


def default_parallel(store: Store, run_ids: list[str]) -> int:
    plan = run_plan(store, run_ids[0])
    if plan.resources.max_parallel:
        return plan.resources.max_parallel
    return max(1, int(available_cores() / plan.resources.cpus_per_job))


@contextlib.contextmanager
def _stop_on_signals(scheduler: Scheduler) -> Iterator[None]:
    """SIGINT (Ctrl-C) and SIGTERM stop the scheduler's jobs cleanly: each stage checkpoints and exits,
    and is recorded as cancelled. Jobs run in their own sessions, so a terminal's Ctrl-C reaches only us."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, _frame: Any) -> None:
        scheduler.signal = signum  # only a flag: the loop acts on it (no I/O inside a handler)

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def schedule(
    runs_dir: Path,
    run_ids: list[str],
    backend: str | None = None,
    address: str | None = None,
    quiet: bool = False,
    resume: bool = False,
) -> Scheduler:
    """Drive the runs to their end; the returned scheduler holds their final states and any signal."""
    store = Store(runs_dir)
    for run_id in run_ids:
        refuse_if_driven(store, run_id)
    name = backend or store.run(run_ids[0])["backend"]
    plan = run_plan(store, run_ids[0])
    parallel = default_parallel(store, run_ids)
    scheduler = Scheduler(
        store,
        run_ids,
        make_backend(name, address or plan.resources.address, parallel),
        parallel,
        quiet,
        resume,
    )
    scheduler.states = scheduler.run()
    return scheduler
