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
Environments whose parts are neither known nor found (`SimEnv.scripting_problem`: no end effector,
workspace, step size or objects, or an action that is not [dx, dy, dz, gripper]) get the random mode only.

goal: one clean scripted push of one object by 6-10 cm, from a start pose to a target both inside the
objects' region, in a direction within 70 degrees of the camera's (pushed from its far side, the object
is never hidden), along a path no other object is near (about one scene in ten has no such push and is
redrawn: see `run_episode`). The hand first moves, unrecorded, to table height just behind the object
(`setup`), so the recorded episode is the push alone: its first frame's physics state is a planning
task's start, its last frame (the hand resting against the pushed object) the goal image.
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
GOAL_DISTANCE = (0.06, 0.10)  # metres a goal episode pushes its object
BEHIND = 0.065  # fingertip distance behind the object's centre where a goal episode starts
CONTACT = 0.035  # fingertip distance behind the object's centre while pushing it
SETUP_STEPS = 30  # unrecorded steps to reach the start pose
TOWARD_CAMERA = np.radians(70)  # largest angle between a goal push and the direction to the camera
CLEARANCE = 0.08  # least distance from another object's centre to the path of a goal push
REGION_MARGIN = 0.04  # the objects' region: the workspace shrunk by this much on every side


class NoFeasiblePush(GhvaeError):
    """The scene leaves no object a push that meets the goal policy's conditions: draw another scene."""


class _Scripted:
    """Shared machinery: P-control toward a target and phase bookkeeping."""

    def __init__(self, env: SimEnv, rng: np.random.Generator, steps: int) -> None:
        problem = env.scripting_problem
        if problem is not None or env.ee_step is None or env.workspace is None:
            raise GhvaeError(f"{env.name} cannot be scripted: {problem}")
        self.env, self.rng, self.steps = env, rng, steps
        self.ee_step = env.ee_step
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
        return np.clip(delta / self.ee_step, -1.0, 1.0), bool(np.linalg.norm(delta) < tolerance)

    def objects(self) -> dict[str, np.ndarray]:
        return self.env.object_positions()


class ExplorePolicy(_Scripted):
    def __init__(self, env: SimEnv, rng: np.random.Generator, steps: int) -> None:
        self.random_only = env.scripting_problem is not None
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

    def setup(self) -> None:
        """Exploration records from the reset pose: nothing to do before the first frame."""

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
        # An object and a direction such that: the target and the start pose behind the object stay inside
        # the objects' region (the workspace shrunk by a margin: a start pose by a wall leaves the palm
        # resting on the wall, above the table, and the push misses); the push points towards the
        # camera (within TOWARD_CAMERA), so the hand works from the object's far side and never hides it;
        # and no other object lies within CLEARANCE of the hand's path, so only the pushed one moves.
        lo, hi = self.low[:2] + REGION_MARGIN, self.high[:2] - REGION_MARGIN
        view = env.view_direction()
        toward_camera = 0.0 if view is None else float(np.arctan2(-view[1], -view[0]))
        spread = np.pi if view is None else TOWARD_CAMERA
        for _ in range(256):
            self.target_name = str(rng.choice(sorted(objects)))
            obj = objects[self.target_name]
            angle = toward_camera + rng.uniform(-spread, spread)
            self.direction = np.array([np.cos(angle), np.sin(angle), 0.0])
            self.distance = rng.uniform(*GOAL_DISTANCE)
            goal = obj[:2] + self.direction[:2] * self.distance
            pre = obj[:2] - self.direction[:2] * BEHIND
            others = [p[:2] for name, p in objects.items() if name != self.target_name]
            if (
                np.all(goal >= lo)
                and np.all(goal <= hi)
                and np.all(pre >= lo)
                and np.all(pre <= hi)
                and all(_segment_distance(p, pre, goal) >= CLEARANCE for p in others)
            ):
                break
        else:
            raise NoFeasiblePush(f"no object of this {env.name} scene can be pushed as a goal episode needs")
        self.goal = np.array([*goal, obj[2]])

    def setup(self) -> None:
        """Bring the hand, unrecorded, to table height behind the object: the task starts in contact
        range, so what a planner must find is the push, not a long approach the goal image says nothing
        about."""
        for _ in range(SETUP_STEPS):
            obj = self.objects()[self.target_name]
            behind = obj - self.direction * BEHIND
            if self.phase == 0:
                move, done = self.toward(behind + [0, 0, HOVER], tolerance=0.015)
            else:
                move, done = self.toward(np.array([*behind[:2], obj[2]]), tolerance=0.008)
                if done:
                    return
            if done:
                self.phase = 1
            self.env.step(np.array([*move, 1.0], dtype=np.float32))

    def act(self) -> np.ndarray:
        """Push until the fingers rest where the object's far side reaches the target, then stay there:
        the goal image shows the hand at the end of the push, as a planner's last frame would."""
        move, _ = self.toward(self.goal - self.direction * CONTACT, tolerance=0.005)
        return np.array([*move, 1.0], dtype=np.float32)


def _segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    t = np.clip(np.dot(point - a, b - a) / max(float(np.dot(b - a, b - a)), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(point - (a + t * (b - a))))


def make_policy(name: str, env: SimEnv, rng: np.random.Generator, steps: int) -> ExplorePolicy | GoalPolicy:
    if name == "explore":
        return ExplorePolicy(env, rng, steps)
    if name == "goal":
        return GoalPolicy(env, rng, steps)
    raise GhvaeError(f"policy must be one of {POLICIES}, got {name!r}")
