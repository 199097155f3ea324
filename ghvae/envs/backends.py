"""Backends for `tabletop-push` and for any MuJoCo-backed gymnasium environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from ghvae.envs.base import Backend, EnvError, free_joint_bodies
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
    counters such as TimeLimit's. The end effector is `ee_body`'s position where given, else qpos.
    """

    def __init__(
        self, env: gym.Env, name: str, *, action_repeat: int = 1, ee_body: str | None = None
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
        if ee_body is not None:
            try:
                self._ee_body = self.model.body(ee_body).id
            except KeyError:
                bodies = [self.model.body(i).name for i in range(self.model.nbody)]
                raise EnvError(f"ee_body {ee_body!r} not in {name!r}; its bodies are {bodies}") from None
            self.ee_names = ["x", "y", "z"]
        else:
            self._ee_body = None
            self.ee_names = [f"qpos{i}" for i in range(self.model.nq)]
        self._objects = free_joint_bodies(self.model)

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
        if self._ee_body is not None:
            return self.data.xpos[self._ee_body].astype(np.float32)
        return self.data.qpos.astype(np.float32)

    def object_names(self) -> list[str]:
        return list(self._objects)

    def close(self) -> None:
        self.env.close()
