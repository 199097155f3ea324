"""`ghvae import-mcap`: MCAP recordings -> a LeRobot v3 dataset, frames and actions aligned by log time.

The files are checked and decoded whole first (`ghvae.data.mcap_align` says how frames, actions and states
line up), so bad input fails before the dataset is touched; then the episodes are written, or appended to
an earlier import of the same topics. Without an action topic the dataset is action-free.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ghvae.data.mcap_align import Aligned, align_file
from ghvae.data.mcap_read import list_topics
from ghvae.data.meta import FORMAT
from ghvae.data.writer import LeRobotWriter, stack_frames
from ghvae.errors import DataError
from ghvae.progress import StepProgress

_GENERIC = {"image", "image_raw", "image_rect", "image_color", "compressed", "color", "rgb", "raw"}


@dataclass
class ImportReport:
    root: Path
    episodes: int
    frames: int
    fps: float
    image_key: str
    action_dim: int
    files: list[str] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)  # why -> images that became no frame

    def summary(self) -> str:
        actions = f"actions of width {self.action_dim}" if self.action_dim else "no actions"
        text = (
            f"imported {self.episodes} episodes ({self.frames} frames at {self.fps:g} fps, {self.image_key}, "
            f"{actions}) from {len(self.files)} MCAP files into {self.root}"
        )
        if self.dropped:
            reasons = ", ".join(f"{n} {why}" for why, n in self.dropped.items())
            text += f"; images not taken as frames: {reasons}"
        return text


def camera_name_for(topic: str) -> str:
    parts = [p for p in topic.strip("/").split("/") if p]
    kept = [p for p in parts if p.lower() not in _GENERIC] or parts or ["camera"]
    return re.sub(r"[^A-Za-z0-9_]+", "_", "_".join(kept)).strip("_") or "camera"


def _require_topic(path: Path, topic: str, what: str) -> None:
    topics = list_topics(path)
    if topic not in {t.topic for t in topics}:
        listing = (
            ", ".join(f"{t.topic} ({t.schema or t.message_encoding}, {t.count})" for t in topics) or "none"
        )
        raise DataError(f"{path} has no {what} topic {topic!r}; its topics: {listing}")


def _check_inputs(
    files: Sequence[Path],
    image_topic: str,
    action_topic: str | None,
    state_topic: str | None,
    fps: float | None,
) -> list[Path]:
    if not files:
        raise DataError("give at least one MCAP file")
    files = [Path(f) for f in files]
    for path in files:
        if not path.is_file():
            raise DataError(f"MCAP file {path} does not exist")
        _require_topic(path, image_topic, "image")
        for topic, what in ((action_topic, "action"), (state_topic, "state")):
            if topic:
                _require_topic(path, topic, what)
    if fps is not None and fps <= 0:
        raise DataError(f"--fps must be positive, got {fps}")
    return files


def _features(
    shape: tuple[int, ...],
    image_key: str,
    episode: dict[str, np.ndarray],
    action_fields: list[str] | None,
    state_fields: list[str] | None,
) -> tuple[dict[str, dict[str, Any]], int]:
    """The dataset's features, from the first episode (the video, source times, actions and states), and
    the action width (0: no actions)."""
    features: dict[str, dict[str, Any]] = {
        image_key: {"dtype": "video", "shape": tuple(shape), "names": ["height", "width", "channels"]},
        "observation.source_time_ns": {"dtype": "int64", "shape": (1,), "names": None},
    }
    action_dim = episode["action"].shape[1] if "action" in episode else 0
    if action_dim:
        names = action_fields if action_fields and len(action_fields) == action_dim else None
        features["action"] = {"dtype": "float32", "shape": (action_dim,), "names": names}
    if "state" in episode:
        width = episode["state"].shape[1]
        features["observation.state"] = {
            "dtype": "float32",
            "shape": (width,),
            "names": state_fields if state_fields and len(state_fields) == width else None,
        }
    return features, action_dim


def _dataset_writer(
    out: Path,
    features: dict[str, dict[str, Any]],
    rate: float,
    run_meta: dict[str, Any],
    files: list[Path],
    episodes: int,
) -> LeRobotWriter:
    """A writer that appends only to an earlier import of the same features, recording this import's run."""

    def check_existing(meta: dict[str, Any], info: dict[str, Any]) -> None:
        same = {k: (f["dtype"], list(f["shape"])) for k, f in info["features"].items() if k in features}
        want = {k: (f["dtype"], list(f["shape"])) for k, f in features.items()}
        if meta.get("source") != "mcap" or same != want or set(want) - set(info["features"]):
            raise DataError(
                f"{out} holds another kind of dataset (source {meta.get('source')!r}, other features); "
                "import "
                "into a new directory, or append only imports of the same topics and image size"
            )

    def update_meta(existing: dict[str, Any] | None, first: int) -> dict[str, Any]:
        runs = list((existing or {}).get("runs", []))
        runs.append(
            {
                "kind": "import-mcap",
                "files": [str(f) for f in files],
                "first_episode": first,
                "episodes": episodes,
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
            }
        )
        return {**(existing or {}), **run_meta, "format": FORMAT, "runs": runs}

    return LeRobotWriter(
        out,
        features=features,
        fps=int(rate),
        robot_type=None,
        check_existing=check_existing,
        update_meta=update_meta,
    )


def _write_episodes(
    writer: LeRobotWriter, episodes: list[dict[str, np.ndarray]], image_key: str, task: str, progress: bool
) -> int:
    """Each episode's columns to the dataset; returns the frames written."""
    frames = 0
    with writer:
        bar = StepProgress(len(episodes), description="importing", enabled=progress)
        try:
            for done, episode in enumerate(episodes, 1):
                columns: dict[str, np.ndarray] = {
                    image_key: episode["frames"],
                    "observation.source_time_ns": episode["times"].reshape(-1, 1),
                }
                if "action" in episode:
                    columns["action"] = episode["action"]
                if "state" in episode:
                    columns["observation.state"] = episode["state"]
                writer.add_episode(stack_frames(columns), task)
                frames += len(episode["frames"])
                bar.update(done)
        finally:
            bar.close()
    return frames


def import_mcap(
    files: list[Path],
    out: Path,
    *,
    image_topic: str,
    action_topic: str | None = None,
    action_fields: list[str] | None = None,
    state_topic: str | None = None,
    state_fields: list[str] | None = None,
    fps: float | None = None,
    camera: str | None = None,
    task: str = "imported",
    progress: bool = True,
) -> ImportReport:
    """Import `files` (in the order given) into the LeRobot dataset `out` (new, or an earlier import of
    the same topics to append to). Bad input raises DataError before anything is written."""
    files = _check_inputs(files, image_topic, action_topic, state_topic, fps)
    # Decode everything first: a bad message aborts before the dataset is touched.
    aligned = Aligned(rate=fps)
    for path in files:
        align_file(path, image_topic, action_topic, action_fields, state_topic, state_fields, aligned)
    if aligned.gaps:
        warnings.warn(
            f"{aligned.gaps} frames took an image more than one frame period away (gaps in {image_topic}); "
            "they repeat the nearest image",
            stacklevel=2,
        )
    shape, rate, episodes = aligned.shape, aligned.rate, aligned.episodes
    assert shape is not None and rate is not None
    if abs(rate - round(rate)) > 1e-9:
        raise DataError(f"--fps must be a whole number for a LeRobot dataset, got {rate}")
    rate = float(round(rate))
    image_key = f"observation.images.{camera or camera_name_for(image_topic)}"
    features, action_dim = _features(shape, image_key, episodes[0], action_fields, state_fields)
    run_meta = {
        "source": "mcap",
        "image_key": image_key,
        "image_topic": image_topic,
        "action_topic": action_topic,
        "state_topic": state_topic,
        "fps": rate,
    }
    writer = _dataset_writer(out, features, rate, run_meta, files, len(episodes))
    frames = _write_episodes(writer, episodes, image_key, task, progress)
    return ImportReport(
        root=Path(out),
        episodes=len(episodes),
        frames=frames,
        fps=rate,
        image_key=image_key,
        action_dim=action_dim,
        files=[str(f) for f in files],
        dropped={why: n for why, n in aligned.dropped.items() if n},
    )
