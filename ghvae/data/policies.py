"""Scripted collection policies: biased random interaction ("explore") and planning goals ("goal").

Both are closed-loop over privileged simulator state (end-effector and object positions) and use only
their own generator, so an episode is a function of its seed. Translation commands are proportional:
the action that would reach the target in one step, clipped to [-1, 1] (`ee_step` metres per unit).

explore: the paper's self-supervised random interaction, biased towards contact, because uniform actions
in a bin rarely touch anything. Each episode draws one mode:
  - push (55%): hover behind a random object, descend, push it 5-15 cm in a random direction, then wander;
  - grasp (25%): descend on an object with the gripper open, close, lift, carry it a random offset, release;
  - random (20%): uniform random translations, a gripper that toggles now and then.
Scripted steps get Gaussian noise (sigma 0.25) and, with probability 0.1, a uniform random action; a
phase that has not reached its target after 6 steps (another object or a wall in the way) moves on.
Environments without a known workspace and step size (generic gymnasium ids) get the random mode only.

goal: one clean scripted push of one object by 8-15 cm, toward a target that stays inside the objects'
region, then a lift away so the final frame shows where the object ended: that frame is the goal image
of a planning task, the first frame's physics state its start.
"""

from __future__ import annotations

import numpy as np

from ghvae.envs.base import SimEnv
from ghvae.errors import GhvaeError

POLICIES = ("explore", "goal")
HOVER = 0.07  # metres above an object's centre when travelling
NOISE = 0.25
EPSILON = 0.1
PHASE_STEPS = 6


class _Scripted:
    """Shared machinery: P-control toward a target and phase bookkeeping."""

    def __init__(self, env: SimEnv, rng: np.random.Generator, steps: int) -> None:
        if env.ee_step is None or env.workspace is None or env.action_dim != 4:
            raise GhvaeError(
                f"{env.name} has no known end-effector workspace and step size (or its action is not "
                "[dx, dy, dz, gripper]); scripted goal episodes need them"
            )
        self.env, self.rng, self.steps = env, rng, steps
        self.low, self.high = (np.asarray(b, float) for b in env.workspace)
        self.phase = 0
        self._in_phase = 0

    def advance(self, done: bool) -> None:
        """Next phase when this one is done, or after PHASE_STEPS tries (another object in the way, a
        wall): a stalled script would otherwise waste the episode."""
        self._in_phase += 1
        if done or self._in_phase >= PHASE_STEPS:
            self.phase += 1
            self._in_phase = 0

    def ee(self) -> np.ndarray:
        return self.env.ee_state()[:3].astype(float)

    def toward(self, target: np.ndarray, tolerance: float = 0.012) -> tuple[np.ndarray, bool]:
        target = np.clip(target, self.low, self.high)
        delta = target - self.ee()
        return np.clip(delta / self.env.ee_step, -1.0, 1.0), bool(np.linalg.norm(delta) < tolerance)

    def objects(self) -> dict[str, np.ndarray]:
        return self.env.object_positions()


class ExplorePolicy(_Scripted):
    def __init__(self, env: SimEnv, rng: np.random.Generator, steps: int) -> None:
        self.random_only = env.ee_step is None or env.workspace is None or env.action_dim != 4
        self.env, self.rng, self.steps = env, rng, steps
        self.gripper = float(rng.choice([-1.0, 1.0]))
        if self.random_only:
            self.mode = "random"
            return
        super().__init__(env, rng, steps)
        objects = self.objects()
        self.mode = (
            "random" if not objects else str(rng.choice(["push", "grasp", "random"], p=[0.55, 0.25, 0.2]))
        )
        if self.mode == "random":
            return
        self.target_name = str(rng.choice(sorted(objects)))
        angle = rng.uniform(-np.pi, np.pi)
        self.direction = np.array([np.cos(angle), np.sin(angle), 0.0])
        self.distance = rng.uniform(0.05, 0.15)
        self.push_closed = bool(rng.random() < 0.5)
        self.carry = np.array([*rng.uniform(-0.1, 0.1, 2), 0.0])
        self.timer = 0
        self.push_goal: np.ndarray | None = None  # fixed when the push starts
        self.carry_goal: np.ndarray | None = None  # fixed when the lift starts

    def _random_action(self) -> np.ndarray:
        if self.rng.random() < 0.2:
            self.gripper = -self.gripper
        low, high = self.env.action_low, self.env.action_high
        action = self.rng.uniform(low, high).astype(np.float32)
        if self.env.action_dim == 4:
            action[3] = self.gripper
        return action

    def act(self) -> np.ndarray:
        if self.mode == "random" or self.phase < 0 or self.rng.random() < EPSILON:
            return self._random_action()
        obj = self.objects().get(self.target_name)
        if obj is None:
            self.phase = -1
            return self._random_action()
        move, gripper = (self.push if self.mode == "push" else self.grasp)(obj)
        if move is None:
            self.phase = -1  # script done: wander
            return self._random_action()
        move = np.clip(move + self.rng.normal(0.0, NOISE, 3), -1.0, 1.0)
        return np.array([*move, gripper], dtype=np.float32)

    def push(self, obj: np.ndarray) -> tuple[np.ndarray | None, float]:
        low_z = obj[2]
        grip = 1.0 if self.push_closed else -1.0
        if self.phase == 0:  # hover behind the object
            move, done = self.toward(obj - self.direction * 0.08 + [0, 0, HOVER], tolerance=0.025)
        elif self.phase == 1:  # descend
            move, done = self.toward(np.array([*self.ee()[:2], low_z]), tolerance=0.015)
        elif self.phase == 2:  # push through
            if self.push_goal is None:
                self.push_goal = obj + self.direction * self.distance
            move, done = self.toward(self.push_goal - self.direction * 0.03, tolerance=0.02)
        else:
            return None, grip
        self.advance(done)
        return move, grip

    def grasp(self, obj: np.ndarray) -> tuple[np.ndarray | None, float]:
        if self.phase == 0:  # above the object, open
            move, done = self.toward(obj + [0, 0, HOVER], tolerance=0.02)
            grip = -1.0
        elif self.phase == 1:  # descend around it
            move, done = self.toward(np.array([obj[0], obj[1], obj[2] - 0.01]), tolerance=0.015)
            grip = -1.0
        elif self.phase == 2:  # close for two steps
            self.timer += 1
            move, done, grip = np.zeros(3), self.timer >= 2, 1.0
        elif self.phase == 3:  # lift and carry
            if self.carry_goal is None:
                self.carry_goal = self.ee() + self.carry + [0, 0, 0.06]
            move, done = self.toward(self.carry_goal, tolerance=0.02)
            grip = 1.0
        elif self.phase == 4:  # lower and release
            move, done = self.toward(np.array([*self.ee()[:2], obj[2]]), tolerance=0.02)
            grip = -1.0 if done else 1.0
        else:
            return None, -1.0
        self.advance(done)
        return move, grip


class GoalPolicy(_Scripted):
    """A clean push of one object to a target; the last frame is the goal (see the module docstring)."""

    def __init__(self, env: SimEnv, rng: np.random.Generator, steps: int) -> None:
        super().__init__(env, rng, steps)
        objects = self.objects()
        if not objects:
            raise GhvaeError(f"{env.name} has no free-joint objects to move for a goal episode")
        self.target_name = str(rng.choice(sorted(objects)))
        obj = objects[self.target_name]
        # Objects' region: the workspace box shrunk by a margin; a target direction that stays inside it.
        margin = 0.04
        lo, hi = self.low[:2] + margin, self.high[:2] - margin
        for _ in range(64):
            angle = rng.uniform(-np.pi, np.pi)
            self.direction = np.array([np.cos(angle), np.sin(angle), 0.0])
            self.distance = rng.uniform(0.08, 0.15)
            goal = obj[:2] + self.direction[:2] * self.distance
            pre = obj[:2] - self.direction[:2] * 0.08
            if (
                np.all(goal >= lo)
                and np.all(goal <= hi)
                and np.all(pre >= self.low[:2])
                and np.all(pre <= self.high[:2])
            ):
                break
        self.goal = np.array([*(obj[:2] + self.direction[:2] * self.distance), obj[2]])
        self.retreat: np.ndarray | None = None
        self.t = 0

    def act(self) -> np.ndarray:
        self.t += 1
        obj = self.objects()[self.target_name]
        remaining = self.steps - self.t
        if self.phase < 3 and remaining < 2:
            self.phase, self._in_phase = 3, 0  # keep the last steps to lift clear of the object
        if self.phase == 0:
            move, done = self.toward(obj - self.direction * 0.08 + [0, 0, HOVER], tolerance=0.02)
        elif self.phase == 1:
            move, done = self.toward(np.array([*self.ee()[:2], obj[2]]), tolerance=0.012)
        elif self.phase == 2:
            move, done = self.toward(self.goal - self.direction * 0.035, tolerance=0.01)
        elif self.phase == 3:
            if self.retreat is None:
                self.retreat = self.ee() - self.direction * 0.05 + [0, 0, 0.1]
            move, done = self.toward(self.retreat, tolerance=0.02)
        else:
            return np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)
        self.advance(done)
        return np.array([*move, 1.0], dtype=np.float32)


def make_policy(name: str, env: SimEnv, rng: np.random.Generator, steps: int) -> ExplorePolicy | GoalPolicy:
    if name == "explore":
        return ExplorePolicy(env, rng, steps)
    if name == "goal":
        return GoalPolicy(env, rng, steps)
    raise GhvaeError(f"policy must be one of {POLICIES}, got {name!r}")
