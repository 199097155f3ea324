"""Reading MCAP files: their topics, their metadata records and one topic's messages, decoded.

Messages decode from ROS 2 (CDR, via mcap-ros2-support: no ROS install needed), protobuf (via
mcap-protobuf-support, e.g. Foxglove's schemas) and JSON channels; `ghvae.data.mcap_messages` turns them
into images and vectors.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from ghvae.errors import DataError


@dataclass(frozen=True, order=True)
class TopicInfo:
    topic: str
    schema: str
    message_encoding: str
    count: int


def _reader(handle: Any) -> Any:
    return make_reader(handle, decoder_factories=[Ros2DecoderFactory(), ProtobufDecoderFactory()])


def list_topics(path: Path) -> list[TopicInfo]:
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
