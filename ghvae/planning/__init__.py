"""Visual-foresight planning: planners, what they plan with (checkpoint, simulator oracle, random), trials.

- `planners`: random shooting (the paper's appendix B.2) and CEM behind one `plan(rollout, goal, rng)`.
- `actions`: the sampling distribution (training-data statistics, binary gripper).
- `models`: controllers — a checkpoint's `predict`, the simulator oracle, random actions.
- `trial`: one trial from a goal task, judged by object positions; MP4 recording.
- `record`: a trial written as MP4 and MCAP.
- `evaluation`: trials over goal tasks in worker processes, aggregated (`ghvae eval plan`).
"""

from ghvae.planning.actions import ActionDistribution
from ghvae.planning.models import (
    CheckpointPredictor,
    ForesightController,
    History,
    RandomController,
    SimulatorOracle,
)
from ghvae.planning.planners import CEM, ActionPlan, PlannerConfig, RandomShooting, l1_cost, make_planner
from ghvae.planning.trial import TrialResult, run_trial

__all__ = [
    "CEM",
    "ActionDistribution",
    "CheckpointPredictor",
    "ForesightController",
    "History",
    "ActionPlan",
    "PlannerConfig",
    "RandomController",
    "RandomShooting",
    "SimulatorOracle",
    "TrialResult",
    "l1_cost",
    "make_planner",
    "run_trial",
]
