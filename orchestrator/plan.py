"""The YAML plan: loaded with `safe_load`, validated by a schema, refused with file and field path.

A plan names the dataset, the model, the greedy stages, optional end-to-end fine-tuning, evaluations,
resources and an optional sweep (a list or grid of dotted-path overrides, one run per member).
"""

from __future__ import annotations

import copy
import itertools
import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from ghvae.config import load_model_config
from ghvae.errors import GhvaeError
from ghvae.specs import CollectSpec, Spec, TrainingSpec, format_errors


class PlanError(GhvaeError):
    """A plan is malformed; the message names the file and the field path."""


class UniqueKeyLoader(yaml.SafeLoader):
    """`safe_load` that refuses a key given twice in one mapping (YAML keeps the last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                line = key_node.start_mark.line + 1
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} is given twice (line {line}); keep one", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_yaml_unique(text: str) -> Any:
    return yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)


# A run name becomes a directory name under the runs directory: no separators, no "..", no hidden files.
RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class SyntheticSpec(Spec):
    episodes: int = Field(64, ge=2)
    episode_length: int = Field(20, ge=2)
    seed: int = 0


class DatasetSpec(Spec):
    root: str | None = None  # a local LeRobot dataset (collected there if `collect` is given)
    repo_id: str | None = None  # or a dataset already in the local Hub cache (read offline)
    synthetic: SyntheticSpec | None = None  # or synthetic moving shapes (tests, smoke runs)
    collect: CollectSpec | None = None
    image_key: str | None = None
    action_key: str | None = "action"
    resolution: int = Field(64, ge=8)
    context: int = Field(2, ge=1)
    horizon: int = Field(10, ge=1)
    stride: int = Field(1, ge=1)
    val_fraction: float = Field(0.1, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _one_source(self) -> DatasetSpec:
        sources = [s for s in (self.root, self.repo_id, self.synthetic) if s is not None]
        if len(sources) != 1:
            raise ValueError("give exactly one of root, repo_id, synthetic")
        if self.collect is not None and self.root is None:
            raise ValueError("collect needs root: the directory to collect into")
        window = self.context + self.horizon
        if self.collect is not None and self.collect.steps + 1 < window:
            raise ValueError(
                f"context + horizon = {window} frames exceeds collected episodes of {self.collect.steps + 1} frames"
            )
        if self.synthetic is not None and self.synthetic.episode_length < window:
            raise ValueError(
                f"context + horizon = {window} exceeds synthetic episode_length {self.synthetic.episode_length}"
            )
        return self


class ModelSpec(Spec):
    preset: str = "demo"
    modules: int = Field(3, ge=1)  # K
    prior: Literal["learned", "uniform"] | None = None
    action_conditioned: bool = True
    overrides: dict[str, Any] = Field(default_factory=dict)


class StagesSpec(TrainingSpec):
    # greedy: one stage per module (module k trained with 1..k-1 frozen); end-to-end: one stage training
    # all K modules from scratch (the paper's Ablation 2 baseline, and the only way to train SVG')
    mode: Literal["greedy", "end-to-end"] = "greedy"
    per_module: dict[int, dict[str, Any]] = Field(default_factory=dict)  # module k -> TrainingSpec fields
    feature_cache: bool = True
    cache_dtype: Literal["float16", "bfloat16", "float32"] = "float16"

    def for_module(self, k: int) -> TrainingSpec:
        base = {name: getattr(self, name) for name in TrainingSpec.model_fields}
        return TrainingSpec(**{**base, **self.per_module.get(k, {})})


class FinetuneSpec(TrainingSpec):
    steps: int = Field(100, ge=1)
    lr: float = Field(1e-4, gt=0)


class EvalSpec(Spec):
    kind: Literal["video", "plan"]
    samples: int = Field(3, ge=1)  # video: best of N samples
    windows: int = Field(64, ge=1)  # video: held-out windows scored
    per_stage: bool = False  # video: score every stage's model (and the fine-tuned one), not only the final
    env: str | None = None  # plan
    tasks: str | None = None  # plan: LeRobot dataset of goal episodes
    collect_tasks: CollectSpec | None = None  # plan: collect the goal episodes first if missing
    trials: int = Field(10, ge=1)
    sequences: int = Field(140, ge=1)  # plan: action sequences sampled per re-plan (the paper's 140)
    # plan: actions per trial; None: `eval plan`'s default (the task set's calibration, 20; the paper's is 50)
    max_steps: int | None = Field(None, ge=1)
    planner: Literal["shooting", "cem"] = "shooting"
    hold: bool = False  # plan: one sampled sequence holds still (`ghvae eval plan --hold`; not the paper's)
    min_prefix: int = Field(1, ge=1)  # plan: shortest prefix a re-plan executes (1: the paper's)
    references: list[Literal["oracle", "random"]] = Field(default_factory=list)
    seed: int = 0

    @model_validator(mode="after")
    def _plan_fields(self) -> EvalSpec:
        if self.kind == "plan" and (self.env is None or self.tasks is None):
            raise ValueError("a plan evaluation needs env and tasks")
        return self


class ResourcesSpec(Spec):
    backend: Literal["local", "ray"] = "local"
    address: str | None = None  # Ray cluster address
    processes_per_stage: int = Field(1, ge=1)  # > 1: the stage runs under torchrun (DDP)
    gpus_per_stage: float = Field(0, ge=0)
    cpus_per_job: float = Field(1, gt=0)
    max_parallel: int | None = Field(None, ge=1)  # default: the machine's cores / cpus_per_job
    retries: int = Field(1, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"


class SweepSpec(Spec):
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    members: list[dict[str, Any]] = Field(default_factory=list)

    @field_validator("grid")
    @classmethod
    def _no_empty_axis(cls, grid: dict[str, list[Any]]) -> dict[str, list[Any]]:
        empty = [key for key, values in grid.items() if not values]
        if empty:
            raise ValueError(f"{empty} has no values, so the sweep has no member: give each at least one")
        return grid


class Plan(Spec):
    name: str = "run"
    seed: int = 0
    dataset: DatasetSpec
    model: ModelSpec = ModelSpec()
    stages: StagesSpec = StagesSpec()
    finetune: FinetuneSpec | None = None
    evaluations: list[EvalSpec] = Field(default_factory=list)
    resources: ResourcesSpec = ResourcesSpec()
    sweep: SweepSpec | None = None
    report: bool = True  # end with `ghvae report`: runs/<id>/report.md

    @field_validator("name")
    @classmethod
    def _safe_name(cls, name: str) -> str:
        if not RUN_NAME.fullmatch(name) or ".." in name:
            raise ValueError(
                f"{name!r} cannot name a run directory: use letters, digits, '.', '_' and '-' (no '..'), "
                "starting with a letter or digit, at most 64 characters"
            )
        return name


def _set_dotted(data: dict[str, Any], path: str, value: Any, source: str) -> None:
    keys = path.split(".")
    node = data
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise PlanError(f"{source}: sweep: {path} does not name a mapping field (check the dotted path)")
    node[keys[-1]] = value


def sweep_members(raw: dict[str, Any], source: str = "plan") -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """One (overrides, plan mapping) per member; a plan without a sweep is its own single member."""
    sweep = raw.get("sweep") or {}
    grid, members = sweep.get("grid") or {}, sweep.get("members") or []
    combos = (
        [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]
        if grid
        else [{}]
    )
    overrides_list = [{**combo, **member} for combo in combos for member in (members or [{}])]
    out = []
    for overrides in overrides_list:
        data = copy.deepcopy({k: v for k, v in raw.items() if k != "sweep"})
        for path, value in overrides.items():
            _set_dotted(data, path, value, source)
        out.append((overrides, data))
    return out


def validate_plan_mapping(data: Any, source: str) -> Plan:
    if not isinstance(data, dict):
        raise PlanError(f"{source}: a plan must be a mapping at the top level, got {type(data).__name__}")
    try:
        plan = Plan.model_validate(data)
    except ValidationError as error:
        raise PlanError(format_errors(source, error)) from None
    _check_per_module(plan, source)
    try:
        config = model_config(plan)
    except GhvaeError as error:
        raise PlanError(f"{source}: model: {error}") from None
    if not config.hierarchical and plan.stages.mode == "greedy":
        raise PlanError(
            f"{source}: stages.mode: {plan.model.preset} is a one-level {config.kind!r} model, with no modules "
            "to train greedily; set stages.mode: end-to-end"
        )
    if plan.stages.mode == "greedy" and plan.stages.feature_cache:
        cached = [k for k in range(2, plan.model.modules + 1) if plan.stages.for_module(k).rollout]
        if cached:
            raise PlanError(
                f"{source}: stages: module(s) {cached} would train on their own rollouts, which re-encode "
                "predicted frames, so they cannot read the feature cache of true frames: set rollout for "
                "module 1 only (per_module: {1: {rollout: true}}) or feature_cache: false"
            )
    return plan


def _check_per_module(plan: Plan, source: str) -> None:
    """stages.per_module names modules 1..K and holds stage fields, each checked as a whole stage is."""
    modules = plan.model.modules
    for k in plan.stages.per_module:
        if not 1 <= k <= modules:
            raise PlanError(
                f"{source}: stages.per_module.{k}: no module {k} (the model has modules 1..{modules})"
            )
        try:
            plan.stages.for_module(k)
        except ValidationError as error:
            raise PlanError(format_errors(source, error, f"stages.per_module.{k}")) from None
    stages = [(f"stages.per_module.{k}", plan.stages.for_module(k)) for k in plan.stages.per_module]
    stages += [("stages", plan.stages)] + ([("finetune", plan.finetune)] if plan.finetune else [])
    for where, stage in stages:
        _check_options(stage.options, f"{source}: {where}.options")
    if plan.stages.mode == "end-to-end" and plan.stages.per_module:
        raise PlanError(
            f"{source}: stages.per_module: end-to-end training is one stage for all modules; "
            "set its fields on stages directly"
        )


def _check_options(options: dict[str, Any], where: str) -> None:
    """A stage's `options` are StepOptions fields (memory trade-offs of a training step)."""
    if not options:
        return
    import dataclasses

    from ghvae.video_model import StepOptions

    known = {f.name for f in dataclasses.fields(StepOptions)}
    for name, value in options.items():
        if name not in known:
            raise PlanError(f"{where}.{name}: unknown option; known: {', '.join(sorted(known))}")
        if name == "frozen_dtype":
            if value not in (None, "bfloat16", "float16", "float32"):
                raise PlanError(
                    f"{where}.frozen_dtype: must be bfloat16, float16, float32 or null, got {value!r}"
                )
        elif not isinstance(value, bool):
            raise PlanError(f"{where}.{name}: must be true or false, got {value!r}")


def check_against_dataset(plan: Plan, source: str) -> None:
    """What the plan names on disk exists: the dataset (unless collected), its image key, episodes
    long enough for one window of context + horizon, and the evaluations' environments and tasks."""
    _check_evaluations(plan, source)
    d = plan.dataset
    location = d.root or d.repo_id
    if location is None:
        return  # synthetic
    if d.root is not None and not (Path(d.root) / "meta" / "info.json").is_file():
        if d.collect is not None:
            return  # collected by the plan itself (collect.steps is checked above)
        raise PlanError(
            f"{source}: dataset.root: {d.root} holds no LeRobot dataset (no meta/info.json); "
            "fix the path, or add dataset.collect to collect it there"
        )
    from ghvae.data.lerobot_io import open_layout

    try:
        layout = open_layout(location)
    except GhvaeError as error:
        if d.collect is not None:
            return
        raise PlanError(f"{source}: dataset: {error}") from None
    if d.image_key is not None and d.image_key not in layout.image_keys():
        raise PlanError(
            f"{source}: dataset.image_key: {d.image_key!r} is not an image or video feature of {location}; "
            f"its image features: {', '.join(layout.image_keys()) or 'none'}"
        )
    if d.action_key is not None and d.action_key not in layout.features:
        raise PlanError(
            f"{source}: dataset.action_key: {d.action_key!r} is not a feature of {location}; "
            f"it has: {layout.describe_features()} (action_key: null trains without actions)"
        )
    window = (d.context + d.horizon - 1) * d.stride + 1
    longest = max((e.length for e in layout.episodes), default=0)
    if longest < window:
        raise PlanError(
            f"{source}: dataset.horizon: context + horizon = {d.context + d.horizon} frames (stride {d.stride}) "
            f"need episodes of {window} frames; the longest episode of {location} has {longest}"
        )


def _check_evaluations(plan: Plan, source: str) -> None:
    from ghvae.envs import check_env_name

    for i, evaluation in enumerate(plan.evaluations):
        if evaluation.kind != "plan":
            continue
        try:
            check_env_name(str(evaluation.env))
        except GhvaeError as error:
            raise PlanError(f"{source}: evaluations.{i}.env: {error}") from None
        tasks = Path(str(evaluation.tasks)).expanduser()
        if evaluation.collect_tasks is None and not (tasks / "meta" / "info.json").is_file():
            from ghvae.data.lerobot_io import resolve_root

            try:
                resolve_root(str(evaluation.tasks))  # a dataset in the local Hub cache
            except GhvaeError:
                raise PlanError(
                    f"{source}: evaluations.{i}.tasks: {evaluation.tasks} holds no LeRobot dataset of goal "
                    "episodes; fix the path, or add collect_tasks to collect them there"
                ) from None


def _single_line(text: str) -> str:
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def load_plan(
    path: Path, *, on_disk: bool = True
) -> tuple[dict[str, Any], list[tuple[dict[str, Any], Plan]]]:
    """The raw mapping and its validated sweep members; every member is checked before anything runs.

    `on_disk=False` skips the checks against the dataset and tasks on disk, for commands that only read
    the plan (`ghvae memory PLAN` sizes a paper plan on a machine without its dataset)."""
    path = Path(path)
    if not path.is_file():
        raise PlanError(f"{path}: no such plan file")
    try:
        raw = load_yaml_unique(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as error:
        raise PlanError(
            f"{path}: not a text file (byte {error.start} is not UTF-8); a plan is YAML text"
        ) from None
    except yaml.YAMLError as error:
        raise PlanError(f"{path}: not valid YAML: {_single_line(str(error))}") from None
    if not isinstance(raw, dict):
        raise PlanError(f"{path}: a plan must be a mapping at the top level")
    sweep = raw.get("sweep") or {}
    if not isinstance(sweep, dict):
        raise PlanError(f"{path}: sweep: must be a mapping with grid and/or members")
    try:
        SweepSpec.model_validate(sweep)
    except ValidationError as error:
        raise PlanError(format_errors(str(path), error, "sweep")) from None
    members = []
    for overrides, data in sweep_members(raw, str(path)):
        label = f"{path} (sweep member {overrides})" if overrides else str(path)
        plan = validate_plan_mapping(data, label)
        if on_disk:
            check_against_dataset(plan, label)
        members.append((overrides, plan))
    return raw, members


def model_config(plan: Plan) -> Any:
    """The plan's ModelConfig at full K (checks K against the preset and the resolution)."""
    overrides = dict(plan.model.overrides)
    overrides["resolution"] = plan.dataset.resolution
    if plan.model.prior is not None:
        overrides["prior"] = plan.model.prior
    if not plan.model.action_conditioned:
        overrides["action_dim"] = 0
    elif (width := _dataset_action_width(plan.dataset)) is not None:
        explicit = overrides.setdefault("action_dim", width)
        if explicit != width:
            raise GhvaeError(
                f"overrides.action_dim is {explicit} but the actions ({plan.dataset.action_key}) of "
                f"{plan.dataset.root or plan.dataset.repo_id} are {width} wide; drop the override (the "
                f"width comes from the data) or set it to {width}"
            )
    return load_model_config(plan.model.preset, overrides, num_modules=plan.model.modules)


def _dataset_action_width(d: DatasetSpec) -> int | None:
    """The action width of a dataset on disk: the model's action_dim unless the plan says otherwise."""
    location = d.root or d.repo_id
    if location is None or d.action_key is None:
        return None
    from ghvae.data.lerobot_io import action_width

    return action_width(location, d.action_key)
