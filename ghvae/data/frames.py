"""Decoding a dataset's frames (video with PyAV, or embedded images) and resizing them for the model.

Both the decoded-frame cache and the uncached loader go through `decode_video` and `prepare_frame`, so
they return identical pixels: one decoder, one resize (OpenCV area interpolation).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import av
import cv2
import numpy as np

from ghvae.errors import DataError

av.logging.set_level(av.logging.ERROR)


def prepare_frame(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """HxWx3 uint8 -> 3xhxw uint8 at `size` (h, w): centre-cropped to the target aspect, area-resized."""
    h, w = size
    src_h, src_w = rgb.shape[:2]
    target = w / h
    if abs(src_w / src_h - target) > 1e-6:  # crop, never stretch
        if src_w / src_h > target:
            crop = round(src_h * target)
            x0 = (src_w - crop) // 2
            rgb = rgb[:, x0 : x0 + crop]
        else:
            crop = round(src_w / target)
            y0 = (src_h - crop) // 2
            rgb = rgb[y0 : y0 + crop]
    if rgb.shape[:2] != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def _iter_decoded(path: Path, start_time: float | None) -> Iterator[tuple[float, av.VideoFrame]]:
    try:
        container = av.open(str(path))
    except (av.error.FileNotFoundError, FileNotFoundError):
        raise DataError(f"video file {path} is missing: the dataset is incomplete") from None
    except av.error.FFmpegError as error:
        raise DataError(f"cannot open video {path}: {error}") from None
    with container:
        stream = container.streams.video[0]
        if start_time is not None and start_time > 0:
            container.seek(int(start_time / stream.time_base), stream=stream, backward=True, any_frame=False)
        try:
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                yield float(frame.pts * stream.time_base), frame
        except av.error.FFmpegError as error:
            raise DataError(f"video {path} is corrupt: {error}") from None


def decode_video(
    path: Path,
    timestamps: np.ndarray,
    emit: Callable[[int, np.ndarray], None],
    *,
    tolerance: float,
    seek: bool = False,
) -> None:
    """Call emit(i, rgb) for the decoded frame nearest to each timestamps[i] (sorted ascending).

    One sequential pass (after an optional seek to the keyframe before the first timestamp); a wanted
    timestamp with no frame within `tolerance` seconds is an error, not a silently repeated frame.
    """
    order = np.argsort(timestamps, kind="stable")
    wanted = np.asarray(timestamps, dtype=np.float64)[order]
    if len(wanted) == 0:
        return
    last_needed = wanted[-1] + tolerance
    j = 0
    prev: tuple[float, av.VideoFrame, int] | None = None
    memo: dict[int, np.ndarray] = {}  # decode position -> rgb, for the previous and the current frame

    def rgb_of(frame: av.VideoFrame, position: int) -> np.ndarray:
        if position not in memo:
            for stale in [k for k in memo if k < position - 1]:
                del memo[stale]
            memo[position] = frame.to_ndarray(format="rgb24")
        return memo[position]

    def settle(t: float, candidate: tuple[float, av.VideoFrame, int] | None) -> None:
        nonlocal j
        best = candidate
        if prev is not None and (best is None or abs(prev[0] - t) <= abs(best[0] - t)):
            best = prev
        if best is None or abs(best[0] - t) > tolerance:
            got = "no frame" if best is None else f"nearest frame at {best[0]:.4f}s"
            raise DataError(
                f"video {path} has {got} for timestamp {t:.4f}s: the video and the episode metadata "
                "disagree (a truncated or re-encoded file?)"
            )
        emit(int(order[j]), rgb_of(best[1], best[2]))
        j += 1

    decoded = _iter_decoded(path, wanted[0] - tolerance if seek else None)
    try:
        for position, (time, frame) in enumerate(decoded):
            while j < len(wanted) and wanted[j] <= time:
                settle(wanted[j], (time, frame, position))
            prev = (time, frame, position)
            if j >= len(wanted) or time > last_needed:
                break
    finally:
        decoded.close()  # closes the container now, not at garbage collection
    while j < len(wanted):
        settle(wanted[j], None)


def decode_image_bytes(data: bytes, where: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"cannot decode the image at {where}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
