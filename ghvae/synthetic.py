"""Synthetic action-conditioned moving shapes: a dataset the tests and the first demo make in memory.

Each episode holds 1-2 coloured squares on a grey floor; the action [dx, dy, dz, gripper] moves the
first square by (dx, dy) pixels per unit, the others drift at a constant velocity. The same interface as
`ghvae.data.windows.WindowDataset`: windows of context + horizon frames, raw actions, `frame_index` into
`frames_array()`, `action_stats()` and a `fingerprint`.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch
from torch.utils.data import Dataset


class SyntheticShapes(Dataset):
    def __init__(
        self,
        *,
        episodes: int = 64,
        episode_length: int = 20,
        resolution: int = 32,
        context: int = 2,
        horizon: int = 6,
        seed: int = 0,
        split: str = "train",
        val_fraction: float = 0.1,
    ) -> None:
        if context + horizon > episode_length:
            raise ValueError(
                f"context + horizon = {context + horizon} exceeds the episode length {episode_length}"
            )
        self.resolution, self.context, self.horizon = resolution, context, horizon
        self.episode_length = episode_length
        rng = np.random.default_rng(seed)
        frames, actions = zip(*(self._episode(rng) for _ in range(episodes)), strict=True)
        self._frames = np.concatenate(frames)  # [N, 3, H, W] uint8
        self._actions = np.concatenate(actions)  # [N, 4]; the last of each episode is unused
        num_val = int(round(episodes * val_fraction)) if split != "all" else 0
        order = np.random.default_rng(seed + 1).permutation(episodes)
        chosen = {"train": order[num_val:], "val": order[:num_val], "all": order}[split]
        self.episodes = sorted(int(e) for e in chosen)
        window = context + horizon
        self._starts = [
            e * episode_length + s for e in self.episodes for s in range(episode_length - window + 1)
        ]
        self.action_dim = 4
        self.num_frames = len(self._frames)
        self.episode_lengths = [episode_length] * episodes
        digest = hashlib.sha256(self._frames.tobytes()).hexdigest()[:16]
        self.fingerprint = f"synthetic-{digest}-{resolution}"

    def _episode(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        res, length = self.resolution, self.episode_length
        size = max(res // 8, 2)
        count = int(rng.integers(1, 3))
        pos = rng.uniform(size, res - 2 * size, (count, 2))
        vel = rng.uniform(-1.0, 1.0, (count, 2)) * res / 32
        colors = rng.integers(60, 255, (count, 3))
        actions = np.zeros((length, 4), np.float32)
        actions[:, :2] = rng.uniform(-1, 1, (length, 2))
        actions[:, 3] = rng.integers(0, 2, length)
        frames = np.empty((length, 3, res, res), np.uint8)
        for t in range(length):
            image = np.full((res, res, 3), 40, np.uint8)
            for i in range(count):
                x, y = pos[i].astype(int)
                image[y : y + size, x : x + size] = colors[i]
            frames[t] = image.transpose(2, 0, 1)
            step = vel.copy()
            step[0] = actions[t, :2] * res / 16
            pos = np.clip(pos + step, 0, res - size)
        return frames, actions

    def __len__(self) -> int:
        return len(self._starts)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        start = self._starts[index]
        stop = start + self.context + self.horizon
        return {
            "frames": torch.from_numpy(self._frames[start:stop].copy()),
            "actions": torch.from_numpy(self._actions[start : stop - 1].copy()),
            "frame_index": torch.arange(start, stop, dtype=torch.int64),
        }

    def frames_array(self) -> np.ndarray:
        return self._frames

    def action_stats(self) -> dict[str, list[float]]:
        used = np.concatenate(
            [
                self._actions[e * self.episode_length : (e + 1) * self.episode_length - 1]
                for e in self.episodes
            ]
        )
        return {"mean": used.mean(0).tolist(), "std": used.std(0).tolist()}
