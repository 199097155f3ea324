"""Specs the library owns and validates at construction: a plan's fields are these fields, defined once.

`TrainingSpec` holds what a plan's `stages:` and `finetune:` set for a stage; `ghvae.train.StageConfig`
extends it with where the stage reads and writes, and `orchestrator.plan` builds its stage sections on it.
So a hand-written stage config with `lr: 0` or `steps: -5` is refused with the same bounds and the same
kind of message as a plan. `CollectSpec` is a plan's `collect:` section. The `*Job` specs are what each
other kind of job reads from its job.json (`ghvae_cli.jobs` validates them at the door). No torch here:
plans are validated without it.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ghvae.data.calibration import default_steps
from ghvae.errors import GhvaeError


class Spec(BaseModel):
    """A validated spec: unknown keys are refused (a typo would otherwise be ignored)."""

    model_config = ConfigDict(extra="forbid")

    @classmethod
    def parse(cls, data: Any, source: str) -> Any:
        """`cls` from a mapping, or a GhvaeError naming `source` and every bad field."""
        try:
            return cls.model_validate(data)
        except ValidationError as error:
            raise GhvaeError(format_errors(source, error)) from None


class TrainingSpec(Spec):
    """One stage's optimisation: steps, batch, AdamW, clipping, schedule, logging and checkpoints."""

    steps: int = Field(200, ge=0)
    batch_size: int = Field(8, ge=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    grad_clip: float = Field(1.0, ge=0)  # 0: no clipping
    checkpoint_every: int = Field(50, ge=1)
    log_every: int = Field(10, ge=1)
    options: dict[str, Any] = Field(default_factory=dict)  # ghvae.model.StepOptions fields
    rollout: bool = False  # train on the model's own rollouts (not in a greedy stage reading a feature cache)
    lr_schedule: Literal["constant", "cosine"] = "constant"  # cosine: from lr to lr / 10 over the steps
    ssim_weight: float = Field(0.0, ge=0)  # add this x (1 - SSIM) of each predicted frame to the loss
    # the stage's model is the exponential moving average of its weights at this decay (0: its last weights)
    ema_decay: float = Field(0.0, ge=0, lt=1)


class CollectSpec(Spec):
    """Episodes to collect in MuJoCo (`ghvae collect`'s options)."""

    env: str = "tabletop-push"
    episodes: int = Field(100, ge=1)
    steps: int = Field(20, ge=2)
    workers: int = Field(1, ge=1)
    seed: int = 0
    policy: Literal["explore", "goal"] = "explore"
    env_kwargs: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _steps_by_policy(cls, data: Any) -> Any:
        """Without steps, goal episodes get the calibrated length (12), as `ghvae collect` gives them."""
        if isinstance(data, dict) and "steps" not in data:
            return {**data, "steps": default_steps(str(data.get("policy", "explore")))}
        return data


class CollectJob(CollectSpec):
    out: str  # the LeRobot dataset directory (created, or appended to up to `episodes`)


class PrepareJob(Spec):
    data: dict[str, Any]  # see ghvae.sources.open_dataset


class CacheJob(Spec):
    checkpoint: str  # the stage whose encoders 1..levels are frozen next
    levels: int = Field(ge=1)
    data: dict[str, Any]
    dtype: Literal["float16", "bfloat16", "float32"]


class VideoEvalJob(Spec):
    checkpoint: str
    data: dict[str, Any]
    samples: int = Field(ge=1)  # best of N
    windows: int = Field(ge=1)  # held-out windows scored
    seed: int = 0


class PlanEvalJob(Spec):
    model: str  # a checkpoint directory, or "oracle" / "random"
    env: str
    tasks: str  # LeRobot dataset of goal episodes
    trials: int = Field(ge=1)
    planner: Literal["shooting", "cem"] = "shooting"
    sequences: int = Field(140, ge=1)  # action sequences a re-plan (the planner's `samples`)
    seed: int = 0
    action_stats: str | None = None  # references: the training data whose action statistics to sample
    hold: bool = False
    min_prefix: int = Field(1, ge=1)  # shortest prefix a re-plan executes (1: the paper's argmin)
    max_steps: int | None = Field(None, ge=1)  # None: the task set's calibration


class ReportJob(Spec):
    run: str
    runs_dir: str


def format_errors(source: str, error: ValidationError, prefix: str = "") -> str:
    """One line: the source, then each bad field's path and what is wrong with it."""
    problems = []
    for item in error.errors():
        path = ".".join([*([prefix] if prefix else []), *(str(part) for part in item["loc"])])
        path = path or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        if item["type"] == "extra_forbidden":
            message = "unknown key (check its spelling and nesting)"
        problems.append(f"{path}: {message}")
    return f"{source}: " + "; ".join(problems)
