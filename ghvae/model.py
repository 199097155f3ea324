"""The Greedy Hierarchical VAE (Wu et al., CVPR 2021), read top to bottom.

A K-module model. Module k holds four sub-networks: an encoder h^{k-1} -> h^k (H, W halve, channels
grow; h^0 is the frame), a decoder (its mirror: takes the skip h^k_t and the top-down signal, gives
h^{k-1}_{t+1}, or the frame for k = 1), and a latent head with the prior (ConvLSTM over h^k_t and the
tiled action -> Gaussian over z^k_{t+1}) and the posterior (h^k_{t+1} -> mean of z^k_{t+1}, with a fixed
standard deviation). Only the top module's latent head is used. Its `project` maps z^k to the shape of
h^k, the top-down input of decoder k (our decision where the paper is silent; dropped, like the rest of
the head, once a module is added above). Actions enter the prior (the paper) and, with
`decoder_actions`, every decoder too (appendix C's general form p(x_{t+1} | x_t, a_t, z)).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from ghvae.actions import ActionNormalization
from ghvae.config import ModelConfig, ModuleSpec
from ghvae.distributions import Gaussian, reconstruction_nll, standard_normal_like, structural_dissimilarity
from ghvae.layers import ConvLSTMCell, ResBlock, norm, tile_action
from ghvae.precision import predicts_in_autocast
from ghvae.video_model import LossOutput, StepOptions

MASK_BIAS = 3.0  # a FrameHead's mask starts at sigmoid(3) = 0.95: a new model first copies its input


class Encoder(nn.Module):
    """h^{k-1}_t -> h^k_t: a stride-2 convolution, then residual blocks."""

    def __init__(self, in_channels: int, spec: ModuleSpec, groups: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, spec.channels, 4, stride=2, padding=1),
            *[ResBlock(spec.channels, groups) for _ in range(spec.blocks)],
            norm(spec.channels, groups),
            nn.SiLU(),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)


class FrameHead(nn.Module):
    """The bottom decoder's last layer: upsampled features (and x_t) -> the frame x_{t+1} at full resolution.

    - `direct` (the paper): a sigmoid of the features; every pixel is re-synthesised from stride-2 maps.
    - `composite`: two 3x3 convolutions at full resolution over the features and x_t give colours and a
      mask, x_{t+1} = m * x_t + (1 - m) * colours: unchanged pixels are copied.
    - `warp`: the same convolutions also give a flow f (pixels), and x_t is moved along it before
      compositing, x_{t+1} = m * x_t(p + f) + (1 - m) * colours: a moved arm keeps its pixels.
    The mask starts near 1 and the flow at 0, so a new model copies its input frame.
    """

    def __init__(self, mode: str, features: int, channels: int) -> None:
        super().__init__()
        self.mode = mode
        if mode == "direct":
            return
        self.flow_channels = 2 if mode == "warp" else 0
        self.net = nn.Sequential(
            nn.SiLU(),
            nn.Conv2d(features + channels, features, 3, padding=1),
            nn.SiLU(),
            nn.Conv2d(features, self.flow_channels + channels + 1, 3, padding=1),
        )
        with torch.no_grad():
            last = self.net[-1]
            last.weight[: self.flow_channels].zero_()
            last.bias[: self.flow_channels].zero_()
            last.bias[-1].fill_(MASK_BIAS)

    def forward(self, y: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        if self.mode == "direct":
            return torch.sigmoid(y)
        source, colours, mask, _ = self.parts(y, frame)
        return mask * source + (1 - mask) * colours

    def parts(
        self, y: torch.Tensor, frame: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """What `forward` composites: x_t moved along the flow, the colours, the mask, and the flow
        (None but with `warp`). `bench/bench_frame_head.py` reads them: does the warp carry the arm?"""
        y = self.net(torch.cat([y, frame], dim=1))
        flow, colours, mask = y.split([self.flow_channels, frame.shape[1], 1], dim=1)
        source = warp(frame, flow) if self.flow_channels else frame
        return source, torch.sigmoid(colours), torch.sigmoid(mask), flow if self.flow_channels else None


def warp(frame: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """frame [N, C, H, W] sampled at p + flow(p) (flow [N, 2, H, W] in pixels, x then y), bilinearly."""
    n, _, h, w = frame.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, device=frame.device, dtype=frame.dtype),
        torch.arange(w, device=frame.device, dtype=frame.dtype),
        indexing="ij",
    )
    x = (xs + flow[:, 0] + 0.5) * (2.0 / w) - 1.0  # pixel centres to [-1, 1] (align_corners=False)
    y = (ys + flow[:, 1] + 0.5) * (2.0 / h) - 1.0
    grid = torch.stack([x, y], dim=-1)
    return nn.functional.grid_sample(frame, grid, mode="bilinear", padding_mode="border", align_corners=False)


class Decoder(nn.Module):
    """(h^k_t, top-down signal shaped like h^k[, a_t]) -> h^{k-1}_{t+1}, or the frame x_{t+1} when k = 1.

    The bottom decoder ends in a `FrameHead` (config.output), which may also read x_t itself.
    """

    def __init__(self, out_channels: int, spec: ModuleSpec, config: ModelConfig, is_bottom: bool) -> None:
        super().__init__()
        groups, width = config.groups, spec.channels
        self.action_dim = config.action_dim if config.decoder_actions else 0
        full_resolution = is_bottom and config.output != "direct"
        up = width // 2 if full_resolution else out_channels
        self.body = nn.Sequential(
            nn.Conv2d(2 * width + self.action_dim, width, 3, padding=1),
            *[ResBlock(width, groups) for _ in range(spec.blocks)],
            norm(width, groups),
            nn.SiLU(),
            nn.ConvTranspose2d(width, up, 4, stride=2, padding=1),
        )
        self.out: nn.Module = (
            FrameHead(config.output, up, out_channels)
            if is_bottom
            else nn.Sequential(norm(out_channels, groups), nn.SiLU())
        )
        self.is_bottom = is_bottom

    def forward(
        self,
        skip: torch.Tensor,
        top_down: torch.Tensor,
        action: torch.Tensor | None = None,
        frame: torch.Tensor | None = None,
    ) -> torch.Tensor:
        inputs = [skip, top_down]
        if self.action_dim:
            inputs.append(tile_action(action, skip.shape[-2], skip.shape[-1]))
        y = self.body(torch.cat(inputs, dim=1))
        return self.out(y, frame) if self.is_bottom else self.out(y)


class LatentHead(nn.Module):
    """Prior, posterior and top-down projection of z^k: used only while module k is the top."""

    def __init__(self, spec: ModuleSpec, config: ModelConfig) -> None:
        super().__init__()
        p, z = spec.prior_channels, spec.latent_channels
        action_dim, learned_prior, posterior_std = (
            config.action_dim,
            config.prior == "learned",
            config.posterior_std,
        )
        # with `prior_state`, the projection also reads the prior's recurrent state: the decoder then
        # knows the history (the arm's velocity), not only x_t and a sampled z
        self.uses_state = learned_prior and config.prior_state
        self.posterior_std = posterior_std
        self.posterior = nn.Sequential(
            nn.Conv2d(spec.channels, p, 3, padding=1), nn.SiLU(), nn.Conv2d(p, z, 3, padding=1)
        )
        self.prior_cell = ConvLSTMCell(spec.channels + action_dim, p) if learned_prior else None
        self.prior_out = nn.Conv2d(p, 2 * z, 3, padding=1) if learned_prior else None
        self.project = nn.Conv2d(z + (p if self.uses_state else 0), spec.channels, 3, padding=1)
        self.latent_channels = z

    def posterior_of(self, h_next: torch.Tensor) -> Gaussian:
        mean = self.posterior(h_next)
        return Gaussian(mean, torch.full_like(mean, self.posterior_std))

    def prior_step(
        self, h: torch.Tensor, action: torch.Tensor, state: tuple | None
    ) -> tuple[Gaussian, tuple | None]:
        """One step of the recurrent prior: (h^k_t, a_t, state) -> p(z^k_{t+1}), next state."""
        if self.prior_cell is None:  # uniform prior N(0, I): ignores history and actions
            shape = (h.shape[0], self.latent_channels, h.shape[-2], h.shape[-1])
            return standard_normal_like(h.new_zeros(shape)), None
        x = torch.cat([h, tile_action(action, h.shape[-2], h.shape[-1])], dim=1)
        if state is None:
            state = self.prior_cell.initial_state(x)
        out, state = self.prior_cell(x, state)
        mean, raw_std = self.prior_out(out).chunk(2, dim=1)
        return Gaussian(mean, nn.functional.softplus(raw_std) + 1e-4), state

    def projection_input(self, z: torch.Tensor, state: tuple | None) -> torch.Tensor:
        """What `project` maps to the top-down signal: z, and the prior's output after a_t with `prior_state`."""
        return torch.cat([z, state[0]], dim=1) if self.uses_state else z


class GHVAEModule(nn.Module):
    def __init__(self, in_channels: int, spec: ModuleSpec, config: ModelConfig, is_bottom: bool) -> None:
        super().__init__()
        self.encoder: Encoder | None = Encoder(in_channels, spec, config.groups)
        self.decoder = Decoder(in_channels, spec, config, is_bottom)
        self.latent: LatentHead | None = LatentHead(spec, config)


class GHVAE(nn.Module):
    """The `VideoModel` of kind "ghvae"."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        channels = [3] + [spec.channels for spec in config.modules]
        self.stack = nn.ModuleList(
            GHVAEModule(channels[k], spec, config, is_bottom=(k == 0))
            for k, spec in enumerate(config.modules)
        )
        self.actions = ActionNormalization(config.action_dim)
        self.frozen = 0  # modules 1..frozen are frozen (greedy stage frozen+1)

    @property
    def num_modules(self) -> int:
        return len(self.stack)

    def parts(self) -> dict[str, nn.Module]:
        parts: dict[str, nn.Module] = {f"module_{k}": m for k, m in enumerate(self.stack, start=1)}
        parts["actions"] = self.actions
        return parts

    # -- training modes -------------------------------------------------------------------------
    def set_stage(self, greedy: bool) -> tuple[list[nn.Parameter], list[str]]:
        """Greedy: the top module trains, those below are frozen; else every module (not `actions`)."""
        if greedy:
            return self.set_greedy_stage(self.num_modules), [f"module_{self.num_modules}"]
        return self.set_end_to_end(), [name for name in self.parts() if name != "actions"]

    def set_greedy_stage(self, k: int) -> list[nn.Parameter]:
        """Stage k: modules 1..k-1 frozen (no grad, eval mode); returns module k's parameters only."""
        if not 1 <= k <= self.num_modules:
            raise ValueError(f"stage {k} outside 1..{self.num_modules}")
        self.frozen = k - 1
        for j, module in enumerate(self.stack, start=1):
            module.requires_grad_(j == k)
            module.train(j == k)
        return [p for p in self.stack[k - 1].parameters()]

    def set_end_to_end(self) -> list[nn.Parameter]:
        """All modules trainable; only the top latent head is used, so lower heads stay out of the optimizer."""
        self.frozen = 0
        self.train()
        params = []
        for j, module in enumerate(self.stack, start=1):
            module.requires_grad_(True)
            if j < self.num_modules and module.latent is not None:
                module.latent.requires_grad_(False)
            params += [p for p in module.parameters() if p.requires_grad]
        return params

    def drop_unused(self, cached_levels: int = 0) -> None:
        """Free what the current stage never runs: lower latent heads, and encoders whose features are cached."""
        for j, module in enumerate(self.stack, start=1):
            if j < self.num_modules:
                module.latent = None
            if j <= cached_levels:
                module.encoder = None

    def cast_frozen(self, dtype: torch.dtype) -> None:
        """Hold the frozen modules in `dtype` (bfloat16 halves their bytes; they take no gradient steps)."""
        for module in self.stack[: self.frozen]:
            module.to(dtype)

    # -- the hierarchy ----------------------------------------------------------------------------
    def encode(
        self,
        frames: torch.Tensor,
        levels: int,
        features: list[torch.Tensor] | None = None,
        options: StepOptions = StepOptions(),
    ) -> list[torch.Tensor]:
        """Frames [N, 3, H, W] -> [h^1, ..., h^levels]; levels given in `features` are taken as they are."""
        hs = [f.float() for f in (features or [])]
        h = hs[-1] if hs else frames
        for j in range(len(hs), levels):
            encoder = self.stack[j].encoder
            if encoder is None:
                raise RuntimeError(
                    f"encoder {j + 1} was dropped (its features are cached) but its features were not given"
                )
            if j < self.frozen:
                with torch.no_grad():
                    h = self._frozen_call(encoder, h)
            else:
                h = self._run(encoder, j + 1, options, h)
            hs.append(h)
        return hs

    def decode(
        self,
        skips: list[torch.Tensor],
        latent: torch.Tensor,
        top: int,
        frame: torch.Tensor,
        action: torch.Tensor,
        options: StepOptions = StepOptions(),
    ) -> torch.Tensor:
        """The projection's input (LatentHead.projection_input of z^top_{t+1}), the skips h^1_t..h^top_t,
        x_t and a_t -> the predicted frame x_{t+1}.

        Every decoder below the top runs; a_t reaches them only with `decoder_actions`, x_t only the bottom
        one with `pixel_skip`.
        """
        signal = self._run(self.stack[top - 1].latent.project, top, options, latent)
        for j in range(top, 0, -1):
            signal = self._run(self.stack[j - 1].decoder, j, options, skips[j - 1], signal, action, frame)
        return signal

    def _run(self, net: nn.Module, level: int, options: StepOptions, *inputs: torch.Tensor) -> torch.Tensor:
        frozen = level <= self.frozen
        if frozen and options.checkpoint_frozen_decoders or not frozen and options.checkpoint_trainable:
            return checkpoint(
                self._frozen_call if frozen else net,
                *((net,) if frozen else ()),
                *inputs,
                use_reentrant=False,
            )
        return self._frozen_call(net, *inputs) if frozen else net(*inputs)

    def _frozen_call(self, net: nn.Module, *inputs: torch.Tensor) -> torch.Tensor:
        dtype = next(net.parameters()).dtype
        return net(*(x.to(dtype) for x in inputs)).float()

    # -- training objective -----------------------------------------------------------------------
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
        """Per-step ELBO summed over the horizon (plus `ssim_weight` x (1 - SSIM) of each predicted frame).

        frames [B, L, 3, H, W] in [0, 1]; actions [B, L-1, A] raw (a_t moves x_t to x_{t+1});
        features: cached h^1..h^m (m < K) of every frame, [B, L, C_j, H_j, W_j], instead of running
        those frozen encoders. Steps t+1 = context..L-1 are scored; the prior runs from t = 0.
        Teacher forcing (the paper) decodes every step from the true x_t; with `rollout` each step after
        the first starts from the model's own prediction, as `predict` does, so it learns to continue
        from its own frames (the posterior still encodes the true x_{t+1}).
        """
        if rollout and features:
            raise ValueError("a rollout loss re-encodes predicted frames, so it cannot use cached features")
        top = self.num_modules
        batch, length = frames.shape[:2]
        flat_features = [f.flatten(0, 1) for f in features] if features else None
        hs = [
            h.unflatten(0, (batch, length))
            for h in self.encode(frames.flatten(0, 1), top, flat_features, options)
        ]
        actions = self.actions(actions, batch, length - 1)
        head = self.stack[top - 1].latent
        horizon = length - context
        posterior = head.posterior_of(hs[-1][:, context:].flatten(0, 1))
        z = posterior.sample().unflatten(0, (batch, horizon))
        run = self._rollout_steps if rollout else self._teacher_forced_steps
        prediction, priors = run(frames, hs, actions, z, context, options)
        stacked = lambda xs: torch.stack(xs, 1).flatten(0, 1)  # noqa: E731  [B, T, ...] -> [B*T, ...]
        prior = Gaussian(stacked([p.mean for p in priors]), stacked([p.std for p in priors]))
        target = frames[:, context:].flatten(0, 1)
        recon = reconstruction_nll(prediction, target, self.config.likelihood)
        kl = posterior.kl(prior)
        per_step = recon + self.config.beta * kl
        if ssim_weight:
            per_step = per_step + ssim_weight * structural_dissimilarity(prediction, target)
        per_sample = per_step.view(batch, horizon).sum(1)
        mse = (prediction.detach() - target).square().mean()
        return LossOutput(per_sample.mean(), recon.mean().detach(), kl.mean().detach(), mse)

    def _teacher_forced_steps(
        self,
        frames: torch.Tensor,
        hs: list[torch.Tensor],
        actions: torch.Tensor,
        z: torch.Tensor,
        context: int,
        options: StepOptions,
    ) -> tuple[torch.Tensor, list[Gaussian]]:
        """Every step decoded from the true x_t, all steps as one batch: predictions [B*T, 3, H, W]."""
        top, head = self.num_modules, self.stack[self.num_modules - 1].latent
        priors, states, state = [], [], None
        for t in range(frames.shape[1] - 1):
            prior, state = head.prior_step(hs[-1][:, t], actions[:, t], state)
            if t >= context - 1:
                priors.append(prior)
                states.append(state[0] if state is not None else None)
        state = (torch.stack(states, 1).flatten(0, 1),) if head.uses_state else None
        latent = head.projection_input(z.flatten(0, 1), state)
        skips = [h[:, context - 1 : -1].flatten(0, 1) for h in hs]
        inputs = frames[:, context - 1 : -1].flatten(0, 1)
        step_actions = actions[:, context - 1 :].flatten(0, 1)
        return self.decode(skips, latent, top, inputs, step_actions, options), priors

    def _rollout_steps(
        self,
        frames: torch.Tensor,
        hs: list[torch.Tensor],
        actions: torch.Tensor,
        z: torch.Tensor,
        context: int,
        options: StepOptions,
    ) -> tuple[torch.Tensor, list[Gaussian]]:
        """Each step after the first decoded from the previous prediction, re-encoded (gradients flow
        through the whole rollout): predictions [B*T, 3, H, W]."""
        top, head = self.num_modules, self.stack[self.num_modules - 1].latent
        state = None
        for t in range(context - 1):
            _, state = head.prior_step(hs[-1][:, t], actions[:, t], state)
        frame, skips = frames[:, context - 1], [h[:, context - 1] for h in hs]
        predictions, priors = [], []
        for i, t in enumerate(range(context - 1, frames.shape[1] - 1)):
            if i > 0:
                skips = self.encode(frame, top, options=options)
            prior, state = head.prior_step(skips[-1], actions[:, t], state)
            latent = head.projection_input(z[:, i], state)
            frame = self.decode(skips, latent, top, frame, actions[:, t], options)
            predictions.append(frame)
            priors.append(prior)
        return torch.stack(predictions, 1).flatten(0, 1), priors

    # -- prediction (metrics and planning) ----------------------------------------------------------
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
        """context [B, C, 3, H, W] in [0, 1], actions [B, T, A] raw -> samples [B, S, T, 3, H, W].

        Autoregressive in pixel space: each predicted frame is re-encoded as the next input. The prior's
        state is warmed up over the context with `context_actions` [B, C-1, A] (zeros: the robot held still).
        """
        batch, num_context = context.shape[:2]
        steps = actions.shape[1] if actions is not None else horizon
        if steps is None:
            raise ValueError("an action-free predict needs `horizon`")
        top = self.num_modules
        head = self.stack[top - 1].latent
        repeat = lambda x: x.repeat_interleave(num_samples, dim=0)  # noqa: E731
        frames = repeat(context.float())
        all_actions = repeat(
            torch.cat(
                [self.actions(context_actions, batch, num_context - 1), self.actions(actions, batch, steps)],
                1,
            )
        )

        state = None
        for t in range(num_context - 1):
            h_top = self.encode(frames[:, t], top)[-1]
            _, state = head.prior_step(h_top, all_actions[:, t], state)
        frame = frames[:, -1]
        outputs = []
        for t in range(steps):
            hs = self.encode(frame, top)
            prior, state = head.prior_step(hs[-1], all_actions[:, num_context - 1 + t], state)
            action = all_actions[:, num_context - 1 + t]
            frame = self.decode(hs, head.projection_input(prior.sample(generator), state), top, frame, action)
            outputs.append(frame)
        return torch.stack(outputs, 1).unflatten(0, (batch, num_samples))
