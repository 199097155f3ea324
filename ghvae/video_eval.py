"""Video metrics over held-out windows, each beside its trivial baselines measured on the same windows.

For every window the model predicts the horizon from the context frames and the window's actions; its
best of N samples is scored frame by frame (PSNR, SSIM; LPIPS and FVD where their weights are local).
Beside it, on the same frames:

- **copy-last-frame**: the last context frame repeated over the horizon, the no-model baseline a video
  model must beat;
- **action sensitivity**: the mean absolute pixel difference between the model's rollout under the
  window's actions and under another window's actions, with the same sampling noise. A model that
  ignores its actions scores 0. Where the dataset records physics states of a known environment, the
  simulator replays both action sequences from the window's last context state, and the same difference
  between its two renders is the figure a model that follows its actions should match
  (`action_sensitivity_truth`); the model's rollout under the other actions is then also scored
  against the simulator's render of them (`counterfactual_psnr`, beside copy's);
- **SSIM split by motion**: over the pixels whose SSIM window sees the truth change after the context
  (the arm) and over the rest, where a copied frame is exact (`ssim_moving`, `ssim_static`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ghvae import metrics
from ghvae.data.frames import prepare_frame
from ghvae.data.lerobot_io import read_column
from ghvae.errors import GhvaeError
from ghvae.progress import StepProgress
from ghvae.visualize import write_gif, write_grid


def window_indices(length: int, count: int | None) -> list[int]:
    """`count` windows spread evenly over the split (all of them when count is None or larger)."""
    if length == 0:
        raise GhvaeError("the evaluation split has no windows: use a dataset with more (or longer) episodes")
    if count is None or count >= length:
        return list(range(length))
    return sorted({int(round(x)) for x in np.linspace(0, length - 1, count)})


def other_window(position: int, count: int) -> int:
    """Whose actions window `position` is also rolled out under: the one half the evaluated set away."""
    return (position + count // 2) % count


# -- the simulator's counterfactual -------------------------------------------------------------------
class Replayer:
    """Re-renders a window's future from its recorded physics state under any actions (our datasets)."""

    def __init__(self, env: Any, states: np.ndarray, size: tuple[int, int]) -> None:
        self.env, self.states, self.size = env, states, size

    @classmethod
    def open(cls, dataset: Any) -> tuple[Replayer | None, str]:
        """A replayer for `dataset`, or None and the reason there is none."""
        layout = getattr(dataset, "layout", None)
        meta = layout.ghvae_meta() if layout is not None else None
        if not meta or "env" not in meta or meta.get("physics_key") not in layout.features:
            return None, "no simulator truth: the dataset records no physics states of a known environment"
        if getattr(dataset, "stride", 1) != 1:
            return None, "no simulator truth: windows with a frame stride do not replay recorded actions"
        from ghvae.envs import make_env  # mujoco

        kwargs = dict(meta.get("env_kwargs") or {})
        env = make_env(meta["env"], **kwargs)
        return cls(env, read_column(layout, meta["physics_key"]), tuple(dataset.size)), ""

    def render(self, frame_index: int, actions: np.ndarray) -> torch.Tensor:
        """Frames [T, 3, H, W] in [0, 1] after each of `actions` [T, A], from the state at `frame_index`."""
        self.env.set_physics_state(np.asarray(self.states[frame_index], dtype=np.float64))
        frames = []
        for action in actions:
            self.env.step(action)
            frames.append(prepare_frame(self.env.render_frame(), self.size))
        return torch.from_numpy(np.stack(frames)).float() / 255.0

    def close(self) -> None:
        self.env.close()


# -- scores ------------------------------------------------------------------------------------------
@dataclass
class Scores:
    """Per-window results of one scored quantity: the window's mean and its per-step row."""

    means: list[float] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)

    def add(self, mean: float, row: np.ndarray) -> None:
        self.means.append(mean)
        self.rows.append(row)

    def summary(self, name: str) -> dict[str, Any]:
        mean, stderr = metrics.mean_and_stderr(self.means)
        return {name: mean, f"{name}_stderr": stderr, f"{name}_per_step": np.mean(self.rows, 0).tolist()}


def best_of(samples: torch.Tensor, truth: torch.Tensor, metric: str) -> tuple[float, np.ndarray]:
    """Best of N (SVG-style: the sample with the best mean over the horizon): samples [S, T, ...]."""
    return metrics.best_of_samples(metrics.frame_scores(samples, truth, metric))


@dataclass
class VideoScores:
    psnr: Scores = field(default_factory=Scores)
    ssim: Scores = field(default_factory=Scores)
    copy_last_psnr: Scores = field(default_factory=Scores)
    copy_last_ssim: Scores = field(default_factory=Scores)
    sensitivity: list[float] = field(default_factory=list)
    sensitivity_truth: list[float] = field(default_factory=list)
    counterfactual_psnr: list[float] = field(default_factory=list)
    counterfactual_copy_psnr: list[float] = field(default_factory=list)
    lpips: list[float] = field(default_factory=list)
    moving_share: list[float] = field(default_factory=list)
    ssim_moving: list[float] = field(default_factory=list)
    ssim_static: list[float] = field(default_factory=list)
    copy_last_ssim_moving: list[float] = field(default_factory=list)
    copy_last_ssim_static: list[float] = field(default_factory=list)

    def score_window(self, samples: torch.Tensor, truth: torch.Tensor, last_context: torch.Tensor) -> None:
        """Best of N PSNR and SSIM, the model's and copy's. SSIM also split into the pixels that see
        motion after the context (the arm, pushed objects) and the rest, for the sample whose
        whole-frame SSIM is best: whole-frame SSIM mixes how well a model draws the arm with how much
        of the static background, where copying is exact, it damages."""
        copied = last_context.expand_as(truth)[None]
        self.psnr.add(*best_of(samples, truth, "psnr"))
        self.copy_last_psnr.add(*best_of(copied, truth, "psnr"))
        moving = metrics.moving_pixels(truth, last_context)
        self.moving_share.append(float(moving.mean()))
        for prefix, frames in (("", samples), ("copy_last_", copied)):
            maps = metrics.ssim_maps(frames, truth)  # [S, T, H', W']
            scores = maps.mean(axis=(2, 3))
            best = metrics.best_sample(scores)
            getattr(self, f"{prefix}ssim").add(float(scores[best].mean()), scores[best])
            parts = metrics.region_means(maps[best], moving)
            for region, value in zip(("moving", "static"), parts, strict=True):
                if value is not None:
                    getattr(self, f"{prefix}ssim_{region}").append(value)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in ("psnr", "ssim", "copy_last_psnr", "copy_last_ssim"):
            out.update(getattr(self, name).summary(name))
        pairs = (
            ("action_sensitivity", self.sensitivity),
            ("action_sensitivity_truth", self.sensitivity_truth),
            ("counterfactual_psnr", self.counterfactual_psnr),
            ("counterfactual_copy_last_psnr", self.counterfactual_copy_psnr),
            ("lpips", self.lpips),
            ("moving_share", self.moving_share),
            ("ssim_moving", self.ssim_moving),
            ("ssim_static", self.ssim_static),
            ("copy_last_ssim_moving", self.copy_last_ssim_moving),
            ("copy_last_ssim_static", self.copy_last_ssim_static),
        )
        for name, values in pairs:
            mean, stderr = metrics.mean_and_stderr(values) if values else (None, None)
            out[name], out[f"{name}_stderr"] = mean, stderr
        return out


# -- the evaluation ---------------------------------------------------------------------------------
@dataclass
class _Extras:
    """The optional parts of an evaluation: LPIPS, FVD (its clips), the simulator, the windows to show."""

    lpips: metrics.LPIPSMetric | None
    fvd: metrics.FVDMetric | None
    replayer: Replayer | None
    grid_windows: int
    real_clips: list[torch.Tensor] = field(default_factory=list)
    fake_clips: list[torch.Tensor] = field(default_factory=list)
    grid_items: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)


def _batch(dataset: Any, indices: list[int], resolution: int, context: int) -> dict[str, torch.Tensor]:
    items = [dataset[i] for i in indices]
    frames = torch.stack([item["frames"] for item in items]).float() / 255.0
    if frames.shape[-1] != resolution or frames.shape[-2] != resolution:
        raise GhvaeError(
            f"dataset frames are {frames.shape[-2]}x{frames.shape[-1]} but the model predicts "
            f"{resolution}x{resolution}: open the dataset at resolution={resolution}"
        )
    if frames.shape[1] <= context:
        raise GhvaeError(
            f"windows of {frames.shape[1]} frames leave nothing to predict after {context} context frames"
        )
    return {
        "frames": frames,
        "actions": torch.stack([item["actions"] for item in items]).float(),
        "frame_index": torch.stack([item["frame_index"] for item in items]),
    }


def _rollout(
    model: torch.nn.Module,
    batch: dict[str, torch.Tensor],
    actions: torch.Tensor,
    context: int,
    samples: int,
    seed: int,
) -> torch.Tensor:
    """The model's samples [B, S, T, 3, H, W]; the same `seed` gives the same noise for any actions."""
    use_actions = int(getattr(model.config, "action_dim", 0)) > 0
    return model.predict(
        batch["frames"][:, :context],
        actions[:, context - 1 :] if use_actions else None,
        samples,
        horizon=batch["frames"].shape[1] - context,
        context_actions=batch["actions"][:, : context - 1] if use_actions else None,
        generator=torch.Generator().manual_seed(seed),
    )


def _score_window(
    scores: VideoScores,
    extras: _Extras,
    frames: torch.Tensor,
    predicted: torch.Tensor,
    counterfactual: torch.Tensor,
    own_actions: torch.Tensor,
    other_actions: torch.Tensor,
    first: int,
    context: int,
) -> None:
    """One window: frames [L, ...], the rollouts [S, T, ...] under its own and the other window's actions."""
    truth = frames[context:]
    scores.score_window(predicted, truth, frames[context - 1])
    scores.sensitivity.append(float((predicted - counterfactual).abs().mean()))
    if extras.replayer is not None:
        own = extras.replayer.render(first, own_actions[context - 1 :].numpy())
        other = extras.replayer.render(first, other_actions[context - 1 :].numpy())
        scores.sensitivity_truth.append(float((own - other).abs().mean()))
        scores.counterfactual_psnr.append(best_of(counterfactual, other, "psnr")[0])
        copied = frames[context - 1].expand_as(other)[None]
        scores.counterfactual_copy_psnr.append(best_of(copied, other, "psnr")[0])
    if extras.lpips is not None:
        s, t = predicted.shape[:2]
        d = extras.lpips(predicted.flatten(0, 1), truth.repeat(s, 1, 1, 1)).view(s, t)
        scores.lpips.append(metrics.best_of_samples(d.numpy(), higher_is_better=False)[0])
    if extras.fvd is not None:
        extras.real_clips.append(frames)
        extras.fake_clips.append(torch.cat([frames[:context], predicted[0]]))
    if len(extras.grid_items) < extras.grid_windows:
        extras.grid_items.append((truth, predicted))


def _score_windows(
    model: torch.nn.Module,
    dataset: Any,
    indices: list[int],
    scores: VideoScores,
    extras: _Extras,
    *,
    context: int,
    samples: int,
    batch_size: int,
    seed: int,
    progress: bool,
) -> None:
    """Roll out and score the windows `indices` in batches, each also under its other window's actions."""
    resolution = int(model.config.resolution)
    others = [indices[other_window(p, len(indices))] for p in range(len(indices))]
    bar = StepProgress(len(indices), description="video metrics", enabled=progress)
    try:
        for start in range(0, len(indices), batch_size):
            batch = _batch(dataset, indices[start : start + batch_size], resolution, context)
            other_actions = _batch(dataset, others[start : start + batch_size], resolution, context)[
                "actions"
            ]
            noise_seed = seed * 1_000_003 + start
            predicted = _rollout(model, batch, batch["actions"], context, samples, noise_seed)
            counterfactual = _rollout(model, batch, other_actions, context, samples, noise_seed)
            for b in range(predicted.shape[0]):
                first = int(batch["frame_index"][b, context - 1])
                _score_window(
                    scores,
                    extras,
                    batch["frames"][b],
                    predicted[b],
                    counterfactual[b],
                    batch["actions"][b],
                    other_actions[b],
                    first,
                    context,
                )
            bar.update(min(start + batch_size, len(indices)))
    finally:
        bar.close()


def evaluate_video(
    model: torch.nn.Module,
    dataset: Any,
    *,
    context: int,
    samples: int = 5,
    windows: int | None = 64,
    batch_size: int = 8,
    seed: int = 0,
    grid_path: Path | None = None,
    gif_path: Path | None = None,
    grid_windows: int = 4,
    lpips: bool = True,
    fvd: bool = True,
    simulator: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Best-of-N PSNR and SSIM over held-out windows beside copy-last-frame, and the action sensitivity.

    Means ± standard errors over windows; per-step means over windows. `simulator=False` skips the
    simulator's counterfactual even where the dataset allows it.
    """
    if samples < 1:
        raise GhvaeError(f"--samples must be at least 1, got {samples}")
    indices = window_indices(len(dataset), windows)
    lpips_status, fvd_status = metrics.lpips_status(), metrics.fvd_status()
    lpips_metric = metrics.LPIPSMetric() if lpips and lpips_status.available else None
    fvd_metric = metrics.FVDMetric() if fvd and fvd_status.available and len(indices) >= 2 else None
    replayer, replay_message = (
        Replayer.open(dataset) if simulator else (None, "simulator truth not asked for")
    )
    extras = _Extras(lpips_metric, fvd_metric, replayer, grid_windows)
    scores = VideoScores()
    started = time.time()
    try:
        _score_windows(
            model,
            dataset,
            indices,
            scores,
            extras,
            context=context,
            samples=samples,
            batch_size=batch_size,
            seed=seed,
            progress=progress,
        )
    finally:
        if replayer is not None:
            replayer.close()

    grid_items = extras.grid_items
    result: dict[str, Any] = {
        "windows": len(scores.psnr.means),
        "samples": samples,
        "context": context,
        "horizon": int(grid_items[0][0].shape[0]) if grid_items else 0,
        "psnr_cap_db": metrics.PSNR_CAP_DB,
        **scores.summary(),
        "fvd": None,
        "messages": [] if replayer is not None else [replay_message],
    }
    if lpips_metric is None:
        result["messages"].append(
            lpips_status.message if not lpips_status.available else "LPIPS not asked for"
        )
    if fvd_metric is not None:
        result["fvd"] = fvd_metric(torch.stack(extras.real_clips), torch.stack(extras.fake_clips))
    elif not fvd_status.available:
        result["messages"].append(fvd_status.message)
    elif fvd:
        result["messages"].append("FVD skipped: it needs at least 2 windows")
    if grid_items and grid_path is not None:
        result["grid"] = str(write_grid(Path(grid_path), grid_items))
    if grid_items and gif_path is not None:
        result["gif"] = str(write_gif(Path(gif_path), grid_items))
    result["seconds"] = time.time() - started
    return result
