"""One planning trial: start from a goal episode's first state, plan towards its last frame, judge it.

Success is physical, not visual: every object that moved in the goal episode must end within
`tolerance` metres (in the table plane) of where it ended there. Where the environment has its own
success flag (Meta-World's info["success"]) the last step's value is reported beside it.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ghvae.errors import GhvaeError
from ghvae.planning.models import History, image_to_tensor, timed_act

GOAL_SOURCES = ("stored", "render")


@dataclass
class TrialResult:
    episode_index: int
    seed: int
    success: bool
    env_success: bool | None  # the environment's own signal at the last step, where it has one
    final_distance: float  # mean planar distance of the moved objects to their goals (m)
    max_final_distance: float
    initial_distance: float
    distances: dict[str, float]
    steps: int
    replans: int
    replan_seconds: list[float]
    seconds: float
    final_cost: float  # L1 distance of the last frame to the goal image, at the planning resolution
    record: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrialFrames:
    """What a recording shows: executed frames, the goal, and the predicted frame of each executed step."""

    executed: list[np.ndarray]  # uint8 [H, W, 3], the first is the start
    predicted: list[np.ndarray | None]  # one per executed action: the plan's prediction of that frame
    actions: list[np.ndarray]
    goal: np.ndarray  # uint8 [H, W, 3] at the planning resolution
    states: list[np.ndarray]  # physics state at each executed frame
    ee_states: list[np.ndarray]  # end-effector state at each executed frame
    positions: list[dict[str, np.ndarray]]
    env_success: list[bool | None]


def planar_distances(
    positions: dict[str, np.ndarray], goals: dict[str, np.ndarray], objects: list[str]
) -> dict[str, float]:
    missing = [name for name in objects if name not in positions or name not in goals]
    if missing:
        raise GhvaeError(
            f"objects {missing} of the task are not in the environment ({sorted(positions)}) or have no goal "
            f"position ({sorted(goals)}): were the tasks collected in another environment?"
        )
    return {
        name: float(np.linalg.norm(np.asarray(positions[name])[:2] - np.asarray(goals[name])[:2]))
        for name in objects
    }


def _ee(env: Any) -> np.ndarray:
    ee_state = getattr(env, "ee_state", None)
    return np.asarray(ee_state(), np.float32) if ee_state is not None else np.zeros(0, np.float32)


def _to_uint8(frame: torch.Tensor) -> np.ndarray:
    return (frame.clamp(0, 1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)


def _goal_image(task: Any, env: Any, goal_source: str, resolution: int) -> torch.Tensor:
    """The goal as the planner sees it: the stored last frame, or that frame rendered from its state."""
    if goal_source != "render":
        return image_to_tensor(task.goal_image, resolution)
    goal_state = np.asarray(getattr(task, "goal_state", np.zeros(0)), dtype=np.float64)
    if goal_state.size == 0:
        raise GhvaeError(
            f"task of episode {task.episode_index} has no goal physics state to render the goal from; "
            "use the stored goal image (--goal stored)"
        )
    env.set_physics_state(goal_state)
    return image_to_tensor(env.render_frame(), resolution)


def _keep_frame(
    frames: TrialFrames,
    env: Any,
    image: np.ndarray,
    action: np.ndarray,
    predicted: np.ndarray | None,
    env_success: bool | None,
) -> None:
    """One executed step for the recording: frame, action, the plan's prediction of it, and state."""
    frames.executed.append(image)
    frames.actions.append(np.asarray(action, np.float32))
    frames.predicted.append(predicted)
    frames.states.append(env.get_physics_state())
    frames.ee_states.append(_ee(env))
    frames.positions.append(env.object_positions())
    frames.env_success.append(env_success)


def run_trial(
    task: Any,
    controller: Any,
    env: Any,
    *,
    seed: int,
    max_steps: int = 50,
    tolerance: float = 0.03,
    keep_frames: bool = False,
    goal_source: str = "stored",
) -> tuple[TrialResult, TrialFrames | None]:
    """Plan and act until `max_steps` actions have been executed; `env` renders at the planning size.

    goal_source "stored": the goal episode's last frame as the dataset holds it (decoded video, resized
    with INTER_AREA); "render": that frame rendered afresh from its exact physics state (`goal_state`),
    at the planning resolution, free of video-compression noise.
    """
    if max_steps < 1:
        raise GhvaeError(f"max_steps must be at least 1, got {max_steps}")
    if goal_source not in GOAL_SOURCES:
        raise GhvaeError(f"goal source must be one of {GOAL_SOURCES}, got {goal_source!r}")
    started = time.perf_counter()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(task.episode_index)]))
    env.reset(seed=int(seed))
    resolution = int(env.height)
    goal = _goal_image(task, env, goal_source, resolution)
    env.set_physics_state(np.asarray(task.start_state, dtype=np.float64))
    moved = list(task.moved_objects)
    if not moved:
        raise GhvaeError(
            f"task of episode {task.episode_index} has no moved objects: nothing to judge success by "
            "(raise the dataset's movement threshold or choose other episodes)"
        )
    goals = {k: np.asarray(v, np.float64) for k, v in task.goal_positions.items()}
    initial = planar_distances(env.object_positions(), goals, moved)

    first = env.render_frame()
    history = History([image_to_tensor(first, resolution)], [], env.get_physics_state())
    frames = None
    if keep_frames:
        state = history.physics_state
        frames = TrialFrames(
            [first], [], [], _to_uint8(goal), [state], [_ee(env)], [env.object_positions()], [None]
        )
    replan_seconds: list[float] = []
    env_success: bool | None = None
    steps = 0
    while steps < max_steps:
        plan, seconds = timed_act(controller, history, goal, rng, max_steps - steps)
        replan_seconds.append(seconds)
        if len(plan.actions) == 0:
            raise GhvaeError(f"{controller.name} returned an empty plan")
        for t, action in enumerate(plan.actions[: max_steps - steps]):
            _, _, _, _, info = env.step(action)
            if "success" in info:
                env_success = bool(float(info["success"]) > 0.5)
            image = env.render_frame()
            history.frames.append(image_to_tensor(image, resolution))
            history.actions.append(np.asarray(action, np.float32))
            steps += 1
            if frames is not None:
                predicted = None if plan.predicted is None else _to_uint8(plan.predicted[t])
                _keep_frame(frames, env, image, action, predicted, env_success)
        history.physics_state = env.get_physics_state()

    final = planar_distances(env.object_positions(), goals, moved)
    final_cost = float((history.frames[-1] - goal).abs().mean())
    result = TrialResult(
        episode_index=int(task.episode_index),
        seed=int(seed),
        success=all(d <= tolerance for d in final.values()),
        env_success=env_success,
        final_distance=float(np.mean(list(final.values()))),
        max_final_distance=float(max(final.values())),
        initial_distance=float(np.mean(list(initial.values()))),
        distances=final,
        steps=steps,
        replans=len(replan_seconds),
        replan_seconds=replan_seconds,
        seconds=time.perf_counter() - started,
        final_cost=final_cost,
    )
    return result, frames


def side_by_side(frames: TrialFrames, scale: int = 4, gap: int = 2) -> list[np.ndarray]:
    """Video frames [executed | goal | predicted] (grey where nothing was predicted), scaled up."""
    import cv2

    h, w = frames.executed[0].shape[:2]
    goal = (
        frames.goal
        if frames.goal.shape[:2] == (h, w)
        else cv2.resize(frames.goal, (w, h), interpolation=cv2.INTER_AREA)
    )
    blank = np.full((h, w, 3), 128, np.uint8)
    out = []
    for i, executed in enumerate(frames.executed):
        predicted = frames.predicted[i - 1] if i > 0 else None
        predicted = blank if predicted is None else predicted
        if predicted.shape[:2] != (h, w):
            predicted = cv2.resize(predicted, (w, h), interpolation=cv2.INTER_AREA)
        row = np.full((h, 3 * w + 2 * gap, 3), 255, np.uint8)
        for k, image in enumerate((executed, goal, predicted)):
            row[:, k * (w + gap) : k * (w + gap) + w] = image
        out.append(cv2.resize(row, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST))
    return out


def write_trial_mp4(path: Path, frames: TrialFrames, fps: float = 10.0) -> None:
    from ghvae.visualize import write_mp4

    write_mp4(Path(path), side_by_side(frames), fps=fps)
