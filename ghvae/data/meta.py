"""`meta/ghvae.json`: what ghvae records beside lerobot's own metadata.

The environment name and keyword arguments (so a planning task remakes its environment), the physics
state layout, how stride-reduced actions combine, and one entry per collection or import run (policy,
seed, episode range, the share of episodes in which an object moved). lerobot ignores the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ghvae.errors import DataError
from ghvae.fileio import atomic_write_json

META_FILE = "ghvae.json"
FORMAT = "ghvae-dataset/1"


def meta_path(root: Path) -> Path:
    return Path(root) / "meta" / META_FILE


def read_meta(root: Path) -> dict[str, Any] | None:
    path = meta_path(root)
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DataError(f"{path} is corrupt ({error}); restore it from a copy of the dataset") from None
    if meta.get("format") != FORMAT:
        raise DataError(f"{path} has format {meta.get('format')!r}; this ghvae reads {FORMAT!r}")
    return meta


def write_meta(root: Path, meta: dict[str, Any]) -> None:
    atomic_write_json(meta_path(root), {**meta, "format": FORMAT})
