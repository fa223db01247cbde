"""``flexserve record OUT.mcap``: every message of one daemon into an MCAP file, nothing skipped.

Subscribes with FIFO queues (never newest-only) to the raw wrench, robot state, estimates, status,
reference normal and the simulator's truth (``sim/truth``, when a rig publishes it), and stores
each payload exactly as it travelled (:mod:`flexserve.record.mcap_io`), after a cheap columnar
check of its type, schema version and robot (a malformed payload is counted, not stored). The
daemon's ``config`` queryable is asked in the background until it answers; the reply goes into the
file's metadata. SIGINT / SIGTERM (or ``--duration``) end the recording with a complete file; a
crash loses at most the chunk in progress (``--flush-s``).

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

from flexserve.bus import keys
from flexserve.bus.client import STREAM_KEYS, Bus
from flexserve.bus.schema import (
    ConfigSnapshot,
    Message,
    SchemaError,
    WrenchBatch,
    decode,
)
from flexserve.record.columns import binary_columns, json_columns
from flexserve.record.gaps import RdtGaps
from flexserve.record.mcap_io import RECORDED_KEYS, RecordingWriter
from flexserve.record.progress import ProgressLine

DEFAULT_ZENOH = Path(__file__).resolve().parents[2] / "web_config" / "zenoh-client.json5"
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


class Recorder:
    """Drains the subscriptions of one robot into a :class:`RecordingWriter` (call :meth:`poll` often)."""

    def __init__(self, bus: Bus, writer: RecordingWriter, robot_id: str, capacity: int = FIFO_CAPACITY) -> None:
        self.bus, self.writer, self.robot_id = bus, writer, robot_id
        self.counts = RecorderCounts()
        robot_keys = keys.RobotKeys(robot_id)
        types = [*STREAM_KEYS, *(t for t in RECORDED_KEYS if t not in STREAM_KEYS)]
        self._streams = [_RawStream(bus.session, robot_keys.key(RECORDED_KEYS[t]), t, capacity) for t in types]
        self._config: ConfigSnapshot | None = None
        self.config_written = False
        self._stop_config = threading.Event()
        self._config_thread = threading.Thread(target=self._fetch_config, name="recorder-config", daemon=True)
        self._config_thread.start()

    def _fetch_config(self) -> None:
        while not self._stop_config.is_set():
            try:
                self._config = self.bus.get_config(self.robot_id, timeout_s=CONFIG_RETRY_S)
                return
            except (TimeoutError, RuntimeError, SchemaError):
                self._stop_config.wait(CONFIG_RETRY_S)

    def _valid(self, payloads: list[bytes], cls: type[Message]) -> list[bytes]:
        """The payloads that are ``cls`` messages of this robot; the others counted as malformed."""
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
            good.append(payload)
        return good

    def poll(self) -> int:
        """Store everything queued now; returns the number of messages stored."""
        stored = 0
        if self._config is not None and not self.config_written:
            self.writer.write_config(self._config)
            self.config_written = True
        self.writer.flush_if_due()  # a quiet stream still gets its last chunk onto the disk
        for stream in self._streams:
            payloads = stream.drain()
            if not payloads:
                continue
            cls = stream.message_type
            log_time = time.time_ns()
            try:  # the cheap check of a whole drain; on any problem, message by message
                if cls.BINARY:
                    columns, _counts = binary_columns(payloads, cls)
                else:
                    columns = json_columns(payloads, cls, ("robot_id", "stamp_ns"))
                if set(columns["robot_id"].tolist()) != {self.robot_id}:
                    raise SchemaError("robot_id")
            except (SchemaError, ValueError, IndexError, UnicodeDecodeError):
                payloads = self._valid(payloads, cls)
                if not payloads:
                    continue
                columns = binary_columns(payloads, cls)[0] if cls.BINARY else json_columns(payloads, cls, ("robot_id", "stamp_ns"))
            if cls is WrenchBatch:
                self.counts.add_wrench(columns["sample_stamp_ns"], columns["rdt_sequence"])
            for payload, stamp in zip(payloads, columns["stamp_ns"].tolist()):
                self.writer.write_payload(cls, payload, log_time, stamp)
            self.counts.messages[cls.__name__] += len(payloads)
            stored += len(payloads)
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
        for stream in self._streams:
            stream.close()
        self._config_thread.join(timeout=CONFIG_RETRY_S + 1.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="MCAP file to write (overwritten)")
    parser.add_argument("--robot", help="robot id (default: the one daemon that is running)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--zenoh-config", type=Path, default=DEFAULT_ZENOH, help="Zenoh JSON5 config (default %(default)s)")
    parser.add_argument("--no-sample-view", action="store_true",
                        help="do not write the per-sample JSON view of the raw wrench (Foxglove plots); saves CPU and space")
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
        recorder = Recorder(bus, writer, robot_id)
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
