"""RTDE client for the daemon: reads a UR e-Series controller (default 127.0.0.1:30004).

A dedicated reader thread (blocking socket reads release the GIL; see benchmarks/devices_rtde.py
for the measured cost against an asyncio reader) does the handshake (protocol version 2,
controller version), sets up the output recipe (frequency refused before sending outside
[1, 500] Hz) and an optional input recipe, starts the stream, checks every ``U`` package, counts
controller-`timestamp` gaps, and reconnects with exponential backoff after silence, a closed
socket or a framing error (redoing handshake and recipes). A bad package is counted, never
raised out of the reader. ``NOT_FOUND`` is reported by variable name (``RTDEVariableNotFound``
from `wait_streaming`, and in `status()`); it stops the reader, since retrying cannot help.

Samples are handed out as :class:`RTDEBlock` (numpy arrays, one row per ``U`` package), each row
with the host's `time.monotonic_ns()` at the read that delivered it and the controller's
`timestamp`.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flexserve.devices.rtde_protocol import (
    CONTROL_PERIOD_S,
    DEFAULT_MAX_PACKAGE_SIZE,
    FLEXSERVE_OUTPUTS,
    IN_USE,
    INPUT_VARIABLES,
    NOT_FOUND,
    OUTPUT_VARIABLES,
    PROTOCOL_VERSION,
    RTDE_PORT,
    ControllerVersion,
    MessageLevel,
    Package,
    PackageFramer,
    PackageType,
    Recipe,
    RTDEError,
    RTDEFramingError,
    RTDEInputInUse,
    RTDEMalformedPackage,
    RTDERecipeRefused,
    RTDEVariableNotFound,
    TextMessage,
    check_frequency,
    decode_accepted,
    decode_controller_version,
    decode_setup_reply,
    decode_text_message,
    encode_controller_version_request,
    encode_pause_request,
    encode_protocol_version_request,
    encode_setup_inputs_request,
    encode_setup_outputs_request,
    encode_start_request,
    encode_text_message,
)

log = logging.getLogger(__name__)

_TIMESTAMP = struct.Struct(">d")
# Plausibility of a package's values: a controller timestamp within [0, 10 years] s, TCP coordinates
# within 10 m and 10 rad, TCP speeds within 10 m/s and 10 rad/s (a UR5e reaches 0.85 m and ~3 rad/s).
# Anything else (inf, NaN, 1e154) is counted as `rejected` and never reaches the estimators.
MAX_TIMESTAMP_S = 10 * 365.25 * 86400.0
MAX_ABS_TCP_COORDINATE = 10.0
MAX_ABS_TCP_SPEED = 10.0


@dataclass(frozen=True)
class RTDEClientConfig:
    """Where to connect, what to read, and how patiently."""

    host: str = "127.0.0.1"
    port: int = RTDE_PORT
    frequency_hz: float = 500.0
    variables: tuple[str, ...] = FLEXSERVE_OUTPUTS  # `timestamp` is added first if missing
    input_variables: tuple[str, ...] = ()  # e.g. input_double_register_24.. for later control
    connect_timeout_s: float = 1.0
    reply_timeout_s: float = 1.0
    silence_timeout_s: float = 0.25  # no `U` package for this long -> reconnect
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 2.0
    buffer_samples: int = 10_000  # rows kept for `drain` (20 s at 500 Hz); oldest dropped, counted
    max_package_size: int = DEFAULT_MAX_PACKAGE_SIZE

    def __post_init__(self) -> None:
        check_frequency(self.frequency_hz)
        if not self.variables:
            raise ValueError("variables: at least one output variable is needed")
        if len(set(self.variables)) != len(self.variables):
            raise ValueError(f"variables: duplicate names in {self.variables}")
        for key in ("connect_timeout_s", "reply_timeout_s", "backoff_initial_s", "backoff_max_s"):
            if getattr(self, key) <= 0:
                raise ValueError(f"{key} must be positive, got {getattr(self, key)}")
        if self.silence_timeout_s <= 2.0 / self.frequency_hz:
            raise ValueError(f"silence_timeout_s={self.silence_timeout_s} must exceed two sample periods")
        if self.buffer_samples < 1:
            raise ValueError(f"buffer_samples must be >= 1, got {self.buffer_samples}")

    @property
    def recipe_variables(self) -> tuple[str, ...]:
        """The output names actually requested: `timestamp` first, then `variables`."""
        return self.variables if "timestamp" in self.variables else ("timestamp", *self.variables)


@dataclass(frozen=True)
class RTDEBlock:
    """Consecutive ``U`` packages decoded into arrays, one row per package.

    `host_monotonic_ns`: `time.monotonic_ns()` when the read that delivered the package returned
    (packages arriving in one read share it). `values`: by RTDE output name, (n,) or (n, k)
    arrays in SI units (docs/protocols.md §2.4).
    """

    host_monotonic_ns: np.ndarray
    values: Mapping[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.host_monotonic_ns)

    def _field(self, name: str) -> np.ndarray:
        try:
            return self.values[name]
        except KeyError:
            raise KeyError(f"{name!r} is not in the output recipe ({', '.join(self.values)})") from None

    @property
    def timestamp_s(self) -> np.ndarray:
        """Controller time since its start [s], steps of 0.002 s (n,)."""
        return self._field("timestamp")

    @property
    def tcp_pose(self) -> np.ndarray:
        """``actual_TCP_pose`` (n, 6): position [m] and rotation vector [rad], base frame."""
        return self._field("actual_TCP_pose")

    @property
    def tcp_position_m(self) -> np.ndarray:
        return self.tcp_pose[:, :3]

    @property
    def tcp_rotvec_rad(self) -> np.ndarray:
        return self.tcp_pose[:, 3:]

    @property
    def tcp_speed(self) -> np.ndarray:
        """``actual_TCP_speed`` (n, 6): linear [m/s] and angular velocity [rad/s], base frame."""
        return self._field("actual_TCP_speed")

    @property
    def robot_mode(self) -> np.ndarray:
        return self._field("robot_mode")

    @property
    def safety_mode(self) -> np.ndarray:
        return self._field("safety_mode")

    @property
    def runtime_state(self) -> np.ndarray:
        return self._field("runtime_state")


@dataclass(frozen=True)
class RTDEClientStatus:
    """Snapshot of the reader: state, controller, counters and the last problem seen."""

    state: str  # idle, connecting, streaming, backoff, failed, closed
    controller_version: ControllerVersion | None
    packets: int  # valid `U` packages
    malformed: int  # bad packages and framing errors
    reconnects: int  # streams re-established after a loss
    disconnects: int  # links lost (silence, EOF, error) or handshakes failed
    timestamp_gaps: int  # steps of `timestamp` larger than 1.5 periods
    missed_samples: int  # packages those gaps imply
    timestamp_regressions: int  # `timestamp` not increasing within one connection
    overflow_dropped: int  # rows dropped because nobody drained the buffer
    rejected: int  # well-formed packages with a non-finite or implausible value (never delivered)
    reader_errors: int  # unexpected exceptions in the reader thread (it reconnects after each)
    text_messages: int
    inputs_sent: int
    not_found: tuple[str, ...]  # names the controller answered NOT_FOUND (fatal)
    last_error: str | None
    last_message: TextMessage | None


def _plausible(values: Mapping[str, np.ndarray]) -> np.ndarray:
    """(n,) bool: rows whose TCP pose and speed are finite and within the bounds above."""
    n = len(next(iter(values.values())))
    ok = np.ones(n, bool)
    for name, bound in (("actual_TCP_pose", MAX_ABS_TCP_COORDINATE), ("actual_TCP_speed", MAX_ABS_TCP_SPEED)):
        if name in values:
            column = np.asarray(values[name], float).reshape(n, -1)
            with np.errstate(invalid="ignore"):
                ok &= np.all(np.abs(column) <= bound, axis=1)
    return ok


class RTDEConnection:
    """One blocking RTDE connection with the request/reply steps of the handshake.

    Replies are matched by type; ``M`` packages met on the way are kept in `messages`, stray
    ``U`` packages are discarded. Used by :class:`RTDEClient`'s reader thread, usable alone.
    """

    def __init__(
        self,
        host: str,
        port: int = RTDE_PORT,
        connect_timeout_s: float = 1.0,
        reply_timeout_s: float = 1.0,
        max_package_size: int = DEFAULT_MAX_PACKAGE_SIZE,
    ) -> None:
        self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._reply_timeout_s = reply_timeout_s
        self._framer = PackageFramer(max_package_size)
        self._backlog: deque[tuple[int, Package]] = deque()
        self._framing_error: RTDEFramingError | None = None
        self._send_lock = threading.Lock()
        self.messages: deque[TextMessage] = deque(maxlen=32)

    def close(self) -> None:
        self._sock.close()

    def send(self, data: bytes) -> None:
        with self._send_lock:
            self._sock.sendall(data)

    def read(self, timeout_s: float) -> list[tuple[int, Package]]:
        """Packages from one socket read (or buffered earlier), each with its receive time [ns].

        Returns [] on timeout; raises ConnectionError when the peer closed (naming a truncated
        package) and RTDEFramingError when the stream lost sync.
        """
        if self._backlog:
            items = list(self._backlog)
            self._backlog.clear()
            return items
        if self._framing_error is not None:
            raise self._framing_error
        self._sock.settimeout(timeout_s)
        try:
            data = self._sock.recv(65536)
        except TimeoutError:
            return []
        received_ns = time.monotonic_ns()
        if not data:
            pending = self._framer.pending_bytes
            truncated = f" ({pending} bytes of a truncated package)" if pending else ""
            raise ConnectionError("controller closed the connection" + truncated)
        try:
            packages = self._framer.feed(data)
        except RTDEFramingError as error:
            if not error.packages:
                raise
            self._framing_error, packages = error, list(error.packages)  # raised on the next read
        return [(received_ns, package) for package in packages]

    def request(self, data: bytes, reply_type: PackageType) -> Package:
        """Send a request and wait for the package of `reply_type` answering it."""
        self.send(data)
        deadline = time.monotonic() + self._reply_timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            items = self.read(remaining)
            for index, (_, package) in enumerate(items):
                if package.type == reply_type:
                    self._backlog.extend(items[index + 1 :])
                    return package
                if package.type == PackageType.TEXT_MESSAGE:
                    self.messages.append(decode_text_message(package.payload))
        raise TimeoutError(f"no {chr(reply_type)} reply within {self._reply_timeout_s} s")

    def negotiate_protocol_version(self, version: int = PROTOCOL_VERSION) -> bool:
        reply = self.request(encode_protocol_version_request(version), PackageType.REQUEST_PROTOCOL_VERSION)
        return decode_accepted(reply.payload, reply.type)

    def get_controller_version(self) -> ControllerVersion:
        reply = self.request(encode_controller_version_request(), PackageType.GET_URCONTROL_VERSION)
        return decode_controller_version(reply.payload)

    def _setup(self, request: bytes, reply_type: PackageType, names: Sequence[str]) -> Recipe:
        recipe_id, types = decode_setup_reply(self.request(request, reply_type).payload, reply_type)
        direction = "output" if reply_type == PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS else "input"
        if len(types) != len(names):
            raise RTDEMalformedPackage(
                f"{chr(reply_type)} reply variable_types: {len(types)} types for {len(names)} names"
            )
        table = OUTPUT_VARIABLES if reply_type == PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS else INPUT_VARIABLES
        wrong = [f"{n} is {t}, expected {table[n]}" for n, t in zip(names, types, strict=True)
                 if t not in (NOT_FOUND, IN_USE) and n in table and t != table[n]]
        if wrong:
            raise RTDEMalformedPackage(f"{chr(reply_type)} reply: the controller's types differ from the RTDE "
                                       f"specification: {'; '.join(wrong)}")
        missing = [n for n, t in zip(names, types, strict=True) if t == NOT_FOUND]
        if missing:
            raise RTDEVariableNotFound(missing, direction)
        in_use = [n for n, t in zip(names, types, strict=True) if t == IN_USE]
        if in_use:
            raise RTDEInputInUse(in_use)
        if recipe_id == 0:
            reason = self.messages[-1].message if self.messages else "no reason given"
            raise RTDERecipeRefused(f"controller refused the {direction} recipe: {reason}")
        return Recipe(recipe_id, tuple(names), types)

    def setup_outputs(self, names: Sequence[str], frequency_hz: float) -> Recipe:
        """``O``; the frequency is checked against [1, 500] Hz before anything is sent."""
        request = encode_setup_outputs_request(frequency_hz, names)
        return self._setup(request, PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS, names)

    def setup_inputs(self, names: Sequence[str]) -> Recipe:
        return self._setup(encode_setup_inputs_request(names), PackageType.CONTROL_PACKAGE_SETUP_INPUTS, names)

    def start(self) -> None:
        reply = self.request(encode_start_request(), PackageType.CONTROL_PACKAGE_START)
        if not decode_accepted(reply.payload, reply.type):
            reason = self.messages[-1].message if self.messages else "no reason given"
            raise RTDEError(f"controller refused to start: {reason}")

    def pause(self) -> bool:
        reply = self.request(encode_pause_request(), PackageType.CONTROL_PACKAGE_PAUSE)
        return decode_accepted(reply.payload, reply.type)

    def send_message(self, message: TextMessage) -> None:
        self.send(encode_text_message(message))


@dataclass
class _Counters:
    packets: int = 0
    malformed: int = 0
    reconnects: int = 0
    disconnects: int = 0
    timestamp_gaps: int = 0
    missed_samples: int = 0
    timestamp_regressions: int = 0
    overflow_dropped: int = 0
    rejected: int = 0
    reader_errors: int = 0
    text_messages: int = 0
    inputs_sent: int = 0


@dataclass
class _Shared:
    """Everything the reader thread and callers share, guarded by `RTDEClient._lock`."""

    state: str = "idle"
    counters: _Counters = field(default_factory=_Counters)
    controller_version: ControllerVersion | None = None
    connection: RTDEConnection | None = None
    input_recipe: Recipe | None = None
    fatal: RTDEError | None = None
    last_error: str | None = None
    last_message: TextMessage | None = None
    latest: tuple[int, bytes, Recipe] | None = None


class RTDEClient:
    """Reader of one controller; use as a context manager or call `start()` / `close()`."""

    def __init__(self, config: RTDEClientConfig = RTDEClientConfig()) -> None:
        self._config = config
        self._lock = threading.Lock()
        self._shared = _Shared()
        self._rows: deque[tuple[int, bytes, Recipe]] = deque(maxlen=config.buffer_samples)
        self._stop = threading.Event()
        self._streaming = threading.Event()
        self._data = threading.Event()
        self._thread: threading.Thread | None = None
        self._expected_step_s = max(CONTROL_PERIOD_S, 1.0 / config.frequency_hz)

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> RTDEClient:
        if self._thread is not None:
            raise RuntimeError("RTDEClient already started")
        self._thread = threading.Thread(target=self._run, name="rtde-reader", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Pause the stream, close the socket and join the reader thread."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise RuntimeError("rtde-reader thread did not stop")
        self._thread = None
        with self._lock:
            if self._shared.state != "failed":  # keep a fatal error visible
                self._shared.state = "closed"

    def __enter__(self) -> RTDEClient:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- consumer side -------------------------------------------------------------------------

    def wait_streaming(self, timeout_s: float) -> bool:
        """True once data flows; raises the fatal error (e.g. RTDEVariableNotFound) if any."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if self._shared.fatal is not None:
                    raise self._shared.fatal
                if self._shared.state == "streaming":
                    return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self._streaming.wait(min(remaining, 0.05))

    def wait_for_samples(self, timeout_s: float) -> bool:
        """Block until at least one row waits for `drain` (or the timeout)."""
        return self._data.wait(timeout_s)

    def drain(self, max_samples: int | None = None) -> RTDEBlock:
        """Take the oldest buffered rows (all, or at most `max_samples`) as one block.

        Rows decoded under a different recipe (a reconnect to a controller answering other
        types) stay for the next call, so one block always has one layout.
        """
        with self._lock:
            rows: list[tuple[int, bytes, Recipe]] = []
            limit = len(self._rows) if max_samples is None else min(max_samples, len(self._rows))
            while len(rows) < limit and (not rows or self._rows[0][2].types == rows[0][2].types):
                rows.append(self._rows.popleft())
            if not self._rows:
                self._data.clear()
        return self._decode(rows)

    def latest(self) -> RTDEBlock:
        """The newest row (without consuming it), or an empty block before the first one."""
        with self._lock:
            latest = self._shared.latest
        return self._decode([latest] if latest is not None else [])

    def _decode(self, rows: Sequence[tuple[int, bytes, Recipe]]) -> RTDEBlock:
        received = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
        if not rows:
            empty = {name: np.empty(0) for name in self._config.recipe_variables}
            return RTDEBlock(received, empty)
        values = rows[0][2].unpack_block([r[1] for r in rows])
        plausible = _plausible(values)
        if not plausible.all():
            with self._lock:
                self._shared.counters.rejected += int(np.count_nonzero(~plausible))
                self._shared.last_error = "U packages rejected: non-finite or implausible TCP pose or speed"
            values = {name: column[plausible] for name, column in values.items()}
            received = received[plausible]
        return RTDEBlock(received, values)

    def send_inputs(self, values: Mapping[str, Any]) -> bool:
        """Write the input recipe's variables (all of them, by name); False when not connected."""
        with self._lock:
            connection, recipe = self._shared.connection, self._shared.input_recipe
        if connection is None or recipe is None:
            return False
        package = recipe.encode_data_package(values)  # ValueError names a missing variable
        try:
            connection.send(package)
        except OSError:
            return False
        with self._lock:
            self._shared.counters.inputs_sent += 1
        return True

    @property
    def reader_alive(self) -> bool:
        """The reader thread runs (False before start, after close, or after a fatal recipe error)."""
        return self._thread is not None and self._thread.is_alive()

    def status(self) -> RTDEClientStatus:
        with self._lock:
            shared = self._shared
            fatal = shared.fatal
            return RTDEClientStatus(
                state=shared.state,
                controller_version=shared.controller_version,
                not_found=fatal.names if isinstance(fatal, RTDEVariableNotFound) else (),
                last_error=shared.last_error,
                last_message=shared.last_message,
                **vars(shared.counters),
            )

    # -- reader thread -------------------------------------------------------------------------

    def _set_state(self, state: str) -> None:
        with self._lock:
            self._shared.state = state
        if state == "streaming":
            self._streaming.set()
        else:
            self._streaming.clear()

    def _run(self) -> None:
        backoff = self._config.backoff_initial_s
        has_streamed = False
        while not self._stop.is_set():
            streamed = False
            try:
                streamed = self._session(has_streamed)
            except (RTDEVariableNotFound, RTDERecipeRefused) as error:
                log.error("rtde %s:%d: %s", self._config.host, self._config.port, error)
                with self._lock:
                    self._shared.fatal = error
                    self._shared.last_error = str(error)
                    self._shared.state = "failed"
                self._streaming.set()  # wake wait_streaming so it raises
                return
            except Exception as error:  # noqa: BLE001 - OSError, RTDEError, or a bug: reconnect, never die
                if isinstance(error, (OSError, RTDEError)):  # TimeoutError and ConnectionError are OSErrors
                    log.debug("rtde %s:%d: %s", self._config.host, self._config.port, error)
                else:
                    log.exception("rtde %s:%d: reader error", self._config.host, self._config.port)
                with self._lock:
                    self._shared.counters.reader_errors += not isinstance(error, (OSError, RTDEError))
                    self._shared.counters.disconnects += 1
                    self._shared.counters.malformed += isinstance(error, (RTDEMalformedPackage, RTDEFramingError))
                    self._shared.last_error = f"{type(error).__name__}: {error}"
                    streamed = self._shared.state == "streaming"
            has_streamed = has_streamed or streamed
            if self._stop.is_set():
                break
            if streamed:
                backoff = self._config.backoff_initial_s
            self._set_state("backoff")
            self._stop.wait(backoff)
            backoff = min(2.0 * backoff, self._config.backoff_max_s)
        self._set_state("closed")

    def _session(self, is_reconnect: bool) -> bool:
        """Connect, handshake and stream until stopped (returns True) or the link fails (raises)."""
        config = self._config
        self._set_state("connecting")
        connection = RTDEConnection(
            config.host, config.port, config.connect_timeout_s, config.reply_timeout_s, config.max_package_size
        )
        try:
            if not connection.negotiate_protocol_version(PROTOCOL_VERSION):
                raise RTDEError(f"controller refused RTDE protocol version {PROTOCOL_VERSION}")
            version = connection.get_controller_version()
            recipe = connection.setup_outputs(config.recipe_variables, config.frequency_hz)
            input_recipe = connection.setup_inputs(config.input_variables) if config.input_variables else None
            connection.start()
            with self._lock:
                self._shared.controller_version = version
                self._shared.connection = connection
                self._shared.input_recipe = input_recipe
                self._shared.counters.reconnects += is_reconnect
            self._set_state("streaming")
            self._stream(connection, recipe)
            try:
                connection.pause()
            except (OSError, RTDEError) as error:
                log.info("rtde pause on close failed: %s", error)
            return True
        finally:
            with self._lock:
                self._shared.connection = None
                self._shared.input_recipe = None
            connection.close()

    def _stream(self, connection: RTDEConnection, recipe: Recipe) -> None:
        """Read until stopped; raise on silence, EOF or a framing error."""
        silence_s = self._config.silence_timeout_s
        timestamp_offset = recipe.offset("timestamp")
        last_data = time.monotonic()
        last_timestamp: float | None = None
        while not self._stop.is_set():
            items = connection.read(min(0.05, silence_s))
            for received_ns, package in items:
                if package.type == PackageType.DATA_PACKAGE:
                    timestamp = self._accept_data(
                        received_ns, package.payload, recipe, timestamp_offset, last_timestamp
                    )
                    if timestamp is not None:
                        last_timestamp = timestamp
                        last_data = time.monotonic()
                elif package.type == PackageType.TEXT_MESSAGE:
                    self._accept_message(package.payload)
                else:
                    log.debug("rtde: unexpected %r package while streaming", chr(package.type))
            if time.monotonic() - last_data > silence_s:
                raise TimeoutError(f"no data package for {silence_s} s")

    def _accept_data(
        self, received_ns: int, payload: bytes, recipe: Recipe, timestamp_offset: int, last_timestamp: float | None
    ) -> float | None:
        """Check, account and buffer one ``U`` payload; its controller timestamp, None if bad."""
        try:
            recipe.check_payload(payload)
        except RTDEMalformedPackage as error:
            with self._lock:
                self._shared.counters.malformed += 1
                self._shared.last_error = str(error)
            return None
        (timestamp,) = _TIMESTAMP.unpack_from(payload, timestamp_offset)
        if not (math.isfinite(timestamp) and 0.0 <= timestamp <= MAX_TIMESTAMP_S):
            with self._lock:
                self._shared.counters.rejected += 1
                self._shared.last_error = f"U package rejected: timestamp = {timestamp!r} s, must be in [0, {MAX_TIMESTAMP_S:g}]"
            return None
        row = (received_ns, payload, recipe)
        with self._lock:
            counters = self._shared.counters
            counters.packets += 1
            if last_timestamp is not None:
                step = timestamp - last_timestamp
                if step <= 0.0:
                    counters.timestamp_regressions += 1
                elif step > 1.5 * self._expected_step_s:
                    counters.timestamp_gaps += 1
                    counters.missed_samples += round(step / self._expected_step_s) - 1
            if len(self._rows) == self._rows.maxlen:
                counters.overflow_dropped += 1
            self._rows.append(row)
            self._shared.latest = row
        self._data.set()
        return timestamp

    def _accept_message(self, payload: bytes) -> None:
        try:
            message = decode_text_message(payload)
        except RTDEMalformedPackage as error:
            with self._lock:
                self._shared.counters.malformed += 1
                self._shared.last_error = str(error)
            return
        level = logging.WARNING if message.level <= MessageLevel.WARNING else logging.INFO
        log.log(level, "rtde controller message [%s] %s: %s", message.level.name, message.source, message.message)
        with self._lock:
            self._shared.counters.text_messages += 1
            self._shared.last_message = message
