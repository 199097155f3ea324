"""Convolutional building blocks shared by the GHVAE modules and the SVG'-style baseline."""

from __future__ import annotations

import torch
from torch import nn


def norm(channels: int, groups: int) -> nn.GroupNorm:
    """GroupNorm: statistics per sample, so batch 1 (the paper's memory setting) trains like batch 32."""
    return nn.GroupNorm(min(groups, channels), channels)


class ResBlock(nn.Module):
    """Pre-activation residual block of two 3x3 convolutions."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            norm(channels, groups),
            nn.SiLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            norm(channels, groups),
            nn.SiLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class ConvLSTMCell(nn.Module):
    """A convolutional LSTM cell: the recurrent part of the prior (and of the SVG' predictor)."""

    def __init__(self, in_channels: int, hidden_channels: int) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.gates = nn.Conv2d(in_channels + hidden_channels, 4 * hidden_channels, 3, padding=1)

    def initial_state(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (like.shape[0], self.hidden_channels, like.shape[-2], like.shape[-1])
        zeros = like.new_zeros(shape)
        return zeros, zeros

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        h, c = state
        i, f, o, g = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, (h, c)


def tile_action(action: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """[B, A] -> [B, A, H, W]: actions enter convolutional nets as constant feature maps."""
    return action[:, :, None, None].expand(-1, -1, height, width)
