"""Cached features of the frozen encoders: h^1..h^m of every frame of a dataset, computed once.

Frozen encoders only ever see ground-truth frames (teacher forcing), so their features are a fixed
function of the data. Greedy stage m+1 reads them from here instead of loading encoders 1..m. A cache
is keyed by the bytes of those encoders' weights and by the dataset's fingerprint, so it is reused
only when exactly valid; it is written atomically with a manifest and checked (sizes, hashes) on open.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open

from ghvae.checkpoint import load_weights, read_manifest
from ghvae.config import ModelConfig
from ghvae.errors import GhvaeError
from ghvae.fileio import atomic_directory, sha256_file
from ghvae.model import GHVAE
from ghvae.precision import autocast, precision_name
from ghvae.progress import StepProgress

FORMAT = "ghvae-features/1"
DTYPES = {
    "float32": (np.float32, torch.float32),
    "float16": (np.float16, torch.float16),
    "bfloat16": (np.uint16, torch.bfloat16),
}


class FeatureCacheError(GhvaeError):
    """A cache is missing, partial, corrupt or made for other weights or data."""


def encoder_fingerprint(checkpoint: Path, levels: int) -> str:
    """sha256 over the tensors of encoders 1..levels: what the cached features are a function of."""
    digest = hashlib.sha256()
    for k in range(1, levels + 1):
        with safe_open(str(Path(checkpoint) / f"module_{k}.safetensors"), framework="pt") as reader:
            for key in sorted(reader.keys()):
                if key.startswith("encoder."):
                    tensor = reader.get_tensor(key)
                    digest.update(f"{k}/{key}/{list(tensor.shape)}/{tensor.dtype}".encode())
                    digest.update(tensor.contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def cache_key(
    checkpoint: Path, levels: int, dataset_fingerprint: str, dtype: str, device: str = "cpu"
) -> str:
    """Also keyed by the precision the encoders compute in on `device`: the cache must hold what an
    uncached stage and prediction compute there (bf16 autocast on hosts that have it), not more."""
    return _key(encoder_fingerprint(checkpoint, levels), levels, dataset_fingerprint, dtype, device)


def _key(encoders: str, levels: int, dataset_fingerprint: str, dtype: str, device: str) -> str:
    material = f"{FORMAT}|{encoders}|{dataset_fingerprint}|{levels}|{dtype}|{precision_name(device)}"
    return hashlib.sha256(material.encode()).hexdigest()[:24]


@dataclass
class FeatureCache:
    path: Path
    manifest: dict[str, Any]
    arrays: list[np.ndarray]

    @property
    def levels(self) -> int:
        return self.manifest["levels"]

    @classmethod
    def open(cls, path: Path, expect_levels: int | None = None, verify_hashes: bool = True) -> FeatureCache:
        path = Path(path)
        manifest_path = path / "manifest.json"
        if not manifest_path.is_file():
            raise FeatureCacheError(f"{path} is not a complete feature cache (no manifest.json); rebuild it")
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("format") != FORMAT:
            raise FeatureCacheError(
                f"{manifest_path}: format {manifest.get('format')!r}, expected {FORMAT!r}"
            )
        if expect_levels is not None and manifest["levels"] != expect_levels:
            raise FeatureCacheError(
                f"{path} caches {manifest['levels']} levels; this stage needs {expect_levels}"
            )
        np_dtype, _ = DTYPES[manifest["dtype"]]
        arrays = []
        for entry in manifest["files"]:
            file = path / entry["name"]
            if not file.is_file() or file.stat().st_size != entry["bytes"]:
                raise FeatureCacheError(
                    f"{file} is missing or truncated (expected {entry['bytes']} bytes); rebuild the cache"
                )
            if verify_hashes and sha256_file(file) != entry["sha256"]:
                raise FeatureCacheError(
                    f"{file} does not match its recorded sha256; the cache is corrupt, rebuild it"
                )
            array = np.load(file, mmap_mode="r")
            if array.dtype != np_dtype or list(array.shape) != entry["shape"]:
                raise FeatureCacheError(
                    f"{file} holds {array.dtype} {list(array.shape)}, manifest says {entry['shape']}"
                )
            arrays.append(array)
        return cls(path, manifest, arrays)

    def check_valid_for(self, checkpoint: Path, dataset: Any) -> None:
        """Refuse a cache made from other encoder weights or another dataset than this stage uses."""
        if self.manifest["dataset_fingerprint"] != dataset.fingerprint:
            raise FeatureCacheError(
                f"{self.path} was computed for dataset {self.manifest['dataset_fingerprint']}, "
                f"this stage reads {dataset.fingerprint}; rebuild the cache for this dataset"
            )
        if self.manifest["encoder_fingerprint"] != encoder_fingerprint(checkpoint, self.levels):
            raise FeatureCacheError(
                f"{self.path} was computed with other weights of encoders 1..{self.levels} than {checkpoint} holds; "
                "rebuild the cache"
            )

    def gather(self, frame_index: torch.Tensor) -> list[torch.Tensor]:
        """frame_index [B, L] -> one tensor [B, L, C_j, H_j, W_j] per cached level (float32)."""
        _, torch_dtype = DTYPES[self.manifest["dtype"]]
        flat = frame_index.reshape(-1).numpy()
        out = []
        for array in self.arrays:
            values = torch.from_numpy(np.ascontiguousarray(array[flat]))
            if torch_dtype is torch.bfloat16:
                values = values.view(torch.bfloat16)
            # A copy into torch's own (aligned) memory: convolutions on numpy-allocated buffers ran 20x slower.
            out.append(values.to(torch.float32, copy=True).view(*frame_index.shape, *array.shape[1:]))
        return out


def build_feature_cache(
    checkpoint: Path,
    frames: np.ndarray,
    levels: int,
    out: Path,
    *,
    dataset_fingerprint: str,
    dtype: str = "float16",
    batch_size: int = 64,
    device: str = "cpu",
) -> FeatureCache:
    """Encode every frame [N, 3, H, W] uint8 with encoders 1..levels of `checkpoint` into `out`."""
    if dtype not in DTYPES:
        raise FeatureCacheError(f"feature cache dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    config = ModelConfig.from_dict(read_manifest(checkpoint)["config"]).truncated(levels)
    model = GHVAE(config)
    model.drop_unused()
    model.stack[-1].latent = None  # only encoders run here
    load_weights(Path(checkpoint), model, [f"module_{k}" for k in range(1, levels + 1)])
    model.to(device).eval()
    np_dtype, torch_dtype = DTYPES[dtype]
    with torch.no_grad():
        probe = model.encode(torch.zeros(1, *frames.shape[1:], device=device), levels)
        shapes = [[len(frames), *h.shape[1:]] for h in probe]
    encoders = encoder_fingerprint(checkpoint, levels)  # hashed once: the key and the manifest hold it
    key = _key(encoders, levels, dataset_fingerprint, dtype, device)

    def write(tmp: Path) -> None:
        arrays = [
            np.lib.format.open_memmap(tmp / f"level_{j}.npy", mode="w+", dtype=np_dtype, shape=tuple(shape))
            for j, shape in enumerate(shapes, start=1)
        ]
        progress = StepProgress(len(frames), 0, f"caching features of encoders 1..{levels}")
        with torch.no_grad(), autocast(device):
            for start in range(0, len(frames), batch_size):
                batch = torch.from_numpy(np.ascontiguousarray(frames[start : start + batch_size])).to(device)
                for array, h in zip(arrays, model.encode(batch.float() / 255.0, levels), strict=True):
                    h = h.to(torch_dtype).cpu()
                    array[start : start + len(batch)] = (
                        h.view(torch.uint16) if torch_dtype is torch.bfloat16 else h
                    ).numpy()
                progress.update(min(start + batch_size, len(frames)))
        progress.close()
        files = []
        for j, (array, shape) in enumerate(zip(arrays, shapes, strict=True), start=1):
            array.flush()
            del array
            file = tmp / f"level_{j}.npy"
            files.append(
                {"name": file.name, "shape": shape, "bytes": file.stat().st_size, "sha256": sha256_file(file)}
            )
        manifest = {
            "format": FORMAT,
            "key": key,
            "levels": levels,
            "dtype": dtype,
            "precision": precision_name(device),
            "num_frames": len(frames),
            "dataset_fingerprint": dataset_fingerprint,
            "encoder_fingerprint": encoders,
            "checkpoint": str(checkpoint),
            "files": files,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))

    atomic_directory(Path(out), write)
    return FeatureCache.open(Path(out), levels)
