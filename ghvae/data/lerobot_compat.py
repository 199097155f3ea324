"""Opening our datasets with lerobot's own `LeRobotDataset`, with the video decoder chosen quietly.

lerobot picks its decoder when none is given by importing torchcodec; where torchcodec is installed but
its FFmpeg libraries are not (as in this project's environment: PyAV brings its own FFmpeg), that probe
logs torchcodec's whole library-loading traceback before falling back to pyav. Choosing the backend here
(the same test, without the log) gives lerobot an explicit `video_backend`, so nothing is printed.
"""

from __future__ import annotations

import functools
import importlib
from pathlib import Path
from typing import Any


@functools.cache
def video_backend() -> str:
    """torchcodec where it loads (it is faster), else pyav: what lerobot would choose, without its log."""
    try:
        importlib.import_module("torchcodec")
    except (ImportError, OSError, RuntimeError):
        return "pyav"
    return "torchcodec"


def open_lerobot_dataset(location: str | Path, **kwargs: Any) -> Any:
    """lerobot's `LeRobotDataset` for a local dataset directory (or a Hub repo id in the local cache)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    kwargs.setdefault("video_backend", video_backend())
    path = Path(location)
    if path.is_dir():
        return LeRobotDataset(f"ghvae/{path.name}", root=path, **kwargs)
    return LeRobotDataset(str(location), **kwargs)
