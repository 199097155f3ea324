"""The registry of model kinds, so checkpoints and plans name a config, not a class.

A kind registers its constructor here; its configuration (its name in `ghvae.config.KINDS`, whether it is
hierarchical, its own section such as `model.svg`) lives in `ghvae.config`, which plans read without torch.
"""

from __future__ import annotations

from collections.abc import Callable

from ghvae.config import ModelConfig
from ghvae.model import GHVAE
from ghvae.svg import SVGPrime
from ghvae.video_model import VideoModel

KINDS: dict[str, Callable[[ModelConfig], VideoModel]] = {"ghvae": GHVAE, "svg": SVGPrime}


def build_model(config: ModelConfig) -> VideoModel:
    config.validate()
    return KINDS[config.kind](config)
