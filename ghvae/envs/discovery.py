"""Finding, in a MuJoCo model nobody described to us, the parts the scripted policies need.

A gymnasium environment we have never seen says nothing about which body is its end effector, which
bodies are objects, where the table is or how far an action moves the hand. The scripted policies
(`ghvae.data.policies`) need all four, so `GymBackend` looks for them in the model and its motion:

- objects: the free-joint bodies, except a hand that is itself free and held by a mocap weld;
- end effector: the body welded to the one mocap body (the physical hand), else that mocap body;
- step size: the end effector's motion per unit of each translation action, probed from a reset state,
  and only where action i moves it along world axis i (a Cartesian [dx, dy, dz, gripper] action);
- workspace: the top face of what the objects rest on (a ray cast down from each, over a few resets),
  inside the nearest fixed geoms beside them (a bin's walls: rays cast along x and y at their height)
  and within `REACH` of where they appear, from just above that face to `WORKSPACE_HEIGHT` over it.

Each can be named instead (`make_env` keywords `objects`, `ee_body` / `ee_site`, `ee_step`,
`workspace`); what could not be found is kept as a sentence naming the keyword that supplies it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from ghvae.envs.base import STATE_SPEC, EnvError, free_joint_bodies

WORKSPACE_RESETS = 4  # resets (seeds 0..3) over which objects and their support are observed
REACH = 0.15  # metres the workspace extends past the box spanned by the objects' reset positions
EDGE_MARGIN = 0.02  # metres the workspace keeps inside the support's edges
FLOOR_CLEARANCE = 0.005  # metres the end effector's lowest target stays above the support
WORKSPACE_HEIGHT = 0.25  # metres above the support the workspace reaches
PROBE_STEPS = 2  # steps per probe action (a servo-driven hand lags on the first)
MIN_MOTION = 1e-4  # metres per unit action below which an axis does not move the end effector
OFF_AXIS = 0.5  # largest off-axis motion, as a share of the on-axis motion, of a Cartesian action


@dataclass
class EndEffector:
    kind: str  # "body" or "site"
    id: int
    name: str

    def position(self, data: mujoco.MjData) -> np.ndarray:
        return (data.xpos if self.kind == "body" else data.site_xpos)[self.id]


@dataclass
class Parts:
    """What was found or named; `problems` says, per missing part, why and how to name it."""

    objects: list[str]
    ee: EndEffector | None
    ee_step: float | None = None
    workspace: tuple[np.ndarray, np.ndarray] | None = None
    problems: list[str] = field(default_factory=list)


def _names(model: mujoco.MjModel, kind: str) -> list[str]:
    count = model.nbody if kind == "body" else model.nsite
    getter = model.body if kind == "body" else model.site
    return [getter(i).name for i in range(count)]


def _mocap_bodies(model: mujoco.MjModel) -> list[int]:
    return [b for b in range(model.nbody) if model.body_mocapid[b] >= 0]


def mocap_held_bodies(model: mujoco.MjModel) -> list[int]:
    """Bodies tied to a mocap body by a weld or connect equality: what a mocap target drives."""
    held = []
    objtype = getattr(model, "eq_objtype", np.full(model.neq, int(mujoco.mjtObj.mjOBJ_BODY)))
    kinds = (int(mujoco.mjtEq.mjEQ_WELD), int(mujoco.mjtEq.mjEQ_CONNECT))
    for i in range(model.neq):
        if int(model.eq_type[i]) not in kinds:
            continue
        pair = [int(model.eq_obj1id[i]), int(model.eq_obj2id[i])]
        if int(objtype[i]) == int(mujoco.mjtObj.mjOBJ_SITE):
            pair = [int(model.site_bodyid[s]) for s in pair]
        for a, b in (pair, pair[::-1]):
            if model.body_mocapid[a] >= 0 and model.body_mocapid[b] < 0:
                held.append(b)
    return sorted(set(held))


def find_end_effector(
    model: mujoco.MjModel, ee_body: str | None, ee_site: str | None
) -> tuple[EndEffector | None, str | None]:
    """The named body or site, else the one mocap-held body, else the one mocap body; (None, why)."""
    if ee_body is not None and ee_site is not None:
        raise EnvError(f"name the end effector once: ee_body={ee_body!r} or ee_site={ee_site!r}, not both")
    for kind, name in (("body", ee_body), ("site", ee_site)):
        if name is None:
            continue
        try:
            index = (model.body if kind == "body" else model.site)(name).id
        except KeyError:
            raise EnvError(
                f"ee_{kind} {name!r} is not in the model; its {kind} names are {_names(model, kind)}"
            ) from None
        return EndEffector(kind, index, name), None
    held, mocap = mocap_held_bodies(model), _mocap_bodies(model)
    if len(held) == 1:
        return EndEffector("body", held[0], model.body(held[0]).name), None
    if not held and len(mocap) == 1:
        return EndEffector("body", mocap[0], model.body(mocap[0]).name), None
    found = (
        f"bodies {[model.body(b).name for b in held]} are held by mocap bodies"
        if held
        else f"it has {len(mocap)} mocap bodies {[model.body(b).name for b in mocap]}"
    )
    return None, (
        f"no end effector found ({found}; one mocap body, or one body welded to one, is what is looked "
        f"for): name it with ee_body=NAME or ee_site=NAME; its bodies are {_names(model, 'body')}"
    )


def find_objects(model: mujoco.MjModel, names: list[str] | None, ee: EndEffector | None) -> list[str]:
    """The named bodies, else the free-joint bodies that are not the hand (mocap-held, or the end
    effector's own free root)."""
    if names is not None:
        bodies = _names(model, "body")
        unknown = [n for n in names if n not in bodies]
        if unknown or not isinstance(names, list):
            raise EnvError(
                f"objects {unknown or names!r} are not bodies of the model; its bodies are {bodies}"
            )
        return list(names)
    hand = {model.body(b).name for b in mocap_held_bodies(model)}
    if ee is not None:
        body = ee.id if ee.kind == "body" else int(model.site_bodyid[ee.id])
        hand.add(model.body(int(model.body_rootid[body])).name)
    return [name for name in free_joint_bodies(model) if name not in hand]


def _support_below(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> tuple[int, float] | None:
    """The geom straight below a body's origin and the height of its surface there."""
    geom = np.array([-1], dtype=np.int32)
    origin = data.xpos[body].astype(np.float64)
    distance = mujoco.mj_ray(model, data, origin, np.array([0.0, 0.0, -1.0]), None, 1, body, geom)
    if distance < 0 or geom[0] < 0:
        return None
    return int(geom[0]), float(origin[2] - distance)


def _walls_around(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> np.ndarray:
    """[low x, low y, high x, high y]: the nearest fixed geom (a bin's wall) along -x, -y, +x, +y from a
    body's origin, at its height (+-inf where there is none)."""
    bounds = np.array([-np.inf, -np.inf, np.inf, np.inf])
    origin = data.xpos[body].astype(np.float64)
    geom = np.array([-1], dtype=np.int32)
    for k, direction in enumerate(([-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0])):
        vec = np.array([*direction, 0.0])
        distance = mujoco.mj_ray(model, data, origin, vec, None, 1, body, geom)
        hit = int(model.geom_bodyid[geom[0]]) if distance >= 0 and geom[0] >= 0 else None
        if hit is not None and model.body_weldid[hit] == 0 and model.body_mocapid[hit] < 0:
            bounds[k] = origin[k % 2] + distance * direction[k % 2]
    return bounds


def _geom_box(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> tuple[np.ndarray, np.ndarray]:
    """World-axis-aligned bounds of a geom (an infinite plane stays huge)."""
    centre, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    corners = data.geom_xpos[geom] + (centre + signs * half) @ data.geom_xmat[geom].reshape(3, 3).T
    return corners.min(axis=0), corners.max(axis=0)


def find_workspace(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    objects: list[str],
    reset: Callable[[int], Any],
) -> tuple[tuple[np.ndarray, np.ndarray] | None, str | None]:
    """The box above the objects' support (see the module docstring), observed over a few resets."""
    positions, surfaces, supports = [], [], set()
    lows, highs, walls = [], [], []
    for seed in range(WORKSPACE_RESETS):
        reset(seed)
        mujoco.mj_forward(model, data)
        for name in objects:
            body = model.body(name).id
            below = _support_below(model, data, body)
            if below is None:
                continue
            geom, surface = below
            positions.append(data.xpos[body][:2].copy())
            surfaces.append(surface)
            walls.append(_walls_around(model, data, body))
            if geom not in supports:
                supports.add(geom)
                low, high = _geom_box(model, data, geom)
                lows.append(low[:2])
                highs.append(high[:2])
    if not positions:
        return None, (
            f"no surface found below objects {objects} after a reset: name the end effector's reachable "
            "box with workspace=[[x0, y0, z0], [x1, y1, z1]] (metres, world frame)"
        )
    spread, walls = np.array(positions), np.array(walls)
    low_xy = np.maximum.reduce(
        [
            spread.min(axis=0) - REACH,
            np.min(lows, axis=0) + EDGE_MARGIN,
            walls[:, :2].max(axis=0) + EDGE_MARGIN,
        ]
    )
    high_xy = np.minimum.reduce(
        [
            spread.max(axis=0) + REACH,
            np.max(highs, axis=0) - EDGE_MARGIN,
            walls[:, 2:].min(axis=0) - EDGE_MARGIN,
        ]
    )
    if np.any(high_xy <= low_xy):
        return None, (
            "the surface below the objects leaves no room to move them: name the end effector's reachable "
            "box with workspace=[[x0, y0, z0], [x1, y1, z1]]"
        )
    floor = float(np.median(surfaces))
    return (
        np.array([*low_xy, floor + FLOOR_CLEARANCE]),
        np.array([*high_xy, floor + WORKSPACE_HEIGHT]),
    ), None


def probe_ee_step(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    ee: EndEffector,
    step: Callable[[np.ndarray], Any],
    low: np.ndarray,
    high: np.ndarray,
) -> tuple[float | None, str | None]:
    """Metres the end effector moves per unit of translation action per step, from the current state
    (restored afterwards), or why the action is not a Cartesian [dx, dy, dz, gripper].

    Each axis is pushed both ways (a hand resting on a limit moves only one way); the largest per-axis
    motion is the step size, so a proportional controller undershoots on a slower axis, never overshoots.
    """
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
    mujoco.mj_getState(model, data, state, STATE_SPEC)
    rates = []
    try:
        for axis in range(3):
            best = np.zeros(3)
            for sign in (1.0, -1.0):
                mujoco.mj_setState(model, data, state, STATE_SPEC)
                mujoco.mj_forward(model, data)
                action = np.clip(np.zeros(len(low)), low, high).astype(np.float32)
                value = float(np.clip(sign, low[axis], high[axis]))
                if abs(value) < 1e-6:
                    continue
                action[axis] = value
                start = ee.position(data).copy()
                for _ in range(PROBE_STEPS):
                    step(action)
                mujoco.mj_forward(model, data)
                motion = (ee.position(data) - start) / (value * PROBE_STEPS)
                if abs(motion[axis]) > abs(best[axis]):
                    best = motion
            on = best[axis]
            off = np.linalg.norm(np.delete(best, axis))
            if on < MIN_MOTION or off > OFF_AXIS * on:
                return None, (
                    f"action {axis} moves the end effector {ee.name!r} by {np.round(best, 4).tolist()} m per "
                    f"unit, not along world axis {'xyz'[axis]}: the scripted policies need a Cartesian "
                    "[dx, dy, dz, gripper] action (if it is one, name the step with ee_step=METRES per unit)"
                )
            rates.append(float(on))
    finally:
        mujoco.mj_setState(model, data, state, STATE_SPEC)
        mujoco.mj_forward(model, data)
    return max(rates), None


def check_workspace(value: Any) -> tuple[np.ndarray, np.ndarray]:
    """A named workspace as (low, high), refused unless it is two xyz corners with low < high."""
    box = np.asarray(value, dtype=np.float64) if isinstance(value, list | tuple) else None
    if box is None or box.shape != (2, 3) or not np.all(box[0] < box[1]):
        raise EnvError(
            f"workspace must be [[x0, y0, z0], [x1, y1, z1]] with x0 < x1, y0 < y1, z0 < z1 (metres), got "
            f"{value!r}"
        )
    return box[0].copy(), box[1].copy()


def check_ee_step(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise EnvError(f"ee_step must be a positive number of metres per unit action, got {value!r}")
    return float(value)
