"""A gymnasium MuJoCo environment ghvae has never seen, for `module:EnvId` tests of part discovery.

`unseen_envs.mocap_box:MocapBox-v0`: a free-joint box ("crate") on a table ("desk", above a lower
ground plane), and a two-finger gripper ("claw", itself a free body) welded to a mocap body. The action
is [dx, dy, dz, gripper]: the mocap target moves to where the claw is plus `STEP` metres per unit, the
fingers close for gripper > 0. Nothing tells ghvae which body is the end effector, which is the object,
where the table is or how far an action moves the claw: that is what it must find in the model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco import MujocoEnv

ENV_ID = "MocapBox-v0"
XML = Path(__file__).with_name("mocap_box.xml")
STEP = 0.03  # metres per unit action per step
FRAME_SKIP = 50  # 0.002 s timestep: 10 actions a second
OPEN = 0.035
TARGET_LOW = np.array([-0.22, -0.22, 0.0])
TARGET_HIGH = np.array([0.22, 0.22, 0.3])


class MocapBoxEnv(MujocoEnv):
    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 10}

    def __init__(self, **kwargs: Any) -> None:
        space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float64)
        super().__init__(str(XML), FRAME_SKIP, space, camera_name="overview", **kwargs)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self._claw = self.model.body("claw").id
        self._crate_qpos = self.model.joint("crate").qposadr[0]
        self._claw_qpos = self.model.joint("claw").qposadr[0]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        hand = self.data.xpos[self._claw]
        self.data.mocap_pos[0] = np.clip(hand + action[:3] * STEP, TARGET_LOW, TARGET_HIGH)
        fingers = 0.0 if action[3] > 0 else OPEN
        self.do_simulation(np.array([fingers, fingers]), self.frame_skip)
        return self._get_obs(), 0.0, False, False, {}

    def reset_model(self) -> np.ndarray:
        rng = self.np_random
        qpos = self.init_qpos.copy()
        crate = self._crate_qpos
        yaw = rng.uniform(-np.pi, np.pi)
        qpos[crate : crate + 3] = [*rng.uniform(-0.1, 0.1, 2), 0.03]
        qpos[crate + 3 : crate + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        claw = self._claw_qpos
        hand = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.12, 0.2)])
        qpos[claw : claw + 3] = hand
        qpos[claw + 3 : claw + 7] = [1.0, 0.0, 0.0, 0.0]
        qpos[self.model.joint("claw_left").qposadr[0]] = OPEN
        qpos[self.model.joint("claw_right").qposadr[0]] = OPEN
        self.set_state(qpos, np.zeros_like(self.init_qvel))
        self.data.mocap_pos[0] = hand
        self.data.ctrl[:] = OPEN
        mujoco.mj_forward(self.model, self.data)
        return self._get_obs()

    def _get_obs(self) -> np.ndarray:
        crate = self._crate_qpos
        return np.concatenate([self.data.xpos[self._claw], self.data.qpos[crate : crate + 3]])


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=f"{__name__}:MocapBoxEnv")
