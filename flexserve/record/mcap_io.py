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
  a Foxglove plot of its ``wrench_sensor[2]`` (Fz) shows every sample at the full 7.8 kHz. It
  costs the recorder about as much CPU again as everything else and quadruples the file
  (benchmarks/recorder.py); ``flexserve record --no-sample-view`` leaves it out. Readers that
  want batches ignore the ``/sample`` channels.
* Foxglove's well-known schemas derived from the recorded messages (``<prefix>/foxglove/tf``:
  ``foxglove.FrameTransforms``, ``<prefix>/foxglove/scene``: ``foxglove.SceneUpdate``; JSON,
  :mod:`flexserve.record.foxglove`), so Foxglove's 3D panel draws the tool, the contact point, both
  normals and the contact force with no setup; plots read the JSON channels directly.
* With ``flexserve record --ros2``, the daemon's ROS 2 topics (its ``[ros2]`` publication,
  :mod:`flexserve.ros2`) as they travelled: one channel per ROS topic (``/tf``,
  ``/flexserve/ur5e/wrench/sensor`` ...), message encoding ``cdr``, schema encoding ``ros2msg``
  with the type's .msg definition and its dependencies (rosbag2's form), channel metadata
  ``offered_qos_profiles`` as rosbag2 writes it (so ``/tf_static`` plays back transient-local).
  ``ros2 bag play`` and Foxglove's ROS panels (3D: TF, markers, points; plots) read these.
* Log time = host wall-clock ns (epoch) at which the recorder received the message (for samples:
  ``sample_stamp_ns``); publish time = the message's ``stamp_ns`` (ROS 2: the publisher's source
  timestamp from the rmw_zenoh attachment).
* Metadata ``flexserve.recording`` (schema version, robot id, what wrote the file, start time),
  ``flexserve.config`` (the daemon's ``config`` queryable reply: ``config_json``, its ``stamp_ns``)
  and, on a clean close, ``flexserve.summary`` (counts, drops).

Crash safety: the writer closes the chunk in progress when it holds ``chunk_size_bytes`` or is
``flush_interval_s`` old, and flushes the file right after, so a killed recorder leaves every
finished chunk on disk; the reader stops cleanly at the first incomplete record
(:attr:`Recording.truncated`). The reader walks the top-level records itself (MCAP spec layout) and
reads only chunks, their message indexes, metadata, schemas and channels: messages live in chunks in
files this writer makes. Inside a chunk it reads the wanted channels' messages at the offsets their
message indexes give, all at once (:meth:`Recording.chunk_messages`), so a replay never touches the
per-sample view; a chunk without indexes is walked record by record.
"""

from __future__ import annotations

import itertools
import json
import struct
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Self

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer

import flexserve
from flexserve.bus import keys
from flexserve.bus.client import STREAM_KEYS
from flexserve.bus.schema import (
    SCHEMA_VERSION,
    ConfigSnapshot,
    Message,
    decode,
    encode,
    encode_json,
    message_types,
)
from flexserve.record.foxglove import SCHEMAS as FOXGLOVE_SCHEMAS
from flexserve.record.schemas import (
    BINARY_MESSAGE_ENCODING,
    BINARY_SCHEMA_ENCODING,
    binary_layout,
    json_schema,
    sample_documents,
    sample_json_schema,
)
from flexserve.record.truth import TRUTH_KEY, PlantTruth
from flexserve.ros2.keys import QoS
from flexserve.ros2.types import typestore

ROS2_VIEW = "ros2"  # channel-table tags of the ROS 2 and the Foxglove channels
FOXGLOVE_VIEW = "foxglove"
RECORDING_METADATA = "flexserve.recording"
CONFIG_METADATA = "flexserve.config"
SUMMARY_METADATA = "flexserve.summary"
SAMPLE_SUFFIX = "/sample"
SCHEMA_PREFIX = "flexserve."

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # MCAP record: opcode, body length
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # MCAP message body: channel id, sequence, log time, publish time
_CHANNEL_ID = struct.Struct("<H")
#: the first bytes of a message record in a chunk (record header, then the message body's header)
_MESSAGE_RECORD = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                            ("log_time", "<u8"), ("publish_time", "<u8")])
_MESSAGE_INDEX_HEADER = struct.Struct("<HI")  # MCAP message index body: channel id, byte length of its entries
_MESSAGE_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])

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

    ``samples``: also write the per-sample JSON view of the binary batches (WrenchBatch, PlantTruth)
    for Foxglove's plots; costs CPU and file size (benchmarks/recorder.py), never read by replay.
    """

    def __init__(self, path: str | Path, *, robot_id: str, source: str, samples: bool = True,
                 chunk_size_bytes: int = 1 << 20, flush_interval_s: float = 1.0,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        keys.validate_robot_id(robot_id)
        self.path = Path(path)
        self.robot_id = robot_id
        self.samples = samples
        self.flush_interval_s = flush_interval_s
        self._file = open(self.path, "wb")  # noqa: SIM115 - the writer's lifetime; closed by close()
        # chunks are closed here (size or age, then the file is flushed), not by the Writer's own size rule
        self.chunk_size_bytes = chunk_size_bytes
        self._writer = Writer(self._file, chunk_size=4 * chunk_size_bytes, compression=compression)
        self._pending_bytes = 0
        self._writer.start(library=f"flexserve {flexserve.__version__}")
        self._topics = {cls: topic(robot_id, cls) for cls in RECORDED_KEYS}
        self._channels: dict[tuple[str, bool | str], int] = {}  # (topic, per-sample view or ROS2_VIEW) -> channel id
        self._last_flush = time.monotonic()
        self.messages = 0
        self._closed = False
        self._final_size = 0
        self._writer.add_metadata(RECORDING_METADATA, {
            "schema_version": SCHEMA_VERSION, "robot_id": robot_id, "source": source,
            "flexserve_version": flexserve.__version__, "started_ns": str(time.time_ns()),
        })

    @property
    def bytes_written(self) -> int:
        """Bytes on disk so far (finished chunks; the whole file once closed)."""
        return self._final_size if self._closed else self._file.tell()

    def _channel(self, topic_name: str, cls: type[Message], view: bool = False) -> int:
        """The channel of ``cls`` on ``topic_name`` (registered with its schema on first use)."""
        key = (topic_name, view)
        channel = self._channels.get(key)
        if channel is None:
            if view:
                name, encoding, schema, message_encoding = f"{SCHEMA_PREFIX}{cls.__name__}.sample", "jsonschema", sample_json_schema(cls), "json"
            elif cls.FIXED_LAYOUT:
                name, encoding, schema, message_encoding = f"{SCHEMA_PREFIX}{cls.__name__}", BINARY_SCHEMA_ENCODING, binary_layout(cls), BINARY_MESSAGE_ENCODING
            else:
                name, encoding, schema, message_encoding = f"{SCHEMA_PREFIX}{cls.__name__}", "jsonschema", json_schema(cls), "json"
            schema_id = self._writer.register_schema(name, encoding, json.dumps(schema, indent=1).encode())
            channel = self._writer.register_channel(topic_name, message_encoding, schema_id,
                                                    metadata={"robot_id": self.robot_id, "schema_version": SCHEMA_VERSION})
            self._channels[key] = channel
        return channel

    def write(self, msg: Message, log_time_ns: int) -> None:
        """Store ``msg`` (encoded as on the bus)."""
        if msg.robot_id != self.robot_id:
            raise ValueError(f"{self.path}: records robot_id {self.robot_id!r}, got a {type(msg).__name__} of {msg.robot_id!r}")
        cls = type(msg)
        data = encode(msg) if cls.FIXED_LAYOUT or not cls.BINARY else encode_json(msg)  # see the module docstring
        self.write_payload(cls, data, log_time_ns, msg.stamp_ns, msg)

    def write_payload(self, cls: type[Message], data: bytes, log_time_ns: int, stamp_ns: int, msg: Message | None = None) -> None:
        """Store the bus bytes of a ``cls`` message of this writer's robot (checked by the caller).

        ``msg``: the decoded message if at hand (the per-sample view needs it; decoded otherwise).
        """
        self.write_payloads(cls, [data], [log_time_ns], [stamp_ns], [msg])

    def write_payloads(self, cls: type[Message], datas: Sequence[bytes], log_times_ns: Sequence[int], stamps_ns: Sequence[int],
                       msgs: Sequence[Message | None] | None = None) -> None:
        """:meth:`write_payload` of many ``cls`` messages, in order (replay writes hundreds of
        Estimates per pipeline call): the topic and the channel are looked up once, and the chunk
        is still closed after the message that fills it or makes it due.

        ``msgs``: the decoded messages if at hand, one per payload (None: decoded when needed).
        """
        name = self._topics[cls]
        channel = self._channel(name, cls)
        view = self._channel(name + SAMPLE_SUFFIX, cls, view=True) if cls.FIXED_LAYOUT and self.samples else None
        for data, log_time_ns, stamp_ns, msg in zip(datas, log_times_ns, stamps_ns, msgs or itertools.repeat(None)):
            self._add(channel, data, log_time_ns, stamp_ns)
            if view is not None:
                msg = msg if msg is not None else decode(data, cls)
                for stamp, document in zip(msg.sample_stamp_ns.tolist(), sample_documents(msg)):
                    self._writer.add_message(view, stamp, document, stamp_ns)
                    self._pending_bytes += len(document)
            self.flush_if_due()

    def write_ros2(self, topic_name: str, type_name: str, qos: QoS, payload: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Store one ROS 2 message (CDR bytes as received) on the ``ros2msg`` channel ``topic_name``."""
        key = (topic_name, ROS2_VIEW)
        channel = self._channels.get(key)
        if channel is None:
            definition, _md5 = typestore().generate_msgdef(type_name, ros_version=2)
            schema_id = self._writer.register_schema(type_name, "ros2msg", definition.encode())
            channel = self._writer.register_channel(topic_name, "cdr", schema_id,
                                                    metadata={"offered_qos_profiles": rosbag2_qos_yaml(qos)})
            self._channels[key] = channel
        self._add(channel, payload, log_time_ns, publish_time_ns)
        self.flush_if_due()

    def write_foxglove(self, topic_name: str, schema_name: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Store one JSON message of a Foxglove well-known schema (:mod:`flexserve.record.foxglove`)."""
        key = (topic_name, FOXGLOVE_VIEW)
        channel = self._channels.get(key)
        if channel is None:
            schema_id = self._writer.register_schema(schema_name, "jsonschema", json.dumps(FOXGLOVE_SCHEMAS[schema_name]).encode())
            channel = self._writer.register_channel(topic_name, "json", schema_id, metadata={"robot_id": self.robot_id})
            self._channels[key] = channel
        self._add(channel, data, log_time_ns, publish_time_ns)
        self.flush_if_due()

    def _add(self, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Add one numbered message to the chunk in progress (the caller then calls :meth:`flush_if_due`)."""
        if not self._pending_bytes:
            self._last_flush = time.monotonic()  # the chunk's age counts from its first message
        self._writer.add_message(channel, log_time_ns, data, publish_time_ns, self.messages & 0xFFFFFFFF)
        self.messages += 1
        self._pending_bytes += len(data)

    def flush_if_due(self) -> None:
        """:meth:`flush` if the chunk in progress is full or its first message is older than ``flush_interval_s``."""
        if self._pending_bytes and (self._pending_bytes >= self.chunk_size_bytes or time.monotonic() - self._last_flush >= self.flush_interval_s):
            self.flush()

    def write_config(self, snapshot: ConfigSnapshot) -> None:
        """The daemon's configuration (its ``config`` queryable reply) as file metadata."""
        self._writer.add_metadata(CONFIG_METADATA, {"config_json": json.dumps(snapshot.config), "robot_id": snapshot.robot_id,
                                                    "stamp_ns": str(snapshot.stamp_ns), "schema_version": snapshot.schema_version})

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (what a crash cannot take back)."""
        self._writer.flush()  # finalises the chunk and flushes the file
        self._pending_bytes = 0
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
            self._file.flush()
            self._final_size = self._file.tell()
        finally:
            self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


_INFINITE = "{sec: 9223372036, nsec: 854775807}"  # RMW_DURATION_INFINITE


def rosbag2_qos_yaml(qos: QoS) -> str:
    """The ``offered_qos_profiles`` channel metadata rosbag2 writes (a one-profile YAML list)."""
    return (f"- history: {int(qos.history)}\n  depth: {qos.depth}\n  reliability: {int(qos.reliability)}\n"
            f"  durability: {int(qos.durability)}\n  deadline: {_INFINITE}\n  lifespan: {_INFINITE}\n  liveliness: 1\n"
            f"  liveliness_lease_duration: {_INFINITE}\n  avoid_ros_namespace_conventions: false\n")


@dataclass(frozen=True)
class ChunkMessages:
    """The wanted messages of one chunk as columns, in file order (= arrival order at the recorder)."""

    channel_id: np.ndarray  # (k,) uint16
    log_time_ns: np.ndarray  # (k,) int64
    publish_time_ns: np.ndarray  # (k,) int64
    payloads: list[bytes]

    def __len__(self) -> int:
        return len(self.payloads)


@dataclass(frozen=True)
class _MessageIndex:
    """One MCAP message index record: where a channel's messages sit in the chunk before it."""

    channel_id: int
    offsets: np.ndarray  # (k,) uint64, into the chunk's uncompressed records


def _walk_chunk(data: bytes, wanted: frozenset[int]) -> tuple[list[Schema | Channel], ChunkMessages]:
    """Schemas, channels and the ``wanted`` channels' messages of a chunk, record by record (MCAP
    spec layout: opcode u8, length u64, body; a message body starts with channel u16, sequence u32,
    log time u64, publish time u64). For chunks without message indexes."""
    found: list[Schema | Channel] = []
    channels, log_times, publish_times, payloads = [], [], [], []
    offset, length = 0, len(data)
    while offset < length:
        opcode, size = _RECORD_HEADER.unpack_from(data, offset)
        body = offset + _RECORD_HEADER.size
        offset = body + size
        if opcode == Opcode.MESSAGE:
            if _CHANNEL_ID.unpack_from(data, body)[0] in wanted:
                channel, _sequence, log_time, publish_time = _MESSAGE_HEADER.unpack_from(data, body)
                channels.append(channel)
                log_times.append(log_time)
                publish_times.append(publish_time)
                payloads.append(data[body + _MESSAGE_HEADER.size : offset])
        elif opcode == Opcode.SCHEMA:
            found.append(Schema.read(ReadDataStream(BytesIO(data[body:offset]))))
        elif opcode == Opcode.CHANNEL:
            found.append(Channel.read(ReadDataStream(BytesIO(data[body:offset]))))
    return found, ChunkMessages(np.array(channels, np.uint16), np.array(log_times, np.int64),
                                np.array(publish_times, np.int64), payloads)


def _indexed_messages(data: bytes, offsets: np.ndarray, wanted: frozenset[int]) -> ChunkMessages | None:
    """The messages at ``offsets`` (from the chunk's message indexes), read at once with numpy; None
    when the indexes do not describe ``data`` (then the chunk is walked)."""
    offsets = np.sort(offsets.astype(np.int64))
    if len(offsets) == 0:
        return ChunkMessages(np.zeros(0, np.uint16), np.zeros(0, np.int64), np.zeros(0, np.int64), [])
    if offsets[0] < 0 or offsets[-1] + _MESSAGE_RECORD.itemsize > len(data):
        return None
    raw = np.frombuffer(data, np.uint8)
    heads = raw[offsets[:, None] + np.arange(_MESSAGE_RECORD.itemsize)].view(_MESSAGE_RECORD)[:, 0]
    body_bytes = heads["length"].astype(np.int64)
    ends = offsets + _RECORD_HEADER.size + body_bytes
    if ((heads["opcode"] != Opcode.MESSAGE).any() or (body_bytes < _MESSAGE_HEADER.size).any() or (ends > len(data)).any()
            or not np.isin(heads["channel"], list(wanted)).all()):
        return None
    starts = offsets + _MESSAGE_RECORD.itemsize
    return ChunkMessages(heads["channel"].copy(), heads["log_time"].astype(np.int64), heads["publish_time"].astype(np.int64),
                         [data[a:b] for a, b in zip(starts.tolist(), ends.tolist())])


def _chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, uncompressed."""
    stream, length = get_chunk_data_stream(chunk)
    return stream.read(length)


def _message_index(body: bytes) -> _MessageIndex:
    channel_id, entries = _MESSAGE_INDEX_HEADER.unpack_from(body)
    if entries % _MESSAGE_INDEX_ENTRY.itemsize or _MESSAGE_INDEX_HEADER.size + entries > len(body):
        raise ValueError(f"message index of {entries} bytes")
    return _MessageIndex(channel_id, np.frombuffer(body, _MESSAGE_INDEX_ENTRY, entries // _MESSAGE_INDEX_ENTRY.itemsize,
                                                   _MESSAGE_INDEX_HEADER.size)["offset"])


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
        self.start_ns: int | None = None  # log-time span of the complete chunks
        self.end_ns: int | None = None
        for record in self._records():
            if isinstance(record, Metadata):
                self.metadata.setdefault(record.name, dict(record.metadata))
            elif isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.channels[record.id] = record
            elif isinstance(record, Chunk):
                self.chunks += 1
                self.start_ns = record.message_start_time if self.start_ns is None else min(self.start_ns, record.message_start_time)
                self.end_ns = record.message_end_time if self.end_ns is None else max(self.end_ns, record.message_end_time)
        if self.truncated or (self.chunks and not self.channels):  # no summary: the channels are in the chunks
            for record in self._records():
                if isinstance(record, Chunk):
                    for inner in _walk_chunk(_chunk_data(record), frozenset())[0]:
                        target = self.schemas if isinstance(inner, Schema) else self.channels
                        target.setdefault(inner.id, inner)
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

    def _records(self) -> Iterator[Chunk | Metadata | Schema | Channel | _MessageIndex]:
        """The top-level records replay needs (chunks unopened, message indexes as offsets), up to
        the footer or the first incomplete record; the summary's other records are skipped unparsed."""
        parsers = {opcode: (lambda body, cls=cls: cls.read(ReadDataStream(BytesIO(body))))
                   for opcode, cls in ((Opcode.CHUNK, Chunk), (Opcode.METADATA, Metadata), (Opcode.SCHEMA, Schema),
                                       (Opcode.CHANNEL, Channel))}
        parsers[Opcode.MESSAGE_INDEX] = _message_index
        with open(self.path, "rb", buffering=1 << 20) as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise RecordingError(f"{self.path}: not an MCAP file (no MCAP magic at its start)")
            while True:
                header = f.read(_RECORD_HEADER.size)
                if len(header) < _RECORD_HEADER.size:
                    self.truncated = True  # a complete file ends with a footer
                    return
                opcode, size = _RECORD_HEADER.unpack(header)
                if opcode == Opcode.FOOTER:
                    return
                parser = parsers.get(opcode)
                if parser is None:
                    f.seek(size, 1)
                    continue
                body = f.read(size)
                if len(body) < size:
                    self.truncated = True
                    return
                try:
                    yield parser(body)
                except (EndOfFile, McapError, struct.error, UnicodeDecodeError, ValueError) as error:
                    raise RecordingError(f"{self.path}: corrupt {Opcode(opcode).name} record ({error})") from None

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

    def chunk_messages(self, types: set[type[Message]] | None = None) -> Iterator[ChunkMessages]:
        """The wanted types' messages chunk by chunk, as columns, in file order, up to the last whole chunk.

        Where the writer left message indexes (every chunk of a complete file this writer made),
        only the wanted messages are read, at once; a chunk without them, or the last one of a file
        cut short (its indexes may be incomplete), is walked record by record.
        """
        wanted = frozenset(cid for cid, cls in self._types.items() if types is None or cls in types)
        chunk: Chunk | None = None
        offsets: list[np.ndarray] | None = None
        for record in itertools.chain(self._records(), [None]):  # None: the end, after the last chunk's indexes
            if isinstance(record, _MessageIndex):
                if chunk is not None:
                    offsets = [] if offsets is None else offsets  # the chunk has indexes, maybe none of a wanted channel
                    if record.channel_id in wanted:
                        offsets.append(record.offsets)
                continue
            if chunk is not None:
                data = _chunk_data(chunk)
                messages = None
                if offsets is not None and not (record is None and self.truncated):
                    messages = _indexed_messages(data, np.concatenate([np.zeros(0, np.uint64), *offsets]), wanted)
                yield messages if messages is not None else _walk_chunk(data, wanted)[1]
            chunk, offsets = (record, None) if isinstance(record, Chunk) else (None, None)

    def messages(self, types: set[type[Message]] | None = None) -> Iterator[RecordedMessage]:
        """Stored messages in file order (= arrival order at the recorder), up to the last whole chunk
        (:meth:`chunk_messages`, one object per message)."""
        for chunk in self.chunk_messages(types):
            for channel_id, log_time, publish_time, payload in zip(
                    chunk.channel_id.tolist(), chunk.log_time_ns.tolist(), chunk.publish_time_ns.tolist(), chunk.payloads):
                yield RecordedMessage(self.channels[channel_id].topic, self._types[channel_id], log_time, publish_time, payload)

    def message_type(self, channel_id: int) -> type[Message]:
        """The flexserve message class of a channel :meth:`chunk_messages` returns."""
        return self._types[channel_id]

    def describe(self) -> str:
        """One line: robot, chunks, and whether the file was cut off."""
        state = "cut off after its last complete chunk" if self.truncated else "complete"
        return f"{self.path}: robot {self.robot_id!r}, {self.chunks} chunks, {state}"

