"""`ghvae submit | status | logs | cancel | resume | finetune`, and the job worker `ghvae run-job`."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from orchestrator.scheduler import Scheduler

DEFAULT_RUNS = Path("runs")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("submit", help="validate a YAML plan and run its jobs (one process per job)")
    p.add_argument("plan", type=Path)
    p.add_argument(
        "--backend", choices=["local", "ray"], default=None, help="default: the plan's resources.backend"
    )
    p.add_argument("--address", default=None, help="Ray cluster address, e.g. 127.0.0.1:6379")
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.add_argument(
        "--detach", action="store_true", help="return at once; the scheduler runs in the background"
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="validate, list the jobs (dependencies, reuse by key) and each stage's memory estimate; write nothing",
    )
    p.set_defaults(func=submit_command)

    p = subparsers.add_parser("status", help="a table of runs, or of one run's jobs")
    p.add_argument("run", nargs="?")
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=status_command)

    p = subparsers.add_parser("logs", help="print a run's job logs")
    p.add_argument("run")
    p.add_argument("job", nargs="?")
    p.add_argument("--follow", action="store_true")
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.set_defaults(func=logs_command)

    p = subparsers.add_parser("cancel", help="stop a run's jobs cleanly at a checkpoint")
    p.add_argument("run")
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.set_defaults(func=cancel_command)

    p = subparsers.add_parser(
        "resume", help="continue a run: finished jobs are kept, a stage continues from its checkpoint"
    )
    p.add_argument("run")
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.add_argument("--detach", action="store_true")
    p.set_defaults(func=resume_command)

    p = subparsers.add_parser(
        "finetune",
        help="add end-to-end fine-tuning after the greedy stages of a run, and run it (again with other "
        "settings: each is its own job)",
    )
    p.add_argument("run")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--lr", type=float, default=None, help="default: the plan's fine-tuning lr, else 1e-4")
    p.add_argument("--batch-size", type=int, default=None, help="default: the plan's, else 8")
    p.add_argument("--lr-schedule", choices=["constant", "cosine"], default=None)
    p.add_argument(
        "--ema-decay", type=float, default=None, help="weight average (default: the plan's, else 0: none)"
    )
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.add_argument("--detach", action="store_true")
    p.set_defaults(func=finetune_command)

    p = subparsers.add_parser("run-job", help="(worker) run one job file; what the scheduler launches")
    p.add_argument("--job", type=Path, required=True)
    p.set_defaults(func=run_job_command)

    p = subparsers.add_parser("schedule", help="(internal) the background scheduler of `submit --detach`")
    p.add_argument("runs", nargs="+")
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.add_argument("--backend", default=None)
    p.add_argument("--address", default=None)
    p.add_argument("--resume", action="store_true", help="reset the runs' unfinished jobs first")
    p.set_defaults(func=schedule_command)


def _start(
    args: argparse.Namespace,
    run_ids: list[str],
    backend: str | None = None,
    address: str | None = None,
    resume: bool = False,
) -> int:
    from orchestrator.scheduler import schedule

    if args.detach:
        log = open(args.runs_dir / run_ids[0] / "scheduler.log", "a")  # noqa: SIM115 (the child keeps it)
        cmd = [sys.executable, "-m", "ghvae_cli.main", "schedule", *run_ids, "--runs-dir", str(args.runs_dir)]
        cmd += ["--backend", backend] if backend else []
        cmd += ["--address", address] if address else []
        cmd += ["--resume"] if resume else []
        subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        print(f"scheduler started in the background; `ghvae status {run_ids[0]}` follows it", file=sys.stderr)
        return 0
    scheduler = schedule(args.runs_dir, run_ids, backend, address, resume=resume)
    for run_id, state in scheduler.states.items():
        print(f"{run_id}: {state}", file=sys.stderr)
    return _exit_code(scheduler)


def _exit_code(scheduler: Scheduler) -> int:
    """0 when every run is done; 128 + the signal that stopped it (130 for Ctrl-C); else 1."""
    if scheduler.signal is not None:
        return 128 + scheduler.signal
    return 0 if all(s == "done" for s in scheduler.states.values()) else 1


def submit_command(args: argparse.Namespace) -> int:
    if args.dry_run:
        from ghvae_cli.dry_run import describe

        text, refused = describe(args.plan, args.runs_dir)
        print(text)
        return 2 if refused else 0
    from orchestrator.scheduler import create_runs

    run_ids = create_runs(args.plan, args.runs_dir, args.backend, args.address)
    for run_id in run_ids:
        print(run_id, flush=True)
    return _start(args, run_ids, args.backend, args.address)


def resume_command(args: argparse.Namespace) -> int:
    from orchestrator.scheduler import refuse_if_driven
    from orchestrator.store import Store

    refuse_if_driven(Store(args.runs_dir), args.run)  # the scheduler checks again as it takes the run
    return _start(args, [args.run], resume=True)


def finetune_command(args: argparse.Namespace) -> int:
    from orchestrator.finetune import add_finetune
    from orchestrator.store import Store

    changes = {
        "steps": args.steps,
        "lr": args.lr,
        "batch_size": args.batch_size,
        "lr_schedule": args.lr_schedule,
        "ema_decay": args.ema_decay,
    }
    job_id = add_finetune(Store(args.runs_dir), args.run, changes)
    print(f"{args.run}: added {job_id} (from the greedy stages' model)", file=sys.stderr)
    return _start(args, [args.run])


def cancel_command(args: argparse.Namespace) -> int:
    from orchestrator.scheduler import cancel_run
    from orchestrator.store import Store

    print(f"{args.run}: {cancel_run(Store(args.runs_dir), args.run)}", file=sys.stderr)
    return 0


def schedule_command(args: argparse.Namespace) -> int:
    from orchestrator.scheduler import schedule

    return _exit_code(schedule(args.runs_dir, args.runs, args.backend, args.address, resume=args.resume))


def run_job_command(args: argparse.Namespace) -> int:
    from ghvae_cli.cmd_train import leave_rank
    from ghvae_cli.jobs import run_job

    return leave_rank(run_job(args.job))


def _duration(job: dict) -> float | None:
    if not job["started"]:
        return None
    return (job["ended"] or time.time()) - job["started"]


def status_command(args: argparse.Namespace) -> int:
    from orchestrator.store import Store

    store = Store(args.runs_dir)
    store.mark_lost()  # runs and jobs whose processes are gone are shown as lost, not running
    if args.run is None:
        rows = [
            {k: r[k] for k in ("id", "name", "state", "backend", "created", "ended")} for r in store.runs()
        ]
        if args.json:
            print(json.dumps(rows, indent=2))
            return 0
        _table(
            ["run", "name", "state", "backend", "created"],
            [
                [
                    r["id"],
                    r["name"],
                    r["state"],
                    r["backend"],
                    time.strftime("%Y-%m-%d %H:%M", time.localtime(r["created"])),
                ]
                for r in rows
            ],
        )
        return 0
    run = store.run(args.run)
    if run is None:
        from ghvae.errors import GhvaeError

        raise GhvaeError(f"no run {args.run!r} in {args.runs_dir}; `ghvae status` lists the runs")
    jobs = store.jobs(args.run)
    fields = [
        "id",
        "kind",
        "module",
        "state",
        "attempts",
        "pid",
        "exit_code",
        "peak_memory",
        "reused",
        "work_dir",
        "log_path",
    ]
    rows = []
    for job in jobs:
        row = {k: job[k] for k in fields}
        row["duration_s"] = _duration(job)
        metrics = job["last_metrics"] or {}
        row["last_loss"] = metrics.get("loss", metrics.get("train_loss"))
        rows.append(row)
    if args.json:
        print(json.dumps({"run": args.run, "state": run["state"], "jobs": rows}, indent=2))
        return 0
    print(f"{args.run}: {run['state']}")
    _table(
        ["job", "module", "state", "tries", "time", "peak memory", "last loss"],  # kind: in --json
        [
            [
                r["id"],
                r["module"] or "",
                r["state"] + (" (reused)" if r["reused"] else ""),
                r["attempts"],
                f"{r['duration_s']:.0f}s" if r["duration_s"] else "",
                f"{r['peak_memory'] / 2**30:.2f} GiB" if r["peak_memory"] else "",
                f"{r['last_loss']:.4g}" if isinstance(r["last_loss"], float) else "",
            ]
            for r in rows
        ],
    )
    return 0


def logs_command(args: argparse.Namespace) -> int:
    from orchestrator.store import Store

    store = Store(args.runs_dir)
    jobs = [j for j in store.jobs(args.run) if args.job in (None, j["id"])]
    if not jobs:
        from ghvae.errors import GhvaeError

        raise GhvaeError(f"run {args.run!r} has no job {args.job!r}" if args.job else f"no run {args.run!r}")
    for job in jobs:
        path = Path(job["log_path"])
        if len(jobs) > 1:
            print(f"==> {job['id']} ({path}) <==")
        if path.is_file():
            print(path.read_text(errors="replace"), end="")
    if args.follow and len(jobs) == 1:
        path = Path(jobs[0]["log_path"])
        offset = path.stat().st_size if path.is_file() else 0
        while True:
            store.mark_lost()  # a dead scheduler ends the follow instead of hanging it
            if store.run(args.run)["state"] not in ("pending", "running", "cancelling"):
                break
            if path.is_file() and path.stat().st_size > offset:
                with open(path) as f:
                    f.seek(offset)
                    sys.stdout.write(f.read())
                    offset = f.tell()
                sys.stdout.flush()
            time.sleep(0.5)
    return 0


def _table(header: list[str], rows: list[list], console: Any = None) -> None:
    """A rich table that never cuts a word short: the first column (the id a user types next) never wraps,
    the others wrap only between words, so a narrow terminal shows every job name and number whole."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    table = Table(box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    cells = [[str(c) for c in row] for row in rows]
    for i, name in enumerate(header):
        column = [name, *(row[i] for row in cells)]
        if i == 0:
            table.add_column(name, no_wrap=True, min_width=max(len(c) for c in column))
        else:
            table.add_column(name, min_width=max(len(w) for c in column for w in c.split() or [""]))
    for row in cells:
        table.add_row(*row)
    (console or Console()).print(table)
