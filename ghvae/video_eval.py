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
  against the simulator's render of them (`counterfactual_psnr`, beside copy's).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ghvae import metrics
from ghvae.errors import GhvaeError
from ghvae.progress import StepProgress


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
        from ghvae.data.lerobot_io import read_column
        from ghvae.envs import make_env

        kwargs = dict(meta.get("env_kwargs") or {})
        env = make_env(meta["env"], **kwargs)
        return cls(env, read_column(layout, meta["physics_key"]), tuple(dataset.size)), ""

    def render(self, frame_index: int, actions: np.ndarray) -> torch.Tensor:
        """Frames [T, 3, H, W] in [0, 1] after each of `actions` [T, A], from the state at `frame_index`."""
        from ghvae.data.frames import prepare_frame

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

    def score_window(self, samples: torch.Tensor, truth: torch.Tensor, last_context: torch.Tensor) -> None:
        copied = last_context.expand_as(truth)[None]
        for name in ("psnr", "ssim"):
            getattr(self, name).add(*best_of(samples, truth, name))
            getattr(self, f"copy_last_{name}").add(*best_of(copied, truth, name))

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
        )
        for name, values in pairs:
            mean, stderr = metrics.mean_and_stderr(values) if values else (None, None)
            out[name], out[f"{name}_stderr"] = mean, stderr
        return out


# -- the evaluation ---------------------------------------------------------------------------------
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
    resolution = int(model.config.resolution)
    lpips_status, fvd_status = metrics.lpips_status(), metrics.fvd_status()
    lpips_metric = metrics.LPIPSMetric() if lpips and lpips_status.available else None
    fvd_metric = metrics.FVDMetric() if fvd and fvd_status.available and len(indices) >= 2 else None
    replayer, replay_message = (
        Replayer.open(dataset) if simulator else (None, "simulator truth not asked for")
    )
    others = [indices[other_window(p, len(indices))] for p in range(len(indices))]

    scores = VideoScores()
    real_clips, fake_clips, grid_items = [], [], []
    started = time.time()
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
            truth = batch["frames"][:, context:]
            for b in range(truth.shape[0]):
                scores.score_window(predicted[b], truth[b], batch["frames"][b, context - 1])
                scores.sensitivity.append(float((predicted[b] - counterfactual[b]).abs().mean()))
                if replayer is not None:
                    first = int(batch["frame_index"][b, context - 1])
                    own = replayer.render(first, batch["actions"][b, context - 1 :].numpy())
                    other = replayer.render(first, other_actions[b, context - 1 :].numpy())
                    scores.sensitivity_truth.append(float((own - other).abs().mean()))
                    scores.counterfactual_psnr.append(best_of(counterfactual[b], other, "psnr")[0])
                    copied = batch["frames"][b, context - 1].expand_as(other)[None]
                    scores.counterfactual_copy_psnr.append(best_of(copied, other, "psnr")[0])
                if lpips_metric is not None:
                    s, t = predicted[b].shape[:2]
                    d = lpips_metric(predicted[b].flatten(0, 1), truth[b].repeat(s, 1, 1, 1)).view(s, t)
                    scores.lpips.append(metrics.best_of_samples(d.numpy(), higher_is_better=False)[0])
                if fvd_metric is not None:
                    real_clips.append(batch["frames"][b])
                    fake_clips.append(torch.cat([batch["frames"][b, :context], predicted[b, 0]]))
                if len(grid_items) < grid_windows:
                    grid_items.append((truth[b], predicted[b]))
            bar.update(min(start + batch_size, len(indices)))
    finally:
        bar.close()
        if replayer is not None:
            replayer.close()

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
        result["fvd"] = fvd_metric(torch.stack(real_clips), torch.stack(fake_clips))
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


# -- pictures ---------------------------------------------------------------------------------------
def _stacked_grid(items: list[tuple[torch.Tensor, torch.Tensor]]) -> np.ndarray:
    from ghvae.visualize import prediction_grid

    grids = [prediction_grid(truth, samples) for truth, samples in items]
    width = max(g.shape[1] for g in grids)
    padded = [np.pad(g, ((0, 8), (0, width - g.shape[1]), (0, 0)), constant_values=255) for g in grids]
    return np.concatenate(padded)[:-8]


def write_grid(path: Path, items: list[tuple[torch.Tensor, torch.Tensor]]) -> Path:
    """PNG: per window, a row of ground truth then a row per sample; columns are time steps."""
    from ghvae.visualize import write_png

    write_png(path, _stacked_grid(items))
    return path


def write_gif(path: Path, items: list[tuple[torch.Tensor, torch.Tensor]], fps: float = 4.0) -> Path:
    """GIF: per window a row [truth | sample 1 | ... ], one GIF frame per predicted step."""
    import cv2
    import imageio.v3 as iio

    from ghvae.fileio import atomic_write
    from ghvae.visualize import to_uint8_image

    steps = min(truth.shape[0] for truth, _ in items)
    frames = []
    for t in range(steps):
        rows = []
        for truth, samples in items:
            tiles = [to_uint8_image(truth[t])] + [to_uint8_image(s[t]) for s in samples]
            rows.append(
                np.concatenate([np.pad(x, ((1, 1), (1, 1), (0, 0)), constant_values=255) for x in tiles], 1)
            )
        width = max(r.shape[1] for r in rows)
        image = np.concatenate(
            [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
        )
        frames.append(cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST))

    def write(tmp: Path) -> None:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)

    atomic_write(path, write)
    return path
