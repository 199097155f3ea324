"""Planning: planners where the optimum is known, trials on a fake point world and on tabletop-push,
the references (oracle beats random), a tiny checkpoint planning repeatably, and `ghvae eval plan`."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ghvae.data.calibration import (
    CALIBRATED_MAX_STEPS,
    GOAL_STEPS,
    PAPER_MAX_STEPS,
    read_calibration,
    resolve_plan_settings,
)
from ghvae.data.meta import read_meta, write_meta
from ghvae.data.tasks import load_tasks
from ghvae.errors import DataError, GhvaeError
from ghvae.metrics import stderr_of_rate
from ghvae.planning.actions import (
    binary_from_moments,
    distribution_from_stats,
    uniform_distribution,
)
from ghvae.planning.evaluation import (
    PlanSpec,
    _Worker,
    aggregate_trials,
    evaluate_planning,
    trial_schedule,
)
from ghvae.planning.models import (
    CheckpointPredictor,
    ForesightController,
    History,
    RandomController,
    SimulatorOracle,
    image_to_tensor,
)
from ghvae.planning.planners import CEM, PlannerConfig, RandomShooting, l1_cost, make_planner
from ghvae.planning.trial import run_trial
from orchestrator.run_record import resolve_checkpoint

# one worker for the whole file (make test runs pytest-xdist): its module fixture is built once
pytestmark = pytest.mark.xdist_group("test_planning")

BOUNDS = (np.full(4, -1.0), np.full(4, 1.0))


# -- a fake world: a square the action pushes around a 0.4 m arena ---------------------------------
class PointEnv:
    """A dot at (x, y) that each action moves by 4 cm per unit, rendered as a soft blob."""

    action_names = ["dx", "dy", "dz", "gripper"]
    fps = 10.0

    def __init__(self, resolution: int = 32) -> None:
        self.height = self.width = resolution
        self.action_low, self.action_high = BOUNDS[0].astype(np.float32), BOUNDS[1].astype(np.float32)
        self.action_dim = 4
        self.pos = np.zeros(2)
        self.steps = 0
        self.renders = 0

    def reset(self, seed: int | None = None) -> tuple[None, dict]:
        self.pos = np.random.default_rng(seed).uniform(-0.15, 0.15, 2)
        return None, {}

    def step(self, action: np.ndarray) -> tuple[None, float, bool, bool, dict]:
        self.pos = np.clip(self.pos + 0.04 * np.clip(np.asarray(action[:2], np.float64), -1, 1), -0.19, 0.19)
        self.steps += 1
        return None, 0.0, False, False, {"success": float(np.linalg.norm(self.pos - GOAL) < 0.03)}

    def render_frame(self) -> np.ndarray:
        self.renders += 1
        return render_point(self.pos, self.height)

    def get_physics_state(self) -> np.ndarray:
        return self.pos.astype(np.float64).copy()

    def set_physics_state(self, state: np.ndarray) -> None:
        assert state.dtype == np.float64
        self.pos = np.asarray(state, np.float64).copy()

    def object_positions(self) -> dict[str, np.ndarray]:
        return {"dot": np.array([*self.pos, 0.0])}

    def close(self) -> None:
        pass


GOAL = np.array([0.1, -0.08])


def render_point(pos: np.ndarray, resolution: int) -> np.ndarray:
    """A soft blob (sigma 10 cm), so the L1 image cost falls as the dot nears its goal."""
    grid = (np.arange(resolution) + 0.5) / resolution * 0.4 - 0.2
    d2 = (grid[None, :] - pos[0]) ** 2 + (grid[:, None] - pos[1]) ** 2
    blob = (255 * np.exp(-d2 / (2 * 0.1**2))).astype(np.uint8)
    return np.repeat(blob[..., None], 3, axis=2)


@dataclass
class FakeTask:
    episode_index: int
    start_state: np.ndarray
    goal_image: np.ndarray
    goal_positions: dict
    moved_objects: list = field(default_factory=lambda: ["dot"])
    env: str = "point"
    env_kwargs: dict = field(default_factory=dict)


def point_task(index: int, start: np.ndarray, resolution: int = 64) -> FakeTask:
    return FakeTask(
        index, np.asarray(start, np.float64), render_point(GOAL, resolution), {"dot": np.array([*GOAL, 0.0])}
    )


# -- action distribution ----------------------------------------------------------------------------
@pytest.mark.parametrize("values,p", [((-1.0, 1.0), 0.5), ((0.0, 1.0), 0.3), ((-1.0, 1.0), 0.8)])
def test_binary_gripper_is_recovered_from_its_mean_and_std(values: tuple, p: float) -> None:
    samples = np.where(np.random.default_rng(0).random(200_000) < p, values[1], values[0])
    got_values, got_p = binary_from_moments(samples.mean(), samples.std(), values[1])
    assert got_values == pytest.approx(values, abs=0.02)
    assert got_p == pytest.approx(p, abs=0.01)


def test_sampled_actions_follow_the_training_statistics_with_a_binary_gripper() -> None:
    dist = distribution_from_stats([0.1, -0.2, 0.0, 0.0], [0.3, 0.2, 0.1, 1.0], *BOUNDS)
    actions = dist.sample(np.random.default_rng(0), (4000, 10))
    assert actions.shape == (4000, 10, 4) and actions.dtype == np.float32
    assert actions[..., :3].mean((0, 1)) == pytest.approx([0.1, -0.2, 0.0], abs=0.01)
    assert actions[..., :3].std((0, 1)) == pytest.approx([0.3, 0.2, 0.1], abs=0.01)
    assert set(np.unique(actions[..., 3])) == {-1.0, 1.0}
    assert np.all(actions >= -1) and np.all(actions <= 1)
    with pytest.raises(GhvaeError, match="action statistics of width 3"):
        distribution_from_stats([0, 0, 0], [1, 1, 1], *BOUNDS)


# -- planners ---------------------------------------------------------------------------------------
def brightness_rollout(actions: np.ndarray) -> torch.Tensor:
    """Frame t of a sequence is uniformly 0.5 + 0.05 * (sum of the first t+1 dx actions)."""
    level = 0.5 + 0.05 * np.cumsum(actions[..., 0], axis=1)
    return torch.from_numpy(level).float()[..., None, None, None].expand(*level.shape, 3, 4, 4).clamp(0, 1)


def test_random_shooting_executes_the_argmin_prefix_over_sequences_and_lengths() -> None:
    calls = []

    def rollout(actions: np.ndarray) -> torch.Tensor:
        calls.append(actions.copy())
        return brightness_rollout(actions)

    goal = torch.full((3, 4, 4), 0.62)
    planner = RandomShooting(PlannerConfig(), uniform_distribution(*BOUNDS))
    plan = planner.plan(rollout, goal, np.random.default_rng(0))
    assert len(calls) == 1 and calls[0].shape == (140, 10, 4)  # all sequences in one call
    costs = l1_cost(brightness_rollout(calls[0]), goal).numpy()
    b, t = np.unravel_index(np.argmin(costs), costs.shape)
    assert (plan.best_index, plan.best_length) == (b, t + 1)
    np.testing.assert_array_equal(plan.actions, calls[0][b, : t + 1])
    assert plan.cost == pytest.approx(costs.min())
    assert 0.5 + 0.05 * plan.actions[:, 0].sum() == pytest.approx(0.62, abs=0.01)


@pytest.mark.parametrize("min_prefix", [3, 7])
def test_min_prefix_executes_the_best_prefix_among_the_longer_ones(min_prefix: int) -> None:
    calls = []

    def rollout(actions: np.ndarray) -> torch.Tensor:
        calls.append(actions.copy())
        return brightness_rollout(actions)

    goal = torch.full((3, 4, 4), 0.53)  # one step's reach: unconstrained, the best prefix is short
    dist = uniform_distribution(*BOUNDS)
    free = RandomShooting(PlannerConfig(), dist).plan(brightness_rollout, goal, np.random.default_rng(0))
    assert free.best_length < min_prefix
    plan = RandomShooting(PlannerConfig(min_prefix=min_prefix), dist).plan(
        rollout, goal, np.random.default_rng(0)
    )
    costs = l1_cost(brightness_rollout(calls[0]), goal).numpy()[:, min_prefix - 1 :]
    b, t = np.unravel_index(np.argmin(costs), costs.shape)
    assert (plan.best_index, plan.best_length) == (b, min_prefix + t)
    assert plan.cost == pytest.approx(costs.min())
    np.testing.assert_array_equal(plan.actions, calls[0][b, : min_prefix + t])
    # fewer steps left in the trial than the floor: the whole remaining horizon is executed
    short = RandomShooting(PlannerConfig(min_prefix=min_prefix), dist).plan(
        brightness_rollout, goal, np.random.default_rng(0), max_length=2
    )
    assert short.best_length == 2
    # CEM refits to elites ranked by the same executable prefixes, and its plan keeps the floor
    cem = make_planner(PlannerConfig(kind="cem", samples=40, min_prefix=min_prefix), dist)
    assert cem.plan(brightness_rollout, goal, np.random.default_rng(0)).best_length >= min_prefix
    with pytest.raises(GhvaeError, match="min_prefix"):
        PlannerConfig(min_prefix=0).validate()


@pytest.mark.parametrize("kind", ["shooting", "cem"])
def test_with_hold_the_planner_stays_put_once_nothing_sampled_does_better(kind: str) -> None:
    goal = torch.full((3, 4, 4), 0.5)  # the present frame (brightness 0.5) already is the goal
    dist = distribution_from_stats([0.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 1.0], *BOUNDS)
    plans = {
        hold: make_planner(PlannerConfig(kind=kind, samples=20, hold=hold), dist).plan(
            brightness_rollout, goal, np.random.default_rng(0)
        )
        for hold in (False, True)
    }
    assert np.abs(plans[False].actions[:, 0]).sum() > 0  # without it, some move is always made
    assert plans[True].cost == 0.0 and plans[True].best_index == 19
    np.testing.assert_array_equal(plans[True].actions[:, :3], 0.0)
    assert set(np.unique(plans[True].actions[:, 3])) <= {-1.0, 1.0}
    for gripper in (-1.0, 1.0):  # holding keeps the fingers as the last action left them
        held = make_planner(PlannerConfig(kind=kind, samples=20, hold=True), dist).plan(
            brightness_rollout, goal, np.random.default_rng(0), last=np.array([0.3, 0.0, 0.0, gripper])
        )
        np.testing.assert_array_equal(held.actions[:, 3], gripper)


def test_cem_refines_beyond_one_round_of_shooting_and_uses_one_call_per_round() -> None:
    goal = torch.full((3, 4, 4), 0.95)  # needs dx summing to 9 in 10 steps: rare under uniform sampling
    dist = uniform_distribution(*BOUNDS)
    gaps_shoot, gaps_cem = [], []
    for seed in range(5):
        shoot = RandomShooting(PlannerConfig(samples=60), dist).plan(
            brightness_rollout, goal, np.random.default_rng(seed)
        )
        calls: list[int] = []

        def counted(actions: np.ndarray, calls: list[int] = calls) -> torch.Tensor:
            calls.append(1)
            return brightness_rollout(actions)

        cem = CEM(PlannerConfig(kind="cem", samples=60, iterations=4, elites=6), dist).plan(
            counted, goal, np.random.default_rng(seed)
        )
        assert len(calls) == 4 and cem.rollout_calls == 4
        gaps_shoot.append(shoot.cost)
        gaps_cem.append(cem.cost)
    assert np.mean(gaps_cem) < 0.5 * np.mean(gaps_shoot)


def test_planner_config_rejects_bad_values_with_the_field_named() -> None:
    with pytest.raises(GhvaeError, match="planner must be one of"):
        PlannerConfig(kind="mppi").validate()
    with pytest.raises(GhvaeError, match="elites"):
        PlannerConfig(kind="cem", samples=10, elites=20).validate()
    with pytest.raises(GhvaeError, match="unknown field"):
        PlannerConfig.from_dict({"sample": 3})
    with pytest.raises(GhvaeError, match="differ in size"):
        l1_cost(torch.zeros(2, 3, 3, 8, 8), torch.zeros(3, 4, 4))


def test_a_planner_config_file_is_read_as_json_or_yaml_and_flags_override_it(tmp_path: Path) -> None:
    import argparse

    from ghvae_cli.cmd_eval import planner_config_from_args

    def args(path: Path, **flags: object) -> argparse.Namespace:
        names = ("planner", "samples", "horizon", "iterations", "elites", "min_prefix")
        return argparse.Namespace(planner_config=str(path), hold=False, **{n: flags.get(n) for n in names})

    (tmp_path / "p.json").write_text('{"planner": {"kind": "cem", "samples": 40, "min_std": 5e-02}}')
    config = planner_config_from_args(args(tmp_path / "p.json", samples=20))
    assert (config.kind, config.samples, config.min_std) == ("cem", 20, 0.05)
    (tmp_path / "p.yaml").write_text("kind: shooting\nhorizon: 6\n")
    assert planner_config_from_args(args(tmp_path / "p.yaml")).horizon == 6
    (tmp_path / "bad.json").write_text("{kind: cem}")
    with pytest.raises(GhvaeError, match="bad.json: not valid JSON"):
        planner_config_from_args(args(tmp_path / "bad.json"))
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(GhvaeError, match="list.yaml: expected a mapping of fields, got list"):
        planner_config_from_args(args(tmp_path / "list.yaml"))


# -- context and the oracle -------------------------------------------------------------------------
def test_context_repeats_the_first_frame_with_zero_actions_before_the_start() -> None:
    f = [torch.full((3, 2, 2), float(i)) for i in range(3)]
    history = History([f[0]], [])
    frames, actions = history.context(3, 4)
    assert frames[:, 0, 0, 0].tolist() == [0, 0, 0] and actions.shape == (2, 4) and not actions.any()
    history = History(f, [np.full(4, 1.0), np.full(4, 2.0)])
    frames, actions = history.context(2, 4)
    assert frames[:, 0, 0, 0].tolist() == [1, 2] and actions[:, 0].tolist() == [2.0]
    assert history.context(1, 4)[1].shape == (0, 4)


def test_oracle_rollout_replays_the_true_simulator_from_the_current_state() -> None:
    sim = PointEnv(16)
    oracle = SimulatorOracle(sim)
    start = np.array([0.0, 0.0])
    actions = np.zeros((2, 3, 4), np.float32)
    actions[0, :, 0] = 1.0  # three steps right
    actions[1, :, 1] = -1.0  # three steps up
    frames = oracle.rollout(History([], [], start), actions, np.random.default_rng(0))
    assert frames.shape == (2, 3, 3, 16, 16)
    expect = image_to_tensor(render_point([0.12, 0.0], 16), 16)
    assert torch.equal(frames[0, 2], expect)
    assert torch.equal(frames[1, 0], image_to_tensor(render_point([0.0, -0.04], 16), 16))


def test_oracle_solves_point_tasks_and_random_actions_do_not() -> None:
    starts = [[-0.12, 0.1], [0.0, 0.12], [-0.1, -0.1]]
    tasks = [
        point_task(i, s, resolution=64) for i, s in enumerate(starts)
    ]  # goal images at 64, planning at 32
    dist = uniform_distribution(*BOUNDS)
    config = PlannerConfig(samples=40)
    outcomes = {}
    for name in ("oracle", "random"):
        env = PointEnv(32)
        if name == "oracle":
            controller = ForesightController("oracle", SimulatorOracle(PointEnv(32)), config, dist)
        else:
            controller = RandomController(10, dist)
        results = [run_trial(t, controller, env, seed=0, max_steps=30)[0] for t in tasks]
        assert all(r.steps == 30 for r in results)
        outcomes[name] = results
    assert all(r.success for r in outcomes["oracle"])
    assert all(r.env_success for r in outcomes["oracle"])
    assert all(r.final_distance < 0.03 for r in outcomes["oracle"])
    assert sum(r.success for r in outcomes["random"]) <= 1
    assert np.mean([r.final_distance for r in outcomes["random"]]) > 3 * np.mean(
        [r.final_distance for r in outcomes["oracle"]]
    )
    assert outcomes["random"][0].replans == 3  # plays whole sequences of the horizon


def test_trial_keeps_frames_and_writes_a_side_by_side_video(tmp_path: Path) -> None:
    from ghvae.planning.trial import side_by_side, write_trial_mp4

    dist = uniform_distribution(*BOUNDS)
    controller = ForesightController("oracle", SimulatorOracle(PointEnv(16)), PlannerConfig(samples=8), dist)
    result, frames = run_trial(
        point_task(0, [0.0, 0.0], 16), controller, PointEnv(16), seed=0, max_steps=5, keep_frames=True
    )
    assert len(frames.executed) == 6 and len(frames.predicted) == 5 and len(frames.states) == 6
    video = side_by_side(frames, scale=2)
    assert video[0].shape == (32, 2 * (3 * 16 + 4), 3)
    # the oracle's prediction of each executed frame is that frame exactly
    for executed, predicted in zip(frames.executed[1:], frames.predicted, strict=True):
        np.testing.assert_array_equal(executed, predicted)
    write_trial_mp4(tmp_path / "t.mp4", frames)
    assert (tmp_path / "t.mp4").stat().st_size > 0
    assert result.steps == 5


# -- aggregation and scheduling ---------------------------------------------------------------------
def test_aggregate_reports_rate_stderr_distance_and_replan_time() -> None:
    rows = [
        {
            "success": s,
            "final_distance": d,
            "initial_distance": 0.1,
            "replan_seconds": [0.5, 1.5],
            "env_success": None,
        }
        for s, d in [(True, 0.01), (False, 0.09), (True, 0.02), (True, 0.02)]
    ]
    summary = aggregate_trials(rows)
    assert summary["success_rate"] == 0.75 and summary["trials"] == 4
    assert summary["stderr"] == pytest.approx(np.sqrt(0.75 * 0.25 / 4))
    assert summary["mean_final_distance"] == pytest.approx(0.035)
    assert summary["replan_seconds"] == pytest.approx(1.0)
    assert summary["env_success_rate"] is None
    assert stderr_of_rate(0, 5) == 0.0


def test_trial_schedule_cycles_tasks_with_new_seeds() -> None:
    schedule = trial_schedule(["a", "b"], 5, seed=7)
    assert [(i, t, s) for i, t, s in schedule] == [
        (0, "a", 7),
        (1, "b", 7),
        (2, "a", 8),
        (3, "b", 8),
        (4, "a", 9),
    ]
    with pytest.raises(GhvaeError, match="no planning tasks"):
        trial_schedule([], None, 0)


# -- checkpoints and runs ---------------------------------------------------------------------------
def test_resolve_checkpoint_takes_a_checkpoint_or_a_run(tmp_path: Path, tiny_checkpoint: Path) -> None:
    assert resolve_checkpoint(tiny_checkpoint) == tiny_checkpoint
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"final_model": str(tiny_checkpoint)}))
    assert resolve_checkpoint(run) == tiny_checkpoint
    (run / "run.json").write_text(json.dumps({"final_model": None}))
    with pytest.raises(GhvaeError, match="has not finished training"):
        resolve_checkpoint(run)
    (run / "run.json").write_text(json.dumps({"final_model": "nowhere"}))
    with pytest.raises(GhvaeError, match="is not a checkpoint"):
        resolve_checkpoint(run)
    with pytest.raises(GhvaeError, match="neither a checkpoint"):
        resolve_checkpoint(tmp_path)


def test_tiny_checkpoint_plans_in_one_predict_call_per_replan_and_repeats_under_a_seed(
    tiny_checkpoint: Path,
) -> None:
    from ghvae.checkpoint import load_model
    from ghvae.planning.actions import distribution_from_model

    model, _ = load_model(tiny_checkpoint)
    calls = []
    predict = model.predict

    def counting_predict(*args, **kwargs):
        calls.append(args[0].shape[0])
        return predict(*args, **kwargs)

    model.predict = counting_predict
    env = PointEnv(32)
    dist = distribution_from_model(model, env)
    assert dist.source == "model" and dist.gripper == 3 and dist.gripper_values == pytest.approx((0.0, 1.0))

    def trial(seed: int):
        controller = ForesightController(
            "tiny", CheckpointPredictor(model, context=2), PlannerConfig(samples=20, horizon=4), dist
        )
        return run_trial(point_task(0, [0.0, 0.05], 32), controller, PointEnv(32), seed=seed, max_steps=8)[0]

    first = trial(3)
    assert len(calls) == first.replans and set(calls) == {20}  # one batched predict per re-plan
    again, other = trial(3), trial(4)
    assert first.final_distance == again.final_distance and first.distances == again.distances
    assert first.final_cost == again.final_cost
    assert (other.final_distance, other.final_cost) != (first.final_distance, first.final_cost)


# -- the real simulator ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def goal_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two goal episodes of tabletop-push, collected as `ghvae collect --policy goal` does."""
    from ghvae.data.collect import collect_dataset

    root = tmp_path_factory.mktemp("goal") / "tabletop-goal"
    collect_dataset("tabletop-push", root, 2, policy="goal", resolution=32, progress=False)
    return root


def test_oracle_beats_random_on_real_tabletop_push_tasks(goal_dataset: Path) -> None:
    tasks = load_tasks(goal_dataset)
    assert len(tasks) == 2 and all(t.moved_objects for t in tasks)  # the scripted pushes moved objects
    planner = PlannerConfig(samples=40)
    results = {}
    for name in ("oracle", "random"):
        spec = PlanSpec(model=name, env="tabletop-push", planner=planner, max_steps=12, seed=0)
        results[name] = evaluate_planning(spec, tasks, workers=1, progress=False)
    oracle, random = results["oracle"], results["random"]
    assert oracle["trials"] == random["trials"] == 2
    assert oracle["mean_final_distance"] < oracle["mean_initial_distance"] - 0.02
    assert oracle["mean_final_distance"] < random["mean_final_distance"] - 0.01
    assert oracle["success_rate"] >= random["success_rate"]
    for key in ("success_rate", "stderr", "trials", "mean_final_distance", "replan_seconds"):
        assert key in oracle
    assert oracle["replan_seconds"] > 0 and oracle["distribution"]["source"] == "uniform"


def test_worker_rejects_a_task_that_moved_nothing(goal_dataset: Path) -> None:
    task = load_tasks(goal_dataset)[0]
    task.moved_objects = []
    worker = _Worker(PlanSpec(model="random", env="tabletop-push", max_steps=2))
    try:
        with pytest.raises(GhvaeError, match="no moved objects"):
            worker.run(0, task, 0)
    finally:
        worker.close()


def test_env_mismatch_between_tasks_and_command_is_an_error() -> None:
    with pytest.raises(GhvaeError, match="--env tabletop-push"):
        evaluate_planning(
            PlanSpec(model="random", env="metaworld/push-v3"),
            [SimpleNamespace(env="tabletop-push")],
            progress=False,
        )


# -- the command ----------------------------------------------------------------------------------
def test_cli_asks_for_exactly_one_model(capsys: pytest.CaptureFixture, tiny_checkpoint: Path) -> None:
    from ghvae_cli.main import main

    assert main(["eval", "plan", str(tiny_checkpoint), "--model", "oracle", "--tasks", "x"]) == 2
    assert "exactly one" in capsys.readouterr().err
    assert main(["eval", "plan", "--tasks", "x"]) == 2


def test_eval_plan_command_reports_the_json_fields_and_records_trials(
    goal_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from ghvae_cli.main import main

    out = tmp_path / "plan.json"
    args = ["eval", "plan", "--model", "random", "--tasks", str(goal_dataset), "--json", "--out", str(out)]
    assert main([*args, "--workers", "1", "--max-steps", "6"]) == 0
    printed = json.loads(capsys.readouterr().out)
    stored = json.loads(out.read_text())
    for key in ("success_rate", "stderr", "trials", "mean_final_distance", "replan_seconds"):
        assert key in printed and printed[key] == stored[key]

    tasks = load_tasks(goal_dataset)
    assert stored["trials"] == len(tasks) >= 1 and stored["env"] == "tabletop-push"
    assert [r["episode_index"] for r in stored["results"]] == [t.episode_index for t in tasks]
    assert all(r["steps"] == 6 for r in stored["results"])

    record = tmp_path / "record"
    oracle = ["eval", "plan", "--model", "oracle", "--env", "tabletop-push", "--tasks", str(goal_dataset)]
    code = main(
        [*oracle, "--trials", "1", "--samples", "6", "--max-steps", "3", "--record", str(record), "--json"]
    )
    assert code == 0
    result = json.loads(capsys.readouterr().out)["results"][0]
    assert Path(result["record"]["mp4"]).stat().st_size > 0
    assert Path(result["record"]["mcap"]).stat().st_size > 0

    assert main([*oracle[:-2], "--tasks", str(goal_dataset), "--env", "metaworld/push-v3"]) == 2
    assert "--env tabletop-push" in capsys.readouterr().err


# -- the settings a trial runs with: flags, --paper, the model's own, the task set's calibration ------
def test_a_goal_collection_records_the_calibrated_planning_settings(goal_dataset: Path) -> None:
    record = read_calibration(goal_dataset)
    assert record is not None
    assert record["max_steps"] == CALIBRATED_MAX_STEPS == 20 and record["episode_steps"] == GOAL_STEPS == 12
    assert all(t.length == GOAL_STEPS + 1 for t in load_tasks(goal_dataset))  # collect's default --steps
    stats = record["action_stats"]
    assert len(stats["mean"]) == len(stats["std"]) == 4 and "explore policy" in stats["source"]


def _plan_json(args: list[str], capsys: pytest.CaptureFixture) -> dict:
    from ghvae_cli.main import main

    assert main(["eval", "plan", *args, "--trials", "1", "--workers", "1", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_plan_without_flags_takes_the_task_sets_calibration_and_flags_override_it(
    goal_dataset: Path, capsys: pytest.CaptureFixture
) -> None:
    random = ["--model", "random", "--tasks", str(goal_dataset)]
    recorded = read_calibration(goal_dataset)["action_stats"]
    calibrated = _plan_json(random, capsys)
    assert calibrated["max_steps"] == 20 and calibrated["results"][0]["steps"] == 20
    assert calibrated["settings"]["max_steps"]["source"].startswith("the task set's calibration")
    assert calibrated["settings"]["actions"]["source"].endswith(recorded["source"])
    assert calibrated["distribution"]["source"] == "dataset"
    assert calibrated["distribution"]["mean"] == pytest.approx(recorded["mean"])

    flagged = _plan_json([*random, "--max-steps", "3", "--action-stats", "uniform"], capsys)
    assert flagged["max_steps"] == 3 and flagged["settings"]["max_steps"]["source"] == "--max-steps"
    assert flagged["distribution"]["source"] == "uniform"

    from ghvae_cli.main import main

    assert main(["eval", "plan", *random, "--trials", "1", "--workers", "1", "--max-steps", "2"]) == 0
    assert "settings: max_steps 2 (--max-steps); actions from the task set's calibration" in (
        capsys.readouterr().out
    )


def test_the_papers_trial_length_is_one_flag_away_and_a_checkpoint_keeps_its_own_actions(
    goal_dataset: Path,
) -> None:
    recorded = read_calibration(goal_dataset)["action_stats"]
    paper = resolve_plan_settings(tasks=goal_dataset, checkpoint=False, paper=True)
    assert (paper.max_steps, paper.max_steps_source) == (PAPER_MAX_STEPS, "--paper") == (50, "--paper")
    assert paper.action_stats == {"mean": recorded["mean"], "std": recorded["std"]}  # the training data's
    assert resolve_plan_settings(tasks=goal_dataset, checkpoint=False, paper=True, max_steps=7).max_steps == 7

    model = resolve_plan_settings(tasks=goal_dataset, checkpoint=True)
    assert model.max_steps == 20 and model.action_stats is None
    assert model.action_stats_source == "the model's training statistics"
    with pytest.raises(DataError, match="--action-stats is for --model oracle"):
        resolve_plan_settings(tasks=goal_dataset, checkpoint=True, action_stats="uniform")


def test_a_task_set_collected_before_the_calibration_record_keeps_its_old_settings(
    goal_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    old = tmp_path / "old-goals"
    shutil.copytree(goal_dataset, old)
    meta = read_meta(old)
    del meta["planning"]
    write_meta(old, meta)
    result = _plan_json(["--model", "random", "--tasks", str(old)], capsys)
    assert result["max_steps"] == 50 and result["distribution"]["source"] == "uniform"
    assert "without a calibration record" in result["settings"]["max_steps"]["source"]
    assert "records no calibration" in result["settings"]["actions"]["source"]


def test_the_svg_baseline_plans_through_the_same_predict_call(tmp_path: Path) -> None:
    from ghvae.build import build_model
    from ghvae.checkpoint import save_checkpoint
    from ghvae.config import ModelConfig

    svg = {"base_channels": 8, "lstm_channels": 8, "latent_channels": 4, "downsamples": 2}
    config = ModelConfig.from_dict(
        {"kind": "svg", "resolution": 32, "action_dim": 4, "groups": 4, "svg": svg}
    )
    save_checkpoint(tmp_path / "svg", build_model(config), {"stage": 1})
    spec = PlanSpec(model=str(tmp_path / "svg"), env="point", planner=PlannerConfig(samples=10, horizon=3))
    worker = _Worker(spec)
    predictor = CheckpointPredictor(worker.model, context=2)
    history = History([torch.rand(3, 32, 32)], [])
    frames = predictor.rollout(history, np.zeros((10, 3, 4), np.float32), np.random.default_rng(0))
    assert frames.shape == (10, 3, 3, 32, 32) and frames.min() >= 0 and frames.max() <= 1


def test_parallel_trials_repeat_the_single_process_results(goal_dataset: Path) -> None:
    tasks = load_tasks(goal_dataset)
    spec = PlanSpec(model="random", env="tabletop-push", max_steps=6, seed=5)
    one = evaluate_planning(spec, tasks, workers=1, progress=False)
    two = evaluate_planning(spec, tasks, workers=2, progress=False)
    assert two["workers"] == 2 and len(two["results"]) == len(one["results"]) == len(tasks)
    for a, b in zip(one["results"], two["results"], strict=True):
        assert (a["trial"], a["distances"], a["final_cost"]) == (b["trial"], b["distances"], b["final_cost"])


def test_a_trial_worker_ends_when_its_parent_is_killed(tmp_path: Path) -> None:
    pid_file = tmp_path / "worker.pid"
    script = (
        "import os, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from multiprocessing import get_context\n"
        "from ghvae.planning.evaluation import die_with_parent\n"
        "def work(path):\n"
        "    open(path, 'w').write(str(os.getpid())); time.sleep(120)\n"
        "if __name__ == '__main__':\n"
        "    pool = ProcessPoolExecutor(1, mp_context=get_context('spawn'), initializer=die_with_parent)\n"
        f"    pool.submit(work, {str(pid_file)!r}); time.sleep(120)\n"
    )
    (tmp_path / "pool.py").write_text(script)  # spawn re-imports the main module: it must be a file
    parent = subprocess.Popen([sys.executable, str(tmp_path / "pool.py")])
    try:
        deadline = time.time() + 60
        while not pid_file.exists() or not pid_file.read_text():
            assert time.time() < deadline and parent.poll() is None, "the worker never started"
            time.sleep(0.2)
        worker = int(pid_file.read_text())
        parent.kill()
        parent.wait()
        deadline = time.time() + 10
        while Path(f"/proc/{worker}").exists() and "Z" not in _proc_state(worker):
            assert time.time() < deadline, "the worker outlived its parent"
            time.sleep(0.1)
    finally:
        parent.kill()


def _proc_state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return "gone"
