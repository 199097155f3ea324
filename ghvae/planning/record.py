"""A planning trial recorded: an MP4 to watch and an MCAP for Foxglove, both showing what happened side by
side with what the model predicted would happen and the goal."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ghvae.data.mcap_write import write_episode_mcap
from ghvae.planning.trial import write_trial_mp4

PREDICTION_TOPIC = "/prediction/image"
GOAL_TOPIC = "/goal/image"


def write_trial_record(
    directory: Path, index: int, task: Any, result: Any, frames: Any, env: Any
) -> dict[str, str]:
    """trial-NNN-epE.mp4 ([executed | goal | predicted]) and .mcap (through ghvae.data.mcap_write)."""
    stem = directory / f"trial-{index:03d}-ep{int(task.episode_index)}"
    write_trial_mp4(stem.with_suffix(".mp4"), frames, fps=float(getattr(env, "fps", 10.0)))
    paths = {"mp4": str(stem.with_suffix(".mp4"))}
    paths["mcap"] = str(write_trial_mcap(stem.with_suffix(".mcap"), task, result, frames, env))
    return paths


def write_trial_mcap(path: Path, task: Any, result: Any, frames: Any, env: Any) -> Path:
    """Executed frames on /<camera>/image, actions on /action, end-effector states on /state, the chosen
    plan's prediction of each executed frame on /prediction/image (the start frame first, so times line
    up) and the goal image once on /goal/image."""
    del task, result  # the trial's numbers live in the result JSON; the file holds the streams
    extra: dict[str, list[np.ndarray]] = {GOAL_TOPIC: [frames.goal]}
    if any(p is not None for p in frames.predicted):
        blank = np.full_like(frames.executed[0], 128)
        extra[PREDICTION_TOPIC] = [frames.executed[0]] + [blank if p is None else p for p in frames.predicted]
    return write_episode_mcap(
        Path(path),
        frames.executed,
        np.stack(frames.actions) if frames.actions else None,
        np.stack(frames.ee_states) if frames.ee_states else None,
        fps=float(getattr(env, "fps", 10.0)),
        camera=str(getattr(env, "camera", "camera")),
        extra_images=extra,
        action_names=list(getattr(env, "action_names", []) or []) or None,
        state_names=list(getattr(env, "ee_names", []) or []) or None,
    )
