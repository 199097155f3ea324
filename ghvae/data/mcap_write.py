"""Writing MCAP: episodes as one file that Foxglove opens, and that `ghvae import-mcap` splits back.

Frames go as foxglove.CompressedImage (protobuf, PNG by default so a round trip is lossless), actions and
states as JSON `{timestamp, data: [...]}` messages, and a `ghvae.episodes` metadata record holds each
episode's time range.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from ghvae.errors import DataError

EPISODES_METADATA = "ghvae.episodes"  # each episode's time range, which `ghvae.data.mcap_align` reads

_VECTOR_SCHEMA = {
    "type": "object",
    "title": "ghvae.Vector",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "data": {"type": "array", "items": {"type": "number"}},
        "names": {"type": "array", "items": {"type": "string"}},
    },
}


class EpisodeMcapWriter:
    """Episodes -> one MCAP file that Foxglove opens; written beside the target and renamed on close."""

    def __init__(self, path: Path, *, fps: float, camera: str = "camera", image_format: str = "png") -> None:
        if image_format not in ("png", "jpeg"):
            raise DataError(f"image format must be png or jpeg, got {image_format!r}")
        if fps <= 0:
            raise DataError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._handle = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
        self._writer = Writer(self._handle, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="ghvae")
        self._message = CompressedImage
        image_schema = register_schema(self._writer, CompressedImage)
        vector_schema = self._writer.register_schema(
            "ghvae.Vector", "jsonschema", json.dumps(_VECTOR_SCHEMA).encode()
        )
        self.fps, self.image_format, self.camera = fps, image_format, camera
        self.image_topic = f"/{camera}/image"
        self._channels = {
            "image": self._writer.register_channel(self.image_topic, "protobuf", image_schema),
            "action": self._writer.register_channel("/action", "json", vector_schema),
            "state": self._writer.register_channel("/state", "json", vector_schema),
        }
        self._extra: dict[str, int] = {}
        self._vector_schema = vector_schema
        self._image_schema = image_schema
        self._episodes: list[dict[str, Any]] = []
        self._next_time = 0
        self._closed = False

    def _stamp(self, t: int) -> dict[str, int]:
        return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}

    def _image(self, channel: int, frame: np.ndarray, t: int, sequence: int) -> None:
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise DataError(f"frames must be uint8 [H, W, 3], got {frame.dtype} {frame.shape}")
        ext = ".png" if self.image_format == "png" else ".jpg"
        ok, encoded = cv2.imencode(ext, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if not ok:
            raise DataError("a frame could not be encoded")
        msg = self._message(frame_id=self.camera, data=encoded.tobytes(), format=self.image_format)
        msg.timestamp.seconds, msg.timestamp.nanos = t // 1_000_000_000, t % 1_000_000_000
        self._writer.add_message(
            channel, log_time=t, publish_time=t, data=msg.SerializeToString(), sequence=sequence
        )

    def _vector(
        self, channel: int, values: np.ndarray, t: int, sequence: int, names: list[str] | None
    ) -> None:
        body: dict[str, Any] = {
            "timestamp": self._stamp(t),
            "data": [float(v) for v in np.asarray(values).ravel()],
        }
        if names:
            body["names"] = names
        self._writer.add_message(
            channel, log_time=t, publish_time=t, data=json.dumps(body).encode(), sequence=sequence
        )

    def add_episode(
        self,
        frames: Sequence[np.ndarray],
        actions: np.ndarray | None = None,
        states: np.ndarray | None = None,
        *,
        episode_index: int | None = None,
        extra_images: dict[str, Sequence[np.ndarray]] | None = None,
        action_names: list[str] | None = None,
        state_names: list[str] | None = None,
    ) -> None:
        """Frame k and actions[k] / states[k] are logged at the same time, start + k / fps. Actions may be
        one shorter than frames (action k is taken between frames k and k+1)."""
        n = len(frames)
        if n == 0:
            raise DataError("an episode needs at least one frame")
        for name, values in (("actions", actions), ("states", states)):
            if values is not None and len(values) not in (n, n - 1):
                raise DataError(
                    f"{len(values)} {name} for {n} frames: give one per frame (or one fewer actions)"
                )
        start = self._next_time
        step = int(round(1e9 / self.fps))
        times = [start + k * step for k in range(n)]
        for k, t in enumerate(times):
            self._image(self._channels["image"], frames[k], t, k)
            if actions is not None and k < len(actions):
                self._vector(self._channels["action"], actions[k], t, k, action_names)
            if states is not None and k < len(states):
                self._vector(self._channels["state"], states[k], t, k, state_names)
        for topic, images in (extra_images or {}).items():
            if topic not in self._extra:
                self._extra[topic] = self._writer.register_channel(topic, "protobuf", self._image_schema)
            for k, frame in enumerate(images):
                self._image(self._extra[topic], frame, times[min(k, n - 1)], k)
        index = len(self._episodes) if episode_index is None else int(episode_index)
        self._episodes.append({"episode_index": index, "start_ns": times[0], "end_ns": times[-1]})
        self._next_time = times[-1] + step + 1_000_000_000  # a one-second gap between episodes

    def close(self) -> Path:
        if self._closed:
            return self.path
        try:
            self._writer.add_metadata(
                EPISODES_METADATA,
                {
                    "episodes": json.dumps(self._episodes),
                    "fps": repr(float(self.fps)),
                    "image_topic": self.image_topic,
                },
            )
            self._writer.finish()
            self._handle.flush()
            os.fsync(self._handle.fileno())
            self._handle.close()
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return self.path

    def abort(self) -> None:
        if not self._handle.closed:
            self._handle.close()
        self._tmp.unlink(missing_ok=True)
        self._closed = True

    def __enter__(self) -> EpisodeMcapWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_episode_mcap(
    path: Path,
    frames: Sequence[np.ndarray],
    actions: np.ndarray | None = None,
    states: np.ndarray | None = None,
    *,
    fps: float = 10.0,
    camera: str = "camera",
    image_format: str = "png",
    extra_images: dict[str, Sequence[np.ndarray]] | None = None,
    action_names: list[str] | None = None,
    state_names: list[str] | None = None,
) -> Path:
    """One episode (e.g. a planning trial: executed frames, actions, states, and optionally the predicted
    frames under `extra_images={"/prediction/image": ...}`) as an MCAP file that Foxglove opens."""
    with EpisodeMcapWriter(path, fps=fps, camera=camera, image_format=image_format) as writer:
        writer.add_episode(
            frames,
            actions,
            states,
            extra_images=extra_images,
            action_names=action_names,
            state_names=state_names,
        )
    return Path(path)
