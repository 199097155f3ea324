"""MCAP recordings as episodes aligned by log time, decoded whole before anything is written.

Each file is one episode, or several when it carries the `ghvae.episodes` metadata our exporter writes.
Frames are resampled at the chosen rate (default: the image topic's median rate): frame k is at
t0 + k / fps and takes the image logged nearest to that time; action k (and state k) is the last
message logged at or before frame k's time (zero-order hold: the command in force when the frame was
taken). t0 is the first image, or the first moment both an image and an action exist; frame times run
to half an image interval past the last image (so actions logged just after their images keep the last
frame). Images no frame takes are counted, with the reason.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ghvae.data.mcap_messages import image_from_message, vector_from_message
from ghvae.data.mcap_read import iter_decoded, read_metadata
from ghvae.data.mcap_write import EPISODES_METADATA
from ghvae.errors import DataError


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


@dataclass
class Aligned:
    """Everything read from the files, before the dataset is touched: the episodes and what aligning cost."""

    rate: float | None  # frames per second: as asked, else the first file's image rate
    shape: tuple[int, ...] | None = None  # of every image
    episodes: list[dict[str, np.ndarray]] = field(default_factory=list)
    gaps: int = 0  # frames whose nearest image is more than a frame period away
    dropped: dict[str, int] = field(
        default_factory=lambda: {
            "before the first action or state message": 0,
            "between frame times (resampled)": 0,
        }
    )


def _read_images(path: Path, topic: str, aligned: Aligned) -> tuple[np.ndarray, list[np.ndarray]]:
    """A file's images in log-time order and their times; all must share one size."""
    image_times, images = [], []
    for t, schema, message in iter_decoded(path, topic):
        image = image_from_message(message, f"{path} {topic} ({schema})")
        if aligned.shape is None:
            aligned.shape = image.shape
        elif image.shape != aligned.shape:
            shape = aligned.shape
            raise DataError(
                f"{path} {topic}: an image of {image.shape[1]}x{image.shape[0]} after ones of "
                f"{shape[1]}x{shape[0]}; a dataset holds one image size"
            )
        image_times.append(t)
        images.append(image)
    if not images:
        raise DataError(f"{path}: topic {topic} has no messages")
    order = np.argsort(np.asarray(image_times), kind="stable")
    return np.asarray(image_times, dtype=np.int64)[order], [images[i] for i in order]


def _align_episode(
    path: Path,
    image_topic: str,
    image_times: np.ndarray,
    images: list[np.ndarray],
    span: tuple[int, int],
    actions: tuple[np.ndarray, np.ndarray] | None,
    states: tuple[np.ndarray, np.ndarray] | None,
    aligned: Aligned,
) -> dict[str, np.ndarray]:
    """The episode logged in `span` (ns): frames resampled at the rate, actions and states held to them."""
    lo, hi = span
    rate = aligned.rate
    assert rate is not None
    first = int(np.searchsorted(image_times, lo, side="left"))
    inside = image_times[first : int(np.searchsorted(image_times, hi, side="right"))]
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
    aligned.gaps += int(np.sum(np.abs(image_times[picks] - at) > 1e9 / rate))
    unpicked = inside[np.setdiff1d(np.arange(len(inside)), local)]
    early = int(np.sum(unpicked < start))
    aligned.dropped["before the first action or state message"] += early
    aligned.dropped["between frame times (resampled)"] += len(unpicked) - early
    episode = {"frames": np.stack([images[i] for i in picks]), "times": image_times[picks]}
    if actions is not None:
        episode["action"] = _hold(actions[0], actions[1], at).astype(np.float32)
    if states is not None:
        episode["state"] = _hold(states[0], states[1], at).astype(np.float32)
    return episode


def align_file(
    path: Path,
    image_topic: str,
    action_topic: str | None,
    action_fields: list[str] | None,
    state_topic: str | None,
    state_fields: list[str] | None,
    aligned: Aligned,
) -> None:
    """A file's episodes (one, or those of its `ghvae.episodes` record) into `aligned`."""
    image_times, images = _read_images(path, image_topic, aligned)
    aligned.rate = aligned.rate or estimate_fps(image_times, path)
    actions = _read_vectors(path, action_topic, action_fields) if action_topic else None
    states = _read_vectors(path, state_topic, state_fields) if state_topic else None
    spans = _episode_ranges(path) or [(int(image_times[0]), int(image_times[-1]))]
    for span in spans:
        aligned.episodes.append(
            _align_episode(path, image_topic, image_times, images, span, actions, states, aligned)
        )
