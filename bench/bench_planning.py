"""Seconds per re-plan of random shooting (140 sequences x T = 10) for the `demo` preset at K = 1..3.

    MUJOCO_GL=egl uv run python bench/bench_planning.py [--repeats 3] [--threads 2] [--oracle]

A re-plan is what `ghvae eval plan` times: sampling the 140 sequences, one batched `predict` call
(context 2, 64x64) and the L1 cost against the goal. Weights are untrained (the time does not depend
on them). With --oracle, the same re-plan with the simulator as the model on tabletop-push and
Meta-World push-v3 (restore the state, step and render 1400 frames). Prints a table and, with --json, the
numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from ghvae.build import build_model  # noqa: E402
from ghvae.config import load_model_config  # noqa: E402
from ghvae.planning.actions import uniform_distribution  # noqa: E402
from ghvae.planning.models import CheckpointPredictor, ForesightController, History, SimulatorOracle  # noqa: E402
from ghvae.planning.planners import PlannerConfig  # noqa: E402


def time_replans(
    controller: ForesightController, history: History, goal: torch.Tensor, repeats: int
) -> list[float]:
    rng = np.random.default_rng(0)
    controller.act(history, goal, rng)  # warm-up: allocator, oneDNN primitives, GL context
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        controller.act(history, goal, rng)
        times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--modules", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--oracle", action="store_true", help="also time the simulator oracle")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    config = PlannerConfig()
    low, high = np.full(4, -1.0), np.full(4, 1.0)
    dist = uniform_distribution(low, high)
    rows = []
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; {config.samples} sequences x T = "
        f"{config.horizon}, context 2, 64x64; median of {args.repeats}"
    )
    print(f"{'model':>24} {'params M':>9} {'s/re-plan':>10} {'min':>7} {'max':>7}")
    for k in args.modules:
        torch.manual_seed(0)
        model = build_model(load_model_config("demo", num_modules=k)).eval()
        model.drop_unused()
        params = sum(p.numel() for p in model.parameters()) / 1e6
        frames = [torch.rand(3, 64, 64) for _ in range(2)]
        history = History(frames, [np.zeros(4, np.float32)])
        controller = ForesightController(f"demo K={k}", CheckpointPredictor(model, 2), config, dist)
        times = time_replans(controller, history, torch.rand(3, 64, 64), args.repeats)
        rows.append(
            {"model": f"demo K={k}", "params_m": params, "seconds": statistics.median(times), "all": times}
        )
        print(
            f"{rows[-1]['model']:>24} {params:9.2f} {statistics.median(times):10.2f} {min(times):7.2f} {max(times):7.2f}"
        )
    if args.oracle:
        from ghvae.envs import make_env

        for name in ("tabletop-push", "metaworld/push-v3"):
            env = make_env(name, resolution=64, seed=0)
            history = History([], [], env.get_physics_state())
            controller = ForesightController(f"oracle {name}", SimulatorOracle(env), config, dist)
            times = time_replans(controller, history, torch.rand(3, 64, 64), args.repeats)
            controller.close()
            rows.append(
                {
                    "model": f"oracle {name}",
                    "params_m": 0.0,
                    "seconds": statistics.median(times),
                    "all": times,
                }
            )
            print(
                f"{rows[-1]['model']:>24} {'-':>9} {statistics.median(times):10.2f} {min(times):7.2f} {max(times):7.2f}"
            )
    if args.json:
        print(json.dumps({"threads": torch.get_num_threads(), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
