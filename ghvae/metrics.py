"""Video-prediction metrics: PSNR and SSIM (scikit-image's definition, in torch), LPIPS and FVD when their weights are local.

Nothing here downloads. LPIPS goes through the `lpips` package, whose AlexNet backbone torchvision loads
from its hub cache; FVD uses the TorchScript I3D that the common PyTorch FVD implementations load
(`i3d_torchscript.pt`, from StyleGAN-V / fvd-comparison). Each is used only when the weights are already on
disk: `lpips_status()` / `fvd_status()` then say so, otherwise they give a message that says what file
to put where. Frames are float in [0, 1], laid out [..., 3, H, W] as `predict` returns them.
Beside them, the standard errors the evaluations report (of a mean, of a success rate).
"""

from __future__ import annotations

import importlib.util
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ghvae.errors import GhvaeError

MOVING_THRESHOLD = 4 / 255  # a pixel moves when a channel changes by more than this (stored video: <= 1/255)
PSNR_CAP_DB = 40.0  # per-frame PSNR cap: an RMS error of 2.55/255; a model reaches it on a near-exact frame
I3D_FILE = "i3d_torchscript.pt"
I3D_ENV = "GHVAE_I3D_TORCHSCRIPT"  # an explicit path to the I3D TorchScript file


@dataclass(frozen=True)
class Availability:
    """Whether an optional metric can run here, and why not when it cannot."""

    available: bool
    message: str
    path: str | None = None


# -- PSNR and SSIM ------------------------------------------------------------------------------------
def _as_frames(frames: torch.Tensor | np.ndarray, ndim: int = 3) -> torch.Tensor:
    """Frames [..., 3, H, W] as float64 in [0, 1] on the CPU (scores are computed in double precision)."""
    tensor = (
        frames.detach().cpu() if isinstance(frames, torch.Tensor) else torch.from_numpy(np.asarray(frames))
    )
    if tensor.ndim != ndim or tensor.shape[-3] != 3:
        what = "a frame must be [3, H, W]" if ndim == 3 else f"frames must be [{ndim - 3} dims..., 3, H, W]"
        raise GhvaeError(f"{what}, got shape {list(tensor.shape)}")
    return tensor.to(torch.float64).clamp(0.0, 1.0)


def psnr(prediction: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray) -> float:
    """PSNR in dB of one frame [3, H, W] in [0, 1], capped at PSNR_CAP_DB.

    Without a cap a copied frame identical to its target (the arm held still) scores +inf, or whatever
    cap is chosen, while a model's float output never does: one such frame lifted copy-last-frame's mean
    by 0.75 dB at a 100 dB cap. 40 dB is a level a model's near-exact frame also reaches.
    """
    mse = float((_as_frames(prediction) - _as_frames(target)).square().mean())
    return PSNR_CAP_DB if mse <= 10 ** (-PSNR_CAP_DB / 10) else float(-10 * np.log10(mse))


def _ssim_window(height: int, width: int) -> int:
    """scikit-image's window: 7x7, or the largest odd size a smaller frame allows."""
    return min(7, *[s if s % 2 else s - 1 for s in (height, width)])


def structural_similarity_maps(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM [N, H', W'] of frames [N, C, H, W] in [0, 1], channels averaged: scikit-image's
    SSIM (a uniform 7x7 window, sample covariances, data range 1), at the pixels whose window lies inside
    the frame, the ones scikit-image averages. Differentiable, so the training loss can use the very
    score the evaluation reports; computed in the inputs' dtype (float32 at least)."""
    dtype = torch.promote_types(prediction.dtype, torch.float32)
    x, y = prediction.to(dtype), target.to(dtype)
    win = _ssim_window(*x.shape[-2:])
    pool = lambda v: torch.nn.functional.avg_pool2d(v, win, stride=1)  # noqa: E731  windows inside only
    unbiased = win * win / (win * win - 1)
    mx, my = pool(x), pool(y)
    vx, vy = (pool(x * x) - mx * mx) * unbiased, (pool(y * y) - my * my) * unbiased
    vxy = (pool(x * y) - mx * my) * unbiased
    c1, c2 = 0.01**2, 0.03**2
    ssim = ((2 * mx * my + c1) * (2 * vxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return ssim.mean(1)


def ssim_map(prediction: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray) -> np.ndarray:
    """Per-pixel SSIM [H', W'] of one frame [3, H, W]: its mean is `ssim`, so the means of its parts (the
    pixels that move and the others) add up to it."""
    return structural_similarity_maps(_as_frames(prediction)[None], _as_frames(target)[None])[0].numpy()


def ssim(prediction: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray) -> float:
    """SSIM of one frame [3, H, W] in [0, 1] (scikit-image's definition, 7x7 window, channels averaged)."""
    return float(ssim_map(prediction, target).mean())


def moving_pixels(
    truth: torch.Tensor, reference: torch.Tensor, threshold: float = MOVING_THRESHOLD
) -> np.ndarray:
    """The pixels whose SSIM window sees motion: [T, H', W'] bool, cropped as `ssim_map` is.

    A pixel changes when a channel of the true frame [T, 3, H, W] differs from `reference` [3, H, W]
    (the last context frame) by more than `threshold`; every pixel within SSIM's window of one counts as
    moving, so the others are the pixels whose SSIM a copied frame cannot lose.
    """
    changed = (truth - reference).abs().amax(dim=1, keepdim=True) > threshold
    win = _ssim_window(*changed.shape[-2:])
    pad = (win - 1) // 2
    seen = torch.nn.functional.max_pool2d(changed.float(), win, stride=1, padding=pad)[:, 0] > 0
    return seen[:, pad : seen.shape[1] - pad, pad : seen.shape[2] - pad].numpy()


def region_means(maps: np.ndarray, moving: np.ndarray) -> tuple[float | None, float | None]:
    """Mean of SSIM maps [T, H', W'] over the `moving` pixels and over the others, pooled over the
    horizon; None for a region without pixels."""
    return tuple(float(maps[mask].mean()) if mask.any() else None for mask in (moving, ~moving))


def _check_aligned(samples: torch.Tensor, truth: torch.Tensor) -> None:
    if samples.shape[1:] != truth.shape:
        raise GhvaeError(
            f"samples {list(samples.shape)} and ground truth {list(truth.shape)} do not line up: expected "
            "samples [S, T, 3, H, W] against truth [T, 3, H, W]"
        )


def frame_scores(samples: torch.Tensor, truth: torch.Tensor, metric: str = "psnr") -> np.ndarray:
    """samples [S, T, 3, H, W], truth [T, 3, H, W] -> [S, T] per-frame scores."""
    fn = {"psnr": psnr, "ssim": ssim}.get(metric)
    if fn is None:
        raise GhvaeError(f"unknown frame metric {metric!r}; choose psnr or ssim")
    _check_aligned(samples, truth)
    return np.array(
        [[fn(samples[s, t], truth[t]) for t in range(truth.shape[0])] for s in range(samples.shape[0])]
    )


def ssim_maps(samples: torch.Tensor, truth: torch.Tensor) -> np.ndarray:
    """samples [S, T, 3, H, W], truth [T, 3, H, W] -> SSIM maps [S, T, H', W'], whose means are `ssim`."""
    _check_aligned(samples, truth)
    samples, truth = _as_frames(samples, 5), _as_frames(truth, 4)
    maps = structural_similarity_maps(samples.flatten(0, 1), truth.repeat(samples.shape[0], 1, 1, 1))
    return maps.unflatten(0, samples.shape[:2]).numpy()


def best_sample(scores: np.ndarray, higher_is_better: bool = True) -> int:
    """SVG-style best of N: the index of the sample [S, T] with the best mean over time."""
    means = scores.mean(axis=1)
    return int(np.argmax(means) if higher_is_better else np.argmin(means))


def best_of_samples(scores: np.ndarray, higher_is_better: bool = True) -> tuple[float, np.ndarray]:
    """The best sample's (mean over time, per-frame row) of scores [S, T]."""
    best = best_sample(scores, higher_is_better)
    return float(scores[best].mean()), scores[best]


def mean_and_stderr(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (sample std / sqrt(n)); stderr is 0 for a single value."""
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0:
        return float("nan"), float("nan")
    if array.size == 1:
        return float(array[0]), 0.0
    return float(array.mean()), float(array.std(ddof=1) / math.sqrt(array.size))


def stderr_of_rate(successes: int, n: int) -> float:
    """Binomial standard error sqrt(p (1 - p) / n)."""
    if n == 0:
        return float("nan")
    p = successes / n
    return math.sqrt(p * (1 - p) / n)


# -- LPIPS --------------------------------------------------------------------------------------------
def _hub_checkpoint(filename: str) -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints" / filename


def lpips_status(net: str = "alex") -> Availability:
    """LPIPS runs only when the `lpips` package is installed and its backbone weights are cached locally."""
    if importlib.util.find_spec("lpips") is None:
        return Availability(
            False,
            "LPIPS skipped: the `lpips` package is not installed (add it to the environment: uv add lpips)",
        )
    if net != "alex":
        raise GhvaeError(f"LPIPS net {net!r} is not supported here; use 'alex' (the LPIPS default)")
    from torchvision.models import AlexNet_Weights

    file = _hub_checkpoint(Path(AlexNet_Weights.IMAGENET1K_V1.url).name)
    if not file.is_file():
        return Availability(
            False,
            f"LPIPS skipped: torchvision's AlexNet weights are not in the local hub cache ({file}); "
            "copy alexnet-owt-7be5be79.pth there (nothing is downloaded)",
        )
    return Availability(True, f"LPIPS (alex) with {file}", str(file))


class LPIPSMetric:
    """LPIPS distance between frames in [0, 1] (lower is better); build only after `lpips_status()` is ok."""

    def __init__(self, net: str = "alex") -> None:
        status = lpips_status(net)
        if not status.available:
            raise GhvaeError(status.message)
        import lpips

        # The backbone file is in the hub cache, so torchvision reads it instead of downloading.
        self.model = lpips.LPIPS(net=net, verbose=False).eval()

    @torch.no_grad()
    def __call__(self, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """[N, 3, H, W] x [N, 3, H, W] in [0, 1] -> [N] distances."""
        return self.model(prediction.float() * 2 - 1, target.float() * 2 - 1).flatten()


# -- FVD ----------------------------------------------------------------------------------------------
def fvd_status() -> Availability:
    """FVD runs only when the I3D TorchScript file is on disk: $GHVAE_I3D_TORCHSCRIPT or the hub cache."""
    explicit = os.environ.get(I3D_ENV)
    candidates = [Path(explicit)] if explicit else [_hub_checkpoint(I3D_FILE)]
    for file in candidates:
        if file.is_file():
            return Availability(True, f"FVD with the I3D TorchScript at {file}", str(file))
    where = candidates[0]
    return Availability(
        False,
        f"FVD skipped: the I3D TorchScript ({I3D_FILE}) is not at {where}; put it there or set {I3D_ENV} "
        "to its path (nothing is downloaded)",
    )


def frechet_distance(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray) -> float:
    """Fréchet distance between two Gaussians: |mu1 - mu2|^2 + Tr(S1 + S2 - 2 (S1 S2)^(1/2))."""
    from scipy import linalg

    diff = mu1 - mu2
    covmean = linalg.sqrtm(sigma1 @ sigma2)
    if not np.isfinite(covmean).all():  # near-singular product: regularise as in the FID reference code
        offset = np.eye(sigma1.shape[0]) * 1e-6
        covmean = linalg.sqrtm((sigma1 + offset) @ (sigma2 + offset))
    covmean = np.real(covmean)
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * np.trace(covmean))


def gaussian_stats(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    features = np.asarray(features, dtype=np.float64)
    return features.mean(axis=0), np.cov(features, rowvar=False)


class FVDMetric:
    """FVD between two sets of videos [N, T, 3, H, W] in [0, 1] (lower is better).

    The I3D TorchScript is called as the reference PyTorch FVD code calls it: videos [N, 3, T, H, W] in
    [-1, 1], `resize=True` (to 224x224 inside), `return_features=True` (the 400-d logits layer inputs).
    """

    def __init__(self, path: str | None = None, batch_size: int = 8) -> None:
        status = fvd_status() if path is None else Availability(Path(path).is_file(), f"I3D at {path}", path)
        if not status.available:
            raise GhvaeError(status.message if path is None else f"FVD: no I3D TorchScript at {path}")
        self.detector = torch.jit.load(status.path, map_location="cpu").eval()
        self.batch_size = batch_size

    @torch.no_grad()
    def features(self, videos: torch.Tensor) -> np.ndarray:
        out = []
        for start in range(0, videos.shape[0], self.batch_size):
            chunk = videos[start : start + self.batch_size].float().permute(0, 2, 1, 3, 4) * 2 - 1
            out.append(self.detector(chunk, rescale=False, resize=True, return_features=True).cpu().numpy())
        return np.concatenate(out)

    def __call__(self, real: torch.Tensor, fake: torch.Tensor) -> float:
        if real.shape[0] < 2 or fake.shape[0] < 2:
            raise GhvaeError("FVD needs at least 2 videos on each side (it fits a Gaussian to each set)")
        return frechet_distance(*gaussian_stats(self.features(real)), *gaussian_stats(self.features(fake)))
