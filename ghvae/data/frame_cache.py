"""The decoded-frame cache: every frame of a dataset, decoded once, resized, stored uint8 [N, 3, H, W].

A memory map, so data-loader workers share the pages and a window costs a copy, not a video seek. It lives
in a directory named by the dataset fingerprint (content identity + image key + size): appending episodes
changes the fingerprint, so a stale cache is never read, and it is pruned once the new one is built. The
frames file is written beside its final name and renamed; the manifest, written last, says it is complete,
and carries digests of sampled frames, so a truncated or overwritten file is detected and rebuilt.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ghvae.data.frames import decode_image_bytes, decode_video, prepare_frame
from ghvae.data.lerobot_io import LeRobotLayout, lerobot_home
from ghvae.errors import DataError
from ghvae.fileio import atomic_write_json
from ghvae.progress import StepProgress

FORMAT = "ghvae-frames/1"
SAMPLE_DIGESTS = 16
_HEAD_TAIL = 1 << 16
log = logging.getLogger("ghvae.data")


def _file_identity(path: Path) -> list[Any]:
    size = path.stat().st_size
    digest = hashlib.blake2b(digest_size=12)
    with open(path, "rb") as f:
        digest.update(f.read(_HEAD_TAIL))
        if size > _HEAD_TAIL:
            f.seek(max(size - _HEAD_TAIL, _HEAD_TAIL))
            digest.update(f.read(_HEAD_TAIL))
    return [size, digest.hexdigest()]


def content_identity(layout: LeRobotLayout) -> dict[str, Any]:
    """What makes two copies of a dataset the same: features, episodes, and each data/video file's size
    and head/tail bytes (not paths or modification times, so a copied dataset keeps its caches)."""
    files = sorted([*layout.data_files(), *(layout.root / "videos").glob("**/*.mp4")])
    info = layout.info
    return {
        "features": {k: [f.get("dtype"), f.get("shape")] for k, f in sorted(info["features"].items())},
        "fps": info.get("fps"),
        "episodes": [[e.index, e.length, e.start] for e in layout.episodes],
        "files": {str(p.relative_to(layout.root)): _file_identity(p) for p in files},
    }


def fingerprint(layout: LeRobotLayout, image_key: str, size: tuple[int, int]) -> str:
    material = json.dumps(
        {"format": FORMAT, "content": content_identity(layout), "image_key": image_key, "size": list(size)},
        sort_keys=True,
    )
    return hashlib.sha256(material.encode()).hexdigest()[:20]


def default_cache_dir(root: Path) -> Path:
    """`<root>/.ghvae-cache`, or under $HF_LEROBOT_HOME for a read-only or Hub-cache snapshot."""
    in_hub_cache = "snapshots" in root.parts and any(p.startswith("datasets--") for p in root.parts)
    if not in_hub_cache and os.access(root, os.W_OK):
        return root / ".ghvae-cache"
    return lerobot_home() / ".ghvae-cache" / hashlib.sha256(str(root).encode()).hexdigest()[:12]


def _sample_rows(num_frames: int) -> list[int]:
    return sorted({int(i) for i in np.linspace(0, num_frames - 1, min(SAMPLE_DIGESTS, num_frames))})


def _digest(row: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(row).tobytes(), digest_size=16).hexdigest()


@contextmanager
def _locked(directory: Path):
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def decode_all(
    layout: LeRobotLayout, image_key: str, size: tuple[int, int], out: np.ndarray, progress: bool = True
) -> None:
    """Decode every frame of `image_key` into out[global_index] (uint8 [N, 3, h, w])."""
    feature = layout.features[image_key]
    bar = StepProgress(layout.num_frames, description=f"decoding {image_key}", enabled=progress)
    done = 0
    filled = np.zeros(len(out), dtype=bool)
    try:
        if feature["dtype"] == "video":
            by_file: dict[Path, list[tuple[float, int]]] = {}
            for episode in layout.episodes:
                path, t0 = episode.videos[image_key]
                by_file.setdefault(path, []).extend(
                    (t0 + i / layout.fps, episode.start + i) for i in range(episode.length)
                )
            for path, wanted in by_file.items():
                times = np.array([t for t, _ in wanted])
                rows = np.array([r for _, r in wanted])

                def emit(i: int, rgb: np.ndarray, rows: np.ndarray = rows) -> None:
                    nonlocal done
                    out[rows[i]] = prepare_frame(rgb, size)
                    filled[rows[i]] = True
                    done += 1
                    if done % 256 == 0:
                        bar.update(done)

                decode_video(path, times, emit, tolerance=0.4 / layout.fps)
        else:
            for path in layout.data_files():
                table = pq.read_table(path, columns=["index", image_key]).to_pydict()
                for index, cell in zip(table["index"], table[image_key], strict=True):
                    data = cell.get("bytes") if isinstance(cell, dict) else cell
                    if data is None and isinstance(cell, dict) and cell.get("path"):
                        data = (layout.root / cell["path"]).read_bytes()
                    out[index] = prepare_frame(decode_image_bytes(data, f"{path} row {index}"), size)
                    filled[index] = True
                    done += 1
                    if done % 256 == 0:
                        bar.update(done)
        bar.update(done)
    finally:
        bar.close()
    missing = np.flatnonzero(~filled)
    if len(missing):
        raise DataError(
            f"{layout.source}: {len(missing)} frames of {image_key!r} could not be decoded "
            f"(first missing global index {missing[0]})"
        )


class FrameCache:
    """Opens the cache of (dataset, image key, size), building it first when missing, stale or corrupt."""

    def __init__(
        self,
        layout: LeRobotLayout,
        image_key: str,
        size: tuple[int, int],
        cache_dir: Path | None = None,
        fingerprint_value: str | None = None,
    ) -> None:
        self.layout, self.image_key, self.size = layout, image_key, size
        self.fingerprint = fingerprint_value or fingerprint(layout, image_key, size)
        self.base = Path(cache_dir) if cache_dir is not None else default_cache_dir(layout.root)
        self.directory = self.base / f"frames-{self.fingerprint}"
        self.frames_path = self.directory / "frames.u8"
        self.manifest_path = self.directory / "manifest.json"
        self.num_frames = max((e.stop for e in layout.episodes), default=0)
        self.shape = (self.num_frames, 3, size[0], size[1])

    def _valid(self) -> bool:
        try:
            manifest = json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        expected = int(np.prod(self.shape))
        if (
            manifest.get("format") != FORMAT
            or manifest.get("fingerprint") != self.fingerprint
            or manifest.get("shape") != list(self.shape)
            or not self.frames_path.is_file()
            or self.frames_path.stat().st_size != expected
        ):
            log.warning("frame cache %s is incomplete or stale; rebuilding it", self.directory)
            return False
        frames = np.memmap(self.frames_path, dtype=np.uint8, mode="r", shape=self.shape)
        for row, digest in manifest.get("samples", {}).items():
            if _digest(frames[int(row)]) != digest:
                log.warning(
                    "frame cache %s is corrupt (frame %s changed); rebuilding it", self.directory, row
                )
                return False
        return True

    def open(self, progress: bool = True) -> np.memmap:
        if self.num_frames == 0:
            raise DataError(f"{self.layout.source} holds no frames")
        if not self._valid():
            with _locked(self.directory):
                if not self._valid():  # another process may have built it while we waited
                    self._build(progress)
            self._prune_stale()
        return np.memmap(self.frames_path, dtype=np.uint8, mode="r", shape=self.shape)

    def _build(self, progress: bool) -> None:
        self.manifest_path.unlink(missing_ok=True)
        tmp = self.directory / f".frames.u8.{os.getpid()}.tmp"
        try:
            frames = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=self.shape)
            decode_all(self.layout, self.image_key, self.size, frames, progress)
            frames.flush()
            samples = {str(r): _digest(frames[r]) for r in _sample_rows(self.num_frames)}
            del frames
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, self.frames_path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        atomic_write_json(
            self.manifest_path,
            {
                "format": FORMAT,
                "fingerprint": self.fingerprint,
                "root": str(self.layout.root),
                "image_key": self.image_key,
                "size": list(self.size),
                "shape": list(self.shape),
                "samples": samples,
            },
        )

    def _prune_stale(self) -> None:
        """Remove caches of earlier contents of the same dataset, key and size (e.g. before an append)."""
        for other in self.base.glob("frames-*"):
            if other == self.directory:
                continue
            try:
                manifest = json.loads((other / "manifest.json").read_text())
            except (OSError, json.JSONDecodeError):
                continue
            same = (
                manifest.get("root") == str(self.layout.root)
                and manifest.get("image_key") == self.image_key
                and manifest.get("size") == list(self.size)
            )
            if same:
                shutil.rmtree(other, ignore_errors=True)
