"""Shared fixtures: small synthetic data and a tiny stage config builder."""

from __future__ import annotations

import os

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
