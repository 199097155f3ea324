"""SVG'-style baseline (Villegas et al. 2019): one conv VAE level, ConvLSTM frame predictor, learned prior.

The comparison the paper makes. Non-hierarchical: an encoder to an s x s feature map, a ConvLSTM
posterior over h_{t+1}, a ConvLSTM prior over h_t, a ConvLSTM frame predictor over (h_t, z_{t+1}, a_t)
and a decoder with skip connections from the last context frame. Width knobs as in Villegas et al.:
`conv_multiplier` (their M) scales every convolution, `lstm_multiplier` (their K) every ConvLSTM.
"""

from __future__ import annotations

import torch
from torch import nn

from ghvae.actions import ActionNormalization
from ghvae.config import ModelConfig, SVGConfig
from ghvae.distributions import Gaussian, reconstruction_nll, structural_dissimilarity
from ghvae.errors import GhvaeError
from ghvae.layers import ConvLSTMCell, ResBlock, norm, tile_action
from ghvae.precision import predicts_in_autocast
from ghvae.video_model import LossOutput, StepOptions


class SVGEncoder(nn.Module):
    def __init__(self, widths: list[int], groups: int) -> None:
        super().__init__()
        self.stages = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(c_in, c_out, 4, 2, 1), ResBlock(c_out, groups), norm(c_out, groups), nn.SiLU()
            )
            for c_in, c_out in zip([3, *widths[:-1]], widths, strict=True)
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        skips = []
        for stage in self.stages:
            x = stage(x)
            skips.append(x)
        return x, skips


class SVGDecoder(nn.Module):
    def __init__(self, in_channels: int, widths: list[int], groups: int) -> None:
        super().__init__()
        outs = [*widths[-2::-1], 3]
        ins = [in_channels + widths[-1]] + [2 * w for w in widths[-2::-1]]
        self.stages = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(ins, outs, strict=True)):
            last = i == len(outs) - 1
            self.stages.append(
                nn.Sequential(
                    nn.Conv2d(c_in, c_in // 2, 3, padding=1),
                    norm(c_in // 2, groups),
                    nn.SiLU(),
                    nn.ConvTranspose2d(c_in // 2, c_out, 4, 2, 1),
                    *([nn.Sigmoid()] if last else [norm(c_out, groups), nn.SiLU()]),
                )
            )

    def forward(self, g: torch.Tensor, skips: list[torch.Tensor]) -> torch.Tensor:
        x = g
        for stage, skip in zip(self.stages, reversed(skips), strict=True):
            x = stage(torch.cat([x, skip], dim=1))
        return x


class SVGPrime(nn.Module):
    """The `VideoModel` of kind "svg": one level, trained end to end, so nothing is frozen or dropped."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.svg = svg = config.svg or SVGConfig()
        widths = [svg.base_channels * svg.conv_multiplier * 2**i for i in range(svg.downsamples)]
        lstm = svg.lstm_channels * svg.lstm_multiplier
        z, a, h = svg.latent_channels, config.action_dim, widths[-1]
        self.encoder = SVGEncoder(widths, config.groups)
        self.posterior_cell = ConvLSTMCell(h, lstm)
        self.posterior_out = nn.Conv2d(lstm, 2 * z, 3, padding=1)
        self.prior_cell = ConvLSTMCell(h + a, lstm)
        self.prior_out = nn.Conv2d(lstm, 2 * z, 3, padding=1)
        self.predictor_cell = ConvLSTMCell(h + z + a, lstm)
        self.decoder = SVGDecoder(lstm, widths, config.groups)
        self.actions = ActionNormalization(a)

    num_modules = 1
    frozen = 0

    def parts(self) -> dict[str, nn.Module]:
        return {"model": self}

    def set_stage(self, greedy: bool) -> tuple[list[nn.Parameter], list[str]]:
        if greedy:
            raise GhvaeError("greedy stages need a GHVAE model; train the SVG' baseline with mode: e2e")
        self.train()
        return list(self.parameters()), ["model"]

    def drop_unused(self, cached_levels: int = 0) -> None:
        """Nothing to drop: one level has no lower latent heads, and no stage caches its encoder's features."""

    def cast_frozen(self, dtype: torch.dtype) -> None:
        """Nothing to cast: nothing is frozen."""

    @staticmethod
    def _gaussian(out: torch.Tensor) -> Gaussian:
        mean, raw = out.chunk(2, dim=1)
        return Gaussian(mean, nn.functional.softplus(raw) + 1e-4)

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
        if features:
            raise ValueError("the SVG' baseline has no frozen encoders to cache")
        if rollout:
            raise ValueError("the SVG' baseline trains teacher-forced, as Villegas et al. do")
        batch, length = frames.shape[:2]
        hs, skips = self.encoder(frames.flatten(0, 1))
        hs = hs.unflatten(0, (batch, length))
        skip = [s.unflatten(0, (batch, length))[:, context - 1] for s in skips]
        actions = self.actions(actions, batch, length - 1)
        post_state = prior_state = pred_state = None
        recon, kl, mse, structure = [], [], [], []
        for t in range(length - 1):
            a = tile_action(actions[:, t], hs.shape[-2], hs.shape[-1])
            post_in, prior_in = hs[:, t + 1], torch.cat([hs[:, t], a], 1)
            post_state = post_state or self.posterior_cell.initial_state(post_in)
            prior_state = prior_state or self.prior_cell.initial_state(prior_in)
            q_out, post_state = self.posterior_cell(post_in, post_state)
            p_out, prior_state = self.prior_cell(prior_in, prior_state)
            posterior, prior = (
                self._gaussian(self.posterior_out(q_out)),
                self._gaussian(self.prior_out(p_out)),
            )
            pred_in = torch.cat([hs[:, t], posterior.sample(), a], 1)
            pred_state = pred_state or self.predictor_cell.initial_state(pred_in)
            g, pred_state = self.predictor_cell(pred_in, pred_state)
            if t >= context - 1:
                prediction = self.decoder(g, skip)
                target = frames[:, t + 1]
                recon.append(reconstruction_nll(prediction, target, self.config.likelihood))
                kl.append(posterior.kl(prior))
                if ssim_weight:
                    structure.append(ssim_weight * structural_dissimilarity(prediction, target))
                mse.append((prediction.detach() - target).square().flatten(1).mean(1))
        recon_t, kl_t = torch.stack(recon, 1), torch.stack(kl, 1)
        loss = (recon_t + self.config.beta * kl_t).sum(1).mean()
        if structure:
            loss = loss + torch.stack(structure, 1).sum(1).mean()
        return LossOutput(loss, recon_t.mean().detach(), kl_t.mean().detach(), torch.stack(mse).mean())

    @torch.no_grad()
    @predicts_in_autocast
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
        """Same contract as GHVAE.predict: [B, C, 3, H, W], [B, T, A] -> [B, S, T, 3, H, W]."""
        batch, num_context = context.shape[:2]
        steps = actions.shape[1] if actions is not None else horizon
        if steps is None:
            raise ValueError("an action-free predict needs `horizon`")
        frames = context.float().repeat_interleave(num_samples, 0)
        past, future = (
            self.actions(context_actions, batch, num_context - 1),
            self.actions(actions, batch, steps),
        )
        all_actions = torch.cat([past, future], 1).repeat_interleave(num_samples, 0)
        h, _ = self.encoder(frames[:, 0])
        _, last_skips = self.encoder(frames[:, -1])
        prior_state = pred_state = None
        outputs = []
        for t in range(num_context - 1 + steps):
            a = tile_action(all_actions[:, t], h.shape[-2], h.shape[-1])
            prior_in = torch.cat([h, a], 1)
            prior_state = prior_state or self.prior_cell.initial_state(prior_in)
            p_out, prior_state = self.prior_cell(prior_in, prior_state)
            z = self._gaussian(self.prior_out(p_out)).sample(generator)
            pred_in = torch.cat([h, z, a], 1)
            pred_state = pred_state or self.predictor_cell.initial_state(pred_in)
            g, pred_state = self.predictor_cell(pred_in, pred_state)
            if t + 1 < num_context:
                h, _ = self.encoder(frames[:, t + 1])  # warm-up on the true context frames
            else:
                frame = self.decoder(g, last_skips)
                outputs.append(frame)
                h, _ = self.encoder(frame)
        return torch.stack(outputs, 1).unflatten(0, (batch, num_samples))
