"""Writing LeRobot v3 datasets with lerobot's own writer, atomically.

A new dataset is written into a hidden sibling directory and renamed into place once finalized, so an
interrupted run leaves nothing at DIR. An append goes into the existing dataset (lerobot's resume writes
new data, video and episode-metadata files, and rewrites only the small top-level meta files); before it
starts, the list of existing files and a copy of those meta files are kept in DIR/.ghvae-append, and any
failure (an exception, Ctrl-C, or a crash noticed on the next open) restores exactly what was there.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import logging
import os
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ghvae.data.meta import META_FILE, read_meta, write_meta
from ghvae.errors import DataError
from ghvae.fileio import atomic_write_json

log = logging.getLogger("ghvae.data")
APPEND_JOURNAL = ".ghvae-append"
WRITE_LOCK = ".ghvae-write.lock"
_IGNORED = (APPEND_JOURNAL, ".ghvae-cache", WRITE_LOCK)

# Simulated 64x64 frames in near-lossless video: H.264 at crf 0 in full-chroma yuv444p (every pixel
# within 1 of 255 of the render, 2 KB a frame). LeRobot's default, AV1 at crf 30 in yuv420p, shares one
# colour between 2x2 pixels and moved pixels by 3.4 levels of 255 on average and up to 122 at object
# edges: at 64x64 the arm and the objects are a few pixels wide, and every model learned those errors.
NEAR_LOSSLESS_VIDEO = {"vcodec": "h264", "pix_fmt": "yuv444p", "crf": 0, "preset": "medium"}


class _WriteLock:
    """An exclusive, non-blocking lock on a dataset directory for the whole of one append, so a second
    writer is refused instead of mistaking the first one's journal for an interrupted append."""

    def __init__(self, root: Path) -> None:
        self.handle = open(root / WRITE_LOCK, "a")  # noqa: SIM115 - held until release()
        try:
            fcntl.flock(self.handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.handle.close()
            raise DataError(f"another ghvae process is writing to {root}; wait for it to finish") from None

    def release(self) -> None:
        if not self.handle.closed:
            fcntl.flock(self.handle, fcntl.LOCK_UN)
            self.handle.close()


def _quiet_encoders() -> None:
    """SVT-AV1 prints its configuration per episode, libav a line per muxed file and `datasets` a bar per
    save (lerobot re-enables them): keep the output to our own progress bar."""
    os.environ.setdefault("SVT_LOG", "1")
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")  # has priority over re-enabling
    warnings.filterwarnings("ignore", message="Cannot enable progress bars")
    import av
    import datasets

    datasets.disable_progress_bars()
    datasets.utils.logging.set_verbosity_error()
    av.logging.set_level(av.logging.ERROR)
    av.logging.set_libav_level(av.logging.ERROR)  # what libav's own callback obeys


def _listing(root: Path) -> list[str]:
    files = []
    for path in root.rglob("*"):
        rel = path.relative_to(root)
        if rel.parts[0] in _IGNORED or not path.is_file():
            continue
        files.append(str(rel))
    return sorted(files)


def rollback_interrupted_append(root: Path) -> bool:
    """Undo an append that did not finish; True if there was one."""
    journal = root / APPEND_JOURNAL
    if not journal.is_dir():
        return False
    listing_path = journal / "files.json"
    if listing_path.is_file():
        before = set(json.loads(listing_path.read_text()))
        for rel in _listing(root):
            if rel not in before:
                (root / rel).unlink()
        for directory in sorted((p for p in root.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
            rel = directory.relative_to(root)
            if rel.parts[0] not in _IGNORED and not any(directory.iterdir()):
                directory.rmdir()
        backup = journal / "meta"
        for path in backup.rglob("*") if backup.is_dir() else []:
            if path.is_file():
                target = root / "meta" / path.relative_to(backup)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, target)
    shutil.rmtree(journal)
    return True


def classify_target(out: Path) -> str:
    """'new' (missing or an empty directory) or 'append' (a ghvae dataset); anything else is an error."""
    if out.exists() and not out.is_dir():
        raise DataError(f"{out} is a file, not a dataset directory; choose a new or empty directory")
    if not out.exists() or not any(p.name != WRITE_LOCK for p in out.iterdir()):
        return "new"
    if rollback_interrupted_append(out):
        log.warning("%s: an earlier append was interrupted; restored the dataset as it was before it", out)
    if (out / "meta" / "info.json").is_file():
        if read_meta(out) is None:
            raise DataError(
                f"{out} is a LeRobot dataset not written by ghvae (no meta/{META_FILE}); ghvae appends only "
                "to its own datasets: choose a new or empty directory"
            )
        return "append"
    found = sorted(p.name for p in out.iterdir())[:5]
    raise DataError(
        f"{out} holds something else ({', '.join(found)}{', ...' if len(found) == 5 else ''}), not a ghvae "
        "dataset: choose a new or empty directory, or an existing ghvae dataset to append to"
    )


class LeRobotWriter:
    """Context manager around LeRobotDataset.create / resume, add_frame, save_episode, finalize.

    `check_existing(meta)` runs before an append and raises DataError when the existing dataset does not
    match (another environment, other features); `update_meta(meta)` returns the ghvae.json to store.
    """

    def __init__(
        self,
        out: Path,
        *,
        features: dict[str, dict[str, Any]],
        fps: int,
        robot_type: str | None,
        check_existing: Callable[[dict[str, Any], dict[str, Any]], None],
        update_meta: Callable[[dict[str, Any] | None, int], dict[str, Any]],
        video: dict[str, Any] | None = None,
    ) -> None:
        """`video`: lerobot RGBEncoderConfig fields for a new dataset (None: lerobot's default); an append
        keeps the encoding the dataset was written with."""
        self.out = Path(out)
        self.video = video
        self.features, self.fps, self.robot_type = features, fps, robot_type
        self.check_existing, self.update_meta = check_existing, update_meta
        self._lock: _WriteLock | None = None
        if (self.out / "meta" / META_FILE).is_file() or (self.out / APPEND_JOURNAL).is_dir():
            self._lock = _WriteLock(self.out)  # our dataset: hold it while we look and append
        try:
            self.mode = classify_target(self.out)
            self.existing_meta: dict[str, Any] | None = None
            self.first_episode = 0
            if self.mode == "append":
                self.existing_meta = read_meta(self.out)
                info = json.loads((self.out / "meta" / "info.json").read_text())
                self.check_existing(self.existing_meta, info)
                if int(info.get("fps", fps)) != fps:
                    raise DataError(f"{self.out} was recorded at {info.get('fps')} fps, this run at {fps}")
                self.first_episode = int(info.get("total_episodes", 0))
        except BaseException:
            self.release()
            raise
        self.dataset: Any = None
        self.episodes_written = 0

    def __enter__(self) -> LeRobotWriter:
        try:
            return self._start()
        except BaseException:
            self.release()
            raise

    def _start(self) -> LeRobotWriter:
        _quiet_encoders()
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        repo_id = f"ghvae/{self.out.name or 'dataset'}"
        common = {"video_backend": "pyav", "streaming_encoding": True, "encoder_threads": 1}
        if self.mode == "new":
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.root = self.out.parent / f".{self.out.name}.partial-{os.getpid()}"
            shutil.rmtree(self.root, ignore_errors=True)
            try:
                from lerobot.configs.video import RGBEncoderConfig

                self.dataset = LeRobotDataset.create(
                    repo_id,
                    fps=self.fps,
                    features=self.features,
                    root=self.root,
                    robot_type=self.robot_type,
                    rgb_encoder=RGBEncoderConfig(**self.video) if self.video else None,
                    **common,
                )
            except BaseException:
                shutil.rmtree(self.root, ignore_errors=True)
                raise
        else:
            self.root = self.out
            journal = self.out / APPEND_JOURNAL
            journal.mkdir()
            try:
                shutil.copytree(
                    self.out / "meta",
                    journal / "meta",
                    ignore=shutil.ignore_patterns("episodes"),
                    dirs_exist_ok=True,
                )
                atomic_write_json(journal / "files.json", _listing(self.out))
                self.dataset = LeRobotDataset.resume(
                    repo_id, root=self.out, rgb_encoder=recorded_encoder(self.out), **common
                )
            except BaseException:
                rollback_interrupted_append(self.out)
                raise
        return self

    def add_episode(self, frames: list[dict[str, Any]], task: str) -> None:
        for frame in frames:
            self.dataset.add_frame({**frame, "task": task})
        self.dataset.save_episode()
        self.episodes_written += 1

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        try:
            self._finish(exc_type is not None)
        finally:
            self.release()

    def _finish(self, failed: bool) -> None:
        try:
            self.dataset.finalize()
        except BaseException:
            if not failed:
                self._undo()
                raise
        if failed:
            self._undo()
            return
        try:
            write_meta(self.root, self.update_meta(self.existing_meta, self.first_episode))
            if self.mode == "new":
                try:
                    os.replace(self.root, self.out)  # also replaces an empty directory
                except OSError as error:
                    raise DataError(f"{self.out} was filled by another process meanwhile ({error})") from None
            else:
                shutil.rmtree(self.out / APPEND_JOURNAL)
        except BaseException:
            self._undo()
            raise

    def _undo(self) -> None:
        if self.mode == "new":
            shutil.rmtree(self.root, ignore_errors=True)
        else:
            rollback_interrupted_append(self.out)

    def release(self) -> None:
        """Give up the directory lock (done on exit; call it if the writer is never entered)."""
        if self._lock is not None:
            self._lock.release()  # the lock file stays: unlinking it would race with a waiting opener
            self._lock = None


def recorded_encoder(root: Path) -> Any:
    """The RGB encoder settings a dataset's videos were written with (from meta/info.json), so an append
    encodes its new files the same way; lerobot's resume would otherwise use its default codec."""
    from lerobot.configs.video import RGBEncoderConfig

    fields = {f.name for f in dataclasses.fields(RGBEncoderConfig)}
    info = json.loads((root / "meta" / "info.json").read_text())
    for feature in info.get("features", {}).values():
        video = feature.get("info") or {}
        if feature.get("dtype") == "video" and not video.get("is_depth_map"):
            recorded = {k.removeprefix("video."): v for k, v in video.items() if k.startswith("video.")}
            recorded["vcodec"] = recorded.pop("codec", None)
            return RGBEncoderConfig(**{k: v for k, v in recorded.items() if k in fields})
    return None


def stack_frames(columns: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """{feature: [T, ...]} -> T frame dicts for add_frame."""
    length = len(next(iter(columns.values())))
    return [{key: values[t] for key, values in columns.items()} for t in range(length)]
