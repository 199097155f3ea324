"""One constructor for every model kind, so checkpoints and plans name a config, not a class."""

from __future__ import annotations

from torch import nn

from ghvae.config import ModelConfig


def build_model(config: ModelConfig) -> nn.Module:
    config.validate()
    if config.kind == "svg":
        from ghvae.svg import SVGPrime

        return SVGPrime(config)
    from ghvae.model import GHVAE

    return GHVAE(config)


def model_parts(model: nn.Module) -> dict[str, nn.Module]:
    """The files a checkpoint holds: one per GHVAE module (so frozen modules are copied bit for bit)."""
    from ghvae.model import GHVAE

    if isinstance(model, GHVAE):
        parts: dict[str, nn.Module] = {f"module_{k}": m for k, m in enumerate(model.stack, start=1)}
        parts["actions"] = model.actions
        return parts
    return {"model": model}
