"""Pictures people would rather look at: prediction grids (PNG) and side-by-side videos (MP4/GIF)."""

from __future__ import annotations

from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np
import torch

from ghvae.fileio import atomic_write


def to_uint8_image(frame: torch.Tensor | np.ndarray) -> np.ndarray:
    """[3, H, W] float in [0, 1] (or uint8) -> [H, W, 3] uint8."""
    array = frame.detach().cpu().numpy() if isinstance(frame, torch.Tensor) else np.asarray(frame)
    if array.dtype != np.uint8:
        array = (np.clip(array, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(array.transpose(1, 2, 0)) if array.shape[0] == 3 else array


def prediction_grid(truth: torch.Tensor, samples: torch.Tensor, scale: int = 2, gap: int = 2) -> np.ndarray:
    """Rows: ground truth, then each sample; columns: time. truth [T, 3, H, W], samples [S, T, 3, H, W]."""
    rows = [truth, *samples]
    steps, height, width = truth.shape[0], truth.shape[-2], truth.shape[-1]
    grid = np.full((len(rows) * (height + gap) - gap, steps * (width + gap) - gap, 3), 255, np.uint8)
    for r, row in enumerate(rows):
        for t in range(steps):
            y, x = r * (height + gap), t * (width + gap)
            grid[y : y + height, x : x + width] = to_uint8_image(row[t])
    return cv2.resize(grid, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def _stacked_grid(items: list[tuple[torch.Tensor, torch.Tensor]]) -> np.ndarray:
    grids = [prediction_grid(truth, samples) for truth, samples in items]
    width = max(g.shape[1] for g in grids)
    padded = [np.pad(g, ((0, 8), (0, width - g.shape[1]), (0, 0)), constant_values=255) for g in grids]
    return np.concatenate(padded)[:-8]


def write_grid(path: Path, items: list[tuple[torch.Tensor, torch.Tensor]]) -> Path:
    """PNG: per window, a row of ground truth then a row per sample; columns are time steps."""
    write_png(path, _stacked_grid(items))
    return path


def write_gif(path: Path, items: list[tuple[torch.Tensor, torch.Tensor]], fps: float = 4.0) -> Path:
    """GIF: per window a row [truth | sample 1 | ... ], one GIF frame per predicted step."""
    steps = min(truth.shape[0] for truth, _ in items)
    frames = []
    for t in range(steps):
        rows = []
        for truth, samples in items:
            tiles = [to_uint8_image(truth[t])] + [to_uint8_image(s[t]) for s in samples]
            rows.append(
                np.concatenate([np.pad(x, ((1, 1), (1, 1), (0, 0)), constant_values=255) for x in tiles], 1)
            )
        width = max(r.shape[1] for r in rows)
        image = np.concatenate(
            [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
        )
        frames.append(cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST))

    def write(tmp: Path) -> None:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)

    atomic_write(path, write)
    return path


def write_png(path: Path, image_rgb: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode {path} as PNG")
    atomic_write(Path(path), lambda tmp: tmp.write_bytes(encoded.tobytes()))


def write_mp4(path: Path, frames_rgb: list[np.ndarray], fps: float = 10.0) -> None:
    """Frames [H, W, 3] uint8 -> an MP4 (mp4v, plays everywhere OpenCV does), written atomically."""
    height, width = frames_rgb[0].shape[:2]

    def write(tmp: Path) -> None:
        target = tmp.with_suffix(".mp4")
        writer = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        for frame in frames_rgb:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        target.replace(tmp)

    atomic_write(Path(path), write)
