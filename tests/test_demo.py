"""The demo plan (jobs/demo.yaml) end to end to its report, shrunk to the tiny preset and a few steps."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator.store import Store

REPO = Path(__file__).resolve().parents[1]


def shrunk_demo(tmp: Path) -> Path:
    """jobs/demo.yaml with every job kept and every size cut: the same stages, evaluations and report."""
    plan = yaml.safe_load((REPO / "jobs" / "demo.yaml").read_text())
    plan["dataset"].update(root=str(tmp / "data" / "explore"), resolution=32, horizon=4)
    plan["dataset"]["collect"].update(episodes=6, steps=8)
    plan["model"]["preset"] = "tiny"
    plan["stages"].update(steps=3, checkpoint_every=3, log_every=1, per_module={})
    plan["finetune"]["steps"] = 2
    video, planning = plan["evaluations"]
    video.update(samples=1, windows=2)
    planning.update(tasks=str(tmp / "data" / "goals"), trials=1, max_steps=2, sequences=8)
    planning["collect_tasks"].update(episodes=1, steps=6)
    plan["resources"]["retries"] = 0
    path = tmp / "demo.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


@pytest.mark.timeout(900)  # every job its own process: about 1.5 minutes on 2 idle cores
def test_the_demo_plan_runs_to_its_report(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "ghvae_cli.main",
            "submit",
            str(shrunk_demo(tmp_path)),
            "--runs-dir",
            str(runs),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=880,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    run_id = done.stdout.split()[0]
    jobs = {j["id"]: j for j in Store(runs).jobs(run_id)}
    assert all(j["state"] == "done" for j in jobs.values()), {k: j["state"] for k, j in jobs.items()}
    modules = yaml.safe_load((REPO / "jobs" / "demo.yaml").read_text())["model"]["modules"]
    greedy = {f"train-{k}" for k in range(1, modules + 1)} | {f"cache-{k}" for k in range(1, modules)}
    assert greedy | {"collect", "finetune", "tasks-2"} <= set(jobs)
    assert {"eval-plan-2-checkpoint", "eval-plan-2-oracle", "eval-plan-2-random", "report"} <= set(jobs)
    assert sum(j.startswith("eval-video-1-") for j in jobs) == modules + 1  # every stage and the fine-tuned

    report = (runs / run_id / "report.md").read_text()
    for section in ("## Jobs", "## Stages", "## Planning", "## Memory"):
        assert section in report
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(pictures) >= 4 and all((runs / run_id / p).resolve().is_file() for p in pictures)
    assert any(p.endswith(".mp4") for p in re.findall(r"\]\(([^)]+\.mp4)\)", report))
    for model in ("checkpoint", "oracle", "random"):
        result = json.loads((Path(jobs[f"eval-plan-2-{model}"]["work_dir"]) / "result.json").read_text())
        assert result["trials"] == 1 and 0.0 <= result["success_rate"] <= 1.0
