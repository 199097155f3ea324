"""Meta-World (Sawyer arm, 4-D action [dx, dy, dz, gripper]) as a `SimEnv` backend.

Built from the task class directly (`metaworld/push-v3`) or found under any gymnasium id whose unwrapped
environment is a Meta-World `SawyerXYZEnv` (`Meta-World/MT1` with `env_name=...`).

Why the extras: a Meta-World reset moves the goal and other markers by writing `model.body_pos` and
`model.site_pos` (the push goal is a visible green site), and its step and reward read Python attributes
(`curr_path_length`, the frame-stacked `_prev_obs`, the target and initial positions). Those are saved
with the physics state so a restored frame renders identically in a fresh process and the following
steps return the same observations, rewards and success flags.

Direct construction samples each reset's object and goal positions from the task's own random reset
space with the reset seed (Meta-World's `seeded_rand_vec` mode), rather than from MT1's 50 fixed tasks.
`action_repeat` (default 8: Meta-World's 80 Hz becomes 10 Hz, the rate the paper plans at) applies each
action that many control steps; Meta-World's own 500-step limit is lifted, episode length is ours.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ghvae.envs.base import Backend, EnvError, free_joint_bodies

REWARD_ATTRS = ("_target_pos", "obj_init_pos", "init_tcp", "init_left_pad", "init_right_pad")
NO_PATH_LIMIT = 10**9
DEFAULT_REPEAT = 8


def is_metaworld_env(core: Any) -> bool:
    return type(core).__module__.startswith("metaworld.")


def metaworld_tasks() -> list[str]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return sorted(ALL_V3_ENVIRONMENTS)


def make_metaworld_core(task: str, **kwargs: Any) -> Any:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    if task not in ALL_V3_ENVIRONMENTS:
        raise EnvError(f"unknown Meta-World task {task!r}; choose one of {metaworld_tasks()}")
    core = ALL_V3_ENVIRONMENTS[task](**kwargs)
    # The public set_task() expects MT1's pickled task records; a task of our own is just "sample the
    # reset space with the seeded generator", which these flags select (see SawyerXYZEnv).
    core._set_task_called = True
    core._freeze_rand_vec = False
    core.seeded_rand_vec = True
    return core


class MetaWorldBackend(Backend):
    robot_type = "sawyer"
    forwards_after_step = True
    default_camera = "corner2"
    ee_names = ["x", "y", "z", "gripper_opening"]
    action_names = ["dx", "dy", "dz", "gripper"]

    def __init__(
        self,
        core: Any,
        *,
        reset_env: Any | None = None,
        action_repeat: int = DEFAULT_REPEAT,
        binary_gripper: bool = True,
    ) -> None:
        if action_repeat < 1:
            raise EnvError(f"action_repeat must be at least 1, got {action_repeat}")
        for attr in ("curr_path_length", "_prev_obs", "seed", "tcp_center"):
            if not hasattr(core, attr):
                raise EnvError(
                    f"this Meta-World version lacks SawyerXYZEnv.{attr}, which state save/restore relies on"
                )
        self.core, self.reset_env = core, reset_env
        self.model, self.data = core.model, core.data
        self.action_repeat, self.binary_gripper = action_repeat, binary_gripper
        core.max_path_length = NO_PATH_LIMIT
        self.action_low = np.full(4, -1.0, np.float32)
        self.action_high = np.full(4, 1.0, np.float32)
        self.fps = 1.0 / (core.dt * action_repeat)
        self.ee_step = float(core.action_scale) * action_repeat
        self.workspace = (np.asarray(core.mocap_low, float), np.asarray(core.mocap_high, float))
        self._objects = free_joint_bodies(self.model)
        self._prev_obs_size = int(np.asarray(core._prev_obs).size)

    def reset(self, seed: int | None) -> tuple[Any, dict]:
        if self.reset_env is not None:  # made through gymnasium: its wrappers pick the task
            obs, info = self.reset_env.reset(seed=seed)
            self.core.max_path_length = NO_PATH_LIMIT
            return obs, info
        if seed is not None:
            self.core.seed(int(seed))
        return self.core.reset()

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        action = np.array(action, dtype=np.float32)
        if self.binary_gripper:
            action[3] = 1.0 if action[3] > 0 else -1.0
        for _ in range(self.action_repeat):
            obs, reward, terminated, truncated, info = self.core.step(action)
        return obs, reward, terminated, truncated, info

    def extras_layout(self) -> list[tuple[str, int]]:
        return [
            ("curr_path_length", 1),
            ("did_see_sim_exception", 1),
            ("_prev_obs", self._prev_obs_size),
            *[(name, 3) for name in REWARD_ATTRS],
            ("model.body_pos", self.model.nbody * 3),
            ("model.site_pos", self.model.nsite * 3),
        ]

    def get_extras(self) -> np.ndarray:
        core = self.core
        parts = [
            [float(core.curr_path_length)],
            [float(bool(getattr(core, "_did_see_sim_exception", False)))],
            np.asarray(core._prev_obs, dtype=np.float64).ravel(),
        ]
        for name in REWARD_ATTRS:
            value = getattr(core, name, None)
            parts.append(
                np.full(3, np.nan) if value is None else np.asarray(value, dtype=np.float64).ravel()[:3]
            )
        parts += [self.model.body_pos.ravel(), self.model.site_pos.ravel()]
        return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts])

    def set_extras(self, values: np.ndarray) -> None:
        core, offset = self.core, 0

        def take(n: int) -> np.ndarray:
            nonlocal offset
            chunk = values[offset : offset + n]
            offset += n
            return chunk

        core.curr_path_length = int(round(take(1)[0]))
        core._did_see_sim_exception = bool(take(1)[0] > 0.5)
        core._prev_obs = take(self._prev_obs_size).copy()
        for name in REWARD_ATTRS:
            chunk = take(3)
            current = getattr(core, name, None)
            if isinstance(current, np.ndarray) and self._aliases_data(current):
                continue  # a live view of mjData (Meta-World's init pads): restored with the data itself
            if not np.isnan(chunk).any():
                setattr(core, name, chunk.copy())
        self.model.body_pos[:] = take(self.model.nbody * 3).reshape(-1, 3)
        self.model.site_pos[:] = take(self.model.nsite * 3).reshape(-1, 3)

    def _aliases_data(self, array: np.ndarray) -> bool:
        return any(np.shares_memory(array, getattr(self.data, f)) for f in ("xpos", "site_xpos", "qpos"))

    def ee_state(self) -> np.ndarray:
        # Meta-World's own observation starts with the tool-centre point and the gripper opening.
        return np.asarray(self.core._get_curr_obs_combined_no_goal()[:4], dtype=np.float32)

    def object_names(self) -> list[str]:
        return list(self._objects)

    def close(self) -> None:
        (self.reset_env or self.core).close()
