"""One real training step of a stage, profiled: the project's model, loss and `ghvae.train.stage_step`.

The stage is built the way `ghvae.train.prepare_stage_model` builds it (the same model methods in the
same order: `set_stage`, `drop_unused`, `cast_frozen`), minus loading `init`:
the weights' values do not change memory, and `estimate` has no values at all. The optimizer is the
AdamW that `ghvae.train` makes. The profiled step is a steady-state one: in training every step after
the first starts with Adam's `exp_avg`/`exp_avg_sq` and the previous step's gradients alive, which a
first step lacks; a warm-up creates them first (see `profile_step`). `stage_step` frees those gradients
before its forward pass, so they count towards no peak, but Adam's state counts towards every one.

`estimate` runs it under `FakeTensorMode` (shapes, dtypes and devices without memory), so a 28 GB
configuration is profiled without allocating it; `tracked` runs the same on real tensors, counted by the
same tracker (a check of the fake tensors, not of the tracker); `measure` is the estimate beside an
independent measure of the same step in a fresh process (`profiling.measure`: the kernel's peak RSS on
CPU, the CUDA allocator's peak on CUDA), which sees what no tensor storage accounts for.
"""

from __future__ import annotations

import dataclasses
import gc
import time
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensor, FakeTensorMode

from ghvae.config import ModelConfig
from ghvae.distributed import World
from ghvae.errors import GhvaeError
from ghvae.train import apply_update, build_stage_model, stage_step
from ghvae.video_model import StepOptions, VideoModel
from profiling.tracker import (
    CATEGORIES,
    GRADIENTS,
    INPUTS,
    OPTIMIZER,
    PARAMS_FROZEN,
    PARAMS_TRAINABLE,
    StorageTracker,
    saved_tensor_tagger,
    tag_all,
)

MODES = ("estimate", "tracked", "measure")


@dataclass(frozen=True)
class Variant:
    """A way to train stage K, as a user weighs them: the mode, the feature cache and StepOptions."""

    name: str
    mode: str  # "greedy" or "e2e"
    cache: bool  # greedy only: frozen encoders' features come from the cache, the encoders are dropped
    options: StepOptions
    label: str

    def fits(self, conditions: Conditions) -> bool:
        """Whether a stage can train this way under `conditions`: a rollout step re-encodes its own
        predictions, so no cache of the encoders' features of true frames can stand in for them."""
        return not (conditions.rollout and self.cache)


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("e2e", "e2e", False, StepOptions(), "end-to-end"),
        Variant("e2e_ckpt", "e2e", False, StepOptions(checkpoint_trainable=True), "end-to-end, checkpointed"),
        Variant("greedy", "greedy", False, StepOptions(), "greedy"),
        Variant("greedy_cache", "greedy", True, StepOptions(), "greedy + feature cache"),
        Variant(
            "greedy_bf16", "greedy", False, StepOptions(frozen_dtype=torch.bfloat16), "greedy, frozen in bf16"
        ),
        Variant(
            "greedy_ckpt",
            "greedy",
            False,
            StepOptions(checkpoint_frozen_decoders=True),
            "greedy, frozen decoders checkpointed",
        ),
        Variant(
            "greedy_all",
            "greedy",
            True,
            StepOptions(checkpoint_frozen_decoders=True, frozen_dtype=torch.bfloat16),
            "greedy + cache + bf16 + checkpointed",
        ),
    )
}


@dataclass(frozen=True)
class Conditions:
    """What one step sees; the defaults are the paper's (appendix A.1): batch 1, horizon 10, 2 context frames."""

    batch_size: int = 1
    context: int = 2
    horizon: int = 10
    device: str = "cpu"  # the device whose training step is profiled ("cuda" is faked by `estimate`)
    autocast: torch.dtype | None = None  # what `ghvae.train` uses on CUDA is bfloat16; the paper's is fp32
    rollout: bool = False  # the stage's training field: the model continues from its own frames
    ssim_weight: float = 0.0  # the stage's training field: an SSIM term in the loss
    ema_decay: float = 0.0  # the stage's training field: a running average of the weights (optimizer state)

    def validate(self) -> None:
        if self.batch_size < 1:
            raise GhvaeError(f"batch size must be >= 1, got {self.batch_size}")
        if self.context < 1:
            raise GhvaeError(f"context must be >= 1 frame, got {self.context}")
        if self.horizon < 1:
            raise GhvaeError(f"horizon must be >= 1 step, got {self.horizon}")
        if self.device not in ("cpu", "cuda"):
            raise GhvaeError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.ssim_weight < 0:
            raise GhvaeError(f"SSIM weight must be >= 0, got {self.ssim_weight}")
        if not 0 <= self.ema_decay < 1:
            raise GhvaeError(f"weight-average decay must be in [0, 1), got {self.ema_decay}")


PAPER_CONDITIONS = Conditions()


@dataclass
class StepProfile:
    """The peak of the second training step of one (model, variant, conditions), and its breakdown."""

    variant: str
    modules: int
    mode: str  # estimate | tracked | measure
    device: str
    peak_bytes: int  # the estimate: the tracker's peak (fake or real tensors)
    start_bytes: int  # what the tracker counted live when the profiled step began (parameters, state)
    breakdown: dict[str, int]  # CATEGORIES -> bytes live at the tracker's peak
    peak_phase: str  # forward | backward | optimizer
    peak_op: str  # the aten op whose output made the peak
    params: int  # parameters of the model as this variant holds it (dropped parts excluded)
    trainable_params: int
    trainable_param_bytes: int
    frozen_param_bytes: int
    frozen_grad_bytes: int  # gradients held by frozen parameters at the end of the step (must be 0)
    frozen_optimizer_bytes: int  # optimizer state of frozen parameters (must be 0)
    seconds: float
    source: str  # storage_tracker
    extra: dict[str, Any] = field(default_factory=dict)
    measured: dict[str, Any] | None = None  # mode measure: `profiling.measure.measure_step`'s result

    @property
    def ratio(self) -> float | None:
        """Estimate over the independent measure (mode measure only)."""
        if not self.measured or not self.measured["peak_bytes"]:
            return None
        return self.peak_bytes / self.measured["peak_bytes"]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"ratio": self.ratio}


class _EstimateTracker(StorageTracker):
    """The storage tracker, answering `.item()`/`bool()` of fake tensors (which have no values) with 1.

    `stage_step` checks the loss is finite and returns float metrics, and AdamW reads its step count
    (1 keeps its bias correction finite); under `FakeTensorMode` those reads would raise. Nothing the
    step allocates depends on their values. One mode instead of two: every op pays for each Python mode.
    """

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        if func is torch.ops.aten._local_scalar_dense.default and isinstance(args[0], FakeTensor):
            dtype = args[0].dtype
            return True if dtype is torch.bool else 1.0 if dtype.is_floating_point else 1
        return super().__torch_dispatch__(func, types, args, kwargs)


def build_stage(config: ModelConfig, variant: Variant) -> tuple[VideoModel, list[torch.nn.Parameter], int]:
    """The stage's model as training holds it (see the module docstring); returns (model, params, cached)."""
    cached = config.num_modules - 1 if variant.cache else 0
    model, params, _ = build_stage_model(config, variant.mode, cached)
    if variant.options.frozen_dtype is not None:
        model.cast_frozen(variant.options.frozen_dtype)
    return model, params, cached


def materialize(model: torch.nn.Module, device: torch.device) -> None:
    """Replace a meta-device model's parameters and buffers by empty tensors on `device` (fake ones
    under `FakeTensorMode`), keeping shapes, dtypes and `requires_grad`.

    `estimate` builds the stage on the meta device and then materializes it: `Module.to(dtype)` (which
    `cast_frozen` uses) cannot convert fake parameters in place, and meta construction skips the
    initialisers, which fake tensors would run op by op for nothing.
    """
    for module in model.modules():
        for name, param in module._parameters.items():
            if param is not None:
                empty = torch.empty(param.shape, dtype=param.dtype, device=device)
                module._parameters[name] = torch.nn.Parameter(empty, requires_grad=param.requires_grad)
        for name, buffer in module._buffers.items():
            if buffer is not None:
                module._buffers[name] = torch.zeros(buffer.shape, dtype=buffer.dtype, device=device)


def make_batch(config: ModelConfig, conditions: Conditions, cached: int) -> dict[str, Any]:
    """A batch as `ghvae.train.collate` makes it, with the cache's features (float32) for `cached` levels."""
    b, length, res = conditions.batch_size, conditions.context + conditions.horizon, config.resolution
    batch: dict[str, Any] = {
        "frames": torch.randint(0, 256, (b, length, 3, res, res), dtype=torch.uint8),
        "actions": torch.randn(b, length - 1, config.action_dim),
        "frame_index": torch.arange(b * length, dtype=torch.int64).view(b, length),
    }
    if cached:
        batch["features"] = [
            torch.randn(b, length, spec.channels, res // 2**j, res // 2**j)
            for j, spec in enumerate(config.modules[:cached], start=1)
        ]
    return batch


def _batch_tensors(batch: dict[str, Any]) -> Iterator[torch.Tensor]:
    for value in batch.values():
        yield from value if isinstance(value, list) else [value]


def _nbytes(tensors: Any) -> int:
    return sum(t.untyped_storage().nbytes() for t in {id(t): t for t in tensors}.values())


def profile_step(
    config: ModelConfig,
    variant: Variant | str,
    conditions: Conditions = PAPER_CONDITIONS,
    mode: str = "estimate",
    *,
    real_warmup: bool = False,
) -> StepProfile:
    """Profile one training step of stage K = config.num_modules, as it is from the second step on.

    Before the profiled step, a warm-up creates what every later step starts with: a gradient for each
    trainable parameter, AdamW's state and any weight average. By default it sets zero gradients and runs
    `ghvae.train.apply_update` (the same tensors a first real step leaves, without its forward and backward
    pass); if the profiled step shows a trainable parameter that received no gradient, the warm-up would
    have counted one too many, and the profile is redone with a real first step (`real_warmup`).
    """
    if isinstance(variant, str):
        if variant not in VARIANTS:
            raise GhvaeError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
        variant = VARIANTS[variant]
    if mode not in MODES:
        raise GhvaeError(f"mode must be one of {MODES}, got {mode!r}")
    conditions.validate()
    if not variant.fits(conditions):
        raise GhvaeError(
            f"variant {variant.name} reads the feature cache, which holds the encoders' features of true "
            "frames; a rollout step re-encodes its own predictions: choose a variant without the cache"
        )
    if variant.mode == "greedy" and not config.hierarchical:
        raise GhvaeError(f"variant {variant.name} is greedy; a {config.kind!r} model trains end-to-end only")
    if mode != "estimate" and conditions.device == "cuda" and not torch.cuda.is_available():
        raise GhvaeError(f"mode {mode} on cuda needs a CUDA device; none is available (use --mode estimate)")
    started = time.perf_counter()
    fake = mode != "tracked"
    result = _profile(config, variant, conditions, fake, real_warmup)
    _release_memory(conditions.device)
    if result.extra["trainable_without_grad"] and not real_warmup:
        result = _profile(config, variant, conditions, fake, True)
        _release_memory(conditions.device)
    if mode == "measure":
        from profiling.measure import measure_in_fresh_process

        result.measured = measure_in_fresh_process(config, variant, conditions)
    result.mode = mode
    result.seconds = time.perf_counter() - started
    return result


def _profile(
    config: ModelConfig, variant: Variant, conditions: Conditions, fake: bool, real_warmup: bool
) -> StepProfile:
    target = torch.device(conditions.device)
    # PyTorch's autograd engine initialises a CUDA context for (fake) CUDA tensors, so without a GPU a
    # CUDA step is emulated: fake CPU tensors with the CUDA choices ghvae.train's step makes (foreach
    # AdamW below; autocast then follows CPU autocast's op lists, which differ slightly from CUDA's).
    emulated = fake and target.type == "cuda" and not torch.cuda.is_available()
    device = torch.device("cpu") if emulated else target
    tracker = (_EstimateTracker if fake else StorageTracker)(device_type=device.type)
    world = World(device=device)
    if fake:  # built outside the fake mode, so the meta tensors stay plain (see `materialize`)
        with torch.device("meta"):
            model, meta_params, cached = build_stage(config, variant)
        names = {id(p): n for n, p in model.named_parameters()}
        param_names = [names[id(p)] for p in meta_params]
        del meta_params
    with ExitStack() as stack:
        if fake:
            stack.enter_context(FakeTensorMode())
        stack.enter_context(tracker)
        torch.manual_seed(0)
        if fake:
            materialize(model, device)
            current = dict(model.named_parameters())
            params = [current[n] for n in param_names]
        else:
            with torch.device(device):
                model, params, cached = build_stage(config, variant)
        # What ghvae.train makes. A fake parameter is not a plain Tensor, so AdamW would not pick its
        # CUDA default (foreach, whose sqrt(exp_avg_sq) is a temporary the size of the trainable
        # parameters) by itself; say it explicitly for a faked CUDA step.
        foreach = True if fake and target.type == "cuda" else None
        optimizer = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.0, foreach=foreach)
        trainable = {id(p) for p in params}

        def step() -> None:
            batch = make_batch(config, conditions, cached)
            tag_all(tracker, _batch_tensors(batch), INPUTS)
            tracker.phase = "forward"
            with saved_tensor_tagger(tracker):
                stage_step(
                    model,
                    optimizer,
                    params,
                    batch,
                    context=conditions.context,
                    options=variant.options,
                    grad_clip=1.0,
                    world=world,
                    autocast_dtype=conditions.autocast,
                    rollout=conditions.rollout,
                    ssim_weight=conditions.ssim_weight,
                    ema_decay=conditions.ema_decay,
                )
            tracker.phase = "idle"

        def tag_state() -> None:
            for p in model.parameters():
                tracker.tag(p, PARAMS_TRAINABLE if id(p) in trainable else PARAMS_FROZEN)
            tag_all(tracker, model.buffers(), PARAMS_FROZEN)
            tag_all(tracker, (p.grad for p in model.parameters()), GRADIENTS)
            tag_all(tracker, _optimizer_tensors(optimizer), OPTIMIZER)

        tag_state()
        if real_warmup:
            step()
        else:
            for p in params:
                p.grad = torch.zeros_like(p)
            apply_update(optimizer, params, conditions.ema_decay)
        tag_state()
        hook = optimizer.register_step_pre_hook(lambda *_: setattr(tracker, "phase", "optimizer"))
        tracker.reset_peak()
        start_bytes = tracker.current
        step()
        tag_state()
        hook.remove()
        result = _step_profile(
            config,
            variant,
            model,
            params,
            optimizer,
            tracker,
            start_bytes,
            real_warmup,
            mode="estimate" if fake else "tracked",
            device="cuda (emulated on cpu)" if emulated else device.type,
        )
        tracker.close()
    return result


def _step_profile(
    config: ModelConfig,
    variant: Variant,
    model: nn.Module,
    params: list[nn.Parameter],
    optimizer: torch.optim.Optimizer,
    tracker: StorageTracker,
    start_bytes: int,
    real_warmup: bool,
    *,
    mode: str,
    device: str,
) -> StepProfile:
    """What the tracker saw at the profiled step's peak, and where the model's bytes sit."""
    breakdown = tracker.breakdown()
    trainable = {id(p) for p in params}
    frozen = [p for p in model.parameters() if id(p) not in trainable]
    frozen_state = [
        t for p in frozen for t in optimizer.state.get(p, {}).values() if isinstance(t, torch.Tensor)
    ]
    return StepProfile(
        variant=variant.name,
        modules=config.num_modules,
        mode=mode,
        device=device,
        peak_bytes=tracker.peak.bytes,
        start_bytes=start_bytes,
        breakdown={name: breakdown[name] for name in CATEGORIES},
        peak_phase=tracker.peak.phase,
        peak_op=tracker.peak.op,
        params=sum(p.numel() for p in model.parameters()),
        trainable_params=sum(p.numel() for p in params),
        trainable_param_bytes=_nbytes(params),
        frozen_param_bytes=_nbytes(frozen),
        frozen_grad_bytes=_nbytes(p.grad for p in frozen if p.grad is not None),
        frozen_optimizer_bytes=_nbytes(frozen_state),
        seconds=0.0,
        source="storage_tracker",
        extra={
            "trainable_without_grad": sum(p.grad is None for p in params),
            "trainable_tensors": len(params),
            "real_warmup": real_warmup,
        },
    )


def _release_memory(device: str) -> None:
    """Free the profiled model now, so the next profile's CUDA baseline and peak start clean."""
    gc.collect()
    if device == "cuda" and torch.cuda.is_available():
        torch.cuda.empty_cache()


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> Iterator[torch.Tensor]:
    for state in optimizer.state.values():
        for value in state.values():
            if isinstance(value, torch.Tensor):
                yield value
