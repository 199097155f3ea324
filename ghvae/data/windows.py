"""Training windows over any LeRobot v3 dataset: context + horizon frames and the actions between them.

A window never crosses an episode boundary. Frames come from the decoded-frame cache (`frame_index`
indexes `frames_array()`, which the orchestrator uses to compute frozen-encoder features of every frame);
with `cache=False` each window is decoded from the video instead, giving the same tensors.

Actions are returned raw; `action_stats()` (over the training episodes) is what the model normalises
with, stored inside it so prediction and planning use the same statistics. With a frame stride s the
action between window frames t and t+s reduces the s recorded actions: "sum" for deltas, "last" for
absolute targets (per dimension; ours record it in meta/ghvae.json, other datasets default to "last").
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset

from ghvae.data.frame_cache import FrameCache, fingerprint
from ghvae.data.frames import decode_image_bytes, decode_video, prepare_frame
from ghvae.data.lerobot_io import IMAGE_DTYPES, LeRobotLayout, open_layout, read_column
from ghvae.errors import DataError

SPLITS = ("train", "val", "all")
REDUCTIONS = ("sum", "last", "first", "mean")
NUMERIC = ("float32", "float64", "float16", "int64", "int32", "int16", "int8", "uint8", "bool")


def split_episodes(
    episodes: Sequence[int], val_fraction: float, split_seed: int
) -> tuple[list[int], list[int]]:
    """Episode -> train or val by a hash of (seed, episode index): stable when episodes are appended.
    With two or more episodes and a positive fraction, at least one goes to validation."""
    scores = {
        e: int.from_bytes(hashlib.blake2b(f"{split_seed}:{e}".encode(), digest_size=8).digest(), "big")
        / 2**64
        for e in episodes
    }
    val = [e for e in episodes if scores[e] < val_fraction]
    if not val and val_fraction > 0 and len(episodes) >= 2:
        val = [min(episodes, key=lambda e: scores[e])]
    if len(val) == len(episodes) and len(episodes) >= 2:
        keep = max(episodes, key=lambda e: scores[e])
        val = [e for e in val if e != keep]
    chosen = set(val)
    return [e for e in episodes if e not in chosen], sorted(chosen)


def _reduce(chunks: np.ndarray, modes: list[str]) -> np.ndarray:
    """chunks [..., s, A] -> [..., A], per-dimension reduction."""
    out = np.empty(chunks.shape[:-2] + chunks.shape[-1:], dtype=np.float32)
    for d, mode in enumerate(modes):
        column = chunks[..., d]
        out[..., d] = {
            "sum": lambda c: c.sum(-1),
            "last": lambda c: c[..., -1],
            "first": lambda c: c[..., 0],
            "mean": lambda c: c.mean(-1),
        }[mode](column)
    return out


class WindowDataset(Dataset):
    """Windows of L = context + horizon frames (stride `stride`) and their L-1 actions.

    Item: {"frames": uint8 [L, 3, H, W], "actions": float32 [L-1, A] raw (A = 0 without actions),
    "frame_index": int64 [L] into frames_array()}. Action t is the one taken between frames t and t+1.
    """

    def __init__(
        self,
        source: str | Path,
        *,
        image_key: str | None = None,
        action_key: str | None = "action",
        resolution: int | tuple[int, int] = 64,
        context: int = 2,
        horizon: int = 10,
        stride: int = 1,
        split: str = "train",
        val_fraction: float = 0.1,
        split_seed: int = 0,
        cache_dir: Path | None = None,
        expected_action_dim: int | None = None,
        cache: bool = True,
        action_reduce: str | Sequence[str] | None = None,
        progress: bool = True,
    ) -> None:
        for name, value, low in (("context", context, 1), ("horizon", horizon, 1), ("stride", stride, 1)):
            if not isinstance(value, int) or value < low:
                raise DataError(f"{name} must be an integer >= {low}, got {value!r}")
        if split not in SPLITS:
            raise DataError(f"split must be one of {SPLITS}, got {split!r}")
        if not 0.0 <= val_fraction < 1.0:
            raise DataError(f"val_fraction must lie in [0, 1), got {val_fraction}")
        size = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
        if len(size) != 2 or min(size) < 1:
            raise DataError(f"resolution must be a positive int or (height, width), got {resolution!r}")
        self.layout: LeRobotLayout = open_layout(source)
        self.root = self.layout.root
        self.size: tuple[int, int] = (int(size[0]), int(size[1]))
        self.resolution = resolution
        self.context, self.horizon, self.stride = context, horizon, stride
        self.window = context + horizon
        self.split, self.fps = split, self.layout.fps / stride
        self.image_key = self._resolve_image_key(image_key)
        self.action_key = action_key
        self._actions, self.action_dim = self._load_actions(action_key, expected_action_dim)
        self._reduce_modes = self._resolve_reduction(action_reduce)

        self.episode_lengths = [e.length for e in self.layout.episodes]
        self.num_frames = max((e.stop for e in self.layout.episodes), default=0)
        all_episodes = [e.index for e in self.layout.episodes]
        train, val = split_episodes(all_episodes, val_fraction, split_seed)
        self.episodes = {"train": train, "val": val, "all": all_episodes}[split]
        self._stats_episodes = all_episodes if split == "all" else train
        if not self.episodes:
            raise DataError(
                f"split {split!r} of {self.layout.source} is empty ({len(all_episodes)} episodes, "
                f"val_fraction={val_fraction}); use more episodes or split='all'"
            )
        by_index = {e.index: e for e in self.layout.episodes}
        self._episode_info = by_index
        span = stride * (self.window - 1) + 1
        starts, skipped = [], []
        for e in self.episodes:
            info = by_index[e]
            if info.length < span:
                skipped.append(e)
                continue
            starts.extend(info.start + s for s in range(info.length - span + 1))
        self.skipped_episodes = skipped
        if skipped:
            warnings.warn(
                f"{len(skipped)} of {len(self.episodes)} episodes (split {split!r}) of {self.layout.source} "
                f"are shorter than a window of {span} frames (context {context} + horizon {horizon}, "
                f"stride {stride}) "
                f"and are skipped (their lengths: {sorted({by_index[e].length for e in skipped})})",
                stacklevel=2,
            )
        if not starts:
            raise DataError(
                f"no episode (split {split!r}) of {self.layout.source} holds a window of {span} frames "
                "(context "
                f"{context} + horizon {horizon}, stride {stride}); the longest has "
                f"{max(by_index[e].length for e in self.episodes)}: shorten the window or the stride"
            )
        self._starts = np.asarray(starts, dtype=np.int64)
        self._episode_of_row = np.empty(self.num_frames, dtype=np.int64)
        for info in self.layout.episodes:
            self._episode_of_row[info.start : info.stop] = info.index
        self.fingerprint = fingerprint(self.layout, self.image_key, self.size)
        self._cache_dir, self._progress, self._use_cache = cache_dir, progress, cache
        self._frames: np.ndarray | None = None
        self._image_bytes: list[Any] | None = None
        if cache:
            self._frames = FrameCache(
                self.layout, self.image_key, self.size, cache_dir, self.fingerprint
            ).open(progress)

    # -- construction helpers ---------------------------------------------------------------------

    def _resolve_image_key(self, image_key: str | None) -> str:
        images = self.layout.image_keys()
        if image_key is None:
            if not images:
                raise DataError(
                    f"{self.layout.source} has no image or video feature; "
                    f"it has: {self.layout.describe_features()}"
                )
            return images[0]
        feature = self.layout.require_feature(image_key, "image key")
        if feature.get("dtype") not in IMAGE_DTYPES:
            raise DataError(
                f"feature {image_key!r} of {self.layout.source} is {feature.get('dtype')} "
                f"{list(feature.get('shape', []))}, not an image or video; image features: {images or 'none'}"
            )
        return image_key

    def _load_actions(self, key: str | None, expected: int | None) -> tuple[np.ndarray, int]:
        if key is None:
            width = 0
            actions = np.zeros((max((e.stop for e in self.layout.episodes), default=0), 0), np.float32)
        else:
            feature = self.layout.require_feature(key, "action key")
            shape = list(feature.get("shape", []))
            if feature.get("dtype") not in NUMERIC or len(shape) != 1:
                raise DataError(
                    f"feature {key!r} of {self.layout.source} is {feature.get('dtype')} {shape}; an action "
                    "must be a numeric vector"
                )
            actions = read_column(self.layout, key).astype(np.float32).reshape(-1, shape[0])
            width = int(shape[0])
            bad = ~np.isfinite(actions).all(axis=1)
            if bad.any():
                frame = int(np.flatnonzero(bad)[0])
                raise DataError(
                    f"{self.layout.source}: {int(bad.sum())} frames of {key!r} hold NaN or infinite actions "
                    f"(the first at frame index {frame}); training on them gives a NaN loss. Fix or drop "
                    "those episodes (or train without actions: action_key null)"
                )
        if expected is not None and expected != width:
            raise DataError(
                f"the model takes actions of width {expected} but {self.layout.source}'s "
                f"{key or '(no action key)'} has width {width}: choose another action key, or a model "
                f"with action_dim={width}"
            )
        return actions, width

    def _resolve_reduction(self, reduce: str | Sequence[str] | None) -> list[str]:
        if reduce is None:
            meta = self.layout.ghvae_meta() or {}
            declared = meta.get("action_reduce")
            reduce = declared if declared and len(declared) == self.action_dim else "last"
        modes = [reduce] * self.action_dim if isinstance(reduce, str) else list(reduce)
        if len(modes) != self.action_dim or any(m not in REDUCTIONS for m in modes):
            raise DataError(
                f"action_reduce must be one of {REDUCTIONS} or one per action dimension "
                f"({self.action_dim}), got {reduce!r}"
            )
        return modes

    # -- dataset API ------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._starts)

    def _window_actions(self, first: int) -> np.ndarray:
        steps = self.window - 1
        if self.stride == 1:
            return self._actions[first : first + steps]
        chunk = self._actions[first : first + steps * self.stride].reshape(
            steps, self.stride, self.action_dim
        )
        return _reduce(chunk, self._reduce_modes)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        first = int(self._starts[i])
        index = first + self.stride * np.arange(self.window, dtype=np.int64)
        frames = self._frames[index] if self._frames is not None else self._decode(index)
        return {
            "frames": torch.from_numpy(np.ascontiguousarray(frames)),
            "actions": torch.from_numpy(np.ascontiguousarray(self._window_actions(first))),
            "frame_index": torch.from_numpy(index),
        }

    def _decode(self, index: np.ndarray) -> np.ndarray:
        """Frames of one window straight from the source (the uncached path)."""
        out = np.empty((len(index), 3, *self.size), dtype=np.uint8)
        info = self._episode_info[int(self._episode_of_row[index[0]])]
        feature = self.layout.features[self.image_key]
        if feature["dtype"] == "video":
            path, t0 = info.videos[self.image_key]
            times = t0 + (index - info.start) / self.layout.fps

            def emit(k: int, rgb: np.ndarray) -> None:
                out[k] = prepare_frame(rgb, self.size)

            decode_video(path, times, emit, tolerance=0.4 / self.layout.fps, seek=True)
            return out
        if self._image_bytes is None:
            self._image_bytes = [None] * self.num_frames
            for path in self.layout.data_files():
                table = pq.read_table(path, columns=["index", self.image_key]).to_pydict()
                for row, cell in zip(table["index"], table[self.image_key], strict=True):
                    self._image_bytes[row] = cell.get("bytes") if isinstance(cell, dict) else cell
        for k, row in enumerate(index):
            out[k] = prepare_frame(decode_image_bytes(self._image_bytes[row], f"frame {row}"), self.size)
        return out

    def frames_array(self) -> np.ndarray:
        """uint8 [N, 3, H, W]: every frame of the dataset (memory-mapped cache); frame_index indexes it."""
        if self._frames is None:
            self._frames = FrameCache(
                self.layout, self.image_key, self.size, self._cache_dir, self.fingerprint
            ).open(self._progress)
        return self._frames

    def action_stats(self) -> dict[str, list[float]]:
        """Mean and std of the (stride-reduced) actions of the training episodes."""
        if self.action_dim == 0:
            return {"mean": [], "std": []}
        rows = []
        for e in self._stats_episodes:
            info = self._episode_info[e]
            transitions = info.length - self.stride
            if transitions <= 0:
                continue
            starts = info.start + np.arange(transitions)
            chunk = self._actions[starts[:, None] + np.arange(self.stride)[None, :]]
            rows.append(_reduce(chunk, self._reduce_modes))
        if not rows:
            raise DataError(
                f"no training episode of {self.layout.source} is longer than the stride {self.stride}"
            )
        used = np.concatenate(rows).astype(np.float64)
        mean, std = used.mean(0), used.std(0)
        if not (np.isfinite(mean).all() and np.isfinite(std).all()):
            raise DataError(
                f"the statistics of {self.action_key!r} in {self.layout.source} overflow (mean {mean.tolist()}, "
                f"std {std.tolist()}): its actions are too large to normalise; rescale them"
            )
        return {"mean": mean.tolist(), "std": std.tolist()}

    def episode_min_length(self) -> int:
        """The shortest episode of this split, in frames at the dataset's own rate."""
        return min(self._episode_info[e].length for e in self.episodes)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_frames"] = None  # a memory map is reopened in the worker, not copied into the pickle
        state["_reopen"] = self._use_cache
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        reopen = state.pop("_reopen", False)
        self.__dict__.update(state)
        if reopen:
            cache = FrameCache(self.layout, self.image_key, self.size, self._cache_dir, self.fingerprint)
            self._frames = np.memmap(cache.frames_path, dtype=np.uint8, mode="r", shape=cache.shape)

    def __repr__(self) -> str:
        return (
            f"WindowDataset({str(self.root)!r}, split={self.split!r}, windows={len(self)}, "
            f"image_key={self.image_key!r}, size={self.size}, L={self.window}, stride={self.stride}, "
            f"action_dim={self.action_dim})"
        )
