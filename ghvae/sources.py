"""Training data by specification: what a stage config's `data` mapping names."""

from __future__ import annotations

from typing import Any

from torch.utils.data import Dataset

from ghvae.errors import DataError

DATA_KINDS = ("synthetic", "lerobot")


def open_dataset(spec: dict[str, Any], split: str) -> Dataset:
    """spec: {"kind": "synthetic" | "lerobot", "context": C, "horizon": T, ...kind-specific fields}."""
    spec = dict(spec)
    kind = spec.pop("kind", "lerobot")
    if kind == "synthetic":
        from ghvae.synthetic import SyntheticShapes

        return SyntheticShapes(split=split, **spec)
    if kind == "lerobot":
        from ghvae.data.windows import WindowDataset

        source = spec.pop("source", None)
        if source is None:
            raise DataError("data.source is required for a LeRobot dataset (a local root or a Hub repo id)")
        return WindowDataset(source, split=split, **spec)
    raise DataError(f"data.kind must be one of {DATA_KINDS}, got {kind!r}")
