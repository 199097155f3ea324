"""`ghvae collect`: simulate episodes in worker processes, write them as a LeRobot v3 dataset.

Workers (one process each, spawned: a forked EGL context is not safe) simulate, script and render whole
episodes; the parent writes them in episode order with lerobot's writer (LeRobotDataset.create or
resume, add_frame, save_episode, finalize). Episode i depends only on (seed, i), so the content does not
depend on --workers. Features:

- observation.images.<camera> (video), action (float32 [A]; the last frame's is zero),
- observation.state (end effector: position + gripper opening, float32),
- observation.physics_state (float64: mj_getState's integration state + the backend's extras; read it
  with ghvae.data.lerobot_io.read_column, not LeRobotDataset.__getitem__, which gives float32),
- observation.render_digest (int64, a digest of the rendered frame, to verify a replay pixel-exactly),
- observation.object_poses (float32 [slots * 7], xyz + wxyz quaternion) and observation.object_mask.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from queue import Empty
from typing import Any

import numpy as np

from ghvae.data.calibration import default_steps, goal_calibration
from ghvae.data.episodes import MOVED_THRESHOLD, EpisodeRecord, EpisodeSpec, run_episode
from ghvae.data.meta import FORMAT, read_meta
from ghvae.data.policies import POLICIES
from ghvae.data.writer import NEAR_LOSSLESS_VIDEO, LeRobotWriter, stack_frames
from ghvae.envs import SimEnv, make_env
from ghvae.errors import DataError, GhvaeError
from ghvae.progress import StepProgress

PHYSICS_KEY = "observation.physics_state"
STATE_KEY = "observation.state"
POSES_KEY = "observation.object_poses"
MASK_KEY = "observation.object_mask"
DIGEST_KEY = "observation.render_digest"


@dataclass
class CollectReport:
    root: Path
    env: str
    policy: str
    episodes: int  # written by this run
    frames: int
    first_episode: int
    moved_share: float  # of this run's episodes, an object moved >= MOVED_THRESHOLD
    dataset_episodes: int
    dataset_moved_share: float
    workers: int
    seconds: float
    sim_frames_per_s_per_worker: float  # simulate + script + render, per worker process
    frames_per_s: float  # end to end, writing included

    def summary(self) -> str:
        return (
            f"wrote {self.episodes} {self.policy} episodes ({self.frames} frames) of {self.env} "
            f"to {self.root} "
            f"(episodes {self.first_episode}..{self.first_episode + self.episodes - 1}); an object moved in "
            f"{self.moved_share:.0%} of them ({self.dataset_moved_share:.0%} of the dataset's "
            f"{self.dataset_episodes}); {self.frames_per_s:.0f} frames/s overall, "
            f"{self.sim_frames_per_s_per_worker:.0f} frames/s simulated per worker"
        )


def image_key_for(camera: str) -> str:
    return f"observation.images.{camera}"


def collection_features(env: SimEnv) -> dict[str, dict[str, Any]]:
    slots = env.object_names
    features: dict[str, dict[str, Any]] = {
        image_key_for(env.camera): {
            "dtype": "video",
            "shape": (env.height, env.width, 3),
            "names": ["height", "width", "channels"],
        },
        "action": {"dtype": "float32", "shape": (env.action_dim,), "names": env.action_names},
        STATE_KEY: {"dtype": "float32", "shape": (len(env.ee_state()),), "names": env.ee_names},
        PHYSICS_KEY: {"dtype": "float64", "shape": (env.state_size,), "names": None},
        DIGEST_KEY: {"dtype": "int64", "shape": (1,), "names": None},
    }
    if slots:
        names = [f"{s}.{c}" for s in slots for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        features[POSES_KEY] = {"dtype": "float32", "shape": (len(slots) * 7,), "names": names}
        features[MASK_KEY] = {"dtype": "float32", "shape": (len(slots),), "names": list(slots)}
    return features


def _comparable(features: dict[str, dict[str, Any]]) -> dict[str, tuple[str, tuple[int, ...]]]:
    return {
        k: (f["dtype"], tuple(f["shape"]))
        for k, f in features.items()
        if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }


# -- workers --------------------------------------------------------------------------------------


def _worker_main(
    env_name: str, env_kwargs: dict[str, Any], resolution: int, tasks: Any, results: Any
) -> None:
    """One worker process: make the environment once, then run the episodes it is sent."""
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one software-rasteriser thread per worker process
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        env = make_env(env_name, resolution=resolution, **env_kwargs)
    except BaseException:
        results.put(("error", -1, traceback.format_exc()))
        return
    try:
        while (spec := tasks.get()) is not None:
            try:
                results.put(("ok", spec.index, run_episode(env, spec)))
            except BaseException:
                results.put(("error", spec.index, traceback.format_exc()))
                return
    finally:
        env.close()


def iter_episodes(
    specs: list[EpisodeSpec],
    workers: int,
    env_name: str,
    env_kwargs: dict[str, Any],
    resolution: int,
    local_env: SimEnv | None = None,
) -> Iterator[EpisodeRecord]:
    """Records in spec order. Workers are spawned processes (a forked EGL context is not safe); at most
    2 * workers episodes are in flight, so memory stays bounded. A worker that dies is an error, not a
    silent respawn (with spawn, a script calling this must guard its body with
    `if __name__ == "__main__"`)."""
    if workers == 1:
        env = local_env or make_env(env_name, resolution=resolution, **env_kwargs)
        try:
            for spec in specs:
                yield run_episode(env, spec)
        finally:
            if local_env is None:
                env.close()
        return
    context = mp.get_context("spawn")
    tasks, results = context.Queue(), context.Queue()
    procs = [
        context.Process(
            target=_worker_main, args=(env_name, env_kwargs, resolution, tasks, results), daemon=True
        )
        for _ in range(workers)
    ]
    for proc in procs:
        proc.start()
    try:
        queue = iter(specs)
        in_flight = 0
        for spec in queue:
            tasks.put(spec)
            in_flight += 1
            if in_flight >= 2 * workers:
                break
        done: dict[int, EpisodeRecord] = {}
        for spec in specs:
            while spec.index not in done:
                try:
                    status, index, payload = results.get(timeout=1.0)
                except Empty:
                    dead = [p for p in procs if p.exitcode is not None]
                    if dead:
                        raise DataError(
                            f"a collection worker exited (code {dead[0].exitcode}) before finishing; if you "
                            "call collect_dataset from a script, guard it with `if __name__ == '__main__':`"
                        ) from None
                    continue
                if status == "error":
                    raise DataError(f"a collection worker failed on episode {index}:\n{payload}")
                done[index] = payload
                in_flight -= 1
                nxt = next(queue, None)
                if nxt is not None:
                    tasks.put(nxt)
                    in_flight += 1
            yield done.pop(spec.index)
    finally:
        for _ in procs:
            tasks.put(None)
        for proc in procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join()


def _record_columns(record: EpisodeRecord, image_key: str, has_objects: bool) -> dict[str, np.ndarray]:
    columns = {
        image_key: record.frames,
        "action": record.actions,
        STATE_KEY: record.ee,
        PHYSICS_KEY: record.physics,
        DIGEST_KEY: record.digests.reshape(-1, 1),
    }
    if has_objects:
        columns[POSES_KEY] = record.poses.reshape(len(record.poses), -1)
        columns[MASK_KEY] = record.mask
    return columns


def action_reduction(env: SimEnv) -> list[str]:
    """How a frame stride combines actions: deltas add up, the binary gripper keeps its last command."""
    if env.action_names == ["dx", "dy", "dz", "gripper"]:
        return ["sum", "sum", "sum", "last"]
    return ["mean"] * env.action_dim


def _checked_steps(
    policy: str, action_stats: str | Path | None, episodes: int, steps: int | None, workers: int
) -> int:
    """The actions per episode (`steps`, else the policy's default), once every argument is valid."""
    if policy not in POLICIES:
        raise DataError(f"--policy must be one of {POLICIES}, got {policy!r}")
    if action_stats is not None and policy != "goal":
        raise DataError("--action-stats is recorded for planning on goal tasks: use it with --policy goal")
    steps = default_steps(policy) if steps is None else steps
    for name, value in (("episodes", episodes), ("steps", steps), ("workers", workers)):
        if not isinstance(value, int) or value < 1:
            raise DataError(f"--{name} must be a positive integer, got {value!r}")
    return steps


def _check_collectable(probe: SimEnv, env: str, policy: str) -> None:
    """Refuse an environment a LeRobot dataset cannot hold or the policy cannot drive; warn of one the
    explore policy can drive only with random actions."""
    fps = probe.fps
    if abs(fps - round(fps)) > 1e-6:
        raise DataError(
            f"{env} steps at {fps:g} Hz; a LeRobot dataset needs a whole number of frames per second "
            "(choose action_repeat so that it is one)"
        )
    problem = probe.scripting_problem
    if problem is not None and policy == "goal":
        raise DataError(
            f"the scripted goal policy cannot drive {env}: {problem}. Name the missing parts with "
            "--env-kwarg (see docs/data.md), or use --policy explore (random actions)"
        )
    if problem is not None:
        warnings.warn(  # stacklevel 3: the caller of collect_dataset
            f"exploring {env} with random actions only (no pushes or grasps): {problem}", stacklevel=3
        )


def _run_meta(probe: SimEnv, env: str, resolution: int) -> dict[str, Any]:
    """What ghvae.json records of the environment: how to make it again, its layout and actions."""
    make_kwargs = dict(probe.make_kwargs)
    make_kwargs.pop("resolution", None)
    return {
        "source": "collect",
        "env": env,
        "env_kwargs": {"resolution": resolution, **make_kwargs},
        "camera": probe.camera,
        "image_key": image_key_for(probe.camera),
        "fps": int(round(probe.fps)),
        "robot_type": probe.backend.robot_type,
        "action_names": probe.action_names,
        "action_reduce": action_reduction(probe),
        "physics_state": probe.state_layout(),
        "physics_key": PHYSICS_KEY,
        "object_names": probe.object_names,
        "moved_threshold": MOVED_THRESHOLD,
    }


def _dataset_writer(
    out: Path,
    run_meta: dict[str, Any],
    features: dict[str, dict[str, Any]],
    planning: dict[str, Any] | None,
    run: dict[str, Any],
    moved: list[bool],
) -> LeRobotWriter:
    """A writer that appends only to a dataset of the same environment and features, and records this
    run (`run`: kind, policy, seed, steps, workers; `moved`: filled in as episodes are written)."""
    env = run_meta["env"]

    def check_existing(meta: dict[str, Any], info: dict[str, Any]) -> None:
        for key in ("env", "env_kwargs", "physics_state"):
            if meta.get(key) != run_meta[key]:
                raise DataError(
                    f"{out} holds a dataset of {meta.get('env')} {meta.get('env_kwargs')}; this run "
                    f"collects {env} {run_meta['env_kwargs']} ({key} differs): append only with the same "
                    "environment, "
                    "or choose another directory"
                )
        if _comparable(info["features"]) != _comparable(features):
            raise DataError(
                f"{out} has other features than this collection would write; choose another directory"
            )

    def update_meta(existing: dict[str, Any] | None, first: int) -> dict[str, Any]:
        runs = list((existing or {}).get("runs", []))
        runs.append(
            {
                "kind": "collect",
                "policy": run["policy"],
                "seed": run["seed"],
                "steps": run["steps"],
                "first_episode": first,
                "episodes": len(moved),
                "moved_episodes": int(sum(moved)),
                "moved_share": float(np.mean(moved)) if moved else 0.0,
                "workers": run["workers"],
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
            }
        )
        total = sum(r["episodes"] for r in runs)
        share = sum(r["moved_episodes"] for r in runs) / total if total else 0.0
        record = {"planning": planning} if planning is not None else {}
        return {
            **(existing or {}),
            **run_meta,
            **record,
            "format": FORMAT,
            "runs": runs,
            "moved_share": share,
        }

    return LeRobotWriter(
        out,
        features=features,
        fps=run_meta["fps"],
        robot_type=run_meta["robot_type"],
        check_existing=check_existing,
        update_meta=update_meta,
        video=NEAR_LOSSLESS_VIDEO,
    )


def collect_dataset(
    env: str,
    out: Path,
    episodes: int,
    steps: int | None = None,
    workers: int = 1,
    seed: int = 0,
    policy: str = "explore",
    resolution: int = 64,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool = True,
    action_stats: str | Path | None = None,
) -> CollectReport:
    """Collect `episodes` episodes of `steps` actions (steps + 1 frames) into the LeRobot dataset `out`,
    creating it or appending to it. Returns what was written and the share of episodes that moved an
    object. Raises DataError for bad arguments or a DIR that holds something else; nothing already
    written is touched on failure.

    `steps` defaults by policy (`calibration.default_steps`). A goal collection also records the planning
    calibration (`ghvae.data.calibration`), with the action statistics of the dataset `action_stats`
    when given, else of the exploration policy; an append keeps the record already there."""
    steps = _checked_steps(policy, action_stats, episodes, steps, workers)
    out = Path(out)
    env_kwargs = dict(env_kwargs or {})
    try:
        probe = make_env(env, resolution=resolution, **env_kwargs)
    except GhvaeError as error:
        raise DataError(str(error)) from None
    try:
        _check_collectable(probe, env, policy)
        features = collection_features(probe)
        run_meta = _run_meta(probe, env, resolution)
        planning = (read_meta(out) or {}).get("planning")
        if policy == "goal" and (planning is None or action_stats is not None):
            planning = goal_calibration(probe, action_stats)
        moved: list[bool] = []
        run = {"policy": policy, "seed": seed, "steps": steps, "workers": workers}
        writer = _dataset_writer(out, run_meta, features, planning, run, moved)
        specs = [EpisodeSpec(writer.first_episode + i, seed, policy, steps) for i in range(episodes)]
        sim_seconds, frames = 0.0, 0
        with writer:
            start = time.perf_counter()  # after lerobot's import and the writer's set-up
            bar = StepProgress(episodes, description=f"collecting {env} ({policy})", enabled=progress)
            try:
                local = probe if workers == 1 else None
                if local is None:
                    probe.close()
                has_objects = POSES_KEY in features
                for done, record in enumerate(
                    iter_episodes(specs, workers, env, env_kwargs, resolution, local_env=local), 1
                ):
                    writer.add_episode(
                        stack_frames(_record_columns(record, run_meta["image_key"], has_objects)), policy
                    )
                    moved.append(record.max_displacement >= MOVED_THRESHOLD)
                    sim_seconds += record.seconds
                    frames += len(record.frames)
                    bar.update(done, {"moved": float(np.mean(moved))})
            finally:
                bar.close()
    finally:
        probe.close()
    seconds = time.perf_counter() - start
    meta = _final_meta(out)
    return CollectReport(
        root=out,
        env=env,
        policy=policy,
        episodes=episodes,
        frames=frames,
        first_episode=writer.first_episode,
        moved_share=float(np.mean(moved)),
        dataset_episodes=sum(r["episodes"] for r in meta["runs"]),
        dataset_moved_share=float(meta["moved_share"]),
        workers=workers,
        seconds=seconds,
        sim_frames_per_s_per_worker=frames / sim_seconds if sim_seconds else 0.0,
        frames_per_s=frames / seconds if seconds else 0.0,
    )


def _final_meta(root: Path) -> dict[str, Any]:
    meta = read_meta(root)
    assert meta is not None
    return meta


def report_dict(report: CollectReport) -> dict[str, Any]:
    data = asdict(report)
    data["root"] = str(report.root)
    return data
