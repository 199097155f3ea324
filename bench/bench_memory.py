"""How long `ghvae memory` takes: the paper table (K = 1..6, every variant), serially and in workers.

    .venv/bin/python bench/bench_memory.py [--preset paper] [--jobs 1 2]

Runs the command as a user does (a fresh process per setting) and prints one JSON line per setting:
wall seconds of the whole command, and what it reports about itself (steps profiled, peak RSS).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    for jobs in args.jobs:
        started = time.perf_counter()
        cmd = [sys.executable, "-m", "ghvae_cli.main", "memory", "--preset", args.preset, "--jobs", str(jobs)]
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=True).stdout
        wall = time.perf_counter() - started
        footer = re.search(
            r"(\d+) training steps profiled .* in ([\d.]+) s; peak resident memory .* ([\d.]+) GB", out
        )
        print(
            json.dumps(
                {
                    "preset": args.preset,
                    "jobs": jobs,
                    "command_wall_s": round(wall, 1),
                    "profiling_s": float(footer[2]) if footer else None,
                    "steps": int(footer[1]) if footer else None,
                    "peak_rss_gb": float(footer[3]) if footer else None,
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
