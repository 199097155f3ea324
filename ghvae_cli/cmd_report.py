"""`ghvae report RUN`: the run's results as runs/<id>/report.md, with its pictures.

It reads the store and each job's result, so it ties the orchestrator's records to the profiler's memory
report: that is why it lives in the command line, the one layer that may import both.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

from ghvae.errors import GhvaeError
from ghvae.fileio import atomic_write_text


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="write runs/<id>/report.md: stages, predictions, memory, planning"
    )
    p.add_argument("run")
    p.add_argument("--runs-dir", type=Path, default=Path("runs"))
    p.add_argument("--out", type=Path, default=None, help="also write a small JSON result here (report jobs)")
    p.set_defaults(func=report_command)


def _link(target: Path, run_dir: Path) -> str:
    return os.path.relpath(target, run_dir)


def _num(value: Any, digits: int = 3) -> str:
    return f"{value:.{digits}f}" if isinstance(value, int | float) else "–"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def memory_section(run_dir: Path, out_dir: Path) -> list[str]:
    """The profiler's estimate for this run's stages beside what they measured, then the paper's table
    (end-to-end vs greedy, K = 1..K) for the run's model and batch, as text and as a plot."""
    from dataclasses import replace

    from profiling.report import build_rows, format_table, plot_rows
    from profiling.sources import estimate_stage, find_stages, format_stages
    from profiling.step import PAPER_CONDITIONS

    try:
        records = find_stages(run_dir)
    except GhvaeError as error:  # a run without finished stages has no memory section
        return [f"(no memory report: {error})"]
    estimates = [estimate_stage(r) for r in records]
    lines = ["```", format_stages(records, estimates).rstrip(), "```", ""]
    largest = max(records, key=lambda r: (r.config.num_modules, r.mode == "greedy"))  # the stages' batch
    if not largest.config.hierarchical:
        return lines
    conditions = replace(
        PAPER_CONDITIONS,
        batch_size=largest.batch_size or PAPER_CONDITIONS.batch_size,
        context=largest.context or PAPER_CONDITIONS.context,
        horizon=largest.horizon or PAPER_CONDITIONS.horizon,
    )
    configs = {k: largest.config.truncated(k) for k in range(1, largest.config.num_modules + 1)}
    rows = build_rows(configs, ["e2e", "greedy"], conditions)
    plot = out_dir / "memory.png"
    plot_rows(rows, plot, title=f"training memory of this run's model, batch {conditions.batch_size}")
    return lines + [
        "End-to-end against greedy training of the same model at each K (estimated, `ghvae memory`):",
        "",
        "```",
        format_table(rows, conditions).rstrip(),
        "```",
        "",
        f"![memory per K]({_link(plot, run_dir)})",
    ]


def stages_section(jobs: list[dict[str, Any]], videos: dict[str, Any], run_dir: Path) -> list[str]:
    """Each stage's validation ELBO and rollout scores, with copy-last-frame on the same windows."""
    from orchestrator.store import job_result

    lines = [
        "## Stages",
        "",
        "Validation ELBO terms of each stage's model (held-out windows, teacher forcing), and its rollout "
        "from the context frames (best of N samples, per-frame PSNR capped at 40 dB) beside copying the "
        "last context frame on the same windows. Action sensitivity: the mean absolute pixel change of the "
        "rollout when the window's actions are swapped for another window's (same noise); `truth` is the "
        "same change in the simulator's replay of both. SSIM, moving pixels: over the pixels whose 7×7 "
        "window sees the truth change after the context (the arm, pushed objects). Pictures: top row ground truth, below the samples.",
        "",
    ]
    rows, pictures, copy = [], [], None
    for job in jobs:
        if job["kind"] not in ("train", "finetune") or not (result := job_result(job)):
            continue
        video = videos.get(job["id"], (None, {}))[1]
        if copy is None and video.get("copy_last_psnr") is not None:
            copy = video
        gain = video.get("psnr") - video["copy_last_psnr"] if video.get("copy_last_psnr") else None
        rows.append(
            [
                job["id"],
                str(result.get("steps")),
                _num(result.get("val_loss"), 4),
                _num(result.get("val_psnr"), 2),
                _num(video.get("psnr"), 2),
                (f"{gain:+.2f}" if gain is not None else "–"),
                _num(video.get("ssim"), 3),
                _num(video.get("ssim_moving"), 3),
                _num(video.get("action_sensitivity"), 4),
                _num(result.get("seconds"), 0),
            ]
        )
        grid = Path(video["grid"]) if video.get("grid") else None
        if grid is not None and grid.is_file():
            pictures += [f"**{job['id']}**", "", f"![{job['id']} predictions]({_link(grid, run_dir)})", ""]
    if copy is not None:
        rows.insert(
            0,
            [
                "copy last frame (no model)",
                "–",
                "–",
                "–",
                _num(copy["copy_last_psnr"], 2),
                "±0.00",
                _num(copy["copy_last_ssim"], 3),
                _num(copy.get("copy_last_ssim_moving"), 3),
                f"0 (truth {_num(copy.get('action_sensitivity_truth'), 4)})",
                "–",
            ],
        )
    header = [
        "stage",
        "steps",
        "val loss",
        "val PSNR (teacher forced)",
        "PSNR (rollout)",
        "vs copy (dB)",
        "SSIM",
        "SSIM, moving pixels",
        "action sensitivity",
        "seconds",
    ]
    return lines + _table(header, rows) + ["", *pictures]


def state_line(run_state: str, jobs: list[dict[str, Any]]) -> str:
    """What the report covers. The report job is the run's last, so while it writes the run is still
    `running`: the state of the jobs it reports on is the truth, not the run's."""
    counts: dict[str, int] = {}
    for job in jobs:
        counts[job["state"]] = counts.get(job["state"], 0) + 1
    if counts.get("done", 0) == len(jobs):
        return f"every job done ({len(jobs)} of {len(jobs)})"
    shown = ", ".join(f"{n} {state}" for state, n in sorted(counts.items()))
    return f"run {run_state}; of its {len(jobs)} jobs {shown} (this report covers the finished ones)"


def build_report(run_id: str, runs_dir: Path) -> Path:
    from orchestrator.store import Store, job_result

    store = Store(runs_dir)
    run = store.run(run_id)
    if run is None:
        raise GhvaeError(f"no run {run_id!r} in {runs_dir}; `ghvae status` lists the runs")
    run_dir = runs_dir / run_id
    jobs = [j for j in store.jobs(run_id) if j["kind"] != "report"]
    lines = [
        f"# Run `{run_id}`",
        "",
        f"Plan: `{run['plan_path']}`"
        + (f", sweep member `{run['overrides']}`" if run["overrides"] not in ("{}", None) else ""),
        f"State: {state_line(run['state'], jobs)}, written {time.strftime('%Y-%m-%d %H:%M')}.",
        "",
    ]

    lines += jobs_section(jobs)
    videos = {}
    for job in jobs:
        if job["kind"] == "eval-video" and (result := job_result(job)):
            model_job = job["deps"][0]
            videos[model_job] = (job, result)
    lines += stages_section(jobs, videos, run_dir)
    lines += planning_section(jobs, run_dir)
    lines += [
        "## Memory",
        "",
        "Each stage's training steps, measured over the stage process's own baseline after its first step, "
        "beside the profiler's estimate for the same configuration (`ghvae memory RUN`); one unit per "
        "table, the paper's figures converted to it.",
        "",
    ]
    lines += memory_section(run_dir, run_dir) + [""]
    path = run_dir / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def jobs_section(jobs: list[dict[str, Any]]) -> list[str]:
    rows = []
    for job in jobs:
        duration = (job["ended"] - job["started"]) if job["started"] and job["ended"] else None
        peak = f"{job['peak_memory'] / 2**30:.2f} GiB" if job["peak_memory"] else ""
        rows.append(
            [
                job["id"],
                job["kind"],
                job["state"] + (" (reused)" if job["reused"] else ""),
                _num(duration, 0) + " s" if duration else "",
                peak,
            ]
        )
    return ["## Jobs", "", *_table(["job", "kind", "state", "duration", "peak memory"], rows), ""]


def planning_section(jobs: list[dict[str, Any]], run_dir: Path) -> list[str]:
    """Each planning evaluation's success beside the references, and links to recorded trials."""
    from orchestrator.store import job_result

    plans = [(j, r) for j in jobs if j["kind"] == "eval-plan" and (r := job_result(j))]
    if not plans:
        return []
    lines = [
        "## Planning",
        "",
        "Visual-foresight planning (the paper's appendix B.2: sample, predict, execute the best prefix, "
        "re-plan) on the tasks; success: every moved object within tolerance of its goal. Planner: kind, "
        "sequences × horizon, the shortest prefix executed (the paper: 1).",
        "",
    ]
    rows = []
    for job, result in plans:
        model, planner = job["id"].rsplit("-", 1)[-1], result.get("planner") or {}
        rows.append(
            [
                Path(str(result.get("tasks", ""))).name,
                model,
                "–"  # random actions play sampled sequences without a planner
                if model == "random"
                else f"{planner.get('kind')} {planner.get('samples')} × {planner.get('horizon')}, "
                f"≥ {planner.get('min_prefix', 1)}",
                f"{_num(result.get('success_rate'), 2)} ± {_num(result.get('stderr'), 2)}",
                f"{result.get('successes')}/{result.get('trials')}",
                _num(result.get("mean_final_distance"), 3),
                str(result.get("replans", "")),
                _num(result.get("replan_seconds"), 2),
            ]
        )
    header = ["tasks", "model", "planner", "success rate", "solved", "mean final distance (m)", "re-plans",
              "s per re-plan"]  # fmt: skip
    lines += _table(header, rows)
    lines.append("")
    for job, _ in plans:
        videos_dir = Path(job["work_dir"]) / "record"
        for mp4 in sorted(videos_dir.glob("*.mp4"))[:2]:
            lines.append(f"- [{job['id']}: {mp4.name}]({_link(mp4, run_dir)})")
    return [*lines, ""]


def report_command(args: argparse.Namespace) -> int:
    path = build_report(args.run, args.runs_dir)
    print(f"report: {path}")
    if args.out is not None:
        from ghvae.fileio import atomic_write_json

        atomic_write_json(args.out, {"report": str(path)})
    return 0
