"""The recording's file format: one MCAP file, every topic of one namespace.

Each topic the recording heard has two channels:

- ``{key}`` (the Zenoh key expression, e.g. ``ur5/status``), message encoding ``msgpack``: the
  payload exactly as it was on the wire, which is what ``aapf-replay`` publishes;
- ``json/{key}``, message encoding ``json``: the same message as JSON (non-finite numbers as
  ``null``, byte strings in base64), for generic MCAP tools and viewers (``mcap cat --json``,
  Foxglove).

Both point to the schema ``aapf.{kind}`` (:data:`aapf_service.protocol.MESSAGE_KINDS`; encoding
``jsonschema``): a map of the wire contract's version, whose fields ``docs/protocol.md``
describes. A message's log time and publish time are the wall clock when the recorder received
it [ns since the epoch]; the messages' own ``stamp`` fields are the senders' clocks.

Metadata records: ``aapf.recording`` (the namespace, the wire version, the recorder) and, once
the planner answered its ``{ns}/config`` query, ``aapf.planner_config`` (one JSON map per
section of the planner's parameters).
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import msgpack

from aapf_service.errors import RecordingError
from aapf_service.protocol import VERSION, Keys

RECORDING_METADATA = "aapf.recording"
CONFIG_METADATA = "aapf.planner_config"
RAW_ENCODING = "msgpack"
JSON_PREFIX = "json/"


@dataclass(frozen=True)
class RecordedMessage:
    """One message as the recorder received it.

    Attributes:
        key: Its Zenoh key expression.
        payload: Its bytes, as they were on the wire.
        log_time_ns: When the recorder received it [ns, wall clock].
    """

    key: str
    payload: bytes
    log_time_ns: int


def plain_json(value: Any) -> Any:
    """``value`` (a decoded msgpack message) in strict JSON's terms."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_json(v) for v in value]
    if isinstance(value, bytes):
        return base64.b64encode(value).decode("ascii")
    return value


def json_of(payload: bytes) -> bytes | None:
    """The payload as JSON, or ``None`` if it is no msgpack map."""
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # msgpack raises several unrelated types
        return None
    if not isinstance(body, dict):
        return None
    return json.dumps(plain_json(body), allow_nan=False, separators=(",", ":")).encode()


def _schema(kind: str) -> bytes:
    what = f"the {kind} message" if kind else "a message the contract does not define"
    return json.dumps(
        {
            "title": f"aapf.{kind or 'unknown'}",
            "description": (
                f"aapf wire contract version {VERSION}: {what}, a map (docs/protocol.md). On "
                "the channel named by its Zenoh key the payload is msgpack, as on the wire; on "
                "json/<key> the same map as JSON."
            ),
            "type": "object",
            "properties": {"v": {"const": VERSION}},
        }
    ).encode()


class RecordingWriter:
    """Writes messages of one namespace into an MCAP file (one thread only)."""

    def __init__(self, path: Path, keys: Keys, recorder: str = "aapf-record") -> None:
        from mcap.writer import Writer

        self.path = path
        self.keys = keys
        try:
            self._file: IO[bytes] = path.open("wb")
        except OSError as error:
            raise RecordingError(str(path), f"cannot write it: {error}") from None
        self._writer = Writer(self._file)
        self._writer.start(profile="", library=recorder)
        self._writer.add_metadata(
            RECORDING_METADATA,
            {"namespace": keys.ns, "wire_version": str(VERSION), "recorder": recorder},
        )
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, int]] = {}
        self._sequence: dict[str, int] = {}

    def _channels_of(self, key: str) -> tuple[int, int]:
        channels = self._channels.get(key)
        if channels is None:
            kind = self.keys.kind_of(key)
            schema = self._schemas.get(kind)
            if schema is None:
                schema = self._writer.register_schema(
                    f"aapf.{kind or 'unknown'}", "jsonschema", _schema(kind)
                )
                self._schemas[kind] = schema
            metadata = {"zenoh_key": key, "wire_version": str(VERSION)}
            raw = self._writer.register_channel(key, RAW_ENCODING, schema, metadata)
            mirror = self._writer.register_channel(JSON_PREFIX + key, "json", schema, metadata)
            channels = self._channels[key] = (raw, mirror)
        return channels

    def write(self, message: RecordedMessage) -> None:
        raw, mirror = self._channels_of(message.key)
        sequence = self._sequence.get(message.key, 0)
        self._sequence[message.key] = sequence + 1
        t = message.log_time_ns
        self._writer.add_message(raw, t, message.payload, t, sequence)
        as_json = json_of(message.payload)
        if as_json is not None:
            self._writer.add_message(mirror, t, as_json, t, sequence)

    def add_config(self, config: Mapping[str, Any]) -> None:
        """The planner's parameters (its ``{ns}/config`` reply)."""
        self._writer.add_metadata(
            CONFIG_METADATA,
            {str(k): json.dumps(plain_json(v)) for k, v in config.items() if k != "v"},
        )

    def close(self) -> None:
        """Write the file's index and summary; the file is complete after this."""
        self._writer.finish()
        self._file.close()


class RecordingFile:
    """An MCAP recording opened for reading."""

    def __init__(self, path: Path) -> None:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        self.path = path
        try:
            with path.open("rb") as file:
                reader = make_reader(file)
                metadata = {record.name: record.metadata for record in reader.iter_metadata()}
        except OSError as error:
            raise RecordingError(str(path), f"cannot read it: {error}") from None
        except (McapError, ValueError, EOFError) as error:
            raise RecordingError(str(path), f"not an MCAP file: {error}") from None
        recording = metadata.get(RECORDING_METADATA)
        if recording is None:
            raise RecordingError(str(path), f"not an aapf recording (no {RECORDING_METADATA})")
        self.namespace = recording.get("namespace", "")
        self.keys = Keys(self.namespace)
        config = metadata.get(CONFIG_METADATA)
        self.config: dict[str, Any] | None = (
            None if config is None else {k: json.loads(v) for k, v in config.items()}
        )

    def messages(self) -> Iterator[RecordedMessage]:
        """The wire's messages (the ``msgpack`` channels) in the order they were received."""
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        with self.path.open("rb") as file:
            try:
                for _, channel, message in make_reader(file).iter_messages(log_time_order=True):
                    if channel.message_encoding == RAW_ENCODING:
                        yield RecordedMessage(channel.topic, message.data, message.log_time)
            except (McapError, ValueError, EOFError) as error:
                raise RecordingError(str(self.path), f"damaged: {error}") from None
