"""Backends for `tabletop-push` and for any MuJoCo-backed gymnasium environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from ghvae.envs.base import Backend, EnvError
from ghvae.envs.discovery import (
    check_ee_step,
    check_workspace,
    find_end_effector,
    find_objects,
    find_workspace,
    probe_ee_step,
)
from ghvae.envs.tabletop import TabletopPushEnv


class TabletopBackend(Backend):
    robot_type = "tabletop-gripper"
    forwards_after_step = True
    ee_names = ["x", "y", "z", "gripper_opening"]
    action_names = ["dx", "dy", "dz", "gripper"]

    def __init__(self, **kwargs: Any) -> None:
        self.env = TabletopPushEnv(**kwargs)
        self.model, self.data = self.env.model, self.env.data
        self.default_camera = self.env.default_camera
        self.fps = self.env.fps
        self.action_low, self.action_high = self.env.action_space.low, self.env.action_space.high
        self.ee_step = self.env.ee_step
        self.workspace = (self.env.workspace_low.copy(), self.env.workspace_high.copy())

    def reset(self, seed: int | None) -> tuple[Any, dict]:
        return self.env.reset(seed=seed)

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        return self.env.step(action)

    def extras_layout(self) -> list[tuple[str, int]]:
        return [("scene", self.env.scene_size)]

    def get_extras(self) -> np.ndarray:
        return self.env.scene_vector()

    def set_extras(self, values: np.ndarray) -> None:
        self.env.set_scene_vector(values)

    def ee_state(self) -> np.ndarray:
        return self.env.ee_state()

    def object_names(self) -> list[str]:
        return self.env.object_names()

    def active_objects(self) -> list[str]:
        return self.env.active_objects()


def mujoco_core(env: gym.Env, name: str) -> Any:
    """The innermost environment, checked to hold a MuJoCo model and data."""
    core = env.unwrapped
    if not isinstance(getattr(core, "model", None), mujoco.MjModel) or not isinstance(
        getattr(core, "data", None), mujoco.MjData
    ):
        raise EnvError(
            f"{name!r} is not MuJoCo-backed: its unwrapped environment {type(core).__name__} has no "
            "mujoco.MjModel `model` and mujoco.MjData `data`"
        )
    return core


class GymBackend(Backend):
    """Any gymnasium environment whose unwrapped core holds `model` and `data` (gymnasium's MujocoEnv).

    reset() goes through the wrappers (so task-selecting wrappers run); step() drives the unwrapped core,
    `action_repeat` times: episode length is ours, and a restored state must not depend on wrapper
    counters such as TimeLimit's. Objects, end effector, step size and workspace are found in the model
    (`ghvae.envs.discovery`) unless named; the end-effector state is its xyz where one is known, else
    qpos. Finding the workspace and step size resets the environment a few times (seeds 0..3) and steps
    it, so it is done only for a 4-D action with an end effector and objects, the scripted policies' case.
    """

    def __init__(
        self,
        env: gym.Env,
        name: str,
        *,
        action_repeat: int = 1,
        ee_body: str | None = None,
        ee_site: str | None = None,
        objects: list[str] | None = None,
        ee_step: float | None = None,
        workspace: Any = None,
    ) -> None:
        self.env, self.core = env, mujoco_core(env, name)
        self.model, self.data = self.core.model, self.core.data
        if action_repeat < 1:
            raise EnvError(f"action_repeat must be at least 1, got {action_repeat}")
        self.action_repeat = action_repeat
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise EnvError(f"{name!r} has action space {space}; only flat Box action spaces are supported")
        self.action_low, self.action_high = space.low.astype(np.float32), space.high.astype(np.float32)
        dt = float(getattr(self.core, "dt", self.model.opt.timestep))
        self.fps = 1.0 / (dt * action_repeat)
        self.default_camera = getattr(getattr(self.core, "mujoco_renderer", None), "camera_name", None)
        self._discover(ee_body, ee_site, objects, ee_step, workspace)

    def _discover(
        self,
        ee_body: str | None,
        ee_site: str | None,
        objects: list[str] | None,
        ee_step: float | None,
        workspace: Any,
    ) -> None:
        model, data = self.model, self.data
        self._ee, ee_problem = find_end_effector(model, ee_body, ee_site)
        self.ee_names = ["x", "y", "z"] if self._ee is not None else [f"qpos{i}" for i in range(model.nq)]
        self._objects = find_objects(model, objects, self._ee)
        self.ee_step = None if ee_step is None else check_ee_step(ee_step)
        self.workspace = None if workspace is None else check_workspace(workspace)
        self.problems = [ee_problem] if ee_problem else []
        if not self._objects:
            self.problems.append(
                "no objects: it has no free-joint body but a mocap-held hand; name the bodies to move with "
                f"objects=[NAME, ...] (its bodies: {[model.body(i).name for i in range(model.nbody)]})"
            )
        if len(self.action_low) != 4:
            self.problems.append(f"its action is {len(self.action_low)}-D, not [dx, dy, dz, gripper]")
        if self.problems or self._ee is None:
            return
        if self.workspace is None:
            self.workspace, problem = find_workspace(model, data, self._objects, self.reset)
            if problem:
                self.problems.append(problem)
        if self.ee_step is None:
            self.ee_step, problem = probe_ee_step(
                model, data, self._ee, self.step, self.action_low, self.action_high
            )
            if problem:
                self.problems.append(problem)

    def reset(self, seed: int | None) -> tuple[Any, dict]:
        return self.env.reset(seed=seed)

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        total = 0.0
        for _ in range(self.action_repeat):
            obs, reward, terminated, truncated, info = self.core.step(action)
            total += float(reward)
            if terminated:
                break
        return obs, total, terminated, truncated, info

    def ee_state(self) -> np.ndarray:
        if self._ee is not None:
            return self._ee.position(self.data).astype(np.float32)
        return self.data.qpos.astype(np.float32)

    def object_names(self) -> list[str]:
        return list(self._objects)

    def close(self) -> None:
        self.env.close()
