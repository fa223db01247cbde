"""``flexserve record OUT.mcap``: every message of one daemon into an MCAP file, nothing skipped.

Subscribes with FIFO queues (never newest-only) to the raw wrench, robot state, estimates, status,
reference normal and the simulator's truth (``sim/truth``, when a rig publishes it), and stores
each payload exactly as it travelled (:mod:`flexserve.record.mcap_io`), after a cheap columnar
check of its type, schema version and robot (a malformed payload is counted, not stored). The
daemon's ``config`` queryable is asked in the background until it answers; the reply goes into the
file's metadata. SIGINT / SIGTERM (or ``--duration``) end the recording with a complete file; a
crash loses at most the chunk in progress (``--flush-s``).

Foxglove: once the daemon's config is in, the recorder also writes Foxglove's well-known schemas
(frame transforms, a scene with the deflected nozzle, contact point, normals and contact force:
:mod:`flexserve.record.foxglove`), thinned to 30 Hz, decoding only the messages it uses.

``--ros2``: also the daemon's ROS 2 topics (when its ``[ros2]`` is enabled): the node named after
the robot is found through its rmw_zenoh liveliness tokens (``@ros2_lv/...``, retried in the
background like the config), each of its publishers' data keys is subscribed to, and every CDR
payload is stored on a ``ros2msg`` channel of the same ROS topic (:meth:`RecordingWriter.write_ros2`).

Progress line: recorded time, F/T samples, MB on disk, and drops = samples missing from the
recorded stream by ``rdt_sequence`` (lost between sensor and daemon, or daemon and recorder: the
daemon publishes the raw wrench with CongestionControl.DROP, so a recorder that falls behind shows
up here, never as a stalled daemon).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
import zenoh.ext

from flexserve.bus import keys
from flexserve.bus.client import STREAM_KEYS, Bus
from flexserve.bus.schema import (
    ConfigSnapshot,
    Message,
    SchemaError,
    WrenchBatch,
    decode,
    encode_json,
)
from flexserve.config_loader import shipped_file
from flexserve.config_loader import ConfigError
from flexserve.record.columns import binary_columns, json_columns
from flexserve.record.configs import config_from_snapshot
from flexserve.record.foxglove import FoxgloveView
from flexserve.record.gaps import RdtGaps
from flexserve.record.mcap_io import RECORDED_KEYS, RecordingWriter
from flexserve.record.progress import ProgressLine
from flexserve.ros2.config import node_name
from flexserve.ros2.keys import ADMIN_SPACE, Durability, QoS, Token, parse_attachment

DEFAULT_ZENOH = shipped_file("zenoh-client.json5")
FIFO_CAPACITY = 8192  # ~16 s of raw batches: a writer stall of seconds loses nothing
CONFIG_RETRY_S = 1.0
POLL_PERIOD_S = 0.02  # drains of ~10 batches: the per-drain checks cost less than per-message ones


@dataclass
class RecorderCounts:
    """Totals since the start (the summary written into the file)."""

    messages: Counter = field(default_factory=Counter)  # by message type name
    wrench_samples: int = 0
    gaps: RdtGaps = field(default_factory=RdtGaps)  # samples missing by rdt_sequence, RDT restarts
    malformed: int = 0
    last_error: str = ""
    first_sample_ns: int | None = None
    last_sample_ns: int | None = None

    def add_wrench(self, sample_ns: np.ndarray, rdt_sequence: np.ndarray) -> None:
        if not len(sample_ns):
            return
        self.wrench_samples += len(sample_ns)
        self.first_sample_ns = int(sample_ns[0]) if self.first_sample_ns is None else self.first_sample_ns
        self.last_sample_ns = int(sample_ns[-1])
        self.gaps.add(rdt_sequence)

    @property
    def duration_s(self) -> float:
        return 0.0 if self.first_sample_ns is None else (self.last_sample_ns - self.first_sample_ns) * 1e-9

    def summary(self) -> dict[str, object]:
        return {"wrench_samples": self.wrench_samples, "drops": self.gaps.missing, "rdt_restarts": self.gaps.restarts,
                "malformed": self.malformed, "first_sample_ns": self.first_sample_ns or 0, "last_sample_ns": self.last_sample_ns or 0,
                **{f"messages.{name}": count for name, count in sorted(self.messages.items())}}


class _RawStream:
    """A FIFO subscriber that keeps the payload bytes (the recorder stores what travelled)."""

    def __init__(self, session: zenoh.Session, key: str, message_type: type[Message], capacity: int) -> None:
        self.message_type = message_type
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))

    def drain(self) -> list[bytes]:
        out = []
        while (sample := self._subscriber.handler.try_recv()) is not None:
            out.append(sample.payload.to_bytes())
        return out

    def close(self) -> None:
        self._subscriber.undeclare()


class _Ros2Stream:
    """A FIFO subscriber of one ROS 2 publisher's data key, keeping payload and attachment bytes."""

    def __init__(self, session: zenoh.Session, token: Token, capacity: int) -> None:
        self.topic, self.type_name, self.qos = token.topic, token.type_name, QoS.from_keyexpr(token.qos)
        handler = zenoh.handlers.FifoChannel(capacity)
        if self.qos.durability == Durability.TRANSIENT_LOCAL:  # /tf_static: ask the publisher's cache, as rmw_zenoh does
            history = zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=self.qos.depth)
            self._subscriber = zenoh.ext.declare_advanced_subscriber(session, token.data_key, handler, history=history)
        else:
            self._subscriber = session.declare_subscriber(token.data_key, handler)

    def drain(self) -> list[tuple[bytes, int]]:
        """(CDR payload, the publisher's source timestamp [ns], or 0 without an attachment) of each queued sample."""
        out = []
        while (sample := self._subscriber.handler.try_recv()) is not None:
            try:
                source_ns = parse_attachment(sample.attachment.to_bytes())[1] if sample.attachment is not None else 0
            except ValueError:
                source_ns = 0
            out.append((sample.payload.to_bytes(), source_ns))
        return out

    def close(self) -> None:
        self._subscriber.undeclare()


def ros2_publishers(tokens: list[str], robot_id: str) -> list[Token]:
    """The publisher tokens of robot ``robot_id``'s ROS 2 node (its node name, any namespace or domain)."""
    parsed = []
    for text in tokens:
        try:
            parsed.append(Token.parse(text))
        except ValueError:
            continue
    nodes = {(t.zid, t.node_id) for t in parsed if t.kind == "NN" and t.node == node_name(robot_id)}
    return [t for t in parsed if t.kind == "MP" and (t.zid, t.node_id) in nodes]


class Recorder:
    """Drains the subscriptions of one robot into a :class:`RecordingWriter` (call :meth:`poll` often)."""

    def __init__(self, bus: Bus, writer: RecordingWriter, robot_id: str, capacity: int = FIFO_CAPACITY, ros2: bool = False) -> None:
        self.bus, self.writer, self.robot_id = bus, writer, robot_id
        self.counts = RecorderCounts()
        robot_keys = keys.RobotKeys(robot_id)
        types = [*STREAM_KEYS, *(t for t in RECORDED_KEYS if t not in STREAM_KEYS)]
        self._streams = [_RawStream(bus.session, robot_keys.key(RECORDED_KEYS[t]), t, capacity) for t in types]
        self._config: ConfigSnapshot | None = None
        self.config_written = False
        self._stop_config = threading.Event()
        self._ros2_streams: list[_Ros2Stream] = []
        self._foxglove: FoxgloveView | None = None  # made from the daemon's config once it arrives
        self._ros2_capacity = capacity
        self._config_thread = threading.Thread(target=self._fetch_config, args=(ros2,), name="recorder-config", daemon=True)
        self._config_thread.start()

    def _fetch_config(self, ros2: bool) -> None:
        """Ask for the daemon's config, then (``ros2``) find its ROS 2 publishers; both retried until found."""
        while not self._stop_config.is_set() and self._config is None:
            try:
                self._config = self.bus.get_config(self.robot_id, timeout_s=CONFIG_RETRY_S)
            except (TimeoutError, RuntimeError, SchemaError):
                self._stop_config.wait(CONFIG_RETRY_S)
        while ros2 and not self._stop_config.is_set():
            replies = self.bus.session.liveliness().get(f"{ADMIN_SPACE}/**", timeout=CONFIG_RETRY_S)
            publishers = ros2_publishers([str(r.ok.key_expr) for r in replies if r.ok is not None], self.robot_id)
            if publishers:
                self._ros2_streams = [_Ros2Stream(self.bus.session, token, self._ros2_capacity) for token in publishers]
                return
            self._stop_config.wait(CONFIG_RETRY_S)

    def _valid(self, payloads: list[bytes], cls: type[Message], as_json: bool = False) -> list[bytes]:
        """The payloads that are ``cls`` messages of this robot; the others counted as malformed.
        ``as_json``: return them in their JSON form (what recordings store of binary non-fixed messages)."""
        good = []
        for payload in payloads:
            try:
                msg = decode(payload, cls)
            except SchemaError as error:
                self.counts.malformed += 1
                self.counts.last_error = f"{cls.__name__}: {error}"
                continue
            if msg.robot_id != self.robot_id:
                self.counts.malformed += 1
                self.counts.last_error = f"{cls.__name__} of robot_id {msg.robot_id!r} on a key of {self.robot_id!r}"
                continue
            good.append(encode_json(msg) if as_json else payload)
        return good

    def poll(self) -> int:
        """Store everything queued now; returns the number of messages stored."""
        stored = 0
        if self._config is not None and not self.config_written:
            self.writer.write_config(self._config)
            self.config_written = True
            try:
                self._foxglove = FoxgloveView(config_from_snapshot(self._config.config, "the daemon's config"),
                                              keys.robot_prefix(self.robot_id))
            except ConfigError as error:  # a daemon of another version: no Foxglove view, said in the file's counts
                self.counts.last_error = f"no Foxglove view: {error}"
        self.writer.flush_if_due()  # a quiet stream still gets its last chunk onto the disk
        for stream in self._streams:
            payloads = stream.drain()
            if not payloads:
                continue
            cls = stream.message_type
            log_time = time.time_ns()
            if cls.BINARY and not cls.FIXED_LAYOUT:  # an Estimate: stored as JSON, which Foxglove and any tool read
                payloads = self._valid(payloads, cls, as_json=True)
                if not payloads:
                    continue
            try:  # the cheap check of a whole drain; on any problem, message by message
                if cls.FIXED_LAYOUT:
                    columns, _counts = binary_columns(payloads, cls)
                else:
                    columns = json_columns(payloads, cls, ("robot_id", "stamp_ns"))
                if set(columns["robot_id"].tolist()) != {self.robot_id}:
                    raise SchemaError("robot_id")
            except (SchemaError, ValueError, IndexError, UnicodeDecodeError):
                payloads = self._valid(payloads, cls)
                if not payloads:
                    continue
                columns = binary_columns(payloads, cls)[0] if cls.FIXED_LAYOUT else json_columns(payloads, cls, ("robot_id", "stamp_ns"))
            if cls is WrenchBatch:
                self.counts.add_wrench(columns["sample_stamp_ns"], columns["rdt_sequence"])
            for payload, stamp in zip(payloads, columns["stamp_ns"].tolist()):
                self.writer.write_payload(cls, payload, log_time, stamp)
                if self._foxglove is not None and self._foxglove.due(cls, stamp):
                    for topic_name, schema, document, sample_ns in self._foxglove.add(decode(payload, cls)):
                        self.writer.write_foxglove(topic_name, schema, document, log_time, sample_ns)
            self.counts.messages[cls.__name__] += len(payloads)
            stored += len(payloads)
        for stream in self._ros2_streams:
            received = stream.drain()
            log_time = time.time_ns()
            for payload, source_ns in received:
                self.writer.write_ros2(stream.topic, stream.type_name, stream.qos, payload, log_time, source_ns or log_time)
            self.counts.messages[f"ros2:{stream.topic}"] += len(received)
            stored += len(received)
        return stored

    def progress(self) -> str:
        c = self.counts
        config = "config stored" if self.config_written else "waiting for the daemon's config"
        return (f"recording {c.duration_s:7.1f} s: {c.wrench_samples} samples, {self.writer.bytes_written / 1e6:.1f} MB, "
                f"drops {c.gaps.missing}, {c.messages.get('Estimate', 0)} estimates, malformed {c.malformed}; {config}")

    def close(self) -> None:
        """Store what is still queued, then end the subscriptions (the caller closes the writer)."""
        self._stop_config.set()
        self.poll()
        self._config_thread.join(timeout=CONFIG_RETRY_S + 1.0)
        for stream in [*self._streams, *self._ros2_streams]:
            stream.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="MCAP file to write (overwritten)")
    parser.add_argument("--robot", help="robot id (default: the one daemon that is running)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--zenoh-config", type=Path, default=DEFAULT_ZENOH, help="Zenoh JSON5 config (default %(default)s)")
    parser.add_argument("--no-sample-view", action="store_true",
                        help="do not write the per-sample JSON view of the raw wrench (Foxglove plots); saves CPU and space")
    parser.add_argument("--ros2", action="store_true",
                        help="also record the daemon's ROS 2 topics ([ros2] enabled) as ros2msg/CDR channels (ros2 bag play, Foxglove)")
    parser.add_argument("--flush-s", type=float, default=1.0, help="longest time data waits in memory before a chunk is written [s]")


def _robot_id(bus: Bus, requested: str | None, stop: threading.Event, wait_s: float = 10.0) -> str | None:
    if requested is not None:
        return keys.validate_robot_id(requested)
    deadline = time.monotonic() + wait_s
    while not stop.is_set() and time.monotonic() < deadline:
        robots = bus.live_robots(timeout_s=0.5)
        if len(robots) == 1:
            return robots[0]
        if len(robots) > 1:
            raise ValueError(f"several daemons are running ({', '.join(robots)}): choose one with --robot")
    return None


def run(args: argparse.Namespace) -> int:
    from flexserve.daemon.cli import install_stop_signals

    stop = threading.Event()
    install_stop_signals(stop)
    if args.duration is not None and not args.duration > 0:
        print(f"flexserve record: --duration {args.duration!r}: must be > 0", file=sys.stderr)
        return 2
    try:
        bus = Bus(args.zenoh_config)
    except (ValueError, OSError) as error:
        print(f"flexserve record: {error}", file=sys.stderr)
        return 2
    try:
        try:
            robot_id = _robot_id(bus, args.robot, stop)
        except ValueError as error:
            print(f"flexserve record: {error}", file=sys.stderr)
            return 2
        if robot_id is None:
            print("flexserve record: no running daemon found (flexserve/*/alive); give --robot to wait for one", file=sys.stderr)
            return 2
        writer = RecordingWriter(args.out, robot_id=robot_id, source="flexserve record", samples=not args.no_sample_view,
                                 flush_interval_s=args.flush_s)
        recorder = Recorder(bus, writer, robot_id, ros2=args.ros2)
        progress = ProgressLine()
        print(f"flexserve record: robot {robot_id!r} -> {args.out} (Ctrl-C to stop)", file=sys.stderr)
        started = time.monotonic()
        try:
            while not stop.is_set():
                tick = time.monotonic()
                if args.duration is not None and tick - started >= args.duration:
                    break
                recorder.poll()
                progress.update(recorder.progress())
                stop.wait(max(0.0, tick + POLL_PERIOD_S - time.monotonic()))
        finally:
            recorder.close()
            writer.close(recorder.counts.summary())
            progress.update(recorder.progress(), force=True)
            progress.close()
    finally:
        bus.close()
    c = recorder.counts
    print(f"flexserve record: {args.out}: {c.duration_s:.1f} s, {c.wrench_samples} samples, {c.gaps.missing} dropped, "
          f"{sum(c.messages.values())} messages, {c.malformed} malformed{'' if recorder.config_written else ', no daemon config received'}")
    return 0
