"""The run commands a user types after submitting: status, finetune again, submit --dry-run, the report."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from ghvae_cli.main import main
from orchestrator.scheduler import create_runs
from orchestrator.store import Store

TINY = {
    "name": "tiny",
    "dataset": {
        "synthetic": {"episodes": 24, "episode_length": 10},
        "resolution": 32,
        "context": 2,
        "horizon": 4,
    },
    "model": {"preset": "tiny", "modules": 2},
    "stages": {"steps": 12, "batch_size": 4, "checkpoint_every": 4, "log_every": 2},
    "resources": {"retries": 0},
    "report": True,
}


def write(tmp: Path, plan: dict, name: str = "plan") -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


def test_status_shows_every_job_name_whole_in_an_80_column_terminal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    plan = TINY | {
        "finetune": {"steps": 5},
        "evaluations": [{"kind": "video", "per_stage": True, "windows": 4}],
    }
    runs = tmp_path / "runs"
    [run_id] = create_runs(write(tmp_path, plan), runs)
    store = Store(runs)
    for job in store.jobs(run_id):
        store.set_job(
            run_id,
            job["id"],
            state="done",
            reused=1,
            started=1.0,
            ended=1234.5,
            peak_memory=3 * 2**30,
            last_metrics={"loss": 0.123456},
        )
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["status", run_id, "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    first_words = [line.split()[0] for line in out.splitlines() if line.strip()]
    ids = [j["id"] for j in store.jobs(run_id)]
    assert len(ids) == 9 and "eval-video-1-finetune" in ids
    for job_id in ids:
        assert job_id in first_words, f"{job_id} not shown whole:\n{out}"
    assert "…" not in out and max(len(line) for line in out.splitlines()) <= 80
    assert "0.1235" in out and "3.00" in out  # numbers are whole too


def test_the_report_written_by_the_runs_last_job_says_every_job_is_done(tmp_path: Path) -> None:
    from ghvae_cli.cmd_report import build_report

    runs = tmp_path / "runs"
    [run_id] = create_runs(write(tmp_path, TINY), runs)
    store = Store(runs)
    store.set_run(run_id, state="running")
    store.set_job(run_id, "prepare", state="done")
    store.set_job(run_id, "train-1", state="running")
    text = build_report(run_id, runs).read_text()  # `ghvae report RUN` typed while the run goes on
    assert "State: run running; of its 4 jobs 1 done, 2 pending, 1 running" in text
    for job in store.jobs(run_id):
        store.set_job(run_id, job["id"], state="running" if job["kind"] == "report" else "done")
    text = build_report(run_id, runs).read_text()  # what the report job itself writes
    assert "State: every job done (4 of 4)" in text and "running" not in text
