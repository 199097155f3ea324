"""MuJoCo environments behind one wrapper, `SimEnv`, made by name with `make_env`.

Names: `tabletop-push` (ours), `metaworld/<task>` (e.g. `metaworld/push-v3`), or any gymnasium id,
including gymnasium's `module:EnvId` form (the module is imported first so it can register the id).
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported, or headless rendering fails

from ghvae.envs.base import EnvError, SimEnv  # noqa: E402

__all__ = ["ENV_NAMES", "EnvError", "SimEnv", "make_env"]

ENV_NAMES = ("tabletop-push", "metaworld/<task>", "<gymnasium id>", "<module>:<EnvId>")
_RENDER_KWARGS = ("antialias", "upright")
GYM_PARTS = ("ee_body", "ee_site", "objects", "ee_step", "workspace")  # named parts of a gymnasium env


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


def make_env(
    name: str,
    *,
    resolution: int = 64,
    camera: str | None = None,
    seed: int | None = None,
    **kwargs: Any,
) -> SimEnv:
    """Make, and reset once with `seed`, the environment `name`.

    Keyword arguments go to the environment, except `antialias` and `upright` (rendering), for
    gymnasium and Meta-World environments `action_repeat`, and for other gymnasium environments the
    parts that `ghvae.envs.discovery` otherwise looks for: `ee_body` or `ee_site` (the end effector),
    `objects` (body names), `ee_step` (metres per unit action) and `workspace` ([[x0, y0, z0],
    [x1, y1, z1]]). `env.make_kwargs` holds what remakes the same environment.
    """
    render = {k: kwargs.pop(k) for k in _RENDER_KWARGS if k in kwargs}
    recorded = _jsonable({**kwargs, **render})
    backend = _make_backend(name, kwargs)
    try:
        env = SimEnv(name, backend, resolution=resolution, camera=camera, make_kwargs={}, **render)
    except BaseException:
        backend.close()
        raise
    env.make_kwargs = {"resolution": resolution, "camera": env.camera, **recorded}
    env.reset(seed=seed)
    return env


def _make_backend(name: str, kwargs: dict[str, Any]) -> Any:
    from ghvae.envs.backends import GymBackend, TabletopBackend, mujoco_core

    if name == "tabletop-push":
        return TabletopBackend(**kwargs)
    from ghvae.envs.metaworld_backend import (
        DEFAULT_REPEAT,
        MetaWorldBackend,
        is_metaworld_env,
        make_metaworld_core,
    )

    if name.startswith("metaworld/"):
        repeat = kwargs.pop("action_repeat", DEFAULT_REPEAT)
        binary = kwargs.pop("binary_gripper", True)
        core = make_metaworld_core(name.split("/", 1)[1], **kwargs)
        return MetaWorldBackend(core, action_repeat=repeat, binary_gripper=binary)

    import gymnasium as gym

    repeat = kwargs.pop("action_repeat", None)
    parts = {k: kwargs.pop(k) for k in GYM_PARTS if k in kwargs}
    binary = kwargs.pop("binary_gripper", True)
    kwargs.setdefault("disable_env_checker", True)  # we step the unwrapped core; its warnings are noise here
    try:
        env = gym.make(name, **kwargs)
    except (gym.error.Error, ModuleNotFoundError, ImportError, TypeError) as error:
        raise EnvError(
            f"cannot make environment {name!r}: {error}. Use 'tabletop-push', 'metaworld/<task>' "
            "(e.g. metaworld/push-v3), or a registered gymnasium id, 'module:EnvId' to import its module "
            "first"
        ) from None
    try:
        core = mujoco_core(env, name)
        if is_metaworld_env(core):
            if parts:
                raise EnvError(
                    f"{name!r} is a Meta-World environment, whose end effector, objects and workspace are "
                    f"known: drop {sorted(parts)}"
                )
            return MetaWorldBackend(
                core, reset_env=env, action_repeat=repeat or DEFAULT_REPEAT, binary_gripper=binary
            )
        return GymBackend(env, name, action_repeat=repeat or 1, **parts)
    except BaseException:
        env.close()
        raise


def check_env_name(name: str) -> None:
    """Refuse a name `make_env` could not make, without making it (plans are checked before they run)."""
    if name == "tabletop-push":
        return
    if name.startswith("metaworld/"):
        from ghvae.envs.metaworld_backend import metaworld_tasks

        task = name.split("/", 1)[1]
        if task not in metaworld_tasks():
            raise EnvError(f"unknown Meta-World task {task!r}; choose one of {metaworld_tasks()}")
        return
    import importlib

    import gymnasium as gym

    module = name.split(":", 1)[0] if ":" in name else None
    try:
        if module is not None:
            importlib.import_module(module)
        gym.spec(name.split(":", 1)[1] if module is not None else name)
    except (gym.error.Error, ImportError) as error:
        raise EnvError(
            f"unknown environment {name!r} ({error}); use 'tabletop-push', 'metaworld/<task>' "
            "(e.g. metaworld/push-v3), a registered gymnasium id, or 'module:EnvId'"
        ) from None
