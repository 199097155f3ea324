"""Shared fixtures: small synthetic data, a tiny stage config builder and a tiny checkpoint."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(min(2, os.cpu_count() or 1))

SYNTHETIC = {
    "kind": "synthetic",
    "episodes": 24,
    "episode_length": 10,
    "resolution": 32,
    "context": 2,
    "horizon": 4,
}


@pytest.fixture
def synthetic_data() -> dict:
    return dict(SYNTHETIC)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1-module tiny GHVAE checkpoint (untrained weights: these tests need the predict call, not skill)."""
    from ghvae.build import build_model
    from ghvae.checkpoint import save_checkpoint
    from ghvae.config import load_model_config

    torch.manual_seed(0)
    model = build_model(load_model_config("tiny", num_modules=1))
    model.actions.set_stats([0.0, 0.0, 0.0, 0.5], [0.5, 0.5, 0.5, 0.5])  # a {0, 1} gripper
    path = tmp_path_factory.mktemp("tiny") / "model"
    save_checkpoint(path, model, {"stage": 1, "context": 2})
    return path


@pytest.fixture(scope="session")
def foreign_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Someone else's LeRobot dataset: 7-D actions, two PNG cameras, 15 fps, written by lerobot itself."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("foreign") / "arm7"
    image = {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]}
    features = {
        "observation.images.wrist": image,
        "observation.images.top": image,
        "action": {"dtype": "float32", "shape": (7,), "names": [f"joint_{i}" for i in range(7)]},
    }
    dataset = LeRobotDataset.create(
        "someone/arm7", fps=15, features=features, root=root, video_backend="pyav"
    )
    rng = np.random.default_rng(0)
    for _ in range(4):
        for t in range(12):
            frame = np.full((32, 32, 3), 10 * t, np.uint8)
            dataset.add_frame(
                {
                    "observation.images.wrist": frame,
                    "observation.images.top": 255 - frame,
                    "action": rng.normal(size=7).astype(np.float32),
                    "task": "reach",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def moved_shares(env, episodes: int) -> tuple[float, float]:
    """Shares of episodes that move an object by 1 cm: the explore policy's, then uniform random actions'."""
    import numpy as np

    from ghvae.data.episodes import EpisodeSpec, max_displacement, run_episode

    explore = [run_episode(env, EpisodeSpec(i, 0, "explore", 20)).max_displacement for i in range(episodes)]
    rng = np.random.default_rng(0)
    uniform = []
    for i in range(episodes):
        env.reset(seed=1000 + i)
        poses = [env.object_poses()]
        for _ in range(20):
            env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            poses.append(env.object_poses())
        uniform.append(max_displacement(np.array(poses), env.object_mask()))
    return float(np.mean(np.array(explore) >= 0.01)), float(np.mean(np.array(uniform) >= 0.01))


@pytest.fixture
def explore_and_uniform_shares():
    """`moved_shares` as a fixture, so test modules need not import conftest."""
    return moved_shares
