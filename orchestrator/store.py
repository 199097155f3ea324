"""Run and job state in SQLite (WAL) under the runs directory: safe for several schedulers at once."""

from __future__ import annotations

import json
import os
import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id TEXT PRIMARY KEY, name TEXT, plan_path TEXT, plan_yaml TEXT, overrides TEXT, backend TEXT,
    state TEXT, created REAL, ended REAL, scheduler_pid INTEGER
);
CREATE TABLE IF NOT EXISTS jobs (
    run_id TEXT, id TEXT, kind TEXT, module INTEGER, key TEXT, deps TEXT, spec TEXT, processes INTEGER,
    state TEXT, attempts INTEGER DEFAULT 0, max_attempts INTEGER, pid INTEGER, started REAL, ended REAL,
    exit_code INTEGER, log_path TEXT, work_dir TEXT, peak_memory INTEGER, last_metrics TEXT, reused INTEGER DEFAULT 0,
    PRIMARY KEY (run_id, id)
);
CREATE TABLE IF NOT EXISTS claims (key TEXT PRIMARY KEY, run_id TEXT, job_id TEXT, pid INTEGER, claimed REAL);
"""

JOB_STATES = ("pending", "running", "done", "failed", "cancelled")


class Store:
    def __init__(self, runs_dir: Path) -> None:
        self.runs_dir = Path(runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.runs_dir / "state.sqlite"
        with self.connect() as db:
            db.executescript(SCHEMA)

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
                "INSERT INTO runs VALUES (?, ?, ?, ?, ?, ?, 'pending', ?, NULL, NULL)",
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

    # -- claims: one process works on a shared job key at a time ------------------------------------
    def claim(self, key: str, run_id: str, job_id: str) -> bool:
        """Claim a job key for this scheduler; a claim whose scheduler died is taken over."""
        with self.transaction() as db:
            row = db.execute("SELECT * FROM claims WHERE key = ?", (key,)).fetchone()
            if row is not None and (row["run_id"], row["job_id"]) != (run_id, job_id) and _alive(row["pid"]):
                return False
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


def _alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
