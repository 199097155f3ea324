"""The ablation tables of docs/ablations.md from a finished `ghvae submit jobs/ablations.yaml` sweep.

    uv run python bench/ablation_tables.py [--runs-dir runs] [--name ablations]

Reads the newest sweep of that plan name from the run store: every trained model's validation terms and
rollout metrics (best of N samples, mean ± standard error over held-out windows; SSIM also on the pixels
that see motion, where the evaluation measured it) beside copy-last-frame on the same windows, its action
sensitivity, its total training steps, each stage's estimated peak memory, and the planning results
(success ± standard error over trials). Prints Markdown.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ghvae.errors import GhvaeError
from orchestrator.store import Store, job_result
from profiling.sources import estimate_stage, find_stages


def _result(job: dict[str, Any]) -> dict[str, Any]:
    return (job_result(job) or {}) if job["state"] == "done" else {}


def _member(overrides: dict[str, Any]) -> str:
    if overrides.get("model.preset", "").startswith("svg"):
        return "SVG'"
    if overrides.get("model.prior") == "uniform":
        return "GHVAE, uniform prior"
    if overrides.get("stages.mode") == "end-to-end":
        return "GHVAE, end to end"
    if overrides.get("model.overrides"):
        return "GHVAE, K = 1, the paper's settings"
    if overrides.get("model.modules") == 1:
        return "GHVAE, K = 1 only"
    return "GHVAE"


def _training(job: dict[str, Any]) -> str:
    """How the model of a train/finetune job was trained, as the tables say it."""
    named = {"finetune": "greedy + end-to-end fine-tuning", "train-e2e": "from scratch"}
    return named.get(job["id"], f"greedy, K = {job['module']}")


def newest_sweep(store: Store, name: str) -> list[dict[str, Any]]:
    """The runs of the newest submission of plan `name`: its members share the plan text and were created
    within a minute of each other."""
    runs = [r for r in store.runs() if r["name"] == name]
    if not runs:
        raise SystemExit(f"no run named {name!r} in {store.runs_dir}: submit jobs/{name}.yaml first")
    newest = max(runs, key=lambda r: r["created"])
    members = [
        r
        for r in runs
        if r["plan_yaml"] == newest["plan_yaml"] and abs(r["created"] - newest["created"]) < 60
    ]
    return sorted(members, key=lambda r: r["id"])


MEMBER_ORDER = [
    "GHVAE",
    "GHVAE, K = 1 only",
    "GHVAE, K = 1, the paper's settings",
    "GHVAE, end to end",
    "GHVAE, uniform prior",
    "SVG'",
]


def _moving(video: dict[str, Any], key: str = "ssim_moving") -> str:
    """SSIM on the pixels that see motion (docs/evaluation.md), a model's beside copy's, where the
    evaluation measured it; `key="copy_last_ssim_moving"` gives copy's alone."""
    if video.get(key) is None:
        return "–"
    if key == "copy_last_ssim_moving":
        return f"{video[key]:.3f}"
    return f"{video[key]:.3f} ({video[key] - video['copy_last_ssim_moving']:+.3f})"


def _steps_before(job: dict[str, Any], jobs: dict[str, dict[str, Any]]) -> int:
    """Training steps of this model and every stage it started from (the budget it had in total)."""
    steps = int(_result(job).get("steps") or 0)
    parents = [jobs[d] for d in job["deps"] if d in jobs and jobs[d]["kind"] in ("train", "finetune")]
    return steps + sum(_steps_before(p, jobs) for p in parents)


def tables(store: Store, name: str) -> str:
    sweep = sorted(
        newest_sweep(store, name),
        key=lambda r: MEMBER_ORDER.index(_member(json.loads(r["overrides"] or "{}"))),
    )
    models, plans, seen, copy = [], [], set(), None
    for run in sweep:
        member = _member(json.loads(run["overrides"] or "{}"))
        jobs = {j["id"]: j for j in store.jobs(run["id"])}
        try:
            stages = find_stages(store.runs_dir / run["id"])
        except GhvaeError:  # a member cancelled before any stage finished
            continue
        estimated = {r.directory.name: estimate_stage(r).peak_bytes for r in stages}
        for job_id, job in jobs.items():
            if job["kind"] == "eval-video":
                trained = jobs[job["deps"][0]]
                train, video = _result(trained), _result(job)
                what = _training(trained)
                if (member, what) in seen or not video:
                    continue
                seen.add((member, what))
                copy = copy or video
                steps = f"{train.get('steps')} × {trained['spec'].get('batch_size')}"
                models.append(
                    f"| {member} | {what} | {trained['module']} | {steps} | {_steps_before(trained, jobs)} "
                    f"| {train.get('val_mse', float('nan')):.5f} "
                    f"| {video['psnr']:.2f} ± {video['psnr_stderr']:.2f} ({video['psnr'] - video['copy_last_psnr']:+.2f}) "
                    f"| {video['ssim']:.3f} ± {video['ssim_stderr']:.3f} ({video['ssim'] - video['copy_last_ssim']:+.3f}) "
                    f"| {_moving(video)} "
                    f"| {video['action_sensitivity']:.4f} "
                    f"| {estimated.get(Path(trained['work_dir']).name, 0) / 1e6:.0f} |"
                )
            elif job["kind"] == "eval-plan" and (result := _result(job)):
                label = job_id.rsplit("-", 1)[-1]
                label = (
                    f"{member}, {_training(jobs[job['deps'][0]])}"
                    if label == "checkpoint"
                    else f"reference: {label}"
                )
                if label in seen:
                    continue
                seen.add(label)
                plans.append(
                    f"| {label} | {result['success_rate']:.0%} ± {result['stderr']:.0%} | {result['trials']} "
                    f"| {result['mean_final_distance'] * 100:.1f} (from {result['mean_initial_distance'] * 100:.1f}) "
                    f"| {result['replan_seconds']:.1f} |"
                )
    baseline = (
        f"| copy last frame (no model) | – | – | – | – | – | {copy['copy_last_psnr']:.2f} ± "
        f"{copy['copy_last_psnr_stderr']:.2f} | {copy['copy_last_ssim']:.3f} ± {copy['copy_last_ssim_stderr']:.3f} "
        f"| {_moving(copy, 'copy_last_ssim_moving')} | 0 (truth {copy['action_sensitivity_truth'] or float('nan'):.4f}) | – |"
        if copy
        else ""
    )
    out = [
        f"Runs {', '.join(f'`{r["id"]}`' for r in sweep)}.",
        "",
        "| model | training | K | steps × batch | steps in all | val MSE (teacher forced) "
        "| rollout PSNR, dB (vs copy) | rollout SSIM (vs copy) | SSIM, moving pixels (vs copy) "
        "| action sensitivity | step peak, estimated (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        baseline,
        *models,
    ]
    if plans:
        out += [
            "",
            "| planner's model | success | trials | final distance (cm) | s per re-plan |",
            "|---|---|---|---|---|",
            *sorted(plans, key=lambda row: row.startswith("| reference")),
        ]
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"))
    parser.add_argument("--name", default="ablations")
    args = parser.parse_args()
    print(tables(Store(args.runs_dir), args.name))


if __name__ == "__main__":
    main()
