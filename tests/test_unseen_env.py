"""An environment ghvae has never seen, given as `module:EnvId`: its parts are found in the MuJoCo model,
exploration moves its object, goal episodes are planning tasks, and the oracle plans better than random.

The environment (tests/unseen_envs/mocap_box.py) is a free-joint box on a table and a gripper welded to
a mocap body, with names ghvae does not know; tests/ is on sys.path under pytest, so gymnasium imports
the module from the id.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ghvae.data.collect import collect_dataset
from ghvae.data.meta import read_meta
from ghvae.data.tasks import load_tasks
from ghvae.envs import EnvError, make_env
from ghvae.errors import DataError
from ghvae_cli.main import main

# one worker for the whole file (make test runs pytest-xdist): its module fixture is built once
pytestmark = pytest.mark.xdist_group("test_unseen_env")

UNSEEN = "unseen_envs.mocap_box:MocapBox-v0"


def test_parts_are_found_in_the_model() -> None:
    with make_env(UNSEEN, seed=0) as env:
        assert env.scripting_problem is None
        assert env.object_names == ["crate"]  # the claw is a free body too, but the mocap weld holds it
        assert env.ee_names == ["x", "y", "z"]
        np.testing.assert_allclose(env.ee_state(), env.data.body("claw").xpos, atol=1e-6)
        assert env.ee_step == pytest.approx(0.03, rel=0.05)  # the env's STEP, probed from its motion
        low, high = env.workspace
        # The desk's top (0.22 m square at z = 0) less a 2 cm margin; not the ground plane 45 cm below.
        np.testing.assert_allclose(low, [-0.2, -0.2, 0.005], atol=1e-6)
        np.testing.assert_allclose(high, [0.2, 0.2, 0.25], atol=1e-6)
        # Discovery reset and stepped the env; the state a seeded make_env leaves is the seed's own.
        state = env.get_physics_state()
        env.reset(seed=0)
        np.testing.assert_array_equal(env.get_physics_state(), state)
        # The mocap target is part of the state: a fresh env replays the same steps bit for bit.
        actions = np.random.default_rng(0).uniform(-1, 1, (4, 4)).astype(np.float32)
        for action in actions:
            env.step(action)
        end = env.get_physics_state()
    with make_env(UNSEEN, seed=5) as fresh:
        fresh.set_physics_state(state)
        for action in actions:
            fresh.step(action)
        np.testing.assert_array_equal(fresh.get_physics_state(), end)


def test_parts_discovery_cannot_find_are_named() -> None:
    # Our bin as a plain gymnasium id: its hand rides on slide joints, with no mocap body to find.
    with make_env("ghvae/TabletopPush-v0", seed=0) as env:
        assert "ee_body=NAME" in env.scripting_problem and "'hand'" in env.scripting_problem
    with make_env("ghvae/TabletopPush-v0", seed=0, ee_body="hand") as env:
        assert env.scripting_problem is None
        low, high = env.workspace  # the floor is an endless plane: the bin's walls bound it (tabletop's own)
        np.testing.assert_allclose(low[:2], [-0.18, -0.18], atol=1e-6)
        np.testing.assert_allclose(high[:2], [0.18, 0.18], atol=1e-6)
        assert 0.025 < env.ee_step <= 0.04  # a position servo: 4 cm per unit, lagging on the first step
    named = {"objects": ["crate"], "ee_step": 0.02, "workspace": [[-0.1, -0.1, 0], [0.1, 0.1, 0.2]]}
    with make_env(UNSEEN, seed=0, ee_body="claw_left", **named) as env:
        assert env.object_names == ["crate"] and env.ee_step == 0.02
        np.testing.assert_allclose(env.ee_state(), env.data.body("claw_left").xpos, atol=1e-6)
        np.testing.assert_array_equal(env.workspace[1], [0.1, 0.1, 0.2])
        assert env.make_kwargs["ee_body"] == "claw_left"  # recorded, so tasks remake the same env
    with make_env("InvertedPendulum-v5", seed=0) as env:
        problem = env.scripting_problem
        assert "1-D" in problem and "objects=" in problem and "ee_body=" in problem
    for kwargs, message in (
        ({"ee_body": "nope"}, "its body names are"),
        ({"ee_body": "claw", "ee_site": "x"}, "once"),
        ({"objects": ["nope"]}, "not bodies"),
        ({"ee_step": -1}, "ee_step must be"),
        ({"workspace": [[0, 0, 0]]}, "workspace must be"),
    ):
        with pytest.raises(EnvError, match=message):
            make_env(UNSEEN, **kwargs)
    with pytest.raises(EnvError, match="Meta-World environment"):
        make_env("metaworld:Meta-World/MT1", env_name="push-v3", ee_body="hand")


def test_exploration_moves_the_object_more_than_uniform_actions(explore_and_uniform_shares) -> None:
    with make_env(UNSEEN, resolution=32) as env:
        explore_share, uniform_share = explore_and_uniform_shares(env, 12)  # explore 67-83% over seeds 0-2
    assert explore_share >= 0.5 and explore_share > uniform_share + 0.25, (explore_share, uniform_share)


@pytest.fixture(scope="module")
def unseen_goals(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("unseen") / "goals"
    args = ["collect", "--env", UNSEEN, "--policy", "goal", "--episodes", "3", "--steps", "12"]
    assert main([*args, "--seed", "2", "--resolution", "32", "--out", str(root), "--quiet"]) == 0
    return root


def test_goal_episodes_of_an_unseen_env_are_tasks(unseen_goals: Path) -> None:
    meta = read_meta(unseen_goals)
    assert meta["env"] == UNSEEN and meta["object_names"] == ["crate"] and meta["moved_share"] == 1.0
    tasks = load_tasks(unseen_goals)
    assert len(tasks) == 3 and all(t.moved_objects == ["crate"] for t in tasks)
    for task in tasks:
        push = task.goal_positions["crate"] - task.start_positions["crate"]
        assert 0.04 <= np.linalg.norm(push[:2]) <= 0.14


def test_oracle_plans_better_than_random_on_an_unseen_env(unseen_goals: Path, tmp_path: Path) -> None:
    results = {}
    for model in ("oracle", "random"):
        out = tmp_path / f"{model}.json"
        args = [
            "eval",
            "plan",
            "--model",
            model,
            "--tasks",
            str(unseen_goals),
            "--trials",
            "3",
            "--workers",
            "1",
        ]
        assert main([*args, "--samples", "30", "--max-steps", "12", "--out", str(out)]) == 0
        results[model] = json.loads(out.read_text())
    oracle, random = results["oracle"], results["random"]
    # Measured on collection seeds 1-3: oracle 2-3 of 3, random 0-1 of 3; final 1.5-2.9 cm vs 6.6-10.7 cm.
    assert oracle["success_rate"] > random["success_rate"], (oracle, random)
    assert oracle["mean_final_distance"] < random["mean_final_distance"] - 0.02
    assert oracle["mean_final_distance"] < oracle["mean_initial_distance"] - 0.04


def test_goal_collection_refuses_an_env_it_cannot_script_and_says_what_to_name(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="cannot drive InvertedPendulum-v5.*--env-kwarg"):
        collect_dataset("InvertedPendulum-v5", tmp_path / "x", 1, policy="goal", progress=False)
    with pytest.warns(UserWarning, match="random actions only"):
        collect_dataset("InvertedPendulum-v5", tmp_path / "y", 1, steps=2, resolution=16, progress=False)
