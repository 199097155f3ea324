"""Model configuration: presets are YAML data, overridable per plan with a nested mapping."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from ghvae.errors import GhvaeError, check_known_fields

OUTPUTS = ("direct", "composite", "warp")
# Model kinds, as configurations know them before any model is built (plans are checked without torch);
# ghvae.build.KINDS builds them. A hierarchical kind is a stack of `modules`, trainable module by module
# (greedy stages); the others have one level and train end to end.
HIERARCHICAL_KINDS = ("ghvae",)
KINDS = (*HIERARCHICAL_KINDS, "svg")


@dataclass(frozen=True)
class ModuleSpec:
    """One GHVAE module: its encoder halves H and W and outputs `channels` feature maps."""

    channels: int
    blocks: int = 1  # residual blocks in the encoder and, mirrored, in the decoder
    latent_channels: int = 8  # C_Z of z^k
    prior_channels: int = 32  # ConvLSTM width of the prior, also the posterior's hidden width


@dataclass(frozen=True)
class SVGConfig:
    """The SVG'-style baseline's widths (`model.svg`, see ghvae.svg), checked here so a typo fails at load."""

    base_channels: int = 32  # the first convolution's width, doubled at each downsampling
    conv_multiplier: int = 1  # M of Villegas et al.: scales every convolution
    lstm_channels: int = 64
    lstm_multiplier: int = 1  # K of Villegas et al.: scales every ConvLSTM
    latent_channels: int = 8
    downsamples: int = 3  # 64x64 frames -> 8x8 latent maps

    def __post_init__(self) -> None:
        for spec in dataclasses.fields(self):
            value = getattr(self, spec.name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise GhvaeError(f"model.svg.{spec.name} must be an integer >= 1, got {value!r}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SVGConfig:
        check_known_fields(cls, data, "model.svg")
        return cls(**data)


@dataclass(frozen=True)
class ModelConfig:
    """A K-module GHVAE (or the SVG'-style baseline, `kind: svg`)."""

    kind: str = "ghvae"  # one of KINDS
    resolution: int = 64
    modules: tuple[ModuleSpec, ...] = ()
    action_dim: int = 4  # 0 = action-free
    prior: str = "learned"  # "learned" or "uniform" (N(0, I), the paper's Ablation 4)
    likelihood: str = "gaussian"  # "gaussian" (MSE, fixed variance) or "laplace" (L1)
    beta: float = 1e-4  # KL weight, as in SVG
    posterior_std: float = 0.1  # the posterior's fixed standard deviation (paper: for stability)
    decoder_actions: bool = False  # a_t also enters every decoder: p(x_{t+1} | x_t, a_t, z) (appendix C)
    prior_state: bool = False  # the top-down projection also reads the prior's recurrent state (see model)
    output: str = "direct"  # the bottom decoder's frame: "direct", "composite" or "warp" (model.FrameHead)
    groups: int = 8  # GroupNorm groups (batch-size independent, so batch 1 behaves like batch 32)
    svg: SVGConfig | None = None  # kind: svg only; None: SVGConfig's defaults

    def __post_init__(self) -> None:
        # the section as YAML, JSON and older callers give it: a mapping, empty for none
        if isinstance(self.svg, dict):
            object.__setattr__(self, "svg", SVGConfig.from_dict(self.svg) if self.svg else None)
        elif self.svg is not None and not isinstance(self.svg, SVGConfig):
            raise GhvaeError(f"model.svg must be a mapping, got {self.svg!r}")

    @property
    def num_modules(self) -> int:
        return len(self.modules)

    @property
    def hierarchical(self) -> bool:
        """A stack of `modules` trainable greedily (GHVAE), or one level trained end to end (SVG')."""
        return self.kind in HIERARCHICAL_KINDS

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise GhvaeError(f"model.kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.hierarchical:
            if not self.modules:
                raise GhvaeError("model.modules: a GHVAE needs at least one module (K >= 1)")
            if self.resolution % (2 ** len(self.modules)):
                raise GhvaeError(
                    f"model: resolution {self.resolution} is not divisible by 2^K = {2 ** len(self.modules)}; "
                    "use fewer modules or a larger resolution"
                )
            for k, spec in enumerate(self.modules, start=1):
                if spec.channels % self.groups:
                    raise GhvaeError(
                        f"model.modules[{k - 1}].channels must be a multiple of groups={self.groups}"
                    )
        if self.prior not in ("learned", "uniform"):
            raise GhvaeError(f"model.prior must be 'learned' or 'uniform', got {self.prior!r}")
        if self.output not in OUTPUTS:
            raise GhvaeError(f"model.output must be one of {', '.join(OUTPUTS)}, got {self.output!r}")
        if self.likelihood not in ("gaussian", "laplace"):
            raise GhvaeError(f"model.likelihood must be 'gaussian' or 'laplace', got {self.likelihood!r}")
        if self.action_dim < 0:
            raise GhvaeError("model.action_dim must be >= 0 (0 = action-free)")

    def truncated(self, num_modules: int) -> ModelConfig:
        """The same model with only its first `num_modules` modules (stage k of greedy training)."""
        return dataclasses.replace(self, modules=self.modules[:num_modules])

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["svg"] = data["svg"] or {}  # no section is an empty one, as before (job keys hash this mapping)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        data = dict(data)
        check_known_fields(cls, data, "model config", also=["num_modules"])
        data.pop("num_modules", None)
        check_field_types(cls, data, "model")
        modules = []
        for i, spec in enumerate(data.get("modules", ())):
            if not isinstance(spec, dict):
                raise GhvaeError(f"model.modules[{i}] must be a mapping, got {type(spec).__name__}")
            check_known_fields(ModuleSpec, spec, f"model.modules[{i}]")
            check_field_types(ModuleSpec, spec, f"model.modules[{i}]")
            modules.append(ModuleSpec(**spec))
        data["modules"] = tuple(modules)
        config = cls(**data)
        config.validate()
        return config


def check_field_types(cls: type, data: dict[str, Any], where: str) -> None:
    """Each scalar field holds a value of its declared type (an int where a float is declared is fine),
    so `beta: high` is refused here rather than failing inside training."""
    hints = typing.get_type_hints(cls)
    for name, value in data.items():
        declared = hints.get(name)
        if declared is bool:
            ok = isinstance(value, bool)
        elif declared in (int, float):
            ok = isinstance(value, int if declared is int else int | float) and not isinstance(value, bool)
        elif declared is str:
            ok = isinstance(value, str)
        else:
            continue
        if not ok:
            hint = ""
            if declared is float and isinstance(value, str):
                with contextlib.suppress(ValueError):
                    float(value)
                    hint = f" (YAML reads {value} as text: write it with a dot, e.g. 1.0e-5)"
            raise GhvaeError(f"{where}.{name} must be {declared.__name__}, got {value!r}{hint}")


def read_mapping(path: Path, what: str) -> dict[str, Any]:
    """A config file as a mapping: JSON when it is named *.json (YAML 1.1 would read JSON's `1e-05` as
    text), YAML (`safe_load`) otherwise; a clear error naming the file if it cannot be read."""
    path = Path(path)
    is_json = path.suffix.lower() == ".json"
    try:
        text = path.read_text()
        data = json.loads(text) if is_json else yaml.safe_load(text)
    except OSError as error:
        raise GhvaeError(f"{what} {path}: cannot read it ({error.strerror or error})") from None
    except (json.JSONDecodeError, yaml.YAMLError) as error:
        raise GhvaeError(f"{what} {path}: not valid {'JSON' if is_json else 'YAML'}: {error}") from None
    if not isinstance(data, dict):
        raise GhvaeError(f"{what} {path}: expected a mapping of fields, got {type(data).__name__}")
    return data


PRESETS = ("tiny", "demo", "paper", "svg-demo")


def preset_dict(name: str) -> dict[str, Any]:
    if name not in PRESETS:
        raise GhvaeError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    text = resources.files("ghvae.presets").joinpath(f"{name}.yaml").read_text()
    return yaml.safe_load(text)


def load_model_config(
    preset: str, overrides: dict[str, Any] | None = None, num_modules: int | None = None
) -> ModelConfig:
    """A preset with `overrides` merged in; `num_modules` keeps the first K modules of the preset."""
    data = preset_dict(preset)
    for key, value in (overrides or {}).items():
        if key == "modules" and isinstance(value, dict):
            # per-module overrides: {k: {field: value}}, module k = 1..K as in stages.per_module
            modules = [dict(m) for m in data["modules"]]
            for key_index, fields in value.items():
                k = int(key_index) if str(key_index).isdigit() else 0
                if not 1 <= k <= len(modules) or not isinstance(fields, dict):
                    raise GhvaeError(
                        f"model.overrides.modules: {key_index!r} must be a module k = 1..{len(modules)} "
                        f"of preset {preset!r} mapping to module fields, got {fields!r}"
                    )
                modules[k - 1].update(fields)
            data["modules"] = modules
        else:
            data[key] = value
    kind = data.get("kind", "ghvae")
    if num_modules is not None and kind not in HIERARCHICAL_KINDS:
        if num_modules != 1:
            raise GhvaeError(
                f"preset {preset!r} is a one-level {kind!r} model; set modules: 1, not {num_modules}"
            )
    elif num_modules is not None:
        if num_modules < 1:
            raise GhvaeError(f"K must be >= 1, got {num_modules}")
        if num_modules > len(data["modules"]):
            raise GhvaeError(
                f"preset {preset!r} defines {len(data['modules'])} modules; K = {num_modules} asked"
            )
        data["modules"] = data["modules"][:num_modules]
    return ModelConfig.from_dict(data)
