"""`ghvae collect`: LeRobot datasets from MuJoCo, exact replay, determinism, appends, planning tasks."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from ghvae.data import collect as collect_module
from ghvae.data import episodes as episodes_module
from ghvae.data.collect import PHYSICS_KEY, collect_dataset
from ghvae.data.episodes import EpisodeSpec, episode_generators, frame_digest, run_episode
from ghvae.data.frame_cache import decode_all
from ghvae.data.lerobot_io import open_layout, read_columns
from ghvae.data.meta import read_meta
from ghvae.data.policies import BEHIND, REGION_MARGIN, GoalPolicy, NoFeasiblePush
from ghvae.data.tasks import episode_moved, load_tasks
from ghvae.data.writer import APPEND_JOURNAL, LeRobotWriter, classify_target
from ghvae.envs import make_env
from ghvae.envs.tabletop import WORKSPACE_HIGH, WORKSPACE_LOW
from ghvae.errors import DataError

# one worker for the whole file (make test runs pytest-xdist): its module fixture is built once
pytestmark = pytest.mark.xdist_group("test_collect")

os.environ.setdefault("MUJOCO_GL", "egl")
STEPS = 6
KEYS = ["action", "observation.state", PHYSICS_KEY, "observation.render_digest", "observation.object_poses"]


def _snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and ".ghvae-cache" not in p.parts
    }


def _frames(root: Path) -> np.ndarray:
    layout = open_layout(root)
    out = np.zeros((layout.num_frames, 3, 64, 64), np.uint8)
    decode_all(layout, layout.image_keys()[0], (64, 64), out, progress=False)
    return out


@pytest.fixture(scope="module")
def appended(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """3 episodes, then 2 appended (same seed), with a snapshot of the files before the append."""
    root = tmp_path_factory.mktemp("collect") / "tabletop"
    first = collect_dataset("tabletop-push", root, episodes=3, steps=STEPS, seed=0, progress=False)
    before = _snapshot(root)
    second = collect_dataset("tabletop-push", root, episodes=2, steps=STEPS, seed=0, progress=False)
    return {"root": root, "first": first, "second": second, "before": before}


def test_dataset_loads_with_lerobot(appended: dict) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = appended["root"]
    dataset = LeRobotDataset("ghvae/tabletop", root=root, video_backend="pyav")
    assert dataset.num_episodes == 5 and dataset.num_frames == 5 * (STEPS + 1) and dataset.fps == 10
    features = dataset.features
    for key in ("observation.images.front", *KEYS, "observation.object_mask"):
        assert key in features, key
    assert features["observation.images.front"]["dtype"] == "video"
    assert features[PHYSICS_KEY]["dtype"] == "float64"
    item = dataset[STEPS + 2]
    assert item["observation.images.front"].shape == (3, 64, 64)
    assert item["action"].shape == (4,) and item["observation.state"].shape == (4,)
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 1
    meta = read_meta(root)
    assert meta["env"] == "tabletop-push" and meta["env_kwargs"] == {"resolution": 64, "camera": "front"}
    assert [r["first_episode"] for r in meta["runs"]] == [0, 3]
    assert appended["second"].first_episode == 3 and appended["second"].dataset_episodes == 5


def test_append_does_not_rewrite_existing_files(appended: dict) -> None:
    after = _snapshot(appended["root"])
    updated = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/ghvae.json"}
    rewritten = [p for p, digest in appended["before"].items() if p not in updated and after.get(p) != digest]
    assert rewritten == []
    assert len(after) > len(appended["before"])  # new data, video and episode-metadata files
    assert not (appended["root"] / APPEND_JOURNAL).exists()


def test_restored_states_render_the_stored_frames_exactly(appended: dict) -> None:
    root = appended["root"]
    cols = read_columns(open_layout(root), [PHYSICS_KEY, "observation.render_digest"])
    assert cols[PHYSICS_KEY].dtype == np.float64
    decoded = _frames(root)
    meta = read_meta(root)
    with make_env(meta["env"], **meta["env_kwargs"]) as env:
        for t, (state, digest) in enumerate(
            zip(cols[PHYSICS_KEY], cols["observation.render_digest"], strict=True)
        ):
            env.set_physics_state(state)
            frame = env.render_frame()
            assert frame_digest(frame) == digest, f"frame {t}"
            # the stored video is lossy but shows the same picture
            assert np.abs(frame.transpose(2, 0, 1).astype(int) - decoded[t]).mean() < 8


def test_same_seed_same_content_for_any_worker_count(appended: dict, tmp_path: Path) -> None:
    """5 episodes in one go with 2 worker processes == 3 episodes then 2 appended, in one process."""
    other = tmp_path / "two-workers"
    report = collect_dataset(
        "tabletop-push", other, episodes=5, steps=STEPS, seed=0, workers=2, progress=False
    )
    assert report.workers == 2 and report.frames == 5 * (STEPS + 1)
    a, b = read_columns(open_layout(appended["root"]), KEYS), read_columns(open_layout(other), KEYS)
    for key in KEYS:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    np.testing.assert_array_equal(_frames(appended["root"]), _frames(other))
    different = tmp_path / "other-seed"
    collect_dataset("tabletop-push", different, episodes=1, steps=STEPS, seed=1, progress=False)
    c = read_columns(open_layout(different), [PHYSICS_KEY])
    assert not np.array_equal(c[PHYSICS_KEY][0], a[PHYSICS_KEY][0])


def test_metaworld_collection_replays_exactly(tmp_path: Path) -> None:
    root = tmp_path / "push"
    report = collect_dataset("metaworld/push-v3", root, episodes=1, steps=3, seed=0, progress=False)
    assert report.frames == 4
    meta = read_meta(root)
    assert meta["camera"] == "corner2" and meta["object_names"] == ["obj"]
    cols = read_columns(open_layout(root), [PHYSICS_KEY, "observation.render_digest"])
    with make_env(meta["env"], **meta["env_kwargs"]) as env:
        for state, digest in zip(cols[PHYSICS_KEY], cols["observation.render_digest"], strict=True):
            env.set_physics_state(state)
            assert frame_digest(env.render_frame()) == digest


def test_explore_policy_moves_objects_more_than_uniform_actions(explore_and_uniform_shares) -> None:
    """The bias matters: most explore episodes move an object; uniform random actions rarely do."""
    with make_env("tabletop-push") as env:
        explore_share, uniform_share = explore_and_uniform_shares(env, 16)
    assert explore_share >= 0.5 and explore_share > uniform_share + 0.25, (explore_share, uniform_share)


def test_the_planning_calibration_replays_exploration_and_records_a_given_datasets_statistics(
    tmp_path: Path,
) -> None:
    from ghvae.data.calibration import dataset_action_stats, exploration_action_stats, read_calibration

    explore = tmp_path / "explore"
    collect_dataset("tabletop-push", explore, 6, steps=5, seed=3, resolution=32, progress=False)
    env = make_env("tabletop-push", resolution=32)
    try:
        replayed = exploration_action_stats(env, episodes=6, steps=5, seed=3)
    finally:
        env.close()
    stored = dataset_action_stats(explore)  # what --action-stats DATASET gives: its training split
    np.testing.assert_allclose(replayed["mean"], stored["mean"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(replayed["std"], stored["std"], rtol=0, atol=1e-12)

    goals = tmp_path / "goals"
    collect_dataset(
        "tabletop-push", goals, 1, policy="goal", resolution=32, progress=False, action_stats=explore
    )
    record = read_calibration(goals)
    assert (
        record["action_stats"]["mean"] == stored["mean"] and str(explore) in record["action_stats"]["source"]
    )
    collect_dataset("tabletop-push", goals, 1, policy="goal", resolution=32, progress=False)  # an append
    assert read_calibration(goals) == record  # keeps the record; nothing recomputed
    assert read_calibration(explore) is None  # exploration data has no planning record

    with pytest.raises(DataError, match="--action-stats .* with --policy goal"):
        collect_dataset("tabletop-push", tmp_path / "x", 1, progress=False, action_stats=explore)


def test_goal_episodes_are_planning_tasks(tmp_path: Path) -> None:
    root = tmp_path / "goals"
    report = collect_dataset(
        "tabletop-push", root, episodes=3, steps=20, seed=0, policy="goal", progress=False
    )
    assert report.moved_share == 1.0 and read_meta(root)["moved_share"] == pytest.approx(report.moved_share)
    tasks = load_tasks(root)
    assert len(tasks) == 3
    layout = open_layout(root)
    cols = read_columns(
        layout, ["observation.object_poses", "observation.render_digest", "observation.state"]
    )
    names = read_meta(root)["object_names"]
    for task in tasks:
        assert task.start_state.dtype == np.float64 and task.goal_image.dtype == np.uint8
        assert task.goal_image.shape == (64, 64, 3) and task.env == "tabletop-push"
        info = layout.episodes[task.episode_index]
        assert task.moved_objects and set(task.goal_positions) == set(task.moved_objects)
        last = cols["observation.object_poses"][info.stop - 1].reshape(len(names), 7)
        for name, pos in task.goal_positions.items():
            np.testing.assert_allclose(pos, last[names.index(name), :3])
            assert np.linalg.norm(pos - task.start_positions[name]) > 0.01
        # The recorded push starts in contact range: fingertips at table height, just behind the object
        # on its far side from the camera (front camera at -y), and ends with the object 4+ cm along.
        pushed = max(
            task.moved_objects, key=lambda n: np.linalg.norm(task.goal_positions[n] - task.start_positions[n])
        )
        start, push = task.start_positions[pushed], task.goal_positions[pushed] - task.start_positions[pushed]
        hand = cols["observation.state"][info.start][:3]
        assert hand[2] < 0.04 and np.linalg.norm(hand[:2] - start[:2]) < 0.09
        region = WORKSPACE_HIGH[:2] - REGION_MARGIN + 0.01  # away from the walls (the bin is centred)
        assert np.all(np.abs(hand[:2]) <= region)
        assert np.linalg.norm(push[:2]) >= 0.04 and push[1] / np.linalg.norm(push[:2]) < -0.3
        with make_env(task.env, **task.env_kwargs) as env:
            env.set_physics_state(task.start_state)
            assert frame_digest(env.render_frame()) == cols["observation.render_digest"][info.start]
        assert episode_moved(root, task.episode_index, 0.01)
        assert not episode_moved(root, task.episode_index, 5.0)


def test_any_moving_episode_can_be_a_task(appended: dict) -> None:
    root = appended["root"]
    assert load_tasks(root) == []  # no goal-policy episodes in an explore dataset
    with pytest.warns(UserWarning, match="moved no object"):
        tasks = load_tasks(root, policy="any", min_distance=0.005)
    for task in tasks:
        assert episode_moved(root, task.episode_index, 0.005)
    with pytest.raises(DataError, match="policy"):
        load_tasks(root, policy="all")


def test_bad_targets_are_refused_and_left_alone(appended: dict, tmp_path: Path) -> None:
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="holds something else"):
        collect_dataset("tabletop-push", other, episodes=1, steps=2, progress=False)
    assert (other / "notes.txt").read_text() == "mine" and len(list(other.iterdir())) == 1

    foreign = tmp_path / "foreign"
    (foreign / "meta").mkdir(parents=True)
    (foreign / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0"}))
    with pytest.raises(DataError, match="not written by ghvae"):
        collect_dataset("tabletop-push", foreign, episodes=1, steps=2, progress=False)

    root = appended["root"]
    before = _snapshot(root)
    with pytest.raises(DataError, match="append only with the same environment"):
        collect_dataset(
            "tabletop-push", root, episodes=1, steps=2, env_kwargs={"num_objects": 1}, progress=False
        )
    with pytest.raises(DataError, match="same environment"):
        collect_dataset("tabletop-push", root, episodes=1, steps=2, resolution=32, progress=False)
    with pytest.raises(DataError, match="--policy"):
        collect_dataset("tabletop-push", root, episodes=1, policy="dance", progress=False)
    with pytest.raises(DataError, match="--episodes"):
        collect_dataset("tabletop-push", root, episodes=0, progress=False)
    assert _snapshot(root) == before


def test_failures_lose_nothing(appended: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    original = run_episode
    calls = {"n": 0}

    def flaky(env, spec):  # noqa: ANN001, ANN202
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("simulated crash in the middle of a collection")
        return original(env, spec)

    monkeypatch.setattr(collect_module, "run_episode", flaky)
    copy = tmp_path / "copy"
    shutil.copytree(appended["root"], copy)
    before = _snapshot(copy)
    with pytest.raises(RuntimeError, match="simulated crash"):
        collect_dataset("tabletop-push", copy, episodes=3, steps=2, progress=False)
    assert _snapshot(copy) == before and not (copy / APPEND_JOURNAL).exists()
    assert len(open_layout(copy).episodes) == 5

    calls["n"] = 0
    fresh = tmp_path / "fresh"
    with pytest.raises(RuntimeError, match="simulated crash"):
        collect_dataset("tabletop-push", fresh, episodes=3, steps=2, progress=False)
    assert not fresh.exists() and not list(tmp_path.glob(".fresh.partial-*"))


def test_an_append_interrupted_by_a_crash_is_undone_on_next_open(appended: dict, tmp_path: Path) -> None:
    copy = tmp_path / "crashed"
    shutil.copytree(appended["root"], copy)
    before = _snapshot(copy)
    writer = LeRobotWriter(
        copy,
        features={},
        fps=10,
        robot_type=None,
        check_existing=lambda m, i: None,
        update_meta=lambda m, f: m,
    )
    assert writer.mode == "append"
    with pytest.raises(DataError, match="another ghvae process is writing"):
        collect_dataset("tabletop-push", copy, episodes=1, steps=2, progress=False)
    writer.release()
    # What a killed append leaves: its journal, a new data file, a rewritten info.json.
    (copy / APPEND_JOURNAL).mkdir()
    shutil.copytree(copy / "meta", copy / APPEND_JOURNAL / "meta", ignore=shutil.ignore_patterns("episodes"))
    (copy / APPEND_JOURNAL / "files.json").write_text(json.dumps(sorted(before)))
    (copy / "data" / "chunk-000" / "file-009.parquet").write_bytes(b"half written")
    (copy / "meta" / "info.json").write_text("{}")
    assert classify_target(copy) == "append"
    assert _snapshot(copy) == before


def test_cli_collect(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ghvae_cli.main import main

    out = tmp_path / "cli"
    assert (
        main(
            [
                "collect",
                "--env",
                "tabletop-push",
                "--episodes",
                "1",
                "--steps",
                "2",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert "wrote 1 explore episodes (3 frames)" in capsys.readouterr().out
    (tmp_path / "file").write_text("x")
    code = main(
        ["collect", "--env", "tabletop-push", "--episodes", "1", "--out", str(tmp_path / "file"), "--quiet"]
    )
    assert code == 2 and "is a file" in capsys.readouterr().err
    code = main(
        ["collect", "--env", "NoSuchEnv-v0", "--episodes", "1", "--out", str(tmp_path / "x"), "--quiet"]
    )
    assert code == 2 and "cannot make environment" in capsys.readouterr().err


def test_goal_pushes_start_and_end_inside_the_objects_region() -> None:
    """Both ends of a goal push keep off the walls: a start pose by a wall leaves the 10 cm palm resting
    on the wall, above the table, and the push misses its object."""
    lo = WORKSPACE_LOW[:2] + REGION_MARGIN
    hi = WORKSPACE_HIGH[:2] - REGION_MARGIN
    redrawn = 0
    with make_env("tabletop-push") as env:
        for seed in range(40):
            env.reset(seed=seed)
            try:
                policy = GoalPolicy(env, np.random.default_rng(seed), steps=12)
            except NoFeasiblePush:  # run_episode draws the next scene
                redrawn += 1
                continue
            obj = env.object_positions()[policy.target_name]
            start = obj[:2] - policy.direction[:2] * BEHIND
            for point in (start, policy.goal[:2]):
                assert np.all(point >= lo - 1e-9) and np.all(point <= hi + 1e-9), (seed, point)
    assert 0 < redrawn <= 8  # about one scene in ten has no feasible push


def test_an_episode_redraws_a_scene_its_policy_cannot_use(monkeypatch: pytest.MonkeyPatch) -> None:
    real, calls, refuse_all = episodes_module.make_policy, [], [False]

    def picky(name: str, env: object, rng: np.random.Generator, steps: int) -> object:
        calls.append(name)
        if len(calls) == 1 or refuse_all[0]:  # the first scene, or every scene, has no feasible push
            raise NoFeasiblePush("no push here")
        return real(name, env, rng, steps)

    monkeypatch.setattr(episodes_module, "make_policy", picky)
    spec = EpisodeSpec(index=0, seed=3, policy="goal", steps=4)
    with make_env("tabletop-push") as env:
        record = run_episode(env, spec)
        assert len(calls) == 2 and record.frames.shape[0] == 5
        reset_seed, _ = episode_generators(spec.seed, spec.index)
        env.reset(seed=reset_seed + 1)  # the episode is the second draw's scene
        active = env.object_mask() > 0.5
        np.testing.assert_allclose(record.poses[0][active, :3], env.object_poses()[active, :3], atol=2e-3)
        refuse_all[0] = True
        with pytest.raises(DataError, match="none of 8 scenes"):
            run_episode(env, spec)
