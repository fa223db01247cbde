"""flexserve recordings: MCAP files that Foxglove and the MCAP tools open, and the reader replay uses.

File layout (profile "", library "flexserve <version>"; chunked, zstd-compressed, fully indexed)
-------------------------------------------------------------------------------------------------
* One channel per (robot, message type), its topic the Zenoh key (``flexserve/ur5e/estimate``).
  JSON messages (RobotState, Estimate, Status, ReferenceNormal, ...) are stored exactly as they
  travelled, message encoding ``json``, schema encoding ``jsonschema`` generated from the message
  definition (:func:`flexserve.record.schemas.json_schema`), schema name ``flexserve.<Type>``.
* The raw F/T batches (:class:`~flexserve.bus.schema.WrenchBatch`) are stored as their binary bus
  payload, message encoding ``flexserve.binary``, schema encoding ``flexserve-binary`` whose data is
  the layout (:func:`~flexserve.record.schemas.binary_layout`): lossless, and what replay reads.
  Foxglove cannot decode that, so every sample is also written as one JSON message on
  ``<topic>/sample`` (schema ``flexserve.WrenchBatch.sample``, log time = the sample's own time):
  Foxglove plots ``/flexserve/ur5e/wrench/raw/sample.wrench_sensor[2]`` at the full 7.8 kHz.
  Readers that want batches ignore the ``/sample`` channels.
* Log time = host wall-clock ns (epoch) at which the recorder received the message (for samples:
  ``sample_stamp_ns``); publish time = the message's ``stamp_ns``.
* Metadata ``flexserve.recording`` (schema version, robot id, what wrote the file, start time),
  ``flexserve.config`` (the daemon's ``config`` queryable reply: ``config_json``, its ``stamp_ns``)
  and, on a clean close, ``flexserve.summary`` (counts, drops).

Crash safety: the writer closes the chunk in progress at least every ``flush_interval_s`` and
writes through an unbuffered file, so a killed recorder leaves every finished chunk on disk; the
reader stops cleanly at the first incomplete record (:attr:`Recording.truncated`).
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

import flexserve
from flexserve.bus import keys
from flexserve.bus.client import STREAM_KEYS
from flexserve.bus.schema import SCHEMA_VERSION, ConfigSnapshot, Message, SchemaError, decode, encode, message_types
from flexserve.record.schemas import (
    BINARY_MESSAGE_ENCODING,
    BINARY_SCHEMA_ENCODING,
    binary_layout,
    json_schema,
    sample_documents,
    sample_json_schema,
)
from flexserve.record.truth import TRUTH_KEY, PlantTruth

RECORDING_METADATA = "flexserve.recording"
CONFIG_METADATA = "flexserve.config"
SUMMARY_METADATA = "flexserve.summary"
SAMPLE_SUFFIX = "/sample"
SCHEMA_PREFIX = "flexserve."

#: key suffix (after flexserve/<robot>/) of every message type a recording may hold
RECORDED_KEYS: dict[type[Message], str] = {**STREAM_KEYS, PlantTruth: TRUTH_KEY}


class RecordingError(ValueError):
    """A file that is not a usable flexserve recording (the text names the file and the reason)."""


def topic(robot_id: str, message_type: type[Message]) -> str:
    """The channel topic of ``message_type``: its Zenoh key ``flexserve/<robot_id>/<suffix>``."""
    return keys.RobotKeys(robot_id).key(RECORDED_KEYS[message_type])


def _major(version: str) -> int:
    try:
        return int(str(version).split(".")[0])
    except ValueError:
        raise RecordingError(f"schema_version {version!r} is not 'MAJOR.MINOR'") from None


class RecordingWriter:
    """Writes flexserve messages into an MCAP file (layout: module docstring). Not thread-safe.

    ``samples``: also write the per-sample JSON view of WrenchBatch (Foxglove plots); costs CPU
    and file size (benchmarks/recorder.py), never needed by replay.
    """

    def __init__(self, path: str | Path, *, robot_id: str, source: str, samples: bool = True,
                 chunk_size_bytes: int = 1 << 20, flush_interval_s: float = 1.0,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        keys.validate_robot_id(robot_id)
        self.path = Path(path)
        self.robot_id = robot_id
        self.samples = samples
        self.flush_interval_s = flush_interval_s
        self._file = open(self.path, "wb", buffering=0)  # every finished chunk reaches the OS at once
        self._writer = Writer(self._file, chunk_size=chunk_size_bytes, compression=compression)
        self._writer.start(library=f"flexserve {flexserve.__version__}")
        self._channels: dict[tuple[str, str], int] = {}  # (topic, schema name) -> channel id
        self._last_flush = time.monotonic()
        self.messages = 0
        self._closed = False
        self._writer.add_metadata(RECORDING_METADATA, {
            "schema_version": SCHEMA_VERSION, "robot_id": robot_id, "source": source,
            "flexserve_version": flexserve.__version__, "started_ns": str(time.time_ns()),
        })

    @property
    def bytes_written(self) -> int:
        """Bytes on disk so far (finished chunks)."""
        return self._file.tell()

    def _channel(self, topic_name: str, schema_name: str, schema_encoding: str, schema: dict, message_encoding: str) -> int:
        key = (topic_name, schema_name)
        channel = self._channels.get(key)
        if channel is None:
            schema_id = self._writer.register_schema(schema_name, schema_encoding, json.dumps(schema, indent=1).encode())
            channel = self._writer.register_channel(topic_name, message_encoding, schema_id,
                                                    metadata={"robot_id": self.robot_id, "schema_version": SCHEMA_VERSION})
            self._channels[key] = channel
        return channel

    def write(self, msg: Message, log_time_ns: int, payload: bytes | None = None) -> None:
        """Store ``msg`` (``payload``: its bus bytes if already at hand, saves re-encoding)."""
        cls = type(msg)
        if msg.robot_id != self.robot_id:
            raise ValueError(f"{self.path}: records robot_id {self.robot_id!r}, got a {cls.__name__} of {msg.robot_id!r}")
        name = topic(self.robot_id, cls)
        data = payload if payload is not None else encode(msg)
        if cls.BINARY:
            channel = self._channel(name, f"{SCHEMA_PREFIX}{cls.__name__}", BINARY_SCHEMA_ENCODING, binary_layout(cls), BINARY_MESSAGE_ENCODING)
        else:
            channel = self._channel(name, f"{SCHEMA_PREFIX}{cls.__name__}", "jsonschema", json_schema(cls), "json")
        self._writer.add_message(channel, log_time_ns, data, msg.stamp_ns, self.messages & 0xFFFFFFFF)
        self.messages += 1
        if cls.BINARY and self.samples:
            sample_channel = self._channel(name + SAMPLE_SUFFIX, f"{SCHEMA_PREFIX}{cls.__name__}.sample", "jsonschema",
                                           sample_json_schema(cls), "json")
            for stamp, document in zip(msg.sample_stamp_ns.tolist(), sample_documents(msg)):
                self._writer.add_message(sample_channel, stamp, document, msg.stamp_ns)
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def write_config(self, snapshot: ConfigSnapshot) -> None:
        """The daemon's configuration (its ``config`` queryable reply) as file metadata."""
        self._writer.add_metadata(CONFIG_METADATA, {"config_json": json.dumps(snapshot.config), "robot_id": snapshot.robot_id,
                                                    "stamp_ns": str(snapshot.stamp_ns), "schema_version": snapshot.schema_version})

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (what a crash cannot take back)."""
        self._writer.flush()
        self._last_flush = time.monotonic()

    def close(self, summary: dict[str, object] | None = None) -> None:
        """Finish the file (summary metadata, indexes, footer) and close it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if summary is not None:
                self._writer.add_metadata(SUMMARY_METADATA, {key: str(value) for key, value in summary.items()})
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class _WholeReads(io.RawIOBase):
    """A file whose short reads (the end of a truncated file) raise EndOfFile, so that the MCAP
    stream reader stops at the first incomplete record instead of parsing a partial one."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "rb")

    def read(self, size: int = -1) -> bytes:
        data = self._file.read(size)
        if size > 0 and len(data) < size:
            raise EndOfFile()
        return data

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        self._file.close()
        super().close()


@dataclass(frozen=True)
class RecordedMessage:
    """One stored message; :meth:`decode` checks its schema version (SchemaError names it)."""

    topic: str
    message_type: type[Message]
    log_time_ns: int
    publish_time_ns: int
    payload: bytes

    def decode(self) -> Message:
        return decode(self.payload, self.message_type)


class Recording:
    """An MCAP file opened for reading: metadata, channels and whether it was cut off.

    Opening scans the file once without decompressing (metadata may sit anywhere in it) and refuses
    a file written with another schema major version, naming both versions.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such file")
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.chunks = 0
        self.truncated = False
        for record in self._records(emit_chunks=True):
            if isinstance(record, Metadata):
                self.metadata.setdefault(record.name, dict(record.metadata))
            elif isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.channels[record.id] = record
            elif isinstance(record, Chunk):
                self.chunks += 1
                for inner in breakup_chunk(record):
                    if isinstance(inner, Schema):
                        self.schemas[inner.id] = inner
                    elif isinstance(inner, Channel):
                        self.channels[inner.id] = inner
        info = self.metadata.get(RECORDING_METADATA)
        if info is None:
            raise RecordingError(f"{self.path}: no '{RECORDING_METADATA}' metadata: not a flexserve recording")
        version = info.get("schema_version", "?")
        if _major(version) != _major(SCHEMA_VERSION):
            relation = "newer" if _major(version) > _major(SCHEMA_VERSION) else "older"
            raise RecordingError(f"{self.path}: written with flexserve schema {version}, {relation} than this "
                                 f"reader's {SCHEMA_VERSION} (major versions differ); use a flexserve that reads {version}")
        self.robot_id = info.get("robot_id", "")
        self._types = self._channel_types()

    def _records(self, emit_chunks: bool) -> Iterator[object]:
        stream = _WholeReads(self.path)
        try:
            reader = StreamReader(stream, emit_chunks=emit_chunks)
            try:
                for record in reader.records:
                    yield record
                    if isinstance(record, Footer):
                        return
            except EndOfFile:
                self.truncated = True
            except McapError as error:
                raise RecordingError(f"{self.path}: not a readable MCAP file ({error})") from None
        finally:
            stream.close()

    def _channel_types(self) -> dict[int, type[Message]]:
        """Channel id -> message class, for the flexserve batch/message channels (not /sample views)."""
        known = message_types() | {PlantTruth.__name__: PlantTruth}
        out = {}
        for channel_id, channel in self.channels.items():
            schema = self.schemas.get(channel.schema_id)
            if schema is None or not schema.name.startswith(SCHEMA_PREFIX) or channel.topic.endswith(SAMPLE_SUFFIX):
                continue
            cls = known.get(schema.name[len(SCHEMA_PREFIX):])
            if cls is None:
                raise RecordingError(f"{self.path}: channel {channel.topic!r} holds {schema.name!r}, unknown to schema {SCHEMA_VERSION}")
            out[channel_id] = cls
        return out

    @property
    def message_types(self) -> set[type[Message]]:
        return set(self._types.values())

    def config_json(self) -> dict | None:
        """The daemon configuration stored by the recorder (None if the file has none)."""
        entry = self.metadata.get(CONFIG_METADATA)
        return None if entry is None else json.loads(entry["config_json"])

    def messages(self, types: set[type[Message]] | None = None) -> Iterator[RecordedMessage]:
        """Stored messages in file order (= arrival order at the recorder), up to the last whole chunk."""
        for record in self._records(emit_chunks=False):
            if isinstance(record, McapMessage):
                cls = self._types.get(record.channel_id)
                if cls is not None and (types is None or cls in types):
                    yield RecordedMessage(self.channels[record.channel_id].topic, cls, record.log_time, record.publish_time, record.data)

    def describe(self) -> str:
        """One line: robot, chunks, and whether the file was cut off."""
        state = "cut off after its last complete chunk" if self.truncated else "complete"
        return f"{self.path}: robot {self.robot_id!r}, {self.chunks} chunks, {state}"


__all__ = ["Recording", "RecordingWriter", "RecordedMessage", "RecordingError", "SchemaError", "topic"]
