"""The run commands a user types after submitting: status, finetune again, submit --dry-run, the report."""

from __future__ import annotations

import json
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


def finished(runs: Path, run_id: str) -> Store:
    store = Store(runs)
    for job in store.jobs(run_id):
        store.set_job(run_id, job["id"], state="done")
    store.set_run(run_id, state="done")
    return store


def test_finetune_again_after_a_finished_fine_tuning_adds_a_job_keyed_by_its_settings(tmp_path: Path) -> None:
    from ghvae.errors import GhvaeError
    from orchestrator.finetune import add_finetune

    runs = tmp_path / "runs"
    plan = TINY | {"finetune": {"steps": 50, "lr": 3e-4, "lr_schedule": "cosine"}}
    [run_id] = create_runs(write(tmp_path, plan), runs)
    store = finished(runs, run_id)
    with pytest.raises(GhvaeError, match=r"already fine-tuned with these settings \(job finetune, done"):
        add_finetune(store, run_id, {"steps": 50})  # what the plan already did
    assert add_finetune(store, run_id, {"steps": 20}) == "finetune-2"
    jobs = {j["id"]: j for j in store.jobs(run_id)}
    new, old = jobs["finetune-2"], jobs["finetune"]
    assert new["state"] == "pending" and new["deps"] == old["deps"] == ["train-2"]
    assert new["key"] != old["key"] and new["spec"]["steps"] == 20
    assert new["spec"]["lr"] == 3e-4 and new["spec"]["lr_schedule"] == "cosine"  # the plan's recipe
    assert jobs["report"]["state"] == "pending" and "finetune-2" in jobs["report"]["deps"]
    assert store.run(run_id)["state"] == "pending"
    info = json.loads((runs / run_id / "run.json").read_text())
    assert info["final_model"] == str(Path(new["work_dir"]).resolve() / "model")
    with pytest.raises(GhvaeError, match=rf"finetune-2, pending\); `ghvae resume {run_id}` continues it"):
        add_finetune(store, run_id, {"steps": 20})
    assert add_finetune(store, run_id, {"steps": 20, "lr": 1e-3}) == "finetune-3"
    assert add_finetune(store, run_id, {"steps": 20, "ema_decay": 0.99}) == "finetune-4"
    assert {j["id"]: j for j in store.jobs(run_id)}["finetune-4"]["spec"]["ema_decay"] == 0.99
    with pytest.raises(GhvaeError, match="ema_decay"):
        add_finetune(store, run_id, {"steps": 20, "ema_decay": 1.0})  # an average needs a decay below 1


def test_the_finetune_command_refuses_an_identical_request_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    runs = tmp_path / "runs"
    [run_id] = create_runs(write(tmp_path, TINY | {"finetune": {"steps": 5}}), runs)
    finished(runs, run_id)
    assert main(["finetune", run_id, "--steps", "5", "--runs-dir", str(runs)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "ask for other settings" in err
    assert [j["id"] for j in Store(runs).jobs(run_id)].count("finetune") == 1


REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("plan", sorted((REPO / "jobs").glob("*.yaml")), ids=lambda p: p.name)
def test_dry_run_lists_every_plans_jobs_and_stage_estimates_and_writes_nothing(
    plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from orchestrator.jobs import expand
    from orchestrator.plan import load_plan

    runs = tmp_path / "runs"
    code = main(["submit", str(plan), "--dry-run", "--runs-dir", str(runs)])
    out = capsys.readouterr().out
    assert not runs.exists()
    # a paper plan whose dataset is not on this machine is still listed, and said to be refused here
    assert code == 0 or (code == 2 and "would refuse it: " in out and "holds no LeRobot dataset" in out)
    _, members = load_plan(plan, on_disk=False)
    for _, member in members:
        for job in expand(member):
            assert f"  {job.id} " in out
    stages = [line for line in out.splitlines() if line.split()[1:2] in (["train"], ["finetune"])]
    assert stages and all("peak memory ~" in line and " GB (batch " in line for line in stages)


def test_dry_run_says_which_jobs_a_runs_directory_already_holds(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from orchestrator.jobs import expand
    from orchestrator.plan import load_plan
    from orchestrator.scheduler import work_dir

    runs, path = tmp_path / "runs", write(tmp_path, TINY)
    _, [(_, plan)] = load_plan(path)
    prepare = next(j for j in expand(plan) if j.id == "prepare")
    work_dir(runs, prepare.key).mkdir(parents=True)
    (work_dir(runs, prepare.key) / "result.json").write_text("{}")
    assert main(["submit", str(path), "--dry-run", "--runs-dir", str(runs)]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line.startswith("  ")}
    assert "reused (done in" in lines["prepare"] and lines["train-1"].endswith("(batch 4, cpu)")
    assert "after prepare, train-1, cache-1" in lines["train-2"] and "new" in lines["train-2"]
    assert sorted(p.name for p in runs.iterdir()) == ["work"]  # no state.sqlite
