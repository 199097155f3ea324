"""The profiler against an independent measure: estimate vs peak memory of the real step, per K and variant.

    nice -n 19 .venv/bin/python bench/bench_memory.py [--preset paper] [--modules 1-3] [--variants e2e,greedy]
    .venv/bin/python bench/bench_memory.py --speed [--jobs 1 2]   # how long `ghvae memory` (estimates) takes

Each case is `profiling.step.profile_step(..., mode="measure")`: the estimate (FakeTensorMode, this
process) beside the step run for real in a fresh process (`profiling.measure`: on CPU the peak anonymous
RSS from /proc with a 1 MiB mmap threshold, then again with the default allocator to show what its heap
retains; on CUDA torch.cuda.max_memory_allocated), one case at a time. Prints one JSON line per
case as it finishes, then a Markdown table. The paper's conditions: batch 1, horizon 10, 2 context
frames, 64x64, fp32. A paper-preset case on CPU takes minutes and 3-6 GB of RAM.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ghvae.config import load_model_config  # noqa: E402
from ghvae_cli.cmd_memory import parse_modules  # noqa: E402
from profiling.report import GB  # noqa: E402
from profiling.step import PAPER_CONDITIONS, StepProfile, profile_step  # noqa: E402


def markdown(results: list[StepProfile], device: str) -> str:
    lines = [
        f"| K | variant | estimate (GB) | measured (GB) | estimate / measured | step growth: estimate | "
        f"measured | measured by ({device}) | default allocator (GB) | heap retained (GB) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in results:
        m = p.measured or {}
        grow = p.peak_bytes - p.start_bytes
        lines.append(
            f"| {p.modules} | {p.variant} | {p.peak_bytes / GB:.3f} | {m['peak_bytes'] / GB:.3f} | "
            f"{p.ratio:.3f} | {grow / GB:.3f} | {m['growth_bytes'] / GB:.3f} | {m['source']} | "
            + (
                f"{m['default_allocator']['peak_bytes'] / GB:.3f} | {m['heap_retained_bytes'] / GB:.3f} |"
                if "default_allocator" in m
                else "- | - |"
            )
        )
    return "\n".join(lines)


def speed(preset: str, jobs_list: list[int]) -> None:
    """The paper table (K = 1..6, every variant) as a user runs it, a fresh process per setting: wall
    seconds, and what the command reports about itself (steps profiled, peak RSS)."""
    for jobs in jobs_list:
        started = time.perf_counter()
        cmd = [sys.executable, "-m", "ghvae_cli.main", "memory", "--preset", preset, "--jobs", str(jobs)]
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=True).stdout
        wall = time.perf_counter() - started
        footer = re.search(
            r"(\d+) training steps profiled .* in ([\d.]+) s; peak resident memory .* ([\d.]+) GB", out
        )
        record = {
            "preset": preset,
            "jobs": jobs,
            "command_wall_s": round(wall, 1),
            "profiling_s": float(footer[2]) if footer else None,
            "steps": int(footer[1]) if footer else None,
            "peak_rss_gb": float(footer[3]) if footer else None,
        }
        print(json.dumps(record), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--modules", default="1-3")
    parser.add_argument("--variants", default="e2e,greedy")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--speed", action="store_true", help="time `ghvae memory` instead")
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2], help="--speed: worker counts")
    args = parser.parse_args()
    if args.speed:
        speed(args.preset, args.jobs)
        return
    full = load_model_config(args.preset, {"resolution": 64})
    conditions = replace(PAPER_CONDITIONS, device=args.device)
    results = []
    for k in parse_modules(args.modules, full.num_modules):
        for variant in args.variants.split(","):
            if k == 1 and variant != "e2e" and "e2e" in args.variants:
                continue  # at K = 1 nothing is frozen: greedy is the end-to-end step
            profile = profile_step(full.truncated(k), variant.strip(), conditions, "measure")
            results.append(profile)
            record = {
                "K": k,
                "variant": variant,
                "estimate_gb": profile.peak_bytes / GB,
                "ratio": profile.ratio,
            }
            print(json.dumps({**record, "measured": profile.measured}), flush=True)
    print()
    print(markdown(results, args.device))


if __name__ == "__main__":
    main()
