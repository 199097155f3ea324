"""The distribution planners sample actions from: the training data's, with a binary gripper.

Appendix B.2 samples the translation and a binary open/close gripper. We draw each translation axis from
a Gaussian with the training data's mean and standard deviation (the statistics every model keeps for
its action normalisation), clipped to the environment's bounds, and the gripper from a two-point
distribution whose two values and probability are those that reproduce the data's mean and std.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ghvae.errors import GhvaeError
from ghvae.video_model import VideoModel


@dataclass(frozen=True)
class ActionDistribution:
    """Per-dimension Gaussian (clipped to [low, high]); `gripper` (an index) is two-point instead."""

    mean: np.ndarray
    std: np.ndarray
    low: np.ndarray
    high: np.ndarray
    gripper: int | None = None
    gripper_values: tuple[float, float] = (-1.0, 1.0)  # (open, closed)
    gripper_p: float = 0.5  # probability of gripper_values[1]
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def sample(
        self,
        rng: np.random.Generator,
        shape: tuple[int, ...],
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
        gripper_p: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """Actions [*shape, A] as float32; mean/std/gripper_p override the defaults (CEM's refits)."""
        mean = self.mean if mean is None else mean
        std = self.std if std is None else std
        actions = rng.normal(size=(*shape, self.dim)) * std + mean
        actions = np.clip(actions, self.low, self.high)
        if self.gripper is not None:
            p = self.gripper_p if gripper_p is None else gripper_p
            closed = rng.random(shape) < p
            actions[..., self.gripper] = np.where(closed, self.gripper_values[1], self.gripper_values[0])
        return actions.astype(np.float32)

    def hold(self, length: int, last: np.ndarray | None = None) -> np.ndarray:
        """[length, A] float32 of zero actions (for delta control: stay where you are). The gripper repeats
        the `last` executed action's command, so holding does not also open or close the fingers; before
        any action it takes its more frequent value in the data."""
        actions = np.clip(np.zeros((length, self.dim)), self.low, self.high)
        if self.gripper is not None:
            frequent = self.gripper_values[int(self.gripper_p >= 0.5)]
            actions[:, self.gripper] = frequent if last is None else float(np.asarray(last)[self.gripper])
        return actions.astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "gripper": self.gripper,
            "gripper_values": list(self.gripper_values),
            "gripper_p": self.gripper_p,
            "source": self.source,
        }


def binary_from_moments(mean: float, std: float, high: float) -> tuple[tuple[float, float], float]:
    """Two values (a, high) and P(high) of a two-point variable with this mean and std.

    With d = high - a and q = P(a): mean = high - q d and std^2 = d^2 q (1 - q), so
    d = std^2 / (high - mean) + (high - mean). Recovers {-1, 1} and {0, 1} grippers alike.
    """
    gap = high - mean
    if std < 1e-6 or gap < 1e-6:  # a constant gripper
        return (mean, mean), 1.0
    d = std**2 / gap + gap
    return (high - d, high), float(np.clip(1.0 - gap / d, 0.0, 1.0))


def gripper_index(action_names: list[str] | None, dim: int) -> int | None:
    """The gripper dimension: the action named 'gripper', else the 4th of a 4-D [dx, dy, dz, g] action."""
    names = [n.lower() for n in (action_names or [])]
    if "gripper" in names:
        return names.index("gripper")
    return 3 if dim == 4 else None


def distribution_from_stats(
    mean: list[float] | np.ndarray,
    std: list[float] | np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    *,
    action_names: list[str] | None = None,
    source: str = "",
) -> ActionDistribution:
    mean, std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if not (mean.shape == std.shape == low.shape == high.shape):
        raise GhvaeError(
            f"action statistics of width {mean.shape[0]} for an environment with {low.shape[0]}-D actions: "
            "the model was trained on another action space"
        )
    g = gripper_index(action_names, mean.shape[0])
    values, p = (-1.0, 1.0), 0.5
    if g is not None:
        values, p = binary_from_moments(float(mean[g]), float(std[g]), float(high[g]))
    return ActionDistribution(mean, std, low, high, g, values, p, source)


def uniform_distribution(
    low: np.ndarray, high: np.ndarray, *, action_names: list[str] | None = None
) -> ActionDistribution:
    """What a uniform random-interaction policy gives: mean at the centre, std (high-low)/sqrt(12)."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    dist = distribution_from_stats(
        (low + high) / 2, (high - low) / np.sqrt(12.0), low, high, action_names=action_names, source="uniform"
    )
    if dist.gripper is None:
        return dist
    g = dist.gripper
    return ActionDistribution(
        dist.mean, dist.std, low, high, g, (float(low[g]), float(high[g])), 0.5, "uniform"
    )


def distribution_from_model(model: VideoModel, env: Any) -> ActionDistribution:
    """The model's own training-data statistics (its ActionNormalization buffers), the env's bounds."""
    norm = model.actions
    return distribution_from_stats(
        norm.mean.detach().cpu().numpy(),
        norm.std.detach().cpu().numpy(),
        env.action_low,
        env.action_high,
        action_names=getattr(env, "action_names", None),
        source="model",
    )
