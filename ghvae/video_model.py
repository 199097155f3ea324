"""What training, checkpoints, metrics and planning use of a model, whatever its kind (`ghvae.build.KINDS`).

Every kind is also an `nn.Module` (parameters, state dicts, `to`, `eval`). Callers ask the model, not its
class: a kind that has nothing to freeze, drop or cast says so by doing nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import nn

from ghvae.actions import ActionNormalization
from ghvae.config import ModelConfig


@dataclass(frozen=True)
class StepOptions:
    """Memory trade-offs of one training step (the profiler weighs them; training may use them)."""

    checkpoint_frozen_decoders: bool = False  # recompute frozen decoders' activations in backward
    checkpoint_trainable: bool = False  # recompute trainable encoders, decoders and projection in backward
    frozen_dtype: torch.dtype | None = None  # hold the frozen modules in e.g. bfloat16 (GHVAE.cast_frozen)


@dataclass
class LossOutput:
    loss: torch.Tensor  # scalar: mean over the batch of sum over horizon steps of (recon + beta KL)
    recon: torch.Tensor  # scalar: mean per-step reconstruction term
    kl: torch.Tensor  # scalar: mean per-step KL (nats, summed over latent dims)
    mse: torch.Tensor  # scalar: mean per-pixel squared error of the reconstructions


class VideoModel(Protocol):
    """An action-conditioned video model: the training loss, one `predict` for metrics and planning, the
    parts a checkpoint holds and what a training stage freezes, drops and casts."""

    config: ModelConfig
    actions: ActionNormalization  # the training data's action statistics, set before the first step
    frozen: int  # modules 1..frozen are frozen (a greedy stage above them); 0 when everything trains

    @property
    def num_modules(self) -> int:
        """The levels of the model: the stage a greedy run trains, the encoders a feature cache holds + 1."""
        ...

    def parts(self) -> dict[str, nn.Module]:
        """The files a checkpoint holds, by name (one per GHVAE module, so frozen ones are copied bit for bit)."""
        ...

    def set_stage(self, greedy: bool) -> tuple[list[nn.Parameter], list[str]]:
        """Freeze what a greedy (the top module only) or end-to-end stage freezes; returns the trainable
        parameters and the `parts` they are saved in. Raises GhvaeError for a stage the kind cannot train."""
        ...

    def drop_unused(self, cached_levels: int = 0) -> None:
        """Free what the stage (or `predict`) never runs; `cached_levels` encoders' features are given."""
        ...

    def cast_frozen(self, dtype: torch.dtype) -> None:
        """Hold the frozen parts in `dtype` (they take no gradient steps)."""
        ...

    def loss(
        self,
        frames: torch.Tensor,
        actions: torch.Tensor | None,
        context: int,
        features: list[torch.Tensor] | None = None,
        options: StepOptions = StepOptions(),
        rollout: bool = False,
        ssim_weight: float = 0.0,
    ) -> LossOutput:
        """The ELBO of frames [B, L, 3, H, W] in [0, 1] given raw actions [B, L-1, A], scored after `context`,
        plus `ssim_weight` x (1 - SSIM) of every predicted frame (distributions.structural_dissimilarity)."""
        ...

    def predict(
        self,
        context: torch.Tensor,
        actions: torch.Tensor | None,
        num_samples: int = 1,
        *,
        horizon: int | None = None,
        context_actions: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """context [B, C, 3, H, W], raw actions [B, T, A] -> samples [B, S, T, 3, H, W] in [0, 1]."""
        ...
