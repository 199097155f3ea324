"""Data-side benchmark: collection throughput, window-loader throughput, explore moved share, oracle timings.

    MUJOCO_GL=egl .venv/bin/python bench/bench_data.py            # full (a few minutes on 2 cores)
    MUJOCO_GL=egl .venv/bin/python bench/bench_data.py --quick    # smaller, for a smoke run

Writes bench/out/data.json and prints a summary. Numbers:
- collection: frames/s per worker process (simulate + script + render) and end to end (writing with
  lerobot's encoder included), for --workers 1 and 2;
- moved share: episodes of the explore policy in which an object moved >= 1 cm;
- oracle: mean time of set_physics_state, step, render_frame, get_physics_state (what a planner that
  resets and simulates candidate action sequences pays);
- loader: WindowDataset samples/s (context 2 + horizon 10) from the decoded-frame cache and uncached
  (decoding the video per window), plus the one-off cache build time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def oracle_timings(env_name: str, repeats: int) -> dict[str, float]:
    from ghvae.envs import make_env

    with make_env(env_name, seed=0) as env:
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, (repeats, env.action_dim)).astype(np.float32)
        env.render_frame()  # GL context made outside the timings
        state = env.get_physics_state()

        def mean_ms(fn, n: int = repeats) -> float:  # noqa: ANN001
            start = time.perf_counter()
            for i in range(n):
                fn(i)
            return (time.perf_counter() - start) / n * 1e3

        timings = {
            "set_physics_state_ms": mean_ms(lambda i: env.set_physics_state(state)),
            "get_physics_state_ms": mean_ms(lambda i: env.get_physics_state()),
            "step_ms": mean_ms(lambda i: env.step(actions[i])),
            "render_frame_ms": mean_ms(lambda i: env.render_frame()),
        }
        env.set_physics_state(state)
        start = time.perf_counter()
        for _ in range(10):  # one 10-step candidate rollout with a frame per step, from a reset
            env.set_physics_state(state)
            for a in actions[:10]:
                env.step(a)
                env.render_frame()
        timings["rollout_10_steps_with_frames_ms"] = (time.perf_counter() - start) / 10 * 1e3
        timings["state_size"] = env.state_size
    return timings


def moved_share(env_name: str, episodes: int, steps: int) -> float:
    from ghvae.data.episodes import MOVED_THRESHOLD, EpisodeSpec, run_episode
    from ghvae.envs import make_env

    with make_env(env_name) as env:
        moved = [
            run_episode(env, EpisodeSpec(10_000 + i, 0, "explore", steps)).max_displacement >= MOVED_THRESHOLD
            for i in range(episodes)
        ]
    return float(np.mean(moved))


def collection(env_name: str, root: Path, episodes: int, steps: int, workers: int) -> dict[str, float]:
    from ghvae.data.collect import collect_dataset

    shutil.rmtree(root, ignore_errors=True)
    report = collect_dataset(env_name, root, episodes=episodes, steps=steps, workers=workers, progress=False)
    return {
        "workers": workers,
        "episodes": report.episodes,
        "frames": report.frames,
        "sim_frames_per_s_per_worker": report.sim_frames_per_s_per_worker,
        "end_to_end_frames_per_s": report.frames_per_s,
        "seconds": report.seconds,
        "moved_share": report.moved_share,
    }


def loader(root: Path, cache_dir: Path, samples: int) -> dict[str, float]:
    from ghvae.data.windows import WindowDataset

    shutil.rmtree(cache_dir, ignore_errors=True)
    start = time.perf_counter()
    cached = WindowDataset(root, context=2, horizon=10, split="all", cache_dir=cache_dir, progress=False)
    build = time.perf_counter() - start
    uncached = WindowDataset(root, context=2, horizon=10, split="all", cache=False, progress=False)
    rng = np.random.default_rng(0)
    order = rng.integers(0, len(cached), samples)

    def rate(ds, n: int) -> float:  # noqa: ANN001
        start = time.perf_counter()
        for i in order[:n]:
            ds[int(i)]
        return n / (time.perf_counter() - start)

    return {
        "windows": len(cached),
        "frames": cached.num_frames,
        "cache_build_s": build,
        "cached_samples_per_s": rate(cached, samples),
        "uncached_samples_per_s": rate(uncached, max(samples // 20, 20)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "out" / "data.json")
    args = parser.parse_args()
    episodes, steps = (6, 20) if args.quick else (40, 20)
    results: dict = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "envs": {}}
    work = Path(tempfile.mkdtemp(prefix="ghvae-bench-data-"))
    try:
        for env_name, n in (("tabletop-push", episodes), ("metaworld/push-v3", max(episodes // 4, 3))):
            entry: dict = {"oracle": oracle_timings(env_name, 50 if args.quick else 200)}
            entry["explore_moved_share"] = moved_share(env_name, n, steps)
            entry["collection"] = [
                collection(env_name, work / f"{env_name.replace('/', '_')}-{w}", n, steps, w) for w in (1, 2)
            ]
            results["envs"][env_name] = entry
            print(json.dumps({env_name: entry}, indent=2), flush=True)
        root = work / "tabletop-push-1"
        results["loader"] = loader(root, work / "cache", 500 if args.quick else 2000)
        print(json.dumps({"loader": results["loader"]}, indent=2))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
