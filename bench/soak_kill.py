"""Soak: kill -9 a tiny plan at random points, resume it, and check it ends byte-identical to a run left alone.

    HF_HUB_OFFLINE=1 nice -n 19 .venv/bin/python bench/soak_kill.py              # 20 kill points
    HF_HUB_OFFLINE=1 nice -n 19 .venv/bin/python bench/soak_kill.py --trials 3   # a smoke run

The plan: synthetic moving shapes, the tiny preset, K = 2 greedy stages with a feature cache, checkpoints
every 2 steps. One uninterrupted run gives the reference final model. Each trial submits the plan into a
fresh runs directory, waits a random time within the reference's duration, then kill -9s one of: the
scheduler (`submit`), the scheduler and its running job, or the running job alone. It then runs
`ghvae resume` until the run is done (at most 3 times) and compares the SHA-256 of every file of the final
model with the reference's. Writes bench/out/soak.json; exits 0 only if every trial ended identical.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.store import Store  # noqa: E402

PLAN = {
    "name": "soak",
    "seed": 0,
    "dataset": {
        "synthetic": {"episodes": 16, "episode_length": 8},
        "resolution": 32,
        "context": 2,
        "horizon": 4,
    },
    "model": {"preset": "tiny", "modules": 2},
    "stages": {"steps": 10, "batch_size": 4, "lr": 0.003, "checkpoint_every": 2, "log_every": 2},
    "resources": {"retries": 0, "max_parallel": 1, "device": "cpu"},
    "report": False,
}
VICTIMS = ("scheduler", "scheduler+job", "job")


def ghvae(*args: str) -> list[str]:
    return [sys.executable, "-m", "ghvae_cli.main", *args]


def final_model_digest(runs: Path, run_id: str) -> dict[str, str]:
    """SHA-256 of every file of the run's final model; the manifest's is taken without its `written_at`
    time, the one field two identical trainings cannot share."""
    final = Path(json.loads((runs / run_id / "run.json").read_text())["final_model"])
    digest = {}
    for path in sorted(p for p in final.iterdir() if p.is_file()):
        data = path.read_bytes()
        if path.name == "manifest.json":
            manifest = json.loads(data)
            manifest.pop("written_at", None)
            data = json.dumps(manifest, sort_keys=True).encode()
        digest[path.name] = hashlib.sha256(data).hexdigest()
    return digest


def submit(plan: Path, runs: Path) -> subprocess.Popen:
    return subprocess.Popen(
        ghvae("submit", str(plan), "--runs-dir", str(runs)),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )


def the_run(runs: Path) -> str | None:
    if not (runs / "state.sqlite").is_file():
        return None
    found = Store(runs).runs()
    return found[0]["id"] if found else None


def trial(plan: Path, work: Path, reference: dict[str, str], duration: float, rng: random.Random) -> dict:
    runs = work / "runs"
    delay, victim = rng.uniform(0.0, duration), rng.choice(VICTIMS)
    process = submit(plan, runs)
    time.sleep(delay)
    run_id = the_run(runs)
    running = [j for j in Store(runs).jobs(run_id) if j["state"] == "running"] if run_id else []
    killed = []
    if victim != "job" and process.poll() is None:
        process.kill()
        killed.append("scheduler")
    if victim != "scheduler":
        for job in running:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(job["pid"], signal.SIGKILL)
                killed.append(job["id"])
    process.wait()
    run_id = run_id or the_run(runs)
    resumes = 0
    if run_id is None:  # killed before the run was recorded: submit again, as a user would
        subprocess.run(ghvae("submit", str(plan), "--runs-dir", str(runs)), cwd=REPO, capture_output=True)
        run_id = the_run(runs)
    while Store(runs).run(run_id)["state"] != "done" and resumes < 3:
        subprocess.run(ghvae("resume", run_id, "--runs-dir", str(runs)), cwd=REPO, capture_output=True)
        resumes += 1
    state = Store(runs).run(run_id)["state"]
    identical = state == "done" and final_model_digest(runs, run_id) == reference
    jobs = Store(runs).jobs(run_id)
    return {
        "delay_s": round(delay, 2),
        "victim": victim,
        "killed": killed,
        "running_at_kill": [j["id"] for j in running],
        "resumes": resumes,
        "state": state,
        "identical": identical,
        "launches": {j["id"]: j["attempts"] for j in jobs},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "soak.json")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    root = Path(tempfile.mkdtemp(prefix="ghvae-soak-"))
    try:
        plan = root / "soak.yaml"
        plan.write_text(yaml.safe_dump(PLAN))
        start = time.time()
        done = subprocess.run(
            ghvae("submit", str(plan), "--runs-dir", str(root / "reference")),
            cwd=REPO,
            capture_output=True,
            text=True,
        )
        duration = time.time() - start
        if done.returncode != 0:
            print(done.stderr[-3000:], file=sys.stderr)
            return 1
        reference = final_model_digest(root / "reference", done.stdout.split()[0])
        print(f"reference run: {duration:.0f} s", flush=True)
        results: list[dict] = []
        passed = 0
        args.out.parent.mkdir(parents=True, exist_ok=True)
        for i in range(args.trials):
            result = trial(plan, root / f"trial-{i}", reference, duration, rng)
            results.append(result)
            print(f"trial {i + 1}/{args.trials}: {json.dumps(result)}", flush=True)
            shutil.rmtree(root / f"trial-{i}", ignore_errors=True)
            passed = sum(r["identical"] for r in results)
            summary = {
                "trials": args.trials,
                "completed": len(results),
                "identical": passed,
                "reference_s": round(duration, 1),
                "seed": args.seed,
                "results": results,
            }
            args.out.write_text(
                json.dumps(summary, indent=2) + "\n"
            )  # after every trial: a partial soak counts
        print(f"{passed}/{args.trials} ended byte-identical to the uninterrupted run ({args.out})")
        return 0 if passed == args.trials else 1
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
