"""Diagonal Gaussians over latent maps, and the per-step ELBO terms."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Gaussian:
    mean: torch.Tensor
    std: torch.Tensor

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        noise = torch.randn(
            self.mean.shape, generator=generator, device=self.mean.device, dtype=self.mean.dtype
        )
        return self.mean + self.std * noise

    def kl(self, other: Gaussian) -> torch.Tensor:
        """KL(self || other) summed over all but the first dimension."""
        kl = (
            torch.log(other.std / self.std)
            + (self.std**2 + (self.mean - other.mean) ** 2) / (2 * other.std**2)
            - 0.5
        )
        return kl.flatten(1).sum(1)


def standard_normal_like(x: torch.Tensor) -> Gaussian:
    return Gaussian(torch.zeros_like(x), torch.ones_like(x))


def reconstruction_nll(prediction: torch.Tensor, target: torch.Tensor, likelihood: str) -> torch.Tensor:
    """Per-sample reconstruction term, the mean over pixels (SVG's convention, so beta means the same).

    `gaussian` is a fixed-variance Gaussian (MSE), `laplace` a fixed-scale Laplace (L1).
    """
    error = prediction - target
    per_pixel = error.square() if likelihood == "gaussian" else error.abs()
    return per_pixel.flatten(1).mean(1)
