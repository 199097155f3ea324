"""The planning calibration a goal task set records, and the settings `ghvae eval plan` resolves from it.

The reference rows of docs/evaluation.md (oracle and random actions on goal tasks) were measured on 12-step
goal episodes, with 20 actions a trial and actions sampled from the statistics of the demo's exploration
data. Those settings belong to the tasks, not to the user's memory: `ghvae collect --policy goal` writes
them into meta/ghvae.json ("planning"), and `eval plan` takes each setting from, in order, an explicit flag,
`--paper` (the paper's 50 actions a trial), the model's own training statistics (a checkpoint's actions),
the task set's record, and last the settings of task sets collected before the record existed (50 actions,
uniform actions).

The recorded action statistics are those of the exploration policy, replayed at collection without
rendering: the training split of the demo's exploration data (jobs/demo.yaml: 120 episodes of 20 steps, seed
0), i.e. exactly what `--action-stats runs/data/tabletop-push-explore` gives, so the short commands repeat
docs/evaluation.md's numbers. `ghvae collect --policy goal --action-stats DATASET` records another dataset's
statistics instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ghvae.data.lerobot_io import resolve_root
from ghvae.data.meta import meta_path, read_meta
from ghvae.errors import DataError

if TYPE_CHECKING:
    from ghvae.envs.base import SimEnv

# (light at import: the orchestrator reads these constants when it validates a plan)
GOAL_STEPS = 12  # actions of a goal episode: the length the planning references were calibrated on
EXPLORE_STEPS = 20  # actions of an exploration episode (the paper's)
CALIBRATED_MAX_STEPS = 20  # actions a planning trial may take, as calibrated
PAPER_MAX_STEPS = 50  # the paper's (appendix B.2); also what task sets without a record get
# the exploration data whose training-split statistics the references sample from: jobs/demo.yaml's
# (EXPLORE_EPISODES episodes of EXPLORE_STEPS steps, seed EXPLORE_SEED), split as WindowDataset splits it
EXPLORE_EPISODES, EXPLORE_SEED = 120, 0
VAL_FRACTION, SPLIT_SEED = 0.1, 0


def default_steps(policy: str) -> int:
    """Episode length when `--steps` is not given: goal episodes as calibrated, exploration as the paper."""
    return GOAL_STEPS if policy == "goal" else EXPLORE_STEPS


def exploration_action_stats(
    env: SimEnv,
    episodes: int = EXPLORE_EPISODES,
    steps: int = EXPLORE_STEPS,
    seed: int = EXPLORE_SEED,
) -> dict[str, list[float]]:
    """Mean and std of the actions of the training split of `ghvae collect --episodes E --steps S
    --seed N` (the demo's exploration data by default), replayed in `env` without rendering: the explore
    policy acts on simulator state only, so its actions are those collection stores. ~3 s on
    tabletop-push (7 s on a loaded 2-core machine)."""
    from ghvae.data.episodes import EpisodeSpec, start_episode
    from ghvae.data.windows import split_episodes

    train, _ = split_episodes(list(range(episodes)), VAL_FRACTION, SPLIT_SEED)
    rows: list[np.ndarray] = []
    for index in train:
        spec = EpisodeSpec(index, seed, "explore", steps)
        policy = start_episode(env, spec)
        for _ in range(spec.steps):
            action = np.clip(policy.act(), env.action_low, env.action_high).astype(np.float32)
            rows.append(action)
            env.step(action)
    used = np.stack(rows).astype(np.float64)
    return {"mean": used.mean(0).tolist(), "std": used.std(0).tolist()}


def dataset_action_stats(source: str | Path) -> dict[str, list[float]]:
    """Mean and std of a dataset's training-split actions: what a model trained on it normalises with."""
    from ghvae.data.windows import WindowDataset

    return WindowDataset(
        source, context=1, horizon=1, split="train", cache=False, progress=False
    ).action_stats()


def goal_calibration(env: SimEnv, action_stats: str | Path | None = None) -> dict[str, Any]:
    """The "planning" record of a goal task set collected in `env`: the trial budget and the action
    statistics to sample from (of the dataset `action_stats`, else of the exploration policy)."""
    if action_stats is not None:
        stats = dataset_action_stats(action_stats)
        source = f"the training split of {action_stats}"
    else:
        stats = exploration_action_stats(env)
        source = (
            f"the explore policy of {env.name}: the training split of {EXPLORE_EPISODES} episodes of "
            f"{EXPLORE_STEPS} steps, seed {EXPLORE_SEED} (the demo's exploration data), replayed at "
            "collection"
        )
    if len(stats["mean"]) != env.action_dim:
        raise DataError(
            f"--action-stats {action_stats}: its actions are {len(stats['mean'])} wide, {env.name}'s "
            f"{env.action_dim}; give a dataset collected in {env.name}"
        )
    return {
        "max_steps": CALIBRATED_MAX_STEPS,
        "episode_steps": GOAL_STEPS,
        "action_stats": {**stats, "source": source},
    }


def read_calibration(root: str | Path) -> dict[str, Any] | None:
    """A task set's "planning" record (a directory or a repo id, as `load_tasks` takes), or None for task
    sets collected before it existed."""
    path = meta_path(resolve_root(root))
    meta = read_meta(path.parent.parent)
    record = (meta or {}).get("planning")
    if record is None:
        return None
    if not isinstance(record, dict) or "max_steps" not in record or "action_stats" not in record:
        raise DataError(
            f"{path}: its planning record is malformed ({record!r}); delete the "
            '"planning" key (eval plan then uses 50 steps and uniform actions) or recollect the tasks'
        )
    return record


@dataclass(frozen=True)
class PlanSettings:
    """The settings a planning evaluation runs with, each with where it came from (shown to the user)."""

    max_steps: int
    max_steps_source: str
    action_stats: dict[str, list[float]] | None  # None: the model's own, or uniform in the bounds
    action_stats_source: str
    calibration: str | None = None  # the task set's record (meta/ghvae.json), where it has one

    def to_dict(self) -> dict[str, Any]:
        return {
            "max_steps": {"value": self.max_steps, "source": self.max_steps_source},
            "actions": {"source": self.action_stats_source},
            "calibration": self.calibration,
        }

    def summary(self) -> str:
        recorded = f" (calibration: {self.calibration})" if self.calibration else ""
        return (
            f"settings: max_steps {self.max_steps} ({self.max_steps_source}); actions from "
            f"{self.action_stats_source}{recorded}"
        )


def resolve_plan_settings(
    *,
    tasks: str | Path,
    checkpoint: bool,
    max_steps: int | None = None,
    action_stats: str | None = None,
    paper: bool = False,
) -> PlanSettings:
    """Each setting from the first that gives it: the flag, --paper, the checkpoint's own statistics,
    the task set's record, the settings before the record (50 steps, uniform actions)."""
    if checkpoint and action_stats is not None:
        raise DataError(
            "--action-stats is for --model oracle|random: a checkpoint samples from the statistics of its "
            "own training data; drop the flag"
        )
    record = read_calibration(tasks)
    calibrated = "the task set's calibration"
    if max_steps is not None:
        steps, steps_source = int(max_steps), "--max-steps"
    elif paper:
        steps, steps_source = PAPER_MAX_STEPS, "--paper"
    elif record is not None:
        steps, steps_source = int(record["max_steps"]), calibrated
    else:
        steps, steps_source = PAPER_MAX_STEPS, "the default for task sets without a calibration record"
    stats: dict[str, list[float]] | None = None
    if action_stats == "uniform":
        stats_source = "uniform in the action bounds (--action-stats uniform)"
    elif action_stats is not None:
        stats, stats_source = dataset_action_stats(action_stats), f"the training split of {action_stats}"
    elif checkpoint:
        stats_source = "the model's training statistics"
    elif record is not None:
        recorded = record["action_stats"]
        stats = {"mean": list(recorded["mean"]), "std": list(recorded["std"])}
        stats_source = f"{calibrated}: {recorded.get('source', 'recorded statistics')}"
    else:
        stats_source = "uniform in the action bounds (the task set records no calibration)"
    where = str(meta_path(resolve_root(tasks))) if record is not None else None
    return PlanSettings(steps, steps_source, stats, stats_source, where)
