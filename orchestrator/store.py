"""Run and job state in SQLite (WAL) under the runs directory: safe for several schedulers at once.

A scheduler holds a lease on each run it drives (its pid, host and a heartbeat), so a second scheduler
is refused, and a run whose scheduler is gone reads as `lost` rather than `running` forever.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from ghvae.errors import GhvaeError
from ghvae.fileio import umask

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id TEXT PRIMARY KEY, name TEXT, plan_path TEXT, plan_yaml TEXT, overrides TEXT, backend TEXT,
    state TEXT, created REAL, ended REAL, scheduler_pid INTEGER, scheduler_host TEXT, heartbeat REAL
);
CREATE TABLE IF NOT EXISTS jobs (
    run_id TEXT, id TEXT, kind TEXT, module INTEGER, key TEXT, deps TEXT, spec TEXT, processes INTEGER,
    state TEXT, attempts INTEGER DEFAULT 0, max_attempts INTEGER, pid INTEGER, started REAL, ended REAL,
    exit_code INTEGER, log_path TEXT, work_dir TEXT, peak_memory INTEGER, last_metrics TEXT, reused INTEGER DEFAULT 0,
    PRIMARY KEY (run_id, id)
);
CREATE TABLE IF NOT EXISTS claims (key TEXT PRIMARY KEY, run_id TEXT, job_id TEXT, pid INTEGER, claimed REAL);
"""

JOB_STATES = ("pending", "running", "done", "failed", "cancelled", "lost")
ENDED = ("done", "failed", "cancelled")
LEASE_SECONDS = 30.0  # a scheduler beats every few seconds; silent this long, its lease has lapsed
ADDED_COLUMNS = {"scheduler_host": "TEXT", "heartbeat": "REAL"}  # absent from stores of older versions


class Store:
    """The state database of a runs directory. Only `create=True` (submit) makes one; every other
    command opens an existing one, so a mistyped --runs-dir is an error, not a new empty directory."""

    def __init__(self, runs_dir: Path, create: bool = False) -> None:
        self.runs_dir = Path(runs_dir)
        self.path = self.runs_dir / "state.sqlite"
        if not self.path.is_file():
            if not create:
                raise GhvaeError(
                    f"no runs in {self.runs_dir}: it has no state.sqlite (check --runs-dir; "
                    "`ghvae submit PLAN --runs-dir DIR` records runs there)"
                )
            self._create()
        self._check_and_upgrade()

    def _create(self) -> None:
        """Write the schema into a temporary file, then link it into place: a reader never sees a
        database without its tables, and two submits at once keep the first one made."""
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".state.", suffix=".sqlite", dir=self.runs_dir)
        os.close(fd)
        try:
            db = sqlite3.connect(tmp, isolation_level=None)
            try:
                db.executescript(SCHEMA)
                db.execute("PRAGMA journal_mode=WAL")
            finally:
                db.close()
            os.chmod(tmp, 0o666 & ~umask())
            with suppress(FileExistsError):
                os.link(tmp, self.path)
        finally:
            for leftover in (tmp, tmp + "-wal", tmp + "-shm"):
                Path(leftover).unlink(missing_ok=True)

    def _check_and_upgrade(self) -> None:
        if self.path.stat().st_size == 0:  # sqlite would silently make a fresh database of it
            raise GhvaeError(self._damaged("it is empty"))
        try:
            with self.connect() as db:
                tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
                if not {"runs", "jobs", "claims"} <= tables:
                    raise GhvaeError(self._damaged("it holds no run table (emptied or truncated?)"))
                columns = {r[1] for r in db.execute("PRAGMA table_info(runs)")}
                for name, kind in ADDED_COLUMNS.items():
                    if name not in columns:
                        try:
                            db.execute(f"ALTER TABLE runs ADD COLUMN {name} {kind}")
                        except sqlite3.OperationalError as error:
                            if "duplicate column" not in str(error):  # else another opener added it
                                raise
        except sqlite3.DatabaseError as error:
            raise GhvaeError(self._damaged(str(error))) from None

    def _damaged(self, why: str) -> str:
        runs = sorted(p.parent.name for p in self.runs_dir.glob("*/run.json"))
        remain = f"; {len(runs)} run directories remain beside it" if runs else ""
        return (
            f"{self.path} is not a usable state database ({why}){remain}: restore it from a backup, "
            f"or move {self.runs_dir} aside and submit again (finished work under work/ is not lost)"
        )

    @contextmanager
    def connect(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=30, isolation_level=None)
        db.row_factory = sqlite3.Row
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA busy_timeout=30000")
        try:
            yield db
        finally:
            db.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        with self.connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise

    # -- runs -------------------------------------------------------------------------------------
    def create_run(
        self,
        run_id: str,
        name: str,
        plan_path: str,
        plan_yaml: str,
        overrides: dict,
        backend: str,
        jobs: list[dict[str, Any]],
    ) -> None:
        with self.transaction() as db:
            db.execute(
                "INSERT INTO runs (id, name, plan_path, plan_yaml, overrides, backend, state, created)"
                " VALUES (?, ?, ?, ?, ?, ?, 'pending', ?)",
                (run_id, name, plan_path, plan_yaml, json.dumps(overrides), backend, time.time()),
            )
            for job in jobs:
                self._insert_job(db, run_id, job)

    def add_jobs(self, run_id: str, jobs: list[dict[str, Any]]) -> None:
        with self.transaction() as db:
            for job in jobs:
                self._insert_job(db, run_id, job)

    @staticmethod
    def _insert_job(db: sqlite3.Connection, run_id: str, job: dict[str, Any]) -> None:
        db.execute(
            "INSERT INTO jobs (run_id, id, kind, module, key, deps, spec, processes, state, max_attempts, work_dir, log_path)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'pending', ?, ?, ?)",
            (
                run_id,
                job["id"],
                job["kind"],
                job["module"],
                job["key"],
                json.dumps(job["deps"]),
                json.dumps(job["spec"]),
                job["processes"],
                job["max_attempts"],
                job["work_dir"],
                job["log_path"],
            ),
        )

    def run(self, run_id: str) -> dict[str, Any] | None:
        with self.connect() as db:
            row = db.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
        return dict(row) if row else None

    def runs(self) -> list[dict[str, Any]]:
        with self.connect() as db:
            return [dict(r) for r in db.execute("SELECT * FROM runs ORDER BY created")]

    def set_run(self, run_id: str, **fields: Any) -> None:
        self._update("runs", "id = ?", (run_id,), fields)

    # -- jobs -------------------------------------------------------------------------------------
    def jobs(self, run_id: str) -> list[dict[str, Any]]:
        with self.connect() as db:
            rows = db.execute("SELECT * FROM jobs WHERE run_id = ? ORDER BY rowid", (run_id,)).fetchall()
        out = []
        for row in rows:
            job = dict(row)
            job["deps"] = json.loads(job["deps"])
            job["spec"] = json.loads(job["spec"])
            job["last_metrics"] = json.loads(job["last_metrics"]) if job["last_metrics"] else None
            out.append(job)
        return out

    def set_job(self, run_id: str, job_id: str, **fields: Any) -> None:
        if "last_metrics" in fields and fields["last_metrics"] is not None:
            fields["last_metrics"] = json.dumps(fields["last_metrics"])
        self._update("jobs", "run_id = ? AND id = ?", (run_id, job_id), fields)

    def _update(self, table: str, where: str, args: tuple, fields: dict[str, Any]) -> None:
        if not fields:
            return
        assignments = ", ".join(f"{name} = ?" for name in fields)
        with self.transaction() as db:
            db.execute(f"UPDATE {table} SET {assignments} WHERE {where}", (*fields.values(), *args))

    # -- leases: one scheduler drives a run at a time ----------------------------------------------
    def acquire_lease(self, run_id: str) -> None:
        """Take the run for this process; refused while another live scheduler holds it."""
        with self.transaction() as db:
            run = db.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
            if run is None:
                raise GhvaeError(f"no run {run_id!r} in {self.runs_dir}; `ghvae status` lists the runs")
            holder = lease_holder(dict(run))
            if holder is not None and holder != os.getpid():
                raise GhvaeError(
                    f"run {run_id} is driven by another scheduler (pid {holder} on {run['scheduler_host']}); "
                    f"wait for it, follow it with `ghvae status {run_id}`, or stop it with `ghvae cancel {run_id}`"
                )
            db.execute(
                "UPDATE runs SET scheduler_pid = ?, scheduler_host = ?, heartbeat = ? WHERE id = ?",
                (os.getpid(), socket.gethostname(), time.time(), run_id),
            )

    def beat(self, run_ids: list[str]) -> None:
        with self.transaction() as db:
            db.executemany(
                "UPDATE runs SET heartbeat = ? WHERE id = ? AND scheduler_pid = ?",
                [(time.time(), run_id, os.getpid()) for run_id in run_ids],
            )

    def release_lease(self, run_ids: list[str]) -> None:
        with self.transaction() as db:
            db.executemany(
                "UPDATE runs SET heartbeat = NULL WHERE id = ? AND scheduler_pid = ?",
                [(run_id, os.getpid()) for run_id in run_ids],
            )

    def mark_lost(self) -> None:
        """Runs whose scheduler is gone become `lost`, and so do their running jobs whose process is gone
        (one still alive stays `running`: `ghvae resume` adopts it). Their clocks stop at the last beat."""
        with self.transaction() as db:
            for row in db.execute("SELECT * FROM runs WHERE state IN ('running', 'cancelling')").fetchall():
                run = dict(row)
                if lease_holder(run) is not None:
                    continue
                last = run["heartbeat"] or time.time()
                jobs = db.execute(
                    "SELECT * FROM jobs WHERE run_id = ? AND state = 'running'", (run["id"],)
                ).fetchall()
                for job in jobs:
                    if not job_process_alive(dict(job)):
                        db.execute(
                            "UPDATE jobs SET state = 'lost', ended = ? WHERE run_id = ? AND id = ?",
                            (max(last, job["started"] or 0), run["id"], job["id"]),
                        )
                db.execute("UPDATE runs SET state = 'lost', ended = ? WHERE id = ?", (last, run["id"]))

    # -- claims: one process works on a shared job key at a time ------------------------------------
    def claim(self, key: str, run_id: str, job_id: str) -> bool:
        """Claim a job key for this scheduler. A claim is taken over only when its scheduler is gone
        and no process of the job it was claimed for is still running."""
        with self.transaction() as db:
            row = db.execute("SELECT * FROM claims WHERE key = ?", (key,)).fetchone()
            if row is not None and row["pid"] != os.getpid():
                if _alive(row["pid"]):
                    return False
                holder = db.execute(
                    "SELECT * FROM jobs WHERE run_id = ? AND id = ?", (row["run_id"], row["job_id"])
                ).fetchone()
                orphan = (
                    holder is not None and holder["state"] == "running" and job_process_alive(dict(holder))
                )
                if orphan and (row["run_id"], row["job_id"]) != (run_id, job_id):
                    return False  # an orphan of a dead scheduler works on it; its own run adopts it
            db.execute(
                "INSERT OR REPLACE INTO claims VALUES (?, ?, ?, ?, ?)",
                (key, run_id, job_id, os.getpid(), time.time()),
            )
            return True

    def release(self, key: str) -> None:
        with self.transaction() as db:
            db.execute("DELETE FROM claims WHERE key = ? AND pid = ?", (key, os.getpid()))


def job_result(job: dict[str, Any]) -> dict[str, Any] | None:
    """What a finished job wrote to its work directory's result.json (None while it has none)."""
    path = Path(job["work_dir"]) / "result.json"
    return json.loads(path.read_text()) if path.is_file() else None


def lease_holder(run: dict[str, Any]) -> int | None:
    """The pid of the scheduler holding this run, or None: its heartbeat is recent and, on this host,
    its process exists (a pid reused by another process does not beat)."""
    pid, beat = run.get("scheduler_pid"), run.get("heartbeat")
    if not pid or beat is None or time.time() - beat > LEASE_SECONDS:
        return None
    if run.get("scheduler_host") == socket.gethostname() and not _alive(pid):
        return None
    return pid


def job_process_alive(job: dict[str, Any]) -> bool:
    """The job's recorded process still runs, and is that job's (its command line names the job's work
    directory), not another process that reused the pid."""
    if not _alive(job.get("pid")):
        return False
    try:
        cmdline = (
            Path(f"/proc/{job['pid']}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        )
    except OSError:
        return True  # no /proc (not Linux): the pid is all there is to go on
    return str(job["work_dir"]) in cmdline


def find_job_process(work_dir: str) -> int | None:
    """A live job process for this work directory that the store may not know of (its scheduler died
    between launching it and recording its pid): a session leader whose command line names the directory.
    Every job is launched in a session of its own; a user's shell or `tail -f` on its log is not."""
    proc = Path("/proc")
    if not proc.is_dir():
        return None
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        pid = int(entry.name)
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            leader = os.getsid(pid) == pid
        except (OSError, ProcessLookupError):
            continue
        if leader and work_dir in cmdline and pid != os.getpid() and _alive(pid):
            return pid
    return None


def _alive(pid: int | None) -> bool:
    """The process exists and is not a zombie (an orphan nobody reaps still answers signals)."""
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"
