"""`SimEnv`: one wrapper over every MuJoCo-backed environment we drive (ours, Meta-World, any gymnasium id).

A backend adapts one kind of environment (reset, step, end effector, and the "extras": whatever the
physics state needs beyond `mj_getState` to reproduce a frame and the steps after it, such as model
fields a reset changes). `SimEnv` adds what is common: fast rendering, the full physics state as one
float64 vector, object poses, and clean closing.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from ghvae.envs.rendering import FrameRenderer, resolve_camera
from ghvae.errors import GhvaeError

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


class EnvError(GhvaeError):
    """An environment cannot be made or driven as asked (unknown id, bad camera, bad state vector)."""


def free_joint_bodies(model: mujoco.MjModel) -> list[str]:
    """Names of the bodies attached to the world by a free joint: the movable objects."""
    return [
        model.body(model.jnt_bodyid[j]).name
        for j in range(model.njnt)
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
    ]


class Backend:
    """What one kind of environment must provide; see `SimEnv` for the meaning of each member."""

    model: mujoco.MjModel
    data: mujoco.MjData
    default_camera: str | None = None
    fps: float = 10.0
    action_low: np.ndarray
    action_high: np.ndarray
    ee_step: float | None = None  # metres per unit of translation action per step, where known
    workspace: tuple[np.ndarray, np.ndarray] | None = None  # reachable end-effector box, where known
    ee_names: list[str] = []
    action_names: list[str] = []
    forwards_after_step: bool = False  # True where step() already leaves xpos consistent with qpos
    problems: list[str] = []  # parts the scripted policies need that were not found, each naming the fix
    robot_type: str = "mujoco"

    def reset(self, seed: int | None) -> tuple[Any, dict]:
        raise NotImplementedError

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        raise NotImplementedError

    def extras_layout(self) -> list[tuple[str, int]]:
        return []

    def get_extras(self) -> np.ndarray:
        return np.zeros(0)

    def set_extras(self, values: np.ndarray) -> None:
        del values

    def ee_state(self) -> np.ndarray:
        raise NotImplementedError

    def object_names(self) -> list[str]:
        return free_joint_bodies(self.model)

    def active_objects(self) -> list[str]:
        return self.object_names()

    def close(self) -> None:
        pass


class SimEnv:
    """A MuJoCo environment with exact state save/restore and fast frames (Gymnasium-style reset/step).

    `step` returns the underlying environment's observation; images come from `render_frame()` only,
    so a planner that steps many times pays for a render only when it wants one.
    """

    def __init__(
        self,
        name: str,
        backend: Backend,
        *,
        resolution: int | tuple[int, int] = 64,
        camera: str | int | None = None,
        antialias: bool = False,
        upright: bool = True,
        make_kwargs: dict[str, Any] | None = None,
    ) -> None:
        self.name, self.backend = name, backend
        self.model, self.data = backend.model, backend.data
        self.height, self.width = (resolution, resolution) if isinstance(resolution, int) else resolution
        if self.height < 1 or self.width < 1:
            raise EnvError(f"resolution must be positive, got {resolution!r}")
        try:
            self.camera_id = resolve_camera(self.model, camera, backend.default_camera)
        except GhvaeError as error:
            raise EnvError(f"{name}: {error}") from None
        self.camera = self.model.camera(self.camera_id).name if self.camera_id >= 0 else "free"
        self._antialias, self._upright = antialias, upright
        self._renderer: FrameRenderer | None = None
        self._mj_size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        self._extras_size = sum(n for _, n in backend.extras_layout())
        self.action_low = np.asarray(backend.action_low, dtype=np.float32)
        self.action_high = np.asarray(backend.action_high, dtype=np.float32)
        self.action_dim = int(self.action_low.shape[0])
        self.fps = float(backend.fps)
        self.make_kwargs = dict(make_kwargs or {})
        self._closed = False

    # -- Gymnasium-style API ----------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> tuple[Any, dict]:
        obs, info = self.backend.reset(seed)
        mujoco.mj_forward(self.model, self.data)
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (self.action_dim,):
            raise EnvError(f"{self.name} takes actions of width {self.action_dim}, got shape {action.shape}")
        if not np.all(np.isfinite(action)):
            raise EnvError(f"actions must be finite, got {action}")
        action = np.clip(action, self.action_low, self.action_high)
        obs, reward, terminated, truncated, info = self.backend.step(action)
        if not self.backend.forwards_after_step:
            mujoco.mj_forward(self.model, self.data)  # make xpos match qpos, as after set_physics_state
        return obs, float(reward), bool(terminated), bool(truncated), info

    # -- frames -----------------------------------------------------------------------------------

    def render_frame(self) -> np.ndarray:
        """uint8 [H, W, 3] from the chosen camera; the GL context is made on first use."""
        if self._closed:
            raise EnvError(f"{self.name} was closed")
        if self._renderer is None:
            self._renderer = FrameRenderer(
                self.model,
                height=self.height,
                width=self.width,
                camera=self.camera_id,
                antialias=self._antialias,
                upright=self._upright,
            )
        return self._renderer.render(self.data)

    # -- physics state ----------------------------------------------------------------------------

    @property
    def state_size(self) -> int:
        return self._mj_size + self._extras_size

    def state_layout(self) -> dict[str, Any]:
        """What the state vector holds, for dataset metadata: mj_getState's part, then the extras."""
        return {
            "mujoco_version": mujoco.__version__,
            "mj_state_spec": int(STATE_SPEC),
            "mj_state_size": self._mj_size,
            "extras": [[name, n] for name, n in self.backend.extras_layout()],
            "size": self.state_size,
        }

    def get_physics_state(self) -> np.ndarray:
        state = np.empty(self.state_size, dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, state[: self._mj_size], STATE_SPEC)
        state[self._mj_size :] = self.backend.get_extras()
        return state

    def set_physics_state(self, state: np.ndarray) -> None:
        state = np.asarray(state)
        if state.dtype != np.float64:
            raise EnvError(
                f"a physics state must be float64, got {state.dtype}: a float32 copy (such as LeRobot's "
                "__getitem__ returns) no longer replays exactly; read the column at full precision with "
                "ghvae.data.lerobot_io.read_column"
            )
        if state.shape != (self.state_size,):
            raise EnvError(
                f"{self.name} has a physics state of {self.state_size} values "
                f"({self._mj_size} from mj_getState + extras {self.backend.extras_layout()}), "
                f"got shape {state.shape}: was it recorded with another environment or MuJoCo version?"
            )
        state = np.ascontiguousarray(state)
        self.backend.set_extras(state[self._mj_size :])
        mujoco.mj_setState(self.model, self.data, state[: self._mj_size], STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        # mj_forward rewrites qacc_warmstart (the constraint solver's starting point), which is part of
        # the state: set the state once more so the next step starts exactly where the recorded one did.
        mujoco.mj_setState(self.model, self.data, state[: self._mj_size], STATE_SPEC)

    # -- objects and end effector -----------------------------------------------------------------

    @property
    def object_names(self) -> list[str]:
        """Every object slot, in a fixed order (the columns of `object_poses`)."""
        return self.backend.object_names()

    def active_objects(self) -> list[str]:
        return self.backend.active_objects()

    def object_positions(self) -> dict[str, np.ndarray]:
        """Free-joint bodies in the scene now -> world xyz (float64)."""
        return {name: self.data.body(name).xpos.copy() for name in self.backend.active_objects()}

    def object_poses(self) -> np.ndarray:
        """[slots, 7] xyz + quaternion (w, x, y, z) of every object slot."""
        names = self.backend.object_names()
        poses = np.zeros((len(names), 7))
        for i, name in enumerate(names):
            body = self.data.body(name)
            poses[i, :3], poses[i, 3:] = body.xpos, body.xquat
        return poses

    def object_mask(self) -> np.ndarray:
        active = set(self.backend.active_objects())
        return np.array([name in active for name in self.backend.object_names()], dtype=np.float32)

    def ee_state(self) -> np.ndarray:
        return np.asarray(self.backend.ee_state(), dtype=np.float32)

    @property
    def ee_names(self) -> list[str]:
        return list(self.backend.ee_names)

    @property
    def action_names(self) -> list[str]:
        return list(self.backend.action_names) or [f"a{i}" for i in range(self.action_dim)]

    @property
    def ee_step(self) -> float | None:
        return self.backend.ee_step

    def view_direction(self) -> np.ndarray | None:
        """Unit vector in the table plane along which the camera looks (None for the free camera or a
        camera looking straight down): scripted pushes keep the hand on the object's far side with it."""
        if self.camera_id < 0:
            return None
        forward = -self.data.cam_xmat[self.camera_id].reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
        norm = float(np.linalg.norm(forward[:2]))
        return forward[:2] / norm if norm > 1e-6 else None

    @property
    def workspace(self) -> tuple[np.ndarray, np.ndarray] | None:
        return self.backend.workspace

    @property
    def scripting_problem(self) -> str | None:
        """Why the scripted policies (push, grasp, goal episodes) cannot drive this environment, naming
        what to supply; None where they can."""
        problems = list(self.backend.problems)
        if not problems:
            if self.action_dim != 4:
                problems.append(f"its action is {self.action_dim}-D, not [dx, dy, dz, gripper]")
            if self.ee_step is None or self.workspace is None:
                problems.append("its end-effector step size and workspace are not known")
            if not self.object_names:
                problems.append("it has no objects")
        return "; ".join(problems) or None

    # -- lifetime ---------------------------------------------------------------------------------

    def close(self) -> None:
        """Free the GL context and the environment; safe to call twice (also runs at exit)."""
        if self._closed:
            return
        self._closed = True
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.backend.close()

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"SimEnv({self.name!r}, {self.height}x{self.width}, camera={self.camera!r}, "
            f"action_dim={self.action_dim}, fps={self.fps:g})"
        )
