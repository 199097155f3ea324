"""MuJoCo environments: exact state save/restore, rendering, objects, errors, clean exit."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from ghvae.envs import EnvError, SimEnv, make_env

os.environ.setdefault("MUJOCO_GL", "egl")


def _rollout(env: SimEnv, actions: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    states, frames = [env.get_physics_state()], [env.render_frame()]
    for action in actions:
        env.step(action)
        states.append(env.get_physics_state())
        frames.append(env.render_frame())
    return states, frames


def _check_exact_replay(name: str, steps: int = 6, **kwargs) -> None:
    """Frames rendered from restored states, in a fresh environment, equal the recorded ones pixel for
    pixel, and stepping from a restored state repeats the recorded trajectory bit for bit."""
    rng = np.random.default_rng(0)
    with make_env(name, seed=3, **kwargs) as env:
        actions = rng.uniform(-1, 1, (steps, env.action_dim)).astype(np.float32)
        states, frames = _rollout(env, actions)
    assert len({f.tobytes() for f in frames}) > 1, "the scene should change under random actions"
    with make_env(name, seed=12345, **kwargs) as fresh:
        for state, frame in zip(states, frames, strict=True):
            fresh.set_physics_state(state)
            np.testing.assert_array_equal(fresh.render_frame(), frame)
        fresh.set_physics_state(states[2])
        for k, action in enumerate(actions[2:], start=3):
            fresh.step(action)
            np.testing.assert_array_equal(fresh.get_physics_state(), states[k])
            np.testing.assert_array_equal(fresh.render_frame(), frames[k])


def test_tabletop_basics() -> None:
    with make_env("tabletop-push", seed=0) as env:
        assert env.action_dim == 4 and env.fps == 10
        np.testing.assert_array_equal(env.action_low, -1)
        frame = env.render_frame()
        assert frame.dtype == np.uint8 and frame.shape == (64, 64, 3)
        state = env.get_physics_state()
        assert state.dtype == np.float64 and state.shape == (env.state_size,)
        ee = env.ee_state()
        assert ee.dtype == np.float32 and ee.shape == (4,)
        objects = env.object_positions()
        assert 1 <= len(objects) <= 3 and set(objects) <= set(env.object_names)
        for pos in objects.values():
            assert pos.shape == (3,) and abs(pos[2] - 0.025) < 0.005  # resting on the bin floor
        assert env.make_kwargs == {"resolution": 64, "camera": "front"}
        _, reward, terminated, truncated, info = env.step(np.array([1.0, 0, 0, 1.0], np.float32))
        assert env.ee_state()[0] > ee[0] + 0.02  # moved right by most of one 4 cm step
        assert isinstance(info, dict) and not terminated and not truncated


def test_tabletop_reset_is_seeded_and_varies() -> None:
    with make_env("tabletop-push") as env:
        env.reset(seed=7)
        a = env.get_physics_state()
        env.reset(seed=8)
        b = env.get_physics_state()
        env.reset(seed=7)
        np.testing.assert_array_equal(env.get_physics_state(), a)
        assert not np.array_equal(a, b)
        scenes = set()
        for seed in range(12):
            env.reset(seed=seed)
            scenes.add(tuple(env.backend.env.scene_vector().round(3)))
        counts = {sum(1 for i in range(3) if s[5 * i] > 0.5) for s in scenes}
        assert counts == {1, 2, 3}, "1-3 objects across resets"


def test_tabletop_exact_replay() -> None:
    _check_exact_replay("tabletop-push", steps=8)


def test_tabletop_scene_is_part_of_the_state() -> None:
    """Restoring a 3-object state into an env reset to 1 object brings back all three (model fields)."""
    with make_env("tabletop-push") as env:

        def count(seed: int) -> int:
            env.reset(seed=seed)
            return len(env.object_positions())

        env.reset(seed=next(s for s in range(50) if count(s) == 3))
        state, frame = env.get_physics_state(), env.render_frame()
        env.reset(seed=next(s for s in range(50) if count(s) == 1))
        env.set_physics_state(state)
        assert len(env.object_positions()) == 3
        np.testing.assert_array_equal(env.render_frame(), frame)


def test_tabletop_cameras_and_resolution() -> None:
    with make_env("tabletop-push", seed=1, camera="top", resolution=32) as top:
        frame = top.render_frame()
        assert frame.shape == (32, 32, 3) and top.camera == "top"
    with pytest.raises(EnvError, match="choose one of"):
        make_env("tabletop-push", camera="nope")


def test_metaworld_push_exact_replay_and_success() -> None:
    _check_exact_replay("metaworld/push-v3", steps=4)
    with make_env("metaworld/push-v3", seed=0) as env:
        assert env.action_dim == 4 and env.fps == 10 and env.object_names == ["obj"]
        _, _, _, _, info = env.step(np.zeros(4, np.float32))
        assert "success" in info
        assert env.render_frame().shape == (64, 64, 3)
        assert env.ee_state().shape == (4,)


def test_metaworld_goal_marker_is_restored_in_a_fresh_env() -> None:
    """The push goal is a visible site that reset() moves in the model: part of the saved state."""
    with make_env("metaworld/push-v3", seed=5) as env:
        state, frame = env.get_physics_state(), env.render_frame()
        goal = env.model.site("goal").pos.copy()
    with make_env("metaworld/push-v3", seed=6) as other:
        assert not np.allclose(other.model.site("goal").pos, goal)
        other.set_physics_state(state)
        np.testing.assert_array_equal(other.model.site("goal").pos, goal)
        np.testing.assert_array_equal(other.render_frame(), frame)


def test_sweep_into_and_gym_ids() -> None:
    with make_env("metaworld/sweep-into-v3", seed=0, camera="corner2", resolution=48) as env:
        assert env.render_frame().shape == (48, 48, 3)
        state = env.get_physics_state()
        env.step(np.array([0.5, 0.5, -0.5, 1.0], np.float32))
        env.set_physics_state(state)
        assert np.array_equal(env.get_physics_state(), state)
    # Gymnasium's own id, and its module:EnvId form, reach the same Meta-World backend.
    for name in ("Meta-World/MT1", "metaworld:Meta-World/MT1"):
        with make_env(name, env_name="push-v3", seed=0) as env:
            assert type(env.backend).__name__ == "MetaWorldBackend"
            assert env.action_dim == 4 and env.object_names == ["obj"]


def test_generic_gymnasium_env() -> None:
    _check_exact_replay("InvertedPendulum-v5", steps=5)
    with make_env("InvertedPendulum-v5", seed=0, action_repeat=2) as env:
        assert env.action_dim == 1 and env.object_names == [] and env.object_positions() == {}
        assert env.ee_state().shape == (env.model.nq,)
        assert env.fps == pytest.approx(1 / (2 * env.backend.core.dt))


def test_bad_inputs_are_clear_errors() -> None:
    with pytest.raises(EnvError, match="cannot make environment"):
        make_env("NoSuchEnv-v0")
    with pytest.raises(EnvError, match="unknown Meta-World task"):
        make_env("metaworld/no-such-task-v3")
    with pytest.raises(EnvError, match="not MuJoCo-backed"):
        make_env("CartPole-v1")
    with make_env("tabletop-push", seed=0) as env:
        state = env.get_physics_state()
        with pytest.raises(EnvError, match="float64"):
            env.set_physics_state(state.astype(np.float32))
        with pytest.raises(EnvError, match="158|values"):
            env.set_physics_state(state[:-1])
        with pytest.raises(EnvError, match="width 4"):
            env.step(np.zeros(3, np.float32))
        with pytest.raises(EnvError, match="finite"):
            env.step(np.array([np.nan, 0, 0, 0], np.float32))
        np.testing.assert_array_equal(env.get_physics_state(), state)  # nothing changed


def test_close_is_idempotent_and_clean_at_exit() -> None:
    env = make_env("tabletop-push", seed=0)
    env.render_frame()
    env.close()
    env.close()
    with pytest.raises(EnvError, match="closed"):
        env.render_frame()
    # An environment left open renders and exits without EGL errors (contexts closed before EGL's own hook).
    code = (
        "from ghvae.envs import make_env\n"
        "envs = [make_env('tabletop-push', seed=0), make_env('tabletop-push', seed=1, camera='top')]\n"
        "[e.render_frame() for e in envs]\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "EGLError" not in result.stderr and "Traceback" not in result.stderr
