"""`tabletop-push`: a parallel-gripper end effector over a walled bin holding 1-3 objects.

Written against `mujoco` directly. The action is the paper's [dx, dy, dz, gripper]: a translation of
the fingertip centre of at most `ee_step` metres per axis per step (10 steps a second), and a binary
gripper (> 0 closes). The hand sits on three slide joints driven by critically damped position servos
whose targets are set relative to where the hand *is*, so pushing against an object or a wall never
winds up a large force.

Objects live in three fixed slots, one free-joint body each, so the physics state has the same layout in
every episode. A slot carries the geoms of every shape; a reset picks the number of objects and each
one's shape and colour, enables the chosen geoms and parks unused slots out of sight (no contacts,
gravity compensated). That scene choice is part of the state that `scene_vector()` / `set_scene_vector()`
save and restore, because it lives in model fields, not in mjData.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from ghvae.errors import GhvaeError

SHAPES = ("box", "cylinder", "ell", "bar")
PALETTE = np.array(
    [
        [0.90, 0.15, 0.15],
        [0.15, 0.75, 0.20],
        [0.15, 0.35, 0.95],
        [0.95, 0.85, 0.10],
        [0.85, 0.20, 0.85],
        [0.10, 0.85, 0.85],
        [0.98, 0.55, 0.10],
        [0.55, 0.30, 0.85],
    ]
)
NUM_SLOTS = 3
BIN_HALF = 0.2  # inner half-width of the bin (m)
OBJECT_HALF_HEIGHT = 0.025
HIDDEN_GROUP = 3  # a geom group the default mjvOption does not draw
CONTROL_HZ = 10
TIMESTEP = 0.002
EE_STEP = 0.04  # metres per unit action per step
FINGER_OPEN = 0.035
WORKSPACE_LOW = np.array([-0.18, -0.18, 0.012])
WORKSPACE_HIGH = np.array([0.18, 0.18, 0.2])
PARK_Z = -1.0

# Geoms of each shape: (type, size, relative position); all half-heights equal OBJECT_HALF_HEIGHT.
_SHAPE_GEOMS: dict[str, list[tuple[str, str, str]]] = {
    "box": [("box", "0.026 0.026 0.025", "0 0 0")],
    "cylinder": [("cylinder", "0.027 0.025", "0 0 0")],
    "ell": [("box", "0.034 0.012 0.025", "0 -0.022 0"), ("box", "0.012 0.034 0.025", "-0.022 0 0")],
    "bar": [("box", "0.05 0.016 0.025", "0 0 0")],
}


def _object_xml(slot: int) -> str:
    geoms = []
    for shape in SHAPES:
        for k, (kind, size, pos) in enumerate(_SHAPE_GEOMS[shape]):
            geoms.append(
                f'<geom name="object{slot}_{shape}{k}" type="{kind}" size="{size}" pos="{pos}" '
                f'group="{HIDDEN_GROUP}" contype="0" conaffinity="0" rgba="0.5 0.5 0.5 1" '
                'friction="0.8 0.02 0.001" solref="0.01 1"/>'
            )
    return (
        f'<body name="object{slot}" pos="{slot * 0.5 + 3.0} 0 {PARK_Z}" gravcomp="1">'
        '<freejoint/><inertial pos="0 0 0" mass="0.08" diaginertia="3e-5 3e-5 3e-5"/>'
        + "".join(geoms)
        + "</body>"
    )


def build_mjcf() -> str:
    """The scene's MJCF text (deterministic, so every process builds the same model)."""
    walls = []
    h, t, wall_h = BIN_HALF, 0.01, 0.06
    for name, pos, size in (
        ("wall_n", f"0 {h + t} {wall_h}", f"{h + 2 * t} {t} {wall_h}"),
        ("wall_s", f"0 {-h - t} {wall_h}", f"{h + 2 * t} {t} {wall_h}"),
        ("wall_e", f"{h + t} 0 {wall_h}", f"{t} {h} {wall_h}"),
        ("wall_w", f"{-h - t} 0 {wall_h}", f"{t} {h} {wall_h}"),
    ):
        walls.append(f'<geom name="{name}" type="box" pos="{pos}" size="{size}" material="wall"/>')
    objects = "".join(_object_xml(i) for i in range(NUM_SLOTS))
    return f"""
<mujoco model="tabletop-push">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="64" offheight="64"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.62 0.58 0.52" rgb2="0.56 0.52 0.47"
             width="64" height="64"/>
    <material name="floor" texture="floor" texrepeat="6 6"/>
    <material name="wall" rgba="0.35 0.33 0.31 1"/>
    <material name="hand" rgba="0.72 0.72 0.75 1"/>
    <material name="finger" rgba="0.25 0.25 0.28 1"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" castshadow="false" pos="0 0 2" dir="0.2 0.3 -1"
           diffuse="0.5 0.5 0.5"/>
    <camera name="front" pos="0 -0.52 0.72" xyaxes="1 0 0 0 0.8 0.6" fovy="45"/>
    <camera name="top" pos="0 0 0.78" xyaxes="1 0 0 0 1 0" fovy="40"/>
    <geom name="floor" type="plane" size="1 1 0.05" material="floor" friction="0.9 0.02 0.001"/>
    {"".join(walls)}
    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" range="-0.19 0.19" damping="2"/>
      <joint name="hand_y" type="slide" axis="0 1 0" range="-0.19 0.19" damping="2"/>
      <joint name="hand_z" type="slide" axis="0 0 1" range="0.005 0.3" damping="2"/>
      <inertial pos="0 0 0.06" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>
      <geom name="palm" type="box" pos="0 0 0.062" size="0.05 0.014 0.008" material="hand"
            contype="1" conaffinity="1"/>
      <geom name="wrist" type="cylinder" pos="0 0 0.12" size="0.012 0.05" material="hand"
            contype="0" conaffinity="0"/>
      <body name="finger_left" pos="0 0 0" gravcomp="1">
        <joint name="finger_left" type="slide" axis="1 0 0" range="0 {FINGER_OPEN}" damping="1"/>
        <inertial pos="0.006 0 0.03" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
        <geom name="finger_left" type="box" pos="0.006 0 0.03" size="0.006 0.012 0.028"
              material="finger" friction="1.2 0.02 0.001"/>
      </body>
      <body name="finger_right" pos="0 0 0" gravcomp="1">
        <joint name="finger_right" type="slide" axis="-1 0 0" range="0 {FINGER_OPEN}" damping="1"/>
        <inertial pos="-0.006 0 0.03" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
        <geom name="finger_right" type="box" pos="-0.006 0 0.03" size="0.006 0.012 0.028"
              material="finger" friction="1.2 0.02 0.001"/>
      </body>
    </body>
    {objects}
  </worldbody>
  <actuator>
    <position name="hand_x" joint="hand_x" kp="400" kv="26" ctrlrange="-0.19 0.19"/>
    <position name="hand_y" joint="hand_y" kp="400" kv="26" ctrlrange="-0.19 0.19"/>
    <position name="hand_z" joint="hand_z" kp="400" kv="26" ctrlrange="0.005 0.3"/>
    <position name="finger_left" joint="finger_left" kp="60" kv="2" ctrlrange="0 {FINGER_OPEN}"/>
    <position name="finger_right" joint="finger_right" kp="60" kv="2" ctrlrange="0 {FINGER_OPEN}"/>
  </actuator>
</mujoco>
"""


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class TabletopPushEnv(gym.Env):
    """Gymnasium environment; observations are state vectors (images come from a renderer, see `SimEnv`).

    Observation: [fingertip xyz, gripper opening in [0, 1], then per slot xyz and an active flag].
    """

    metadata = {"render_modes": [], "render_fps": CONTROL_HZ}
    ee_step = EE_STEP
    workspace_low = WORKSPACE_LOW
    workspace_high = WORKSPACE_HIGH
    fps = CONTROL_HZ
    default_camera = "front"

    def __init__(
        self,
        num_objects: int | tuple[int, int] | list[int] = (1, 3),
        shapes: tuple[str, ...] | list[str] = SHAPES,
    ) -> None:
        lo, hi = (num_objects, num_objects) if isinstance(num_objects, int) else tuple(num_objects)
        if not 1 <= lo <= hi <= NUM_SLOTS:
            raise GhvaeError(f"num_objects must lie in 1..{NUM_SLOTS}, got {num_objects!r}")
        unknown = [s for s in shapes if s not in SHAPES]
        if unknown or not shapes:
            raise GhvaeError(f"unknown shapes {unknown}; choose from {list(SHAPES)}")
        self.num_objects_range = (int(lo), int(hi))
        self.shapes = tuple(shapes)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf())
        self.data = mujoco.MjData(self.model)
        self.substeps = round(1.0 / (CONTROL_HZ * self.model.opt.timestep))
        m = self.model
        self._hand_qpos = np.array([m.joint(n).qposadr[0] for n in ("hand_x", "hand_y", "hand_z")])
        self._finger_qpos = np.array([m.joint(n).qposadr[0] for n in ("finger_left", "finger_right")])
        self._slot_bodies = [m.body(f"object{i}").id for i in range(NUM_SLOTS)]
        self._slot_qpos = [m.joint(m.body_jntadr[b]).qposadr[0] for b in self._slot_bodies]
        self._shape_geoms = {
            (i, shape): [m.geom(f"object{i}_{shape}{k}").id for k in range(len(_SHAPE_GEOMS[shape]))]
            for i in range(NUM_SLOTS)
            for shape in SHAPES
        }
        # Scene: per slot [active, shape index, r, g, b]; all slots start parked.
        self._scene = np.zeros((NUM_SLOTS, 5))
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4 + 4 * NUM_SLOTS,), np.float32)
        self.set_scene_vector(self._scene.ravel())
        mujoco.mj_forward(self.model, self.data)

    # -- scene (model fields) ---------------------------------------------------------------------

    @property
    def scene_size(self) -> int:
        return NUM_SLOTS * 5

    def scene_vector(self) -> np.ndarray:
        return self._scene.ravel().copy()

    def set_scene_vector(self, vector: np.ndarray) -> None:
        """Apply a scene: enable the chosen shape's geoms and colour per slot, park the unused slots."""
        scene = np.asarray(vector, dtype=np.float64).reshape(NUM_SLOTS, 5)
        m = self.model
        for slot in range(NUM_SLOTS):
            active = scene[slot, 0] > 0.5
            chosen = SHAPES[int(round(scene[slot, 1]))] if active else None
            for shape in SHAPES:
                on = shape == chosen
                for g in self._shape_geoms[(slot, shape)]:
                    m.geom_group[g] = 0 if on else HIDDEN_GROUP
                    m.geom_contype[g] = 1 if on else 0
                    m.geom_conaffinity[g] = 1 if on else 0
                    if on:
                        m.geom_rgba[g, :3] = scene[slot, 2:5]
            body = self._slot_bodies[slot]
            m.body_gravcomp[body] = 0.0 if active else 1.0
            # The compiler ORs geom contype/conaffinity into per-body masks that prune collision pairs
            # early, so they must follow the geoms.
            m.body_contype[body] = 1 if active else 0
            m.body_conaffinity[body] = 1 if active else 0
        self._scene = scene.copy()

    def active_objects(self) -> list[str]:
        return [f"object{i}" for i in range(NUM_SLOTS) if self._scene[i, 0] > 0.5]

    def object_names(self) -> list[str]:
        return [f"object{i}" for i in range(NUM_SLOTS)]

    # -- gymnasium API ----------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        count = int(rng.integers(self.num_objects_range[0], self.num_objects_range[1] + 1))
        scene = np.zeros((NUM_SLOTS, 5))
        positions: list[np.ndarray] = []
        for slot in range(count):
            shape = SHAPES.index(self.shapes[int(rng.integers(len(self.shapes)))])
            colour = np.clip(PALETTE[int(rng.integers(len(PALETTE)))] + rng.uniform(-0.06, 0.06, 3), 0, 1)
            scene[slot] = [1.0, shape, *colour]
            for _ in range(200):  # rejection sampling for non-overlapping objects
                xy = rng.uniform(-0.13, 0.13, 2)
                if all(np.linalg.norm(xy - p) > 0.09 for p in positions):
                    break
            positions.append(xy)
            q = self._slot_qpos[slot]
            d.qpos[q : q + 3] = [xy[0], xy[1], OBJECT_HALF_HEIGHT]
            d.qpos[q + 3 : q + 7] = _yaw_quat(float(rng.uniform(-np.pi, np.pi)))
        for slot in range(count, NUM_SLOTS):
            q = self._slot_qpos[slot]
            d.qpos[q : q + 3] = [slot * 0.5 + 3.0, 0.0, PARK_Z]
            d.qpos[q + 3 : q + 7] = [1.0, 0.0, 0.0, 0.0]
        self.set_scene_vector(scene.ravel())
        hand = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.12, 0.2)])
        d.qpos[self._hand_qpos] = hand
        d.qpos[self._finger_qpos] = FINGER_OPEN
        d.ctrl[:3] = hand
        d.ctrl[3:5] = FINGER_OPEN
        mujoco.mj_forward(m, d)
        return self._obs(), {}

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (4,):
            raise GhvaeError(
                f"tabletop-push takes a 4-D action [dx, dy, dz, gripper], got shape {action.shape}"
            )
        if not np.all(np.isfinite(action)):
            raise GhvaeError(f"the action must be finite, got {action}")
        m, d = self.model, self.data
        move = np.clip(action[:3], -1.0, 1.0) * EE_STEP
        d.ctrl[:3] = np.clip(d.qpos[self._hand_qpos] + move, WORKSPACE_LOW, WORKSPACE_HIGH)
        d.ctrl[3:5] = 0.0 if action[3] > 0 else FINGER_OPEN
        mujoco.mj_step(m, d, nstep=self.substeps)
        mujoco.mj_forward(m, d)  # derived quantities (xpos) now match the new state, for rendering
        return self._obs(), 0.0, False, False, {}

    # -- state views ------------------------------------------------------------------------------

    def ee_state(self) -> np.ndarray:
        """Fingertip centre xyz and the gripper opening in [0, 1] (1 = fully open)."""
        pos = self.data.qpos[self._hand_qpos]
        opening = float(np.mean(self.data.qpos[self._finger_qpos])) / FINGER_OPEN
        return np.array([*pos, np.clip(opening, 0.0, 1.0)], dtype=np.float32)

    def _obs(self) -> np.ndarray:
        parts = [self.ee_state()]
        for slot in range(NUM_SLOTS):
            q = self._slot_qpos[slot]
            parts.append(np.array([*self.data.qpos[q : q + 3], self._scene[slot, 0]], dtype=np.float32))
        return np.concatenate(parts).astype(np.float32)


GYM_ID = "ghvae/TabletopPush-v0"
if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="ghvae.envs.tabletop:TabletopPushEnv")
