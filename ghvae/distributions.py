"""Diagonal Gaussians over latent maps, and the per-step ELBO terms."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ghvae.metrics import structural_similarity_maps


@dataclass
class Gaussian:
    mean: torch.Tensor
    std: torch.Tensor

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """A sample in float32 (under bfloat16 autocast too: the noise stream does not depend on it)."""
        noise = torch.randn(self.mean.shape, generator=generator, device=self.mean.device)
        return self.mean.float() + self.std.float() * noise

    def kl(self, other: Gaussian) -> torch.Tensor:
        """KL(self || other) summed over all but the first dimension, in float32."""
        mean, std, other_mean, other_std = (x.float() for x in (self.mean, self.std, other.mean, other.std))
        kl = torch.log(other_std / std) + (std**2 + (mean - other_mean) ** 2) / (2 * other_std**2) - 0.5
        return kl.flatten(1).sum(1)


def standard_normal_like(x: torch.Tensor) -> Gaussian:
    return Gaussian(torch.zeros_like(x), torch.ones_like(x))


def structural_dissimilarity(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample 1 - SSIM of frames [N, 3, H, W] in [0, 1], the SSIM `ghvae eval video` reports.

    A squared error lets a blurred arm and a re-sampled floor texture cost little; SSIM compares local
    structure, which both lose.
    """
    return 1 - structural_similarity_maps(prediction, target).flatten(1).mean(1)  # float32 at least


def reconstruction_nll(prediction: torch.Tensor, target: torch.Tensor, likelihood: str) -> torch.Tensor:
    """Per-sample reconstruction term, the mean over pixels (SVG's convention, so beta means the same).

    `gaussian` is a fixed-variance Gaussian (MSE), `laplace` a fixed-scale Laplace (L1).
    """
    error = prediction - target
    per_pixel = error.square() if likelihood == "gaussian" else error.abs()
    return per_pixel.flatten(1).mean(1)
