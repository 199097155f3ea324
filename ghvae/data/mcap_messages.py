"""Decoded MCAP messages as arrays: images (to uint8 RGB) and numeric messages (to float vectors).

Images: sensor_msgs/msg/CompressedImage and Image, foxglove.CompressedImage and RawImage (JSON carries
`data` base64-encoded, per Foxglove). Messages come as ROS 2 objects, protobuf messages or JSON dicts;
these helpers read fields the same way from each.
"""

from __future__ import annotations

import base64
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from ghvae.errors import DataError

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
