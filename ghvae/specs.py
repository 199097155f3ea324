"""Specs the library owns and validates at construction: a plan's fields are these fields, defined once.

`TrainingSpec` holds what a plan's `stages:` and `finetune:` set for a stage; `ghvae.train.StageConfig`
extends it with where the stage reads and writes, and `orchestrator.plan` builds its stage sections on it.
So a hand-written stage config with `lr: 0` or `steps: -5` is refused with the same bounds and the same
kind of message as a plan. No torch here: plans are validated without it.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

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
