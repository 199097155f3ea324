"""What every model kind shares: the options of a training step and what its loss returns."""

from __future__ import annotations

from dataclasses import dataclass

import torch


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
