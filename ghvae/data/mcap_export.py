"""`ghvae export-mcap`: episodes of a LeRobot dataset as one MCAP file (frames at the dataset's resolution,
actions and states), through `ghvae.data.mcap_write`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ghvae.data.frames import decode_image_bytes, decode_video
from ghvae.data.lerobot_io import open_layout, read_columns
from ghvae.data.mcap_write import EpisodeMcapWriter
from ghvae.errors import DataError


def parse_episode_list(text: str | None, available: list[int]) -> list[int]:
    """'0,3,5-7' -> [0, 3, 5, 6, 7], checked against the dataset's episodes; None -> all."""
    if not text:
        return list(available)
    chosen: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                chosen.extend(range(lo, hi + 1))
            elif part:
                chosen.append(int(part))
        except ValueError:
            raise DataError(f"--episodes takes indices and ranges like 0,3,5-7; got {text!r}") from None
    missing = sorted(set(chosen) - set(available))
    if missing:
        raise DataError(
            f"episodes {missing} are not in the dataset (it has {len(available)}: 0..{max(available)})"
        )
    return list(dict.fromkeys(chosen))


def _image_key(layout: Any, image_key: str | None) -> str:
    """The camera to export: the one asked for (checked), else the dataset's first."""
    keys = layout.image_keys()
    if image_key is None:
        if not keys:
            raise DataError(
                f"{layout.source} has no image feature to export; it has {layout.describe_features()}"
            )
        return keys[0]
    if image_key not in keys:
        layout.require_feature(image_key, "image key")
        raise DataError(f"{image_key!r} of {layout.source} is not an image or video feature")
    return image_key


def _stored_images(layout: Any, image_key: str) -> dict[int, bytes]:
    """An image (not video) feature's encoded frames, by global row index."""
    images: dict[int, bytes] = {}
    for path in layout.data_files():
        table = pq.read_table(path, columns=["index", image_key]).to_pydict()
        for row, cell in zip(table["index"], table[image_key], strict=True):
            images[row] = cell.get("bytes") if isinstance(cell, dict) else cell
    return images


def _video_frames(layout: Any, info: Any, image_key: str) -> list[np.ndarray]:
    """An episode's frames decoded from its video, one per row."""
    path, t0 = info.videos[image_key]
    frames: list[np.ndarray] = [np.zeros(0, np.uint8)] * info.length

    def emit(k: int, rgb: np.ndarray) -> None:
        frames[k] = rgb.copy()

    decode_video(path, t0 + np.arange(info.length) / layout.fps, emit, tolerance=0.4 / layout.fps, seek=True)
    return frames


def export_dataset_mcap(
    source: str | Path,
    out: Path,
    *,
    episodes: str | list[int] | None = None,
    image_key: str | None = None,
    image_format: str = "png",
) -> dict[str, Any]:
    """Episodes of a LeRobot dataset -> one MCAP (frames at the dataset's resolution, actions, states)."""
    layout = open_layout(source)
    image_key = _image_key(layout, image_key)
    available = [e.index for e in layout.episodes]
    chosen = episodes if isinstance(episodes, list) else parse_episode_list(episodes, available)
    missing = sorted(set(chosen) - set(available))
    if missing:
        raise DataError(f"episodes {missing} are not in {layout.source}")
    columns = [k for k in ("action", "observation.state") if k in layout.features]
    values = read_columns(layout, columns) if columns else {}
    video = layout.features[image_key]["dtype"] == "video"
    camera = image_key.rsplit(".", 1)[-1]
    by_index = {e.index: e for e in layout.episodes}
    images = {} if video else _stored_images(layout, image_key)
    names = {k: layout.features[k].get("names") for k in columns}
    frames_written = 0
    with EpisodeMcapWriter(out, fps=layout.fps, camera=camera, image_format=image_format) as writer:
        for index in chosen:
            info = by_index[index]
            if video:
                frames = _video_frames(layout, info, image_key)
            else:
                frames = [decode_image_bytes(images[r], f"frame {r}") for r in range(info.start, info.stop)]
            rows = slice(info.start, info.stop)
            writer.add_episode(
                frames,
                values["action"][rows] if "action" in values else None,
                values["observation.state"][rows] if "observation.state" in values else None,
                episode_index=index,
                action_names=_names(names.get("action")),
                state_names=_names(names.get("observation.state")),
            )
            frames_written += info.length
    return {
        "path": str(out),
        "episodes": len(chosen),
        "frames": frames_written,
        "image_topic": f"/{camera}/image",
    }


def _names(names: Any) -> list[str] | None:
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    if isinstance(names, dict):  # lerobot's older {"motors": [...]} form
        flat = [n for v in names.values() if isinstance(v, list) for n in v]
        return flat or None
    return None
