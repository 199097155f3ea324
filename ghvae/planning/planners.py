"""Planners over a batched rollout function: random shooting (appendix B.2) and CEM, one interface.

A planner gets `rollout(actions [N, T, A]) -> frames [N, T, 3, H, W]` (float in [0, 1]) and a goal image
[3, H, W]; it calls `rollout` once per sampling round with every candidate at once (one `predict` call),
scores each predicted frame by its L1 distance to the goal, and returns the prefix to execute.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ghvae.errors import GhvaeError, check_known_fields
from ghvae.planning.actions import ActionDistribution

Rollout = Callable[[np.ndarray], torch.Tensor]
PLANNERS = ("shooting", "cem")


@dataclass(frozen=True)
class PlannerConfig:
    """Planner parameters; defaults are the paper's (140 sequences of T = 10) plus CEM's own."""

    kind: str = "shooting"  # "shooting" (appendix B.2) or "cem"
    samples: int = 140  # action sequences per sampling round
    horizon: int = 10  # T
    iterations: int = 3  # CEM rounds per re-plan (shooting: 1)
    elites: int = 14  # CEM: sequences the distribution is refitted to
    min_std: float = 0.05  # CEM: floor of the refitted std, as a fraction of the action range
    momentum: float = 0.1  # CEM: weight of the previous mean/std in each refit
    # Not in the paper: make one of the sequences "hold still" (zero actions), so that once no sampled
    # sequence is predicted to beat staying put, the planner stays instead of disturbing the scene.
    hold: bool = False
    # Not in the paper: the shortest prefix a re-plan may execute (1: the paper's argmin over every
    # length T'). A model whose later frames blur scores its first frame best and re-plans after almost
    # every action; a floor of a few actions divides the re-plans (docs/evaluation.md).
    min_prefix: int = 1

    def validate(self) -> PlannerConfig:
        if self.kind not in PLANNERS:
            raise GhvaeError(f"planner must be one of {PLANNERS}, got {self.kind!r}")
        for name in ("samples", "horizon", "iterations", "elites", "min_prefix"):
            if getattr(self, name) < 1:
                raise GhvaeError(f"planner.{name} must be at least 1, got {getattr(self, name)}")
        if self.kind == "cem" and self.elites > self.samples:
            raise GhvaeError(f"planner.elites ({self.elites}) cannot exceed planner.samples ({self.samples})")
        if not 0.0 <= self.momentum < 1.0:
            raise GhvaeError(f"planner.momentum must lie in [0, 1), got {self.momentum}")
        return self

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlannerConfig:
        check_known_fields(cls, data, "planner config")
        return cls(**data).validate()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class ActionPlan:
    """The chosen prefix (b*, T*): actions [T*, A], the whole predicted rollout of b* [T, 3, H, W]."""

    actions: np.ndarray
    predicted: torch.Tensor | None
    cost: float
    rollout_calls: int
    best_index: int = 0  # b*
    best_length: int = 0  # T*


def l1_cost(frames: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """frames [N, T, 3, H, W], goal [3, H, W] -> [N, T] mean absolute pixel difference."""
    if frames.shape[-3:] != goal.shape:
        raise GhvaeError(
            f"predicted frames {list(frames.shape[-3:])} and goal image {list(goal.shape)} differ in size: "
            "resize the goal to the model's resolution"
        )
    return (frames.float() - goal.float()).abs().mean(dim=(-3, -2, -1))


def _executable(costs: torch.Tensor, min_prefix: int) -> tuple[torch.Tensor, int]:
    """The costs of the prefixes a re-plan may execute (lengths >= min_prefix; the whole horizon when it
    is shorter) and the number of lengths left out before them."""
    skipped = min(min_prefix, costs.shape[1]) - 1
    return costs[:, skipped:], skipped


def _best_prefix(allowed: torch.Tensor, skipped: int) -> tuple[int, int, float]:
    """(b*, T*) = argmin over sequences b and the executable lengths T' of cost[b, T'-1]; T* from 1."""
    b, t = divmod(int(torch.argmin(allowed).item()), allowed.shape[1])
    return b, skipped + t + 1, float(allowed[b, t])


def _horizon(config: PlannerConfig, max_length: int | None) -> int:
    """T, or fewer when fewer steps remain in the trial (a prefix past the end could not be executed)."""
    return config.horizon if max_length is None else max(1, min(config.horizon, int(max_length)))


def _with_hold(
    actions: np.ndarray, config: PlannerConfig, distribution: ActionDistribution, last: np.ndarray | None
) -> np.ndarray:
    """The sampled sequences, the last one replaced by holding still when `config.hold`."""
    if config.hold:
        actions[-1] = distribution.hold(actions.shape[1], last)
    return actions


class CEM:
    """Cross-entropy method: refit a per-step Gaussian (and gripper probability) to the elites, repeat.

    A sequence's score is its best prefix cost (the same cost as shooting), and the plan is the best
    (b*, T*) seen over all rounds, so CEM with one round is random shooting.
    """

    def __init__(self, config: PlannerConfig, distribution: ActionDistribution) -> None:
        self.config, self.distribution = config.validate(), distribution

    def rounds(self) -> int:
        return self.config.iterations

    def plan(
        self,
        rollout: Rollout,
        goal: torch.Tensor,
        rng: np.random.Generator,
        max_length: int | None = None,
        last: np.ndarray | None = None,
    ) -> ActionPlan:
        """One re-plan: `rounds()` sampling rounds of one `rollout` call each; `last` is the action
        executed last (what holding still keeps the gripper at)."""
        c, d = self.config, self.distribution
        horizon, rounds = _horizon(c, max_length), self.rounds()
        mean = np.broadcast_to(d.mean, (horizon, d.dim)).copy()
        std = np.broadcast_to(d.std, (horizon, d.dim)).copy()
        p = np.full(horizon, d.gripper_p)
        floor = c.min_std * (d.high - d.low)
        best: ActionPlan | None = None
        for round_ in range(rounds):
            actions = d.sample(rng, (c.samples, horizon), mean=mean, std=std, gripper_p=p)
            actions = _with_hold(actions, c, d, last)
            frames = rollout(actions)
            allowed, skipped = _executable(l1_cost(frames, goal), c.min_prefix)
            b, t, cost = _best_prefix(allowed, skipped)
            if best is None or cost < best.cost:
                best = ActionPlan(actions[b, :t].copy(), frames[b].detach().cpu(), cost, 0, b, t)
            if round_ == rounds - 1:
                break
            order = torch.argsort(allowed.min(dim=1).values).numpy()
            elites = actions[order[: c.elites]].astype(np.float64)
            mean = c.momentum * mean + (1 - c.momentum) * elites.mean(0)
            std = np.maximum(c.momentum * std + (1 - c.momentum) * elites.std(0), floor)
            if d.gripper is not None:
                closed = elites[..., d.gripper] == d.gripper_values[1]
                p = c.momentum * p + (1 - c.momentum) * closed.mean(0)
        assert best is not None
        best.rollout_calls = rounds
        return best


class RandomShooting(CEM):
    """Appendix B.2: sample N sequences from the action distribution, predict them in one call, execute
    the best (b*, T*) prefix. One round of CEM, nothing refitted."""

    def rounds(self) -> int:
        return 1


def make_planner(config: PlannerConfig, distribution: ActionDistribution) -> CEM:
    config.validate()
    return RandomShooting(config, distribution) if config.kind == "shooting" else CEM(config, distribution)
