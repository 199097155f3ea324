"""Checkpoints: one safetensors file per part (GHVAE module), a JSON manifest with sha256 of each file.

No pickles anywhere. Loading checks hashes, names and shapes and names what does not match. A part's
file can be copied from an earlier checkpoint (frozen modules), which keeps them bit-identical.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from ghvae.build import build_model
from ghvae.config import ModelConfig
from ghvae.errors import CheckpointError
from ghvae.fileio import atomic_directory, sha256_file
from ghvae.video_model import VideoModel

FORMAT = "ghvae-checkpoint/1"
MANIFEST = "manifest.json"


def save_checkpoint(
    path: Path,
    model: VideoModel,
    info: dict[str, Any],
    *,
    parts: list[str] | None = None,
    copy_from: dict[str, Path] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> None:
    """Write `path` (a new directory) atomically.

    parts: which of the model's parts to write from memory (default all); copy_from: part -> an existing
    checkpoint directory whose file for that part is copied byte for byte instead.
    """
    all_parts = model.parts()
    chosen = list(all_parts) if parts is None else parts
    copy_from = copy_from or {}

    def write(tmp: Path) -> None:
        files: dict[str, dict[str, Any]] = {}
        for name in chosen:
            target = tmp / f"{name}.safetensors"
            if name in copy_from:
                source = Path(copy_from[name]) / f"{name}.safetensors"
                entry = read_manifest(copy_from[name])["files"].get(f"{name}.safetensors")
                if entry is None:
                    raise CheckpointError(f"{copy_from[name]} has no part {name!r} to copy")
                _link_or_copy(source, target)
                files[target.name] = entry
            else:
                state = {k: v.detach().contiguous().cpu() for k, v in all_parts[name].state_dict().items()}
                save_file(state, str(target))
                files[target.name] = {"sha256": sha256_file(target), "bytes": target.stat().st_size}
        optimizer_meta = None
        if optimizer is not None:
            tensors, optimizer_meta = _flatten_optimizer(optimizer)
            target = tmp / "optimizer.safetensors"
            save_file(tensors, str(target))
            files[target.name] = {"sha256": sha256_file(target), "bytes": target.stat().st_size}
        manifest = {
            "format": FORMAT,
            "config": model.config.to_dict(),
            "info": info,
            "files": files,
            "optimizer": optimizer_meta,
            "written_at": time.time(),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))

    atomic_directory(Path(path), write)


def _link_or_copy(source: Path, target: Path) -> None:
    """A hard link where the filesystem allows (checkpoint files are never changed in place, so sharing
    one is safe and an in-stage checkpoint costs no disk for its frozen parts), else a copy."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def read_manifest(path: Path) -> dict[str, Any]:
    manifest_path = Path(path) / MANIFEST
    if not manifest_path.is_file():
        raise CheckpointError(
            f"{path} is not a checkpoint: {MANIFEST} is missing (was the stage that writes it finished?)"
        )
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(
            f"{manifest_path} is not valid JSON ({error}); the checkpoint is corrupt, re-run its stage"
        ) from None
    if manifest.get("format") != FORMAT:
        raise CheckpointError(f"{manifest_path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    return manifest


def verify_checkpoint(path: Path, names: list[str] | None = None) -> dict[str, Any]:
    """Check that every (or every named) file exists and matches its manifest hash."""
    manifest = read_manifest(path)
    for name, entry in manifest["files"].items():
        if names is not None and name not in names:
            continue
        file = Path(path) / name
        if not file.is_file():
            raise CheckpointError(
                f"{file} is missing from the checkpoint; re-run the stage that wrote {path}"
            )
        digest = sha256_file(file)
        if digest != entry["sha256"]:
            raise CheckpointError(
                f"{file} has sha256 {digest[:12]}… but the manifest records {entry['sha256'][:12]}…: "
                "the file is corrupt or was changed; re-run the stage that wrote it"
            )
    return manifest


def load_weights(path: Path, model: VideoModel, parts: list[str] | None = None) -> list[str]:
    """Load the named parts (default: all the model has) from `path`; returns the tensor names read.

    Only tensors the model holds are read, so a dropped encoder is never loaded.
    """
    model_part_map = model.parts()
    chosen = list(model_part_map) if parts is None else parts
    files = [f"{name}.safetensors" for name in chosen]
    manifest = verify_checkpoint(path, files)
    loaded: list[str] = []
    for name, file in zip(chosen, files, strict=True):
        if file not in manifest["files"]:
            raise CheckpointError(
                f"{path} has no part {name!r} (it has {sorted(manifest['files'])}); wrong checkpoint?"
            )
        module = model_part_map[name]
        expected = module.state_dict()
        with safe_open(str(Path(path) / file), framework="pt") as reader:
            available = set(reader.keys())
            values = {}
            for key, tensor in expected.items():
                if key not in available:
                    raise CheckpointError(
                        f"{path}/{file} lacks tensor {key!r}; the checkpoint was made for another model config"
                    )
                value = reader.get_tensor(key)
                if tuple(value.shape) != tuple(tensor.shape):
                    raise CheckpointError(
                        f"{path}/{file}: tensor {key!r} has shape {list(value.shape)}, the model expects "
                        f"{list(tensor.shape)}; the checkpoint was made for another model config"
                    )
                values[key] = value
                loaded.append(f"{name}/{key}")
        module.load_state_dict(values, strict=True)
    return loaded


def load_model(path: Path, device: str | torch.device = "cpu") -> tuple[VideoModel, dict[str, Any]]:
    """A checkpoint as a ready-to-predict model (eval mode, unused latent heads dropped)."""
    manifest = read_manifest(path)
    config = ModelConfig.from_dict(manifest["config"])
    model = build_model(config)
    model.drop_unused()
    load_weights(path, model)
    return model.to(device).eval(), manifest


def checkpoint_context(manifest: dict[str, Any], override: int | None) -> int:
    """The number of context frames: as asked, else as recorded by training, else 2 (the default)."""
    if override is not None:
        return int(override)
    info = manifest.get("info", {}) or {}
    return int(info.get("context", 2))


def load_optimizer(path: Path, optimizer: torch.optim.Optimizer) -> None:
    manifest = verify_checkpoint(path, ["optimizer.safetensors"])
    if manifest.get("optimizer") is None:
        raise CheckpointError(f"{path} holds no optimizer state; it cannot be resumed from")
    tensors: dict[str, torch.Tensor] = {}
    with safe_open(str(Path(path) / "optimizer.safetensors"), framework="pt") as reader:
        for key in reader.keys():  # noqa: SIM118 (safe_open is not iterable)
            tensors[key] = reader.get_tensor(key)
    meta = manifest["optimizer"]
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        index, field = key.split(".", 1)
        state.setdefault(int(index), {})[field] = value
    for index, scalars in meta["scalars"].items():
        state.setdefault(int(index), {}).update(scalars)
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def _flatten_optimizer(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    state_dict = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, entry in state_dict["state"].items():
        for field, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{index}.{field}"] = value.detach().contiguous().cpu()
            else:
                scalars.setdefault(str(index), {})[field] = value
    return tensors, {"param_groups": state_dict["param_groups"], "scalars": scalars}
