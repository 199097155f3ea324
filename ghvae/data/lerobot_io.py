"""Reading LeRobot v3 datasets directly with pyarrow (no lerobot import on the read path).

Why not `LeRobotDataset.__getitem__`: it returns float64 columns as float32 (a physics state read that
way no longer replays exactly), it decodes video one timestamp at a time, and importing lerobot costs
seconds per process (every data-loader worker would pay it). The layout read here is the one lerobot
writes: `meta/info.json`, `meta/episodes/chunk-*/file-*.parquet`, `data/...parquet`, `videos/<key>/...mp4`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ghvae.errors import DataError

IMAGE_DTYPES = ("video", "image")
HUB_REVISIONS = ("v3.0", None)


@dataclass(frozen=True)
class EpisodeInfo:
    """One episode's place in the dataset: its global frame range and, per video key, its file and span."""

    index: int
    length: int
    start: int  # global index of its first frame
    videos: dict[str, tuple[Path, float]] = field(default_factory=dict)  # key -> (file, from_timestamp)

    @property
    def stop(self) -> int:
        return self.start + self.length


@dataclass
class LeRobotLayout:
    root: Path
    info: dict[str, Any]
    episodes: list[EpisodeInfo]
    source: str

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info["features"]

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def num_frames(self) -> int:
        return sum(e.length for e in self.episodes)

    def image_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") in IMAGE_DTYPES]

    def describe_features(self) -> str:
        return ", ".join(
            f"{k} ({f.get('dtype')} {list(f.get('shape', []))})" for k, f in self.features.items()
        )

    def require_feature(self, key: str, what: str) -> dict[str, Any]:
        if key not in self.features:
            raise DataError(
                f"{what} {key!r} is not a feature of {self.source}; it has: {self.describe_features()}"
            )
        return self.features[key]

    def data_files(self) -> list[Path]:
        files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DataError(f"{self.source} has no data files under {self.root / 'data'}")
        return files

    def ghvae_meta(self) -> dict[str, Any] | None:
        path = self.root / "meta" / "ghvae.json"
        return json.loads(path.read_text()) if path.is_file() else None


def lerobot_home() -> Path:
    """$HF_LEROBOT_HOME as lerobot computes it (read at call time, so tests can point it elsewhere)."""
    if "HF_LEROBOT_HOME" in os.environ:
        return Path(os.environ["HF_LEROBOT_HOME"]).expanduser()
    hf_home = os.environ.get(
        "HF_HOME", str(Path(os.environ.get("XDG_CACHE_HOME", "~/.cache")) / "huggingface")
    )
    return Path(hf_home).expanduser() / "lerobot"


def resolve_root(source: str | Path) -> Path:
    """A local dataset directory, `$HF_LEROBOT_HOME/<repo_id>`, or a Hub snapshot already in the local
    cache (never downloaded: this only reads what is there)."""
    path = Path(source).expanduser()
    if path.exists():
        if not (path / "meta" / "info.json").is_file():
            raise DataError(f"{path} is not a LeRobot dataset: it has no meta/info.json")
        return path
    text = str(source)
    if text.count("/") != 1 or text.startswith((".", "/", "~")):
        raise DataError(f"{text!r} is neither an existing dataset directory nor a Hub repo id (owner/name)")
    home = lerobot_home()
    if (home / text / "meta" / "info.json").is_file():
        return home / text
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    for revision in HUB_REVISIONS:
        try:
            snapshot = Path(
                snapshot_download(
                    text,
                    repo_type="dataset",
                    revision=revision,
                    cache_dir=home / "hub",
                    local_files_only=True,
                )
            )
        except (LocalEntryNotFoundError, FileNotFoundError, ValueError):
            continue
        if (snapshot / "meta" / "info.json").is_file():
            return snapshot
    raise DataError(
        f"dataset {text!r} is not on this machine: looked in {home / text} and the Hub cache {home / 'hub'} "
        "(nothing is downloaded; fetch it once with network access, or pass a local directory)"
    )


def action_width(source: str | Path, key: str) -> int | None:
    """The width of feature `key` of a dataset on this machine; None when the dataset or key is not
    there (yet: a plan may collect it)."""
    try:
        info = json.loads((resolve_root(source) / "meta" / "info.json").read_text())
    except (DataError, json.JSONDecodeError, OSError):
        return None
    feature = info.get("features", {}).get(key)
    if feature is None:
        return None
    return int(np.prod(feature.get("shape") or [1]))


def _episode_columns(files: list[Path]) -> pa.Table:
    wanted = None
    tables = []
    for path in files:
        schema = pq.read_schema(path)
        wanted = [
            n
            for n in schema.names
            if n in ("episode_index", "length", "dataset_from_index")
            or (
                n.startswith("videos/")
                and n.rsplit("/", 1)[-1] in ("chunk_index", "file_index", "from_timestamp")
            )
        ]
        tables.append(pq.read_table(path, columns=wanted))
    return pa.concat_tables(tables, promote_options="default")


def open_layout(source: str | Path) -> LeRobotLayout:
    root = resolve_root(source)
    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DataError(f"cannot read {info_path}: {error}") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise DataError(
            f"{root} is a LeRobot {version or 'unknown-version'} dataset; only v3 is read here "
            "(convert it with lerobot's convert_dataset_v21_to_v30 script)"
        )
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DataError(f"{root} has no episode metadata (meta/episodes/*.parquet): was it finalized?")
    table = _episode_columns(files).to_pydict()
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    video_template = info.get("video_path") or ""
    episodes = []
    for row in range(len(table["episode_index"])):
        videos = {}
        for key in video_keys:
            chunk = table[f"videos/{key}/chunk_index"][row]
            index = table[f"videos/{key}/file_index"][row]
            rel = video_template.format(video_key=key, chunk_index=chunk, file_index=index)
            videos[key] = (root / rel, float(table[f"videos/{key}/from_timestamp"][row]))
        episodes.append(
            EpisodeInfo(
                index=int(table["episode_index"][row]),
                length=int(table["length"][row]),
                start=int(table["dataset_from_index"][row]),
                videos=videos,
            )
        )
    episodes.sort(key=lambda e: e.index)
    return LeRobotLayout(root=root, info=info, episodes=episodes, source=str(source))


def _to_numpy(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_fixed_size_list(array.type):
        width = array.type.list_size
        return np.asarray(array.flatten().to_numpy(zero_copy_only=False)).reshape(len(array), width)
    if pa.types.is_list(array.type) or pa.types.is_large_list(array.type):
        rows = array.to_pylist()
        return np.asarray(rows)
    return array.to_numpy(zero_copy_only=False)


def read_columns(layout: LeRobotLayout, keys: list[str]) -> dict[str, np.ndarray]:
    """Whole columns, in global frame order, at the precision they were stored with (float64 stays)."""
    for key in keys:
        if key not in ("index", "episode_index", "frame_index", "timestamp", "task_index"):
            layout.require_feature(key, "column")
    names = list(dict.fromkeys(["index", *keys]))
    table = pa.concat_tables([pq.read_table(path, columns=names) for path in layout.data_files()])
    order = np.argsort(_to_numpy(table.column("index")), kind="stable")
    out = {}
    for key in keys:
        values = _to_numpy(table.column(key))[order]
        shape = layout.features.get(key, {}).get("shape")
        if shape is not None and list(shape) == [1] and values.ndim == 1:
            values = values[:, None]  # lerobot stores a one-wide feature as a plain column
        out[key] = values
    return out


def read_column(source: LeRobotLayout | str | Path, key: str) -> np.ndarray:
    layout = source if isinstance(source, LeRobotLayout) else open_layout(source)
    return read_columns(layout, [key])[key]


def read_tasks(layout: LeRobotLayout) -> dict[int, str]:
    """task_index -> task string (lerobot stores the strings as the index of meta/tasks.parquet)."""
    path = layout.root / "meta" / "tasks.parquet"
    if not path.is_file():
        return {}
    table = pq.read_table(path)
    names = table.column_names
    data = table.to_pydict()
    if "task_index" not in data:
        return {}
    texts = data.get("task") or data.get("__index_level_0__") or data.get(names[0])
    return {int(i): str(t) for i, t in zip(data["task_index"], texts, strict=True)}
