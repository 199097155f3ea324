"""Training one stage: greedy stage k (modules 1..k-1 frozen), or end-to-end (fine-tuning or from scratch).

An explicit loop driven by a `StageConfig`. Every step's batch and noise are a function of (seed, step,
rank), so a stage resumed from an in-stage checkpoint (weights of the trained parts, optimizer, step)
ends exactly where an uninterrupted one does. `stage_step` is the one training step, shared with the
memory profiler.
"""

from __future__ import annotations

import json
import math
import shutil
import signal
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field
from torch import nn

from ghvae.build import build_model
from ghvae.checkpoint import load_optimizer, load_weights, read_manifest, save_checkpoint
from ghvae.config import ModelConfig, read_mapping
from ghvae.distributed import (
    World,
    all_true,
    average_gradients,
    broadcast_parameters,
    init_world,
    replicas_identical,
    shutdown,
)
from ghvae.errors import GhvaeError, NonFiniteLossError
from ghvae.features import FeatureCache
from ghvae.fileio import atomic_write_json, atomic_write_text
from ghvae.memory import StepPeak, peak_memory
from ghvae.precision import autocast_dtype, autocast_with, dtype_name
from ghvae.progress import StepProgress
from ghvae.sources import open_dataset
from ghvae.specs import TrainingSpec
from ghvae.video_model import StepOptions, VideoModel


class StageCancelled(GhvaeError):
    """SIGTERM/SIGINT arrived; the stage saved a checkpoint and stopped, to be resumed later."""


class StageConfig(TrainingSpec):
    """One stage as its process runs it: a plan's stage fields (`TrainingSpec`, same bounds), where it
    reads and writes, and which modules it trains. Validated at construction, from a plan or by hand."""

    output: str  # the stage's directory: checkpoints/, model/, metrics.jsonl, result.json
    model: dict[str, Any]  # a ModelConfig as a mapping (the full K of this stage)
    data: dict[str, Any]  # see ghvae.sources.open_dataset
    mode: Literal["greedy", "e2e"] = "greedy"  # greedy: train module K, modules below frozen; e2e: all
    init: str | None = None  # checkpoint to start from (stage k-1's model, or greedy weights to fine-tune)
    feature_cache: str | None = None  # cached features of the frozen encoders (greedy stage k > 1)
    seed: int = 0
    keep_checkpoints: int = Field(2, ge=1)
    val_batches: int = Field(4, ge=0)
    device: str = "auto"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StageConfig:
        return cls.parse(data, "stage config")

    def lr_at(self, step: int) -> float:
        """The learning rate of step `step` (0-based): a function of the step alone, so a resumed stage
        continues the schedule exactly."""
        if self.lr_schedule == "constant" or self.steps <= 1:
            return self.lr
        progress = step / (self.steps - 1)
        return self.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))

    @classmethod
    def from_file(cls, path: Path) -> StageConfig:
        return cls.from_dict(read_mapping(path, "stage config"))

    def step_options(self) -> StepOptions:
        options = dict(self.options)
        if "frozen_dtype" in options and options["frozen_dtype"] is not None:
            options["frozen_dtype"] = getattr(torch, options["frozen_dtype"])
        return StepOptions(**options)


# -- the model of a stage ---------------------------------------------------------------------------
def build_stage_model(
    model_config: ModelConfig, mode: str, cached_levels: int = 0
) -> tuple[VideoModel, list[nn.Parameter], list[str]]:
    """The model as a stage holds it (frozen modules, dropped parts), before any weights are loaded.

    Returns (model, trainable params, the checkpoint parts the stage trains). The memory profiler builds
    its stages with this too, so what it measures is what training holds.
    """
    model = build_model(model_config)
    params, trained = model.set_stage(greedy=mode == "greedy")
    model.drop_unused(cached_levels)
    return model, params, trained


def prepare_stage_model(config: StageConfig) -> tuple[VideoModel, list[nn.Parameter], list[str], list[str]]:
    """Build the stage's model, freeze what the mode freezes, load `init`.

    Returns (model, trainable params, the checkpoint parts this stage trains — the others are copied from
    init — and the names of the tensors read from init).
    """
    model_config = ModelConfig.from_dict(config.model)
    top = model_config.num_modules if model_config.hierarchical else 1
    if config.mode == "greedy" and top > 1 and config.init is None:
        raise GhvaeError(f"greedy stage {top} needs `init`: the checkpoint of stage {top - 1}")
    if config.mode == "e2e" and config.feature_cache:
        raise GhvaeError("an end-to-end stage trains every encoder, so it cannot read a feature cache")
    if config.rollout and config.feature_cache:
        raise GhvaeError(
            "rollout: true re-encodes the model's own predictions, which a feature cache of true frames "
            "cannot stand in for: turn off the feature cache for this stage or train it teacher-forced"
        )
    torch.manual_seed(config.seed)
    model, params, trained = build_stage_model(
        model_config, config.mode, top - 1 if config.feature_cache else 0
    )
    loaded: list[str] = []
    if config.init is not None:
        init_manifest = read_manifest(Path(config.init))
        available = {name.removesuffix(".safetensors") for name in init_manifest["files"]}
        wanted = [name for name in model.parts() if name not in trained or name in available]
        missing = [name for name in wanted if name not in available]
        if missing:
            raise GhvaeError(f"init checkpoint {config.init} lacks {missing}: it has {sorted(available)}")
        loaded = load_weights(Path(config.init), model, wanted)
    options = config.step_options()
    if options.frozen_dtype is not None:
        model.cast_frozen(options.frozen_dtype)
    return model, params, trained, loaded


# -- one step (training and the memory profiler) ------------------------------------------------------
def stage_step(
    model: VideoModel,
    optimizer: torch.optim.Optimizer,
    params: list[nn.Parameter],
    batch: dict[str, Any],
    *,
    context: int,
    options: StepOptions = StepOptions(),
    grad_clip: float | None = 1.0,
    world: World = World(),
    autocast_dtype: torch.dtype | None = None,
    rollout: bool = False,
    ssim_weight: float = 0.0,
    ema_decay: float = 0.0,
) -> dict[str, float]:
    """Forward, ELBO, backward, gradient average across ranks, clip, optimizer step, weight average."""
    frames = batch["frames"].to(world.device).float() / 255.0
    actions = batch["actions"].to(world.device)
    features = [f.to(world.device) for f in batch["features"]] if batch.get("features") else None
    optimizer.zero_grad(set_to_none=True)  # before the forward: last step's gradients need not outlive it
    with autocast_with(world.device, autocast_dtype):
        out = model.loss(
            frames, actions, context, features, options, rollout=rollout, ssim_weight=ssim_weight
        )
    if not all_true(bool(torch.isfinite(out.loss)), world):
        raise NonFiniteLossError(f"loss is {out.loss.item()} (NaN or infinite)")
    out.loss.backward()
    average_gradients(params, world)
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip) if grad_clip else torch.tensor(0.0)
    apply_update(optimizer, params, ema_decay)
    return {
        "loss": out.loss.item(),
        "recon": out.recon.item(),
        "kl": out.kl.item(),
        "mse": out.mse.item(),
        "grad_norm": float(grad_norm),
    }


AVERAGE = "ema"  # the key of a parameter's running average in its optimizer state


def apply_update(optimizer: torch.optim.Optimizer, params: list[nn.Parameter], ema_decay: float) -> None:
    """The optimizer step and, with `ema_decay`, the weight average after it: what an update leaves
    behind, for a training step and for the memory profiler's warm-up alike."""
    optimizer.step()
    if ema_decay:
        update_average(optimizer, params, ema_decay)


@torch.no_grad()
def update_average(optimizer: torch.optim.Optimizer, params: list[nn.Parameter], decay: float) -> None:
    """An exponential moving average of the weights, kept in the optimizer's per-parameter state so that
    in-stage checkpoints carry it and a resumed stage ends where an uninterrupted one does. It starts at
    zero and `use_average` divides out that start (as Adam does its moments): no weight on the stage's
    initial weights, at any decay."""
    for p in params:
        state = optimizer.state[p]
        if AVERAGE not in state:
            state[AVERAGE], state[f"{AVERAGE}_updates"] = torch.zeros_like(p), 0
        state[AVERAGE].lerp_(p.detach(), 1.0 - decay)
        state[f"{AVERAGE}_updates"] += 1


@torch.no_grad()
def use_average(optimizer: torch.optim.Optimizer, params: list[nn.Parameter], decay: float) -> None:
    """Load each parameter's running average into it (the stage's model is the average)."""
    for p in params:
        state = optimizer.state[p]
        p.copy_(state[AVERAGE] / (1.0 - decay ** state[f"{AVERAGE}_updates"]))


# -- data -------------------------------------------------------------------------------------------
def batch_indices(seed: int, step: int, size: int, batch: int, world: World) -> list[int]:
    """The step's batch for this rank: a deterministic function of (seed, step), split across ranks."""
    rng = np.random.default_rng([seed, step])
    indices = rng.integers(0, size, batch * world.size)
    return indices[world.rank * batch : (world.rank + 1) * batch].tolist()


def collate(dataset: Any, indices: list[int], cache: Any = None) -> dict[str, Any]:
    items = [dataset[i] for i in indices]
    batch = {key: torch.stack([item[key] for item in items]) for key in items[0]}
    if cache is not None:
        batch["features"] = cache.gather(batch["frame_index"])
    return batch


@torch.no_grad()
def evaluate(
    model: VideoModel,
    dataset: Any,
    *,
    context: int,
    batches: int,
    batch_size: int,
    seed: int,
    device: torch.device,
    cache: Any = None,
) -> dict[str, float]:
    """Mean ELBO terms over fixed validation windows (the same windows for every stage and run)."""
    if len(dataset) == 0:
        return {}
    modes = {m: m.training for m in model.modules()}
    model.eval()
    rng = np.random.default_rng([seed, 10**9])
    indices = rng.permutation(len(dataset))[: batches * batch_size].tolist()
    totals: dict[str, float] = {}
    count = 0
    torch.manual_seed(seed + 10**9)
    for start in range(0, len(indices), batch_size):
        batch = collate(dataset, indices[start : start + batch_size], cache)
        frames = batch["frames"].to(device).float() / 255.0
        features = [f.to(device) for f in batch["features"]] if batch.get("features") else None
        out = model.loss(frames, batch["actions"].to(device), context, features)
        n = len(frames)
        for key in ("loss", "recon", "kl", "mse"):
            totals[key] = totals.get(key, 0.0) + getattr(out, key).item() * n
        count += n
    for m, training in modes.items():
        m.train(training)
    metrics = {f"val_{key}": value / count for key, value in totals.items()}
    metrics["val_psnr"] = 10 * math.log10(1.0 / max(metrics["val_mse"], 1e-10))
    return metrics


# -- checkpoints inside the stage ---------------------------------------------------------------------
def latest_step_checkpoint(output: Path) -> Path | None:
    directory = output / "checkpoints"
    if not directory.is_dir():
        return None
    steps = sorted(
        p for p in directory.iterdir() if p.name.startswith("step-") and (p / "manifest.json").is_file()
    )
    return steps[-1] if steps else None


def _prune(output: Path, keep: int) -> None:
    steps = sorted(p for p in (output / "checkpoints").iterdir() if p.name.startswith("step-"))
    for old in steps[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


class _StopFlag:
    """SIGTERM/SIGINT ask the loop to checkpoint and stop at the next step boundary."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._previous[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


# -- the stage --------------------------------------------------------------------------------------
def train_stage(config: StageConfig) -> dict[str, Any]:
    """Train one stage to `config.steps`, resuming from its own latest checkpoint if there is one.

    Writes output/model (the stage's checkpoint), output/result.json and output/metrics.jsonl.
    A finished stage (result.json present) is returned as it is, never silently redone.
    """
    output = Path(config.output)
    result_path = output / "result.json"
    if result_path.is_file():
        return json.loads(result_path.read_text())
    world = init_world(config.device)
    try:
        return _train(config, output, world)
    finally:
        shutdown(world)


def _train(config: StageConfig, output: Path, world: World) -> dict[str, Any]:
    output.mkdir(parents=True, exist_ok=True)
    model, params, trained, loaded = prepare_stage_model(config)
    context = int(config.data.get("context", 2))
    train_data, val_data, cache = _open_data(config, model)
    model.to(world.device)
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    start_step = _resume(output, model, trained, optimizer)
    broadcast_parameters(params, world)
    options = config.step_options()
    autocast = autocast_dtype(world.device)
    info = {"mode": config.mode, "stage": model.num_modules, "seed": config.seed}
    stop = _StopFlag()
    progress = StepProgress(
        config.steps, start_step, f"{config.mode} stage {model.num_modules}", enabled=world.is_main
    )
    metrics: dict[str, float] = {}
    step_peak = StepPeak(world.device)  # the figure `ghvae memory RUN` compares with its estimate
    started = time.time()
    # Every checkpoint (in-stage or final) holds all parts, so each loads as a model; frozen parts are
    # linked or copied from init byte for byte.
    copy_from = {name: Path(config.init) for name in model.parts() if name not in trained and config.init}
    try:
        for step in range(start_step, config.steps):
            for group in optimizer.param_groups:
                group["lr"] = config.lr_at(step)
            torch.manual_seed(
                int(np.random.SeedSequence([config.seed, step, world.rank]).generate_state(1)[0])
            )
            batch = collate(
                train_data, batch_indices(config.seed, step, len(train_data), config.batch_size, world), cache
            )
            try:
                with step_peak.step():
                    metrics = stage_step(
                        model,
                        optimizer,
                        params,
                        batch,
                        context=context,
                        options=options,
                        grad_clip=config.grad_clip,
                        world=world,
                        autocast_dtype=autocast,
                        rollout=config.rollout,
                        ssim_weight=config.ssim_weight,
                        ema_decay=config.ema_decay,
                    )
            except NonFiniteLossError as error:
                last = latest_step_checkpoint(output)
                raise NonFiniteLossError(
                    f"{error} at step {step + 1}; last good checkpoint: {last or 'none (no checkpoint yet)'}"
                ) from None
            done = step + 1
            progress.update(done, metrics)
            if world.is_main and (done % config.log_every == 0 or done == config.steps):
                _log(
                    output / "metrics.jsonl",
                    {"step": done, **metrics, **peak_memory(world.device), "time": time.time() - started},
                )
            stopping = not all_true(not stop.requested, world)
            if world.is_main and (done % config.checkpoint_every == 0 or stopping) and done < config.steps:
                save_checkpoint(
                    output / "checkpoints" / f"step-{done:08d}",
                    model,
                    {**info, "step": done},
                    copy_from=copy_from,
                    optimizer=optimizer,
                )
                _prune(output, config.keep_checkpoints)
            if stopping and done < config.steps:
                raise StageCancelled(f"stopped at step {done} on request; resume continues from there")
    finally:
        stop.restore()
        progress.close()
    if config.ema_decay and config.steps > start_step:
        use_average(optimizer, params, config.ema_decay)
    val = evaluate(
        model,
        val_data,
        context=context,
        batches=config.val_batches,
        batch_size=config.batch_size,
        seed=config.seed,
        device=world.device,
        cache=cache,
    )
    result = {
        **info,
        "steps": config.steps,
        "resumed_from_step": start_step,
        "train": metrics,
        **val,
        **peak_memory(world.device),
        **step_peak.record(),
        "world_size": world.size,
        "autocast": dtype_name(autocast),
        "encoders_loaded": sorted({name.split("/")[0] for name in loaded if "/encoder." in name}),
        "feature_cache": config.feature_cache,
        "replicas_identical": replicas_identical(params, world),
        "seconds": time.time() - started,
        "model": str(output / "model"),
    }
    if world.is_main:
        _publish(output, model, {**info, "step": config.steps, **val}, copy_from, result)
    return result


def _open_data(config: StageConfig, model: nn.Module) -> tuple[Any, Any, Any]:
    """The train and val windows, and the feature cache a greedy stage k > 1 reads instead of encoding.
    A stage trained from scratch takes its action normalisation from its training data."""
    train_data = open_dataset(config.data, "train")
    val_data = open_dataset(config.data, "val")
    if len(train_data) == 0:
        raise GhvaeError(f"the training split of {config.data} has no windows")
    cache = None
    if config.feature_cache:
        cache = FeatureCache.open(Path(config.feature_cache), expect_levels=model.num_modules - 1)
        cache.check_valid_for(Path(config.init), train_data)
    if config.init is None:
        stats = train_data.action_stats()
        if model.config.action_dim:
            model.actions.set_stats(stats["mean"], stats["std"])
    return train_data, val_data, cache


def _resume(output: Path, model: nn.Module, trained: list[str], optimizer: torch.optim.Optimizer) -> int:
    """The step to start from: 0, or the latest in-stage checkpoint's (weights, AdamW state and the
    metrics log rolled back to it)."""
    resumed_from = latest_step_checkpoint(output)
    if resumed_from is None:
        return 0
    load_weights(resumed_from, model, trained)
    load_optimizer(resumed_from, optimizer)
    start_step = read_manifest(resumed_from)["info"]["step"]
    _truncate_metrics(output / "metrics.jsonl", start_step)
    return start_step


def _publish(
    output: Path, model: nn.Module, info: dict[str, Any], copy_from: dict[str, Path], result: dict[str, Any]
) -> None:
    """The final model, then result.json (what marks the stage done), then the spent resume points."""
    final = output / "model"
    if final.exists():  # a previous attempt died between writing the model and the result
        shutil.rmtree(final)
    save_checkpoint(final, model, info, copy_from=copy_from)
    atomic_write_json(output / "result.json", result)
    shutil.rmtree(output / "checkpoints", ignore_errors=True)  # the resume points are spent


def _log(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """On resume, drop records past the checkpoint so the log reads as one uninterrupted run."""
    if not path.is_file():
        return
    kept = [
        line for line in path.read_text().splitlines() if line and json.loads(line).get("step", 0) <= step
    ]
    atomic_write_text(path, "".join(line + "\n" for line in kept))
