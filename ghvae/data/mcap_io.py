"""MCAP in and out: decoding image and numeric topics, and writing episodes as Foxglove messages.

Reading decodes ROS 2 (CDR, via mcap-ros2-support: no ROS install needed), protobuf (via
mcap-protobuf-support, e.g. Foxglove's schemas) and JSON channels. Images: sensor_msgs/msg/CompressedImage
and Image, foxglove.CompressedImage and RawImage (JSON carries `data` base64-encoded, per Foxglove).

Writing (`write_episode_mcap`, `EpisodeMcapWriter`, `export_dataset_mcap`) produces what Foxglove opens:
frames as foxglove.CompressedImage (protobuf, PNG by default so a round trip is lossless), actions and
states as JSON `{timestamp, data: [...]}` messages, and a `ghvae.episodes` metadata record with each
episode's time range, which `ghvae import-mcap` uses to split a file back into episodes.
"""

from __future__ import annotations

import base64
import json
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ghvae.errors import DataError

EPISODES_METADATA = "ghvae.episodes"
_SKIP_FIELDS = {"header", "timestamp", "stamp", "frame_id"}
_RAW_ENCODINGS = {
    "rgb8": (3, np.uint8),
    "bgr8": (3, np.uint8),
    "rgba8": (4, np.uint8),
    "bgra8": (4, np.uint8),
    "mono8": (1, np.uint8),
    "8uc1": (1, np.uint8),
    "8uc3": (3, np.uint8),
    "mono16": (1, np.uint16),
    "16uc1": (1, np.uint16),
}


# -- reading --------------------------------------------------------------------------------------


@dataclass(frozen=True, order=True)
class TopicInfo:
    topic: str
    schema: str
    message_encoding: str
    count: int


def _reader(handle: Any) -> Any:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    return make_reader(handle, decoder_factories=[Ros2DecoderFactory(), ProtobufDecoderFactory()])


def list_topics(path: Path) -> list[TopicInfo]:
    from mcap.exceptions import McapError

    try:
        with open(path, "rb") as handle:
            reader = _reader(handle)
            summary = reader.get_summary()
            if summary is not None and summary.statistics is not None:
                counts = summary.statistics.channel_message_counts
                return sorted(
                    TopicInfo(
                        c.topic,
                        summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "",
                        c.message_encoding,
                        int(counts.get(cid, 0)),
                    )
                    for cid, c in summary.channels.items()
                )
            seen: dict[str, list[Any]] = {}
            for schema, channel, _ in reader.iter_messages(log_time_order=False):
                entry = seen.setdefault(
                    channel.topic, [schema.name if schema else "", channel.message_encoding, 0]
                )
                entry[2] += 1
            return sorted(TopicInfo(t, s, e, n) for t, (s, e, n) in seen.items())
    except FileNotFoundError:
        raise DataError(f"MCAP file {path} does not exist") from None
    except (McapError, ValueError, OSError, EOFError) as error:
        raise DataError(f"{path} is not a readable MCAP file: {error}") from None


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as handle:
        try:
            return {m.name: dict(m.metadata) for m in _reader(handle).iter_metadata()}
        except Exception:  # a file without a summary section has no indexed metadata: that is fine
            return {}


def iter_decoded(path: Path, topic: str) -> Iterator[tuple[int, str, Any]]:
    """(log_time ns, schema name, decoded message) of one topic, in log-time order."""
    from mcap.exceptions import McapError

    decoders: dict[int, Callable[[bytes], Any]] = {}
    with open(path, "rb") as handle:
        reader = _reader(handle)
        try:
            for schema, channel, message in reader.iter_messages(topics=[topic]):
                if channel.message_encoding == "json":
                    try:
                        yield message.log_time, schema.name if schema else "", json.loads(message.data)
                    except json.JSONDecodeError as error:
                        raise DataError(
                            f"{path}: a JSON message on {topic} does not parse: {error}"
                        ) from None
                    continue
                decoder = decoders.get(channel.id)
                if decoder is None:
                    for factory in reader._decoder_factories:
                        decoder = factory.decoder_for(channel.message_encoding, schema)
                        if decoder is not None:
                            break
                    if decoder is None:
                        raise DataError(
                            f"{path}: topic {topic} uses message encoding {channel.message_encoding!r} "
                            f"(schema {schema.name if schema else 'none'}), which ghvae cannot decode: use "
                            "ROS 2 (cdr), protobuf or JSON"
                        )
                    decoders[channel.id] = decoder
                yield message.log_time, schema.name if schema else "", decoder(message.data)
        except (McapError, EOFError) as error:
            raise DataError(f"{path} is truncated or corrupt: {error}") from None


def _has(message: Any, name: str) -> bool:
    if isinstance(message, dict):
        return name in message
    descriptor = getattr(message, "DESCRIPTOR", None)
    if descriptor is not None and hasattr(descriptor, "fields_by_name"):
        return name in descriptor.fields_by_name
    return name in getattr(message, "__slots__", ()) or hasattr(message, name)


def _get(message: Any, name: str) -> Any:
    return message[name] if isinstance(message, dict) else getattr(message, name)


def _bytes(value: Any) -> bytes:
    if isinstance(value, str):
        return base64.b64decode(value)  # Foxglove's JSON encoding of bytes fields
    if isinstance(value, list | tuple):
        return bytes(value)
    return bytes(value)


def image_from_message(message: Any, where: str) -> np.ndarray:
    """A CompressedImage-like or Image-like message -> uint8 [H, W, 3] RGB."""
    if _has(message, "format") and _has(message, "data") and not _has(message, "width"):
        fmt = str(_get(message, "format")).lower()
        if "compresseddepth" in fmt:
            raise DataError(f"{where}: compressedDepth images are depth, not colour; choose a colour topic")
        image = cv2.imdecode(np.frombuffer(_bytes(_get(message, "data")), np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DataError(f"{where}: cannot decode a compressed image of format {fmt!r}")
        if image.ndim == 2:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        if image.shape[2] == 4:
            return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if all(_has(message, f) for f in ("width", "height", "encoding", "data")):
        encoding = str(_get(message, "encoding")).lower()
        if encoding not in _RAW_ENCODINGS:
            raise DataError(
                f"{where}: raw image encoding {encoding!r} is not supported; "
                f"supported: {sorted(_RAW_ENCODINGS)}"
            )
        channels, dtype = _RAW_ENCODINGS[encoding]
        height, width = int(_get(message, "height")), int(_get(message, "width"))
        data = np.frombuffer(_bytes(_get(message, "data")), np.uint8)
        step = int(_get(message, "step")) if _has(message, "step") and _get(message, "step") else 0
        row = width * channels * np.dtype(dtype).itemsize
        step = step or row
        if len(data) < step * height:
            raise DataError(
                f"{where}: {len(data)} bytes for a {width}x{height} {encoding} image (step {step})"
            )
        rows = data[: step * height].reshape(height, step)[:, :row]
        big_endian = bool(_get(message, "is_bigendian")) if _has(message, "is_bigendian") else False
        pixels = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if big_endian else "<"))
        pixels = pixels.reshape(height, width, channels)
        if dtype == np.uint16:
            pixels = (pixels >> 8).astype(np.uint8)
        if channels == 1:
            return np.repeat(pixels, 3, axis=2)
        if encoding.startswith("bgr") or encoding == "8uc3":
            pixels = pixels[:, :, [2, 1, 0, *([3] if channels == 4 else [])]]
        return np.ascontiguousarray(pixels[:, :, :3])
    raise DataError(
        f"{where}: not an image message (expected a CompressedImage with format and data, or an Image / "
        "RawImage with width, height, encoding and data)"
    )


def _numeric_leaves(value: Any, out: list[float]) -> None:
    if isinstance(value, bool | int | float | np.number):
        out.append(float(value))
    elif isinstance(value, dict):
        for key, item in value.items():
            if key not in _SKIP_FIELDS:
                _numeric_leaves(item, out)
    elif isinstance(value, list | tuple | np.ndarray):
        for item in value:
            _numeric_leaves(item, out)
    elif hasattr(value, "DESCRIPTOR") and hasattr(value, "ListFields"):
        for field in value.DESCRIPTOR.fields:
            if field.name not in _SKIP_FIELDS:
                _numeric_leaves(getattr(value, field.name), out)
    elif hasattr(value, "__slots__"):
        for name in value.__slots__:
            if name not in _SKIP_FIELDS:
                _numeric_leaves(getattr(value, name), out)


def vector_from_message(message: Any, fields: Sequence[str] | None, where: str) -> np.ndarray:
    """A numeric message -> float64 vector: `fields` (dotted paths) when given; else a `data` array
    (Float64MultiArray, our JSON), a Twist's linear + angular, a JSON list, or every numeric field."""
    if fields:
        out: list[float] = []
        for path in fields:
            value = message
            for part in path.split("."):
                if part.isdigit() and isinstance(value, list | tuple):
                    value = value[int(part)]
                elif _has(value, part):
                    value = _get(value, part)
                else:
                    raise DataError(f"{where}: the message has no field {path!r}")
            before = len(out)
            _numeric_leaves(value, out)
            if len(out) == before:
                raise DataError(f"{where}: field {path!r} is not numeric")
        return np.asarray(out)
    if isinstance(message, list):
        values: list[float] = []
        _numeric_leaves(message, values)
        return np.asarray(values)
    if _has(message, "twist"):
        message = _get(message, "twist")
    if _has(message, "linear") and _has(message, "angular"):
        values = []
        for part in ("linear", "angular"):
            vec = _get(message, part)
            values += [float(_get(vec, axis)) for axis in ("x", "y", "z")]
        return np.asarray(values)
    if _has(message, "data"):
        values = []
        _numeric_leaves(_get(message, "data"), values)
        return np.asarray(values)
    values = []
    _numeric_leaves(message, values)
    if not values:
        raise DataError(f"{where}: the message holds no numbers to use as an action or state")
    return np.asarray(values)


# -- writing --------------------------------------------------------------------------------------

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
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from mcap.writer import CompressionType, Writer
        from mcap_protobuf.schema import register_schema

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


def parse_episode_list(text: str | None, available: list[int]) -> list[int]:
    """'0,3,5-7' -> [0, 3, 5, 6, 7], checked against the dataset's episodes; None -> all."""
    if not text:
        return list(available)
    chosen: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                chosen.extend(range(lo, hi + 1))
            elif part:
                chosen.append(int(part))
        except ValueError:
            raise DataError(f"--episodes takes indices and ranges like 0,3,5-7; got {text!r}") from None
    missing = sorted(set(chosen) - set(available))
    if missing:
        raise DataError(
            f"episodes {missing} are not in the dataset (it has {len(available)}: 0..{max(available)})"
        )
    return list(dict.fromkeys(chosen))


def export_dataset_mcap(
    source: str | Path,
    out: Path,
    *,
    episodes: str | list[int] | None = None,
    image_key: str | None = None,
    image_format: str = "png",
) -> dict[str, Any]:
    """Episodes of a LeRobot dataset -> one MCAP (frames at the dataset's resolution, actions, states)."""
    from ghvae.data.frames import decode_image_bytes, decode_video
    from ghvae.data.lerobot_io import open_layout, read_columns

    layout = open_layout(source)
    keys = layout.image_keys()
    if image_key is None:
        if not keys:
            raise DataError(
                f"{layout.source} has no image feature to export; it has {layout.describe_features()}"
            )
        image_key = keys[0]
    elif image_key not in keys:
        layout.require_feature(image_key, "image key")
        raise DataError(f"{image_key!r} of {layout.source} is not an image or video feature")
    available = [e.index for e in layout.episodes]
    chosen = episodes if isinstance(episodes, list) else parse_episode_list(episodes, available)
    missing = sorted(set(chosen) - set(available))
    if missing:
        raise DataError(f"episodes {missing} are not in {layout.source}")
    columns = [k for k in ("action", "observation.state") if k in layout.features]
    values = read_columns(layout, columns) if columns else {}
    feature = layout.features[image_key]
    camera = image_key.rsplit(".", 1)[-1]
    by_index = {e.index: e for e in layout.episodes}
    if feature["dtype"] != "video":
        import pyarrow.parquet as pq

        images: dict[int, bytes] = {}
        for path in layout.data_files():
            table = pq.read_table(path, columns=["index", image_key]).to_pydict()
            for row, cell in zip(table["index"], table[image_key], strict=True):
                images[row] = cell.get("bytes") if isinstance(cell, dict) else cell
    names = {k: layout.features[k].get("names") for k in columns}
    frames_written = 0
    with EpisodeMcapWriter(out, fps=layout.fps, camera=camera, image_format=image_format) as writer:
        for index in chosen:
            info = by_index[index]
            if feature["dtype"] == "video":
                path, t0 = info.videos[image_key]
                frames: list[np.ndarray] = [np.zeros(0, np.uint8)] * info.length

                def emit(k: int, rgb: np.ndarray, frames: list[np.ndarray] = frames) -> None:
                    frames[k] = rgb.copy()

                decode_video(
                    path,
                    t0 + np.arange(info.length) / layout.fps,
                    emit,
                    tolerance=0.4 / layout.fps,
                    seek=True,
                )
            else:
                frames = [decode_image_bytes(images[r], f"frame {r}") for r in range(info.start, info.stop)]
            rows = slice(info.start, info.stop)
            writer.add_episode(
                frames,
                values["action"][rows] if "action" in values else None,
                values["observation.state"][rows] if "observation.state" in values else None,
                episode_index=index,
                action_names=_names(names.get("action")),
                state_names=_names(names.get("observation.state")),
            )
            frames_written += info.length
    return {
        "path": str(out),
        "episodes": len(chosen),
        "frames": frames_written,
        "image_topic": f"/{camera}/image",
    }


def _names(names: Any) -> list[str] | None:
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    if isinstance(names, dict):  # lerobot's older {"motors": [...]} form
        flat = [n for v in names.values() if isinstance(v, list) for n in v]
        return flat or None
    return None
