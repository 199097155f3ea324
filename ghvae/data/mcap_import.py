"""`ghvae import-mcap`: MCAP recordings -> a LeRobot v3 dataset, frames and actions aligned by log time.

Each file is one episode, or several when it carries the `ghvae.episodes` metadata our exporter writes.
Frames are resampled at the chosen rate (default: the image topic's median rate): frame k is at
t0 + k / fps and takes the image logged nearest to that time; action k (and state k) is the last
message logged at or before frame k's time (zero-order hold: the command in force when the frame was
taken). t0 is the first image, or the first moment both an image and an action exist; frame times run
to half an image interval past the last image (so actions logged just after their images keep the last
frame). Images no frame takes are counted, with the reason, in the import summary. Without an action
topic the dataset is action-free.
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ghvae.data.mcap_io import (
    EPISODES_METADATA,
    image_from_message,
    iter_decoded,
    list_topics,
    read_metadata,
    vector_from_message,
)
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


def _episode_ranges(path: Path) -> list[tuple[int, int]] | None:
    record = read_metadata(path).get(EPISODES_METADATA)
    if not record or "episodes" not in record:
        return None
    try:
        return [(int(e["start_ns"]), int(e["end_ns"])) for e in json.loads(record["episodes"])]
    except (ValueError, KeyError, TypeError):
        raise DataError(f"{path}: the {EPISODES_METADATA} metadata record is malformed") from None


def _read_vectors(path: Path, topic: str, fields: list[str] | None) -> tuple[np.ndarray, np.ndarray]:
    times, rows = [], []
    for t, _, message in iter_decoded(path, topic):
        vector = vector_from_message(message, fields, f"{path} {topic}")
        if rows and len(vector) != len(rows[0]):
            raise DataError(
                f"{path} {topic}: messages of width {len(rows[0])} and {len(vector)}; an action topic "
                "needs a "
                "fixed width (pick fields with --action-fields)"
            )
        times.append(t)
        rows.append(vector)
    if not rows:
        raise DataError(f"{path}: topic {topic} has no messages")
    return np.asarray(times, dtype=np.int64), np.asarray(rows, dtype=np.float64)


def _hold(times: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Last value logged at or before each time (callers ensure `at` starts at or after times[0])."""
    index = np.searchsorted(times, at, side="right") - 1
    return values[np.clip(index, 0, len(values) - 1)]


def _resample(image_times: np.ndarray, start: int, end: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame times t0 + k / fps within [start, end], and the nearest image to each."""
    step = 1e9 / fps
    count = int(np.floor((end - start) / step + 1e-6)) + 1
    at = start + np.round(np.arange(count) * step).astype(np.int64)
    right = np.clip(np.searchsorted(image_times, at), 0, len(image_times) - 1)
    left = np.clip(right - 1, 0, len(image_times) - 1)
    nearer_left = np.abs(image_times[left] - at) <= np.abs(image_times[right] - at)
    return at, np.where(nearer_left, left, right)


def estimate_fps(image_times: np.ndarray, path: Path) -> float:
    if len(image_times) < 2:
        raise DataError(f"{path}: fewer than two images; give --fps explicitly")
    interval = float(np.median(np.diff(image_times)))
    if interval <= 0:
        raise DataError(f"{path}: images share log times; give --fps explicitly")
    return max(1.0, round(1e9 / interval))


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

    # Decode everything first: a bad message aborts before the dataset is touched.
    episodes: list[dict[str, np.ndarray]] = []
    rate = fps
    shape = None
    gaps = 0
    dropped = {"before the first action or state message": 0, "between frame times (resampled)": 0}
    for path in files:
        image_times, images = [], []
        for t, schema, message in iter_decoded(path, image_topic):
            image = image_from_message(message, f"{path} {image_topic} ({schema})")
            if shape is None:
                shape = image.shape
            elif image.shape != shape:
                raise DataError(
                    f"{path} {image_topic}: an image of {image.shape[1]}x{image.shape[0]} after ones of "
                    f"{shape[1]}x{shape[0]}; a dataset holds one image size"
                )
            image_times.append(t)
            images.append(image)
        if not images:
            raise DataError(f"{path}: topic {image_topic} has no messages")
        order = np.argsort(np.asarray(image_times), kind="stable")
        image_times_arr = np.asarray(image_times, dtype=np.int64)[order]
        images = [images[i] for i in order]
        rate = rate or estimate_fps(image_times_arr, path)
        actions = _read_vectors(path, action_topic, action_fields) if action_topic else None
        states = _read_vectors(path, state_topic, state_fields) if state_topic else None
        ranges = _episode_ranges(path) or [(int(image_times_arr[0]), int(image_times_arr[-1]))]
        for lo, hi in ranges:
            first = int(np.searchsorted(image_times_arr, lo, side="left"))
            inside = image_times_arr[first : int(np.searchsorted(image_times_arr, hi, side="right"))]
            if not len(inside):
                raise DataError(f"{path}: no {image_topic} image in the episode logged from {lo} to {hi} ns")
            start = int(inside[0])
            for extra in (actions, states):
                if extra is not None:
                    start = max(start, int(extra[0][0]))
            if start > inside[-1]:
                raise DataError(
                    f"{path}: no time in [{lo}, {hi}] ns has an image and an action yet; check the topics"
                )
            # Frame times may run up to half an image interval past the last image: that image is still
            # the nearest, so actions logged just after their images do not cost the last frame.
            half = int(np.median(np.diff(inside)) // 2) if len(inside) > 1 else 0
            at, local = _resample(inside, start, int(inside[-1]) + max(half - 1, 0), rate)
            picks = first + local
            gaps += int(np.sum(np.abs(image_times_arr[picks] - at) > 1e9 / rate))
            unpicked = inside[np.setdiff1d(np.arange(len(inside)), local)]
            early = int(np.sum(unpicked < start))
            dropped["before the first action or state message"] += early
            dropped["between frame times (resampled)"] += len(unpicked) - early
            episode = {
                "frames": np.stack([images[i] for i in picks]),
                "times": image_times_arr[picks],
            }
            if actions is not None:
                episode["action"] = _hold(actions[0], actions[1], at).astype(np.float32)
            if states is not None:
                episode["state"] = _hold(states[0], states[1], at).astype(np.float32)
            episodes.append(episode)
    if gaps:
        warnings.warn(
            f"{gaps} frames took an image more than one frame period away (gaps in {image_topic}); "
            "they repeat the nearest image",
            stacklevel=2,
        )
    assert shape is not None and rate is not None
    if abs(rate - round(rate)) > 1e-9:
        raise DataError(f"--fps must be a whole number for a LeRobot dataset, got {rate}")
    rate = float(round(rate))
    camera = camera or camera_name_for(image_topic)
    image_key = f"observation.images.{camera}"
    features: dict[str, dict[str, Any]] = {
        image_key: {"dtype": "video", "shape": tuple(shape), "names": ["height", "width", "channels"]},
        "observation.source_time_ns": {"dtype": "int64", "shape": (1,), "names": None},
    }
    action_dim = episodes[0]["action"].shape[1] if "action" in episodes[0] else 0
    if action_dim:
        names = action_fields if action_fields and len(action_fields) == action_dim else None
        features["action"] = {"dtype": "float32", "shape": (action_dim,), "names": names}
    if "state" in episodes[0]:
        width = episodes[0]["state"].shape[1]
        features["observation.state"] = {
            "dtype": "float32",
            "shape": (width,),
            "names": state_fields if state_fields and len(state_fields) == width else None,
        }
    run_meta = {
        "source": "mcap",
        "image_key": image_key,
        "image_topic": image_topic,
        "action_topic": action_topic,
        "state_topic": state_topic,
        "fps": rate,
    }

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
                "episodes": len(episodes),
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
            }
        )
        return {**(existing or {}), **run_meta, "format": FORMAT, "runs": runs}

    writer = LeRobotWriter(
        out,
        features=features,
        fps=int(rate),
        robot_type=None,
        check_existing=check_existing,
        update_meta=update_meta,
    )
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
    return ImportReport(
        root=Path(out),
        episodes=len(episodes),
        frames=frames,
        fps=rate,
        image_key=image_key,
        action_dim=action_dim,
        files=[str(f) for f in files],
        dropped={why: n for why, n in dropped.items() if n},
    )
