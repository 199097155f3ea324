"""What plans: a video-prediction checkpoint, the simulator oracle, or random actions, behind one call.

Each is a controller: `act(history, goal, rng) -> ActionPlan`. The checkpoint and the oracle are predictors
driven by the same planner (only their `rollout` differs); random actions skip prediction altogether
and play a fresh sampled sequence of the planner's horizon, as the floor of the benchmark.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np
import torch

from ghvae.errors import GhvaeError
from ghvae.planning.actions import ActionDistribution
from ghvae.planning.planners import ActionPlan, PlannerConfig, make_planner
from ghvae.video_model import VideoModel


@dataclass
class History:
    """What the robot has seen and done in this trial: frames [3, H, W] float in [0, 1], raw actions."""

    frames: list[torch.Tensor] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)  # actions[i] moved frames[i] to frames[i+1]
    physics_state: np.ndarray | None = None  # the simulator's state now (only the oracle reads it)

    def context(self, length: int, action_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The last `length` frames [C, 3, H, W] and the C-1 actions between them [C-1, A].

        Before the first frame the robot "held still": the first frame repeated, with zero actions.
        """
        missing = max(0, length - len(self.frames))
        frames = [self.frames[0]] * missing + self.frames[-length:]
        actions = [np.zeros(action_dim, np.float32)] * missing + [
            np.asarray(a, np.float32) for a in self.actions
        ]
        actions = actions[len(actions) - (length - 1) :] if length > 1 else []
        context_actions = (
            torch.from_numpy(np.stack(actions))
            if actions
            else torch.zeros(0, action_dim, dtype=torch.float32)
        )
        return torch.stack(frames), context_actions


def image_to_tensor(image: np.ndarray, resolution: int) -> torch.Tensor:
    """uint8 [H, W, 3] -> float [3, r, r] in [0, 1]; resized with INTER_AREA when the size differs."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise GhvaeError(f"an image must be [H, W, 3], got shape {list(image.shape)}")
    if image.shape[:2] != (resolution, resolution):
        image = cv2.resize(image, (resolution, resolution), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0


class Controller(Protocol):
    name: str
    resolution: int | None  # the image size it plans at (None: any)

    def act(
        self, history: History, goal: torch.Tensor, rng: np.random.Generator, max_length: int | None = None
    ) -> ActionPlan: ...

    def close(self) -> None: ...


class Predictor(Protocol):
    resolution: int

    def rollout(self, history: History, actions: np.ndarray, rng: np.random.Generator) -> torch.Tensor: ...


class CheckpointPredictor:
    """A model with the `predict` call (GHVAE at any K, the SVG' baseline): one call for all sequences.

    The N sequences share one context, repeated N times as the batch, with one sample each, so a
    re-plan is a single `predict(context [N, C, ...], actions [N, T, A], 1)`.
    """

    def __init__(self, model: VideoModel, context: int = 2) -> None:
        if context < 1:
            raise GhvaeError(f"the planning context must be at least 1 frame, got {context}")
        self.model, self.context = model, context
        self.resolution = int(model.config.resolution)
        self.action_dim = int(model.config.action_dim)

    def rollout(self, history: History, actions: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        n = actions.shape[0]
        frames, context_actions = history.context(self.context, self.action_dim)
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        out = self.model.predict(
            frames[None].expand(n, *frames.shape),
            torch.from_numpy(actions),
            1,
            context_actions=context_actions[None].expand(n, *context_actions.shape),
            generator=generator,
        )
        return out[:, 0]


class SimulatorOracle:
    """The true simulator as the "model": restore the current state, step each sequence, render each frame.

    The ceiling for this planner and cost. It owns a second environment so planning never disturbs the
    one being controlled.
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.resolution = int(env.height)

    def rollout(self, history: History, actions: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        del rng  # the simulator is deterministic
        if history.physics_state is None:
            raise GhvaeError("the oracle needs the current physics state in the history")
        env, state = self.env, history.physics_state
        n, steps = actions.shape[:2]
        out = np.empty((n, steps, env.height, env.width, 3), np.uint8)
        for b in range(n):
            env.set_physics_state(state)
            for t in range(steps):
                env.step(actions[b, t])
                out[b, t] = env.render_frame()
        return torch.from_numpy(out).permute(0, 1, 4, 2, 3).float().div_(255.0)

    def close(self) -> None:
        self.env.close()


class ForesightController:
    """Visual foresight: a predictor and a planner; `act` is one re-plan."""

    def __init__(
        self, name: str, predictor: Any, config: PlannerConfig, distribution: ActionDistribution
    ) -> None:
        self.name, self.predictor, self.config = name, predictor, config
        self.planner = make_planner(config, distribution)
        self.resolution: int | None = predictor.resolution
        self.distribution = distribution

    def act(
        self, history: History, goal: torch.Tensor, rng: np.random.Generator, max_length: int | None = None
    ) -> ActionPlan:
        rollout = lambda actions: self.predictor.rollout(history, actions, rng)  # noqa: E731
        last = history.actions[-1] if history.actions else None
        return self.planner.plan(rollout, goal, rng, max_length, last)

    def close(self) -> None:
        close = getattr(self.predictor, "close", None)
        if close is not None:
            close()


class RandomController:
    """Random actions: each "re-plan" plays a whole fresh sequence of `horizon` sampled actions."""

    def __init__(self, horizon: int, distribution: ActionDistribution, resolution: int | None = None) -> None:
        self.name, self.horizon, self.distribution = "random", horizon, distribution
        self.resolution = resolution

    def act(
        self, history: History, goal: torch.Tensor, rng: np.random.Generator, max_length: int | None = None
    ) -> ActionPlan:
        del history, goal
        steps = self.horizon if max_length is None else max(1, min(self.horizon, max_length))
        return ActionPlan(self.distribution.sample(rng, (steps,)), None, float("nan"), 0, 0, steps)

    def close(self) -> None:
        pass


def timed_act(
    controller: Any,
    history: History,
    goal: torch.Tensor,
    rng: np.random.Generator,
    max_length: int | None = None,
) -> tuple[ActionPlan, float]:
    start = time.perf_counter()
    plan = controller.act(history, goal, rng, max_length)
    return plan, time.perf_counter() - start
