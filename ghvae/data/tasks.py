"""Planning tasks from a collected dataset: start from an episode's first physics state, reach its end.

A goal episode (`ghvae collect --policy goal`) is a scripted move of one object; its task is: restore
the first frame's physics state (exact, float64), and make the scene look like the last frame (the goal
image), i.e. bring the objects that moved to where they ended (the goal positions). With
`policy="any"`, any episode in which an object moved at least `min_distance` is a task.

An object counts as moved (and is judged) from the dataset's moved threshold (1 cm); an episode is a task
only if one object moved at least `min_distance` (default 4 cm, above the trials' 3 cm tolerance), so
that leaving the scene alone never solves one.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ghvae.data.frames import decode_video
from ghvae.data.lerobot_io import LeRobotLayout, open_layout, read_columns, read_tasks
from ghvae.data.meta import read_meta
from ghvae.errors import DataError

POSES_KEY = "observation.object_poses"
MASK_KEY = "observation.object_mask"
MIN_TASK_DISTANCE = 0.04  # metres an object must move for an episode to be a task


@dataclass
class PlanningTask:
    episode_index: int
    start_state: np.ndarray  # float64, exact
    goal_image: np.ndarray  # uint8 [H, W, 3]
    goal_positions: dict[str, np.ndarray]  # moved objects -> final xyz
    moved_objects: list[str]
    env: str
    env_kwargs: dict[str, Any]
    goal_state: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # float64, last frame
    start_positions: dict[str, np.ndarray] = field(default_factory=dict)  # every active object, first frame
    length: int = 0  # frames in the episode
    fps: float = 10.0


def object_displacements(poses: np.ndarray, mask: np.ndarray, names: list[str]) -> dict[str, float]:
    """Largest distance each active object got from its start in one episode ([T, slots*7], [slots])."""
    xyz = poses.reshape(len(poses), len(names), 7)[:, :, :3].astype(np.float64)
    distance = np.linalg.norm(xyz - xyz[:1], axis=-1).max(axis=0)
    return {name: float(distance[i]) for i, name in enumerate(names) if mask[i] > 0.5}


def moved_objects(poses: np.ndarray, mask: np.ndarray, names: list[str], min_distance: float) -> list[str]:
    return [n for n, d in object_displacements(poses, mask, names).items() if d >= min_distance]


def _episode_rows(layout: LeRobotLayout) -> dict[int, slice]:
    return {e.index: slice(e.start, e.stop) for e in layout.episodes}


def episode_moved(root: Path | str, episode: int, min_distance: float) -> bool:
    """Whether any object of `episode` got at least `min_distance` metres from where it started."""
    layout = open_layout(root)
    meta = _require_collected(layout)
    rows = _episode_rows(layout)
    if episode not in rows:
        raise DataError(f"{layout.source} has no episode {episode} (it has {len(rows)})")
    cols = read_columns(layout, [POSES_KEY, MASK_KEY])
    r = rows[episode]
    return bool(moved_objects(cols[POSES_KEY][r], cols[MASK_KEY][r][0], meta["object_names"], min_distance))


def _require_collected(layout: LeRobotLayout) -> dict[str, Any]:
    meta = read_meta(layout.root)
    if meta is None or meta.get("source") != "collect":
        raise DataError(
            f"{layout.source} was not written by `ghvae collect`: planning tasks need its physics states, "
            "object poses and environment (meta/ghvae.json)"
        )
    if POSES_KEY not in layout.features:
        raise DataError(f"{layout.source} records no objects, so it has no object-moving tasks")
    return meta


def load_tasks(
    root: Path | str,
    *,
    policy: str = "goal",
    min_distance: float | None = None,
    episodes: list[int] | None = None,
) -> list[PlanningTask]:
    """Planning tasks of a collected dataset, in episode order.

    policy "goal": the goal-policy episodes; "any": every episode. Either way an episode in which no
    object moved at least `min_distance` is left out, with a warning that counts them. The goal image is
    the last frame as stored (decoded from the video).
    """
    if policy not in ("goal", "any"):
        raise DataError(f"policy must be 'goal' or 'any', got {policy!r}")
    layout = open_layout(root)
    meta = _require_collected(layout)
    threshold = float(meta.get("moved_threshold", 0.01))
    min_distance = MIN_TASK_DISTANCE if min_distance is None else float(min_distance)
    image_key = meta["image_key"]
    physics_key = meta.get("physics_key", "observation.physics_state")
    cols = read_columns(layout, [physics_key, POSES_KEY, MASK_KEY, "task_index"])
    task_names = read_tasks(layout)
    names = list(meta["object_names"])
    task_index = np.asarray(cols["task_index"]).reshape(-1)
    wanted = set(episodes) if episodes is not None else None
    tasks, unmoved = [], 0
    for info in layout.episodes:
        if wanted is not None and info.index not in wanted:
            continue
        r = slice(info.start, info.stop)
        if policy == "goal" and task_names.get(int(task_index[info.start])) != "goal":
            continue
        poses, mask = cols[POSES_KEY][r], cols[MASK_KEY][r][0]
        displacements = object_displacements(poses, mask, names)
        if max(displacements.values(), default=0.0) < min_distance:
            unmoved += 1
            continue
        moved = [n for n, d in displacements.items() if d >= min(threshold, min_distance)]
        xyz = poses.reshape(info.length, len(names), 7)[:, :, :3].astype(np.float64)
        active = [n for i, n in enumerate(names) if mask[i] > 0.5]
        tasks.append(
            PlanningTask(
                episode_index=info.index,
                start_state=np.array(cols[physics_key][info.start], dtype=np.float64),
                goal_image=_last_frame(layout, image_key, info.index),
                goal_positions={n: xyz[-1, names.index(n)] for n in moved},
                moved_objects=moved,
                env=meta["env"],
                env_kwargs=dict(meta["env_kwargs"]),
                goal_state=np.array(cols[physics_key][info.stop - 1], dtype=np.float64),
                start_positions={n: xyz[0, names.index(n)] for n in active},
                length=info.length,
                fps=layout.fps,
            )
        )
    if unmoved:
        warnings.warn(
            f"{unmoved} {policy} episodes of {layout.source} moved no object {min_distance:g} m or more and are "
            "not planning tasks",
            stacklevel=2,
        )
    if wanted is not None and not tasks and not unmoved:
        raise DataError(f"none of episodes {sorted(wanted)} of {layout.source} is a {policy} episode")
    return tasks


def _last_frame(layout: LeRobotLayout, key: str, episode: int) -> np.ndarray:
    info = next(e for e in layout.episodes if e.index == episode)
    feature = layout.features[key]
    if feature["dtype"] != "video":
        raise DataError(f"{key} of {layout.source} is not a video feature")
    path, t0 = info.videos[key]
    out: list[np.ndarray] = []
    decode_video(
        path,
        np.array([t0 + (info.length - 1) / layout.fps]),
        lambda _, rgb: out.append(rgb.copy()),
        tolerance=0.4 / layout.fps,
        seek=True,
    )
    return out[0]
