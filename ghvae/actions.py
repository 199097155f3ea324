"""Action normalisation with the training data's statistics, kept inside the model.

Prediction and planning then take raw actions and use the statistics the model was trained with.
"""

from __future__ import annotations

import torch
from torch import nn


class ActionNormalization(nn.Module):
    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.register_buffer("mean", torch.zeros(action_dim))
        self.register_buffer("std", torch.ones(action_dim))

    def set_stats(self, mean: list[float], std: list[float]) -> None:
        if len(mean) != self.action_dim or len(std) != self.action_dim:
            raise ValueError(
                f"action statistics of width {len(mean)} for a model with action_dim {self.action_dim}"
            )
        self.mean.copy_(torch.tensor(mean))
        self.std.copy_(torch.tensor(std).clamp_min(1e-6))

    def forward(self, actions: torch.Tensor | None, batch: int, steps: int) -> torch.Tensor:
        """Raw [B, T, A] -> normalised; None (no actions known) is taken as raw zeros: the robot held still."""
        if actions is None:
            actions = self.mean.new_zeros(batch, steps, self.action_dim)
        if actions.shape[-1] != self.action_dim:
            raise ValueError(
                f"actions of width {actions.shape[-1]} for a model with action_dim {self.action_dim}"
            )
        return (actions.to(self.mean.dtype) - self.mean) / self.std
