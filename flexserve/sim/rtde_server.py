"""Simulated UR e-Series controller speaking RTDE v2 on TCP (default 127.0.0.1:30004).

Faithful enough for ur-rtde's `RTDEReceiveInterface` (tests/peer) per docs/protocols.md §2.8:
``V``/``v``/``O``/``I``/``S``/``P``/``U``/``M``, every output ur-rtde requests by default with its
exact type, ``NOT_FOUND`` for unknown names, output recipes above 500 Hz refused with a text
message, ``timestamp`` in 0.002 s steps from a 500 Hz cycle paced on the monotonic clock without
drift, several clients with their own recipes, slow readers dropped, input recipes with
``IN_USE``, and injectable faults (:class:`RTDEFaults`).

One thread runs a selector loop over the listening socket and every connection; each 500 Hz
controller cycle reads the robot state once from a :class:`RobotStateSource` (the physics plant,
or :class:`StaticRobotSource`) and queues a ``U`` package for every client due in that cycle.
"""

from __future__ import annotations

import logging
import math
import selectors
import socket
import threading
import time
from collections import ChainMap, Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from flexserve.devices.rtde_protocol import (
    CONTROL_PERIOD_S,
    DATA_TYPES,
    IN_USE,
    INPUT_VARIABLES,
    MAX_FREQUENCY_HZ,
    MIN_FREQUENCY_HZ,
    NOT_FOUND,
    OUTPUT_VARIABLES,
    RTDE_PORT,
    ControllerVersion,
    MessageLevel,
    Package,
    PackageFramer,
    PackageType,
    Recipe,
    RTDEError,
    TextMessage,
    decode_protocol_version_request,
    decode_setup_inputs_request,
    decode_setup_outputs_request,
    decode_text_message,
    encode_accepted,
    encode_controller_version,
    encode_setup_reply,
    encode_text_message,
    lookup_types,
)

log = logging.getLogger(__name__)

PROTECTIVE_STOP = 3  # safety_mode value (docs/protocols.md §2.4)
_SELECT_RESOLUTION_S = 0.001  # epoll timeouts are whole milliseconds


def _active(after_s: float | None, duration_s: float, elapsed_s: float) -> bool:
    """Whether a fault window [after, after + duration) contains `elapsed_s`."""
    return after_s is not None and after_s <= elapsed_s < after_s + duration_s


class RobotStateSource(Protocol):
    """Where the simulated controller gets the robot state (the physics plant implements it)."""

    def robot_state(self) -> Mapping[str, Any]:
        """Current values by RTDE output name, e.g. ``actual_TCP_pose`` (6,) [m, rotation vector
        rad, base frame], ``actual_TCP_speed`` (6,) [m/s, rad/s], ``actual_q``, ``actual_qd``,
        ``actual_TCP_force``, ``robot_mode``, ``safety_mode``, ... Missing names get the server's
        plausible defaults; ``timestamp`` is always the server's own controller clock."""
        ...

    def apply_inputs(self, values: Mapping[str, Any]) -> None:
        """Input registers (and other inputs) a client has just written, by RTDE input name."""
        ...


class StaticRobotSource:
    """A robot holding a fixed TCP pose, or moving it in a straight line at constant velocity.

    The position is ``position0 + velocity * (clock() - clock at construction)``; the rotation
    stays fixed, so ``actual_TCP_speed`` is ``(velocity, 0, 0, 0)``. `values` adds or overrides
    any other output by name (fixed values). Inputs written by clients are kept in `inputs`.
    """

    def __init__(
        self,
        tcp_pose: Sequence[float] = (0.4, -0.1, 0.3, math.pi, 0.0, 0.0),
        tcp_velocity_m_s: Sequence[float] = (0.0, 0.0, 0.0),
        values: Mapping[str, Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._pose0 = np.asarray(tcp_pose, dtype=float).reshape(6)
        self._velocity = np.asarray(tcp_velocity_m_s, dtype=float).reshape(3)
        self._values = dict(values or {})
        self._clock = clock
        self._t0 = clock()
        self._lock = threading.Lock()
        self._inputs: dict[str, Any] = {}

    def robot_state(self) -> Mapping[str, Any]:
        pose = self._pose0.copy()
        pose[:3] += self._velocity * (self._clock() - self._t0)
        speed = np.concatenate([self._velocity, np.zeros(3)])
        return {"actual_TCP_pose": pose, "actual_TCP_speed": speed, **self._values}

    def apply_inputs(self, values: Mapping[str, Any]) -> None:
        with self._lock:
            self._inputs.update(values)

    @property
    def inputs(self) -> dict[str, Any]:
        """Latest value of every input written so far."""
        with self._lock:
            return dict(self._inputs)


@dataclass(frozen=True)
class RTDEFaults:
    """Faults to inject; every time is counted from when the faults were applied.

    stall: from `stall_after_s` for `stall_duration_s` the controller sends nothing and serves no
    request, sockets stay open. close: at `close_after_s` every connection is closed at once,
    without a message (once per application; clients may reconnect). protective stop: from
    `protective_stop_after_s` for `protective_stop_duration_s` ``safety_mode`` = 3 and the
    safety status bits say "protective stop". `not_found`: names answered ``NOT_FOUND``.
    """

    stall_after_s: float | None = None
    stall_duration_s: float = math.inf
    close_after_s: float | None = None
    protective_stop_after_s: float | None = None
    protective_stop_duration_s: float = math.inf
    not_found: frozenset[str] = frozenset()


@dataclass(frozen=True)
class SimulatedURConfig:
    """Listening address and controller behaviour (port 0 = any free port, see `address`)."""

    host: str = "127.0.0.1"
    port: int = RTDE_PORT
    controller_version: ControllerVersion = ControllerVersion(5, 23, 0, 0)
    max_frequency_hz: float = MAX_FREQUENCY_HZ
    refuse_above_max_frequency: bool = True  # real behaviour unverified (docs/protocols.md §2.5)
    slow_reader_timeout_s: float = 10.0  # drop a client whose queue stayed non-empty this long
    send_buffer_bytes: int | None = 65536  # SO_SNDBUF of accepted sockets (None: kernel default)
    max_queued_bytes: int = 65536  # per-client queue; beyond it new `U` packages are skipped
    max_catch_up_cycles: int = 50  # a loop later than this skips cycles instead of bursting

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be 0..65535, got {self.port}")
        if not MIN_FREQUENCY_HZ <= self.max_frequency_hz:
            raise ValueError(f"max_frequency_hz must be >= 1, got {self.max_frequency_hz}")
        if self.slow_reader_timeout_s <= 0 or self.max_queued_bytes <= 0 or self.max_catch_up_cycles < 1:
            raise ValueError("slow_reader_timeout_s, max_queued_bytes, max_catch_up_cycles must be positive")


@dataclass(frozen=True)
class OutputRequest:
    """One ``O`` request as received, for tests and logs."""

    frequency_hz: float
    raw_names: str
    recipe_id: int  # 0 = refused
    reason: str = ""


@dataclass(frozen=True)
class SimulatedURStats:
    """Counters of the simulated controller."""

    connections_accepted: int
    connections_open: int
    data_packages_sent: int
    data_packages_skipped: int  # client queue full: only newer data is sent (§2.6)
    cycles_skipped: int  # server loop too late to catch up
    slow_readers_dropped: int
    malformed_received: int
    input_packages_received: int
    source_errors: int  # robot_state()/apply_inputs() raised, or a value did not fit its wire type
    requests: Mapping[str, int]  # by package type letter
    output_requests: tuple[OutputRequest, ...]
    messages_received: tuple[TextMessage, ...]


def _zero(type_name: str) -> Any:
    data_type = DATA_TYPES[type_name]
    scalar: Any = False if data_type.code == "?" else 0.0 if data_type.code == "d" else 0
    return (scalar,) * data_type.count if data_type.count > 1 else scalar


_PLAUSIBLE_DEFAULTS: Mapping[str, Any] = {
    "actual_q": (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0),
    "actual_TCP_pose": (0.4, -0.1, 0.3, math.pi, 0.0, 0.0),
    "robot_mode": 7,  # RUNNING
    "safety_mode": 1,  # NORMAL
    "safety_status": 1,
    "runtime_state": 2,  # PLAYING
    "robot_status_bits": 0b0011,  # power on, program running
    "safety_status_bits": 0b0001,  # normal mode
    "joint_mode": (253,) * 6,  # JOINT_RUNNING
    "speed_scaling": 1.0,
    "target_speed_fraction": 1.0,
    "actual_main_voltage": 48.0,
    "actual_robot_voltage": 48.0,
    "actual_robot_current": 0.8,
    "actual_joint_voltage": (47.5,) * 6,
    "joint_temperatures": (32.0,) * 6,
    "tool_temperature": 30.0,
    "actual_tool_accelerometer": (0.0, 0.0, 9.81),
    "actual_execution_time": 0.15,
}
# Outputs that copy an actual value when the source gives the actual but not the target.
_TARGET_OF_ACTUAL = {
    "target_q": "actual_q",
    "target_qd": "actual_qd",
    "target_TCP_pose": "actual_TCP_pose",
    "target_TCP_speed": "actual_TCP_speed",
}


@dataclass(eq=False)
class _Connection:
    """Server-side state of one client connection."""

    sock: socket.socket
    peer: tuple[str, int]
    framer: PackageFramer = field(default_factory=PackageFramer)
    queue: bytearray = field(default_factory=bytearray)
    queued_since: float | None = None  # monotonic time the queue last became non-empty
    next_recipe_id: int = 1
    output_recipe: Recipe | None = None
    input_recipe: Recipe | None = None
    period_cycles: float = 1.0
    next_cycle: float = 0.0
    streaming: bool = False
    events: int = 0  # what the selector watches for on this socket (0: not registered)


class SimulatedURController:
    """The simulated controller. Use as a context manager, or call `start()` and `close()`."""

    def __init__(
        self,
        source: RobotStateSource,
        config: SimulatedURConfig = SimulatedURConfig(),
        faults: RTDEFaults = RTDEFaults(),
    ) -> None:
        self._source = source
        self._config = config
        self._lock = threading.Lock()
        self._faults = faults
        self._faults_applied_at = 0.0
        self._close_done = False
        self._defaults = {name: _PLAUSIBLE_DEFAULTS.get(name, _zero(t)) for name, t in OUTPUT_VARIABLES.items()}
        self._input_values: dict[str, Any] = {}
        self._input_owner: dict[str, _Connection] = {}
        self._connections: dict[socket.socket, _Connection] = {}
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._selector = selectors.DefaultSelector()  # replaced on every start()
        self._stop = threading.Event()
        self._t0 = 0.0
        self._cycle = 0
        self._counts: Counter[str] = Counter()
        self._requests: Counter[str] = Counter()
        self._output_requests: deque[OutputRequest] = deque(maxlen=100)
        self._messages: deque[TextMessage] = deque(maxlen=100)

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> SimulatedURController:
        if self._thread is not None:
            raise RuntimeError("SimulatedURController already started")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self._config.host, self._config.port))
            listener.listen(16)
        except OSError:
            listener.close()
            raise
        listener.setblocking(False)
        self._listener = listener
        self._selector = selectors.DefaultSelector()
        self._stop.clear()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._t0 = time.monotonic()
        self._faults_applied_at = self._t0
        self._thread = threading.Thread(target=self._run, name="sim-rtde-server", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the loop, close every socket and join the thread."""
        if self._thread is None:
            return
        self._stop.set()
        self._wake()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise RuntimeError("sim-rtde-server thread did not stop")
        self._thread = None
        for connection in list(self._connections.values()):
            self._drop(connection, "server closed")
        self._selector.close()
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._listener = self._wake_r = self._wake_w = None

    def __enter__(self) -> SimulatedURController:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) actually bound (useful with port 0)."""
        if self._listener is None:
            raise RuntimeError("SimulatedURController not started")
        return self._listener.getsockname()[:2]

    def set_faults(self, faults: RTDEFaults) -> None:
        """Replace the injected faults; their times count from now."""
        with self._lock:
            self._faults = faults
            self._faults_applied_at = time.monotonic()
            self._close_done = False
        self._wake()

    def stats(self) -> SimulatedURStats:
        with self._lock:
            return SimulatedURStats(
                connections_accepted=self._counts["accepted"],
                connections_open=len(self._connections),
                data_packages_sent=self._counts["sent"],
                data_packages_skipped=self._counts["skipped"],
                cycles_skipped=self._counts["cycles_skipped"],
                slow_readers_dropped=self._counts["slow_dropped"],
                malformed_received=self._counts["malformed"],
                input_packages_received=self._counts["inputs"],
                source_errors=self._counts["source_errors"],
                requests=dict(self._requests),
                output_requests=tuple(self._output_requests),
                messages_received=tuple(self._messages),
            )

    # -- loop ----------------------------------------------------------------------------------

    def _wake(self) -> None:
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"\0")
            except OSError:
                pass

    def _fault_state(self, now: float) -> tuple[RTDEFaults, float, bool]:
        """(faults, when they were applied, whether the abrupt close is due now)."""
        with self._lock:
            faults, applied_at = self._faults, self._faults_applied_at
            close_now = faults.close_after_s is not None and now - applied_at >= faults.close_after_s
            close_now = close_now and not self._close_done
            self._close_done = self._close_done or close_now
        return faults, applied_at, close_now

    def _run(self) -> None:
        selector = self._selector
        assert self._listener is not None and self._wake_r is not None
        selector.register(self._listener, selectors.EVENT_READ)
        selector.register(self._wake_r, selectors.EVENT_READ)
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                faults, applied_at, close_now = self._fault_state(now)
                if close_now:
                    for connection in list(self._connections.values()):
                        self._drop(connection, "fault: abrupt close")
                self._run_due_cycles(now, faults, applied_at)
                stalled = _active(faults.stall_after_s, faults.stall_duration_s, now - applied_at)
                for connection in list(self._connections.values()):
                    events = 0 if stalled else selectors.EVENT_READ
                    if connection.queue and not stalled:
                        events |= selectors.EVENT_WRITE
                    self._set_events(connection, events)
                timeout = self._t0 + self._cycle * CONTROL_PERIOD_S - time.monotonic()
                if not any(c.streaming for c in self._connections.values()):
                    timeout = 0.05
                elif timeout < _SELECT_RESOLUTION_S:
                    time.sleep(max(timeout, 0.0))  # sub-millisecond precision for the cycle edge
                    timeout = 0.0
                else:  # epoll rounds up to whole ms: wait whole ms that end before the edge, once
                    timeout = math.floor(timeout / _SELECT_RESOLUTION_S) * _SELECT_RESOLUTION_S
                for key, mask in selector.select(timeout):
                    self._dispatch(key.fileobj, mask, faults)
        except Exception:  # a bug here must not leave clients hanging on a silent socket
            log.exception("sim-rtde-server loop failed")
            raise

    def _set_events(self, connection: _Connection, events: int) -> None:
        """(Re-)register the connection for these events; nothing to do when they are unchanged."""
        if events == connection.events:
            return
        selector = self._selector
        if not events:
            selector.unregister(connection.sock)
        elif connection.events:
            selector.modify(connection.sock, events, connection)
        else:
            selector.register(connection.sock, events, connection)
        connection.events = events

    def _unregister(self, connection: _Connection) -> None:
        connection.events = 0
        try:
            self._selector.unregister(connection.sock)
        except (KeyError, ValueError):
            pass

    def _dispatch(self, fileobj: Any, mask: int, faults: RTDEFaults) -> None:
        if fileobj is self._wake_r:
            try:
                self._wake_r.recv(4096)
            except BlockingIOError:
                pass
        elif fileobj is self._listener:
            self._accept()
        else:
            connection = self._connections.get(fileobj)
            if connection is None:
                return
            if mask & selectors.EVENT_READ and not self._read(connection, faults):
                return
            if mask & selectors.EVENT_WRITE:
                self._flush(connection)

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            sock, peer = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._config.send_buffer_bytes is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._config.send_buffer_bytes)
        with self._lock:
            self._connections[sock] = _Connection(sock, peer)
            self._counts["accepted"] += 1
        log.info("rtde client connected from %s:%d", *peer)

    def _drop(self, connection: _Connection, reason: str) -> None:
        self._unregister(connection)
        with self._lock:
            self._connections.pop(connection.sock, None)
            for name in [n for n, owner in self._input_owner.items() if owner is connection]:
                del self._input_owner[name]
        try:
            connection.sock.close()
        except OSError:
            pass
        log.info("rtde client %s:%d dropped: %s", *connection.peer, reason)

    # -- cycles --------------------------------------------------------------------------------

    def _run_due_cycles(self, now: float, faults: RTDEFaults, applied_at: float) -> None:
        """Run every 500 Hz cycle whose time has come (catching up at most max_catch_up_cycles).

        Fault windows are judged on each cycle's own time, so a late loop that catches up still
        stalls and protective-stops exactly the cycles inside the window.
        """
        due = int((now - self._t0) / CONTROL_PERIOD_S)
        if due < self._cycle:
            return
        streaming = [c for c in self._connections.values() if c.streaming]
        if not streaming:
            self._cycle = due + 1  # the controller clock runs on; nothing to send
            return
        backlog = due - self._cycle + 1
        if backlog > self._config.max_catch_up_cycles:
            with self._lock:
                self._counts["cycles_skipped"] += backlog - 1
            self._cycle = due
        for cycle in range(self._cycle, due + 1):
            since_faults = self._t0 + cycle * CONTROL_PERIOD_S - applied_at
            if _active(faults.stall_after_s, faults.stall_duration_s, since_faults):
                continue
            due_clients = [c for c in streaming if c.next_cycle <= cycle]
            if not due_clients:
                continue
            protective_stop = _active(faults.protective_stop_after_s, faults.protective_stop_duration_s, since_faults)
            try:
                state = self._cycle_state(cycle, protective_stop)
            except Exception:  # a plant bug must not silence the controller for every client
                log.exception("robot state source failed")
                with self._lock:
                    self._counts["source_errors"] += 1
                continue
            for connection in due_clients:
                # emit on the cycles closest to the requested period; never burst after a gap
                connection.next_cycle += connection.period_cycles
                if connection.next_cycle <= cycle:
                    connection.next_cycle = cycle + connection.period_cycles
                self._queue_data(connection, state)
        self._cycle = due + 1
        if _active(faults.stall_after_s, faults.stall_duration_s, now - applied_at):
            return
        for connection in streaming:
            if connection.queue and connection.sock in self._connections:
                self._flush(connection)

    def _cycle_state(self, cycle: int, protective_stop: bool) -> Mapping[str, Any]:
        """Every output's value this cycle: the source's, else an actual copied to its target, else
        the last written input, else the default; the timestamp and a protective stop over all.
        A chain of lookups, not a copy of the ~400 defaults per cycle."""
        raw = self._source.robot_state()
        derived = {target: raw[actual] for target, actual in _TARGET_OF_ACTUAL.items() if target not in raw and actual in raw}
        overrides: dict[str, Any] = {"timestamp": cycle * CONTROL_PERIOD_S}
        if protective_stop:
            overrides["safety_mode"] = overrides["safety_status"] = PROTECTIVE_STOP
            overrides["safety_status_bits"] = 1 << 2
        return ChainMap(overrides, raw, derived, self._input_values, self._defaults)

    def _queue_data(self, connection: _Connection, state: Mapping[str, Any]) -> None:
        assert connection.output_recipe is not None
        if len(connection.queue) > self._config.max_queued_bytes:
            with self._lock:
                self._counts["skipped"] += 1
            return
        try:
            package = connection.output_recipe.encode_data_package(state)
        except ValueError as error:  # the source gave a value that does not fit the wire type
            log.error("robot state does not fit output recipe: %s", error)
            with self._lock:
                self._counts["source_errors"] += 1
            return
        self._enqueue(connection, package)
        with self._lock:
            self._counts["sent"] += 1

    def _enqueue(self, connection: _Connection, package: bytes) -> None:
        if not connection.queue:
            connection.queued_since = time.monotonic()
        connection.queue += package

    def _flush(self, connection: _Connection) -> bool:
        """Send what the socket takes; drop the client if its queue stayed non-empty too long."""
        try:
            sent = connection.sock.send(connection.queue)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as error:
            self._drop(connection, f"send failed: {error}")
            return False
        del connection.queue[:sent]
        if not connection.queue:
            connection.queued_since = None
        elif (
            connection.queued_since is not None
            and time.monotonic() - connection.queued_since > self._config.slow_reader_timeout_s
        ):
            with self._lock:
                self._counts["slow_dropped"] += 1
            self._drop(connection, "client stopped reading")
            return False
        return True

    # -- requests ------------------------------------------------------------------------------

    def _read(self, connection: _Connection, faults: RTDEFaults) -> bool:
        try:
            data = connection.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError as error:
            self._drop(connection, f"recv failed: {error}")
            return False
        if not data:
            self._drop(connection, "closed by client")
            return False
        try:
            packages = connection.framer.feed(data)
        except RTDEError as error:
            with self._lock:
                self._counts["malformed"] += 1
            self._drop(connection, f"framing error: {error}")
            return False
        for package in packages:
            try:
                self._handle(connection, package, faults)
            except RTDEError as error:
                with self._lock:
                    self._counts["malformed"] += 1
                log.warning("bad package from %s:%d: %s", *connection.peer, error)
        return self._flush(connection) if connection.queue else True

    def _handle(self, connection: _Connection, package: Package, faults: RTDEFaults) -> None:
        kind = PackageType(package.type)
        with self._lock:
            self._requests[chr(kind)] += 1
        if kind is PackageType.REQUEST_PROTOCOL_VERSION:
            version = decode_protocol_version_request(package.payload)
            self._enqueue(connection, encode_accepted(kind, version == 2))
        elif kind is PackageType.GET_URCONTROL_VERSION:
            self._enqueue(connection, encode_controller_version(self._config.controller_version))
        elif kind is PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS:
            self._setup_outputs(connection, package.payload, faults)
        elif kind is PackageType.CONTROL_PACKAGE_SETUP_INPUTS:
            self._setup_inputs(connection, package.payload, faults)
        elif kind is PackageType.CONTROL_PACKAGE_START:
            accepted = connection.output_recipe is not None
            self._enqueue(connection, encode_accepted(kind, accepted))
            if accepted and not connection.streaming:
                connection.streaming = True
                connection.next_cycle = float(self._cycle)
        elif kind is PackageType.CONTROL_PACKAGE_PAUSE:
            connection.streaming = False
            self._enqueue(connection, encode_accepted(kind, True))
        elif kind is PackageType.TEXT_MESSAGE:
            message = decode_text_message(package.payload)
            with self._lock:
                self._messages.append(message)
            log.info("rtde client message [%s] %s: %s", message.level.name, message.source, message.message)
        elif kind is PackageType.DATA_PACKAGE:
            self._receive_inputs(connection, package.payload)

    def _setup_outputs(self, connection: _Connection, payload: bytes, faults: RTDEFaults) -> None:
        frequency, names = decode_setup_outputs_request(payload)
        raw_names = payload[8:].decode("ascii")
        types = lookup_types(names, OUTPUT_VARIABLES, faults.not_found)
        reason = ""
        if not names:
            reason = "no output variables"
        elif NOT_FOUND in types:
            reason = "NOT_FOUND: " + ",".join(n for n, t in zip(names, types, strict=True) if t == NOT_FOUND)
        elif not MIN_FREQUENCY_HZ <= frequency <= self._config.max_frequency_hz and (
            self._config.refuse_above_max_frequency or frequency < MIN_FREQUENCY_HZ
        ):
            reason = (
                f"output frequency {frequency:g} Hz outside "
                f"[{MIN_FREQUENCY_HZ:g}, {self._config.max_frequency_hz:g}] Hz"
            )
            self._enqueue(connection, encode_text_message(TextMessage(reason, "RTDE", MessageLevel.ERROR)))
        recipe_id = 0
        if not reason:
            recipe_id = self._new_recipe_id(connection)
            connection.output_recipe = Recipe(recipe_id, names, types)
            connection.period_cycles = max(1.0, 1.0 / (frequency * CONTROL_PERIOD_S))
        else:
            log.warning("output recipe from %s:%d refused: %s", *connection.peer, reason)
        with self._lock:
            self._output_requests.append(OutputRequest(frequency, raw_names, recipe_id, reason))
        self._enqueue(connection, encode_setup_reply(PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS, recipe_id, types))

    def _setup_inputs(self, connection: _Connection, payload: bytes, faults: RTDEFaults) -> None:
        names = decode_setup_inputs_request(payload)
        types = list(lookup_types(names, INPUT_VARIABLES, faults.not_found))
        with self._lock:
            for i, name in enumerate(names):
                owner = self._input_owner.get(name)
                if types[i] != NOT_FOUND and owner is not None and owner is not connection:
                    types[i] = IN_USE
            accepted = bool(names) and NOT_FOUND not in types and IN_USE not in types
            if accepted:
                for name in [n for n, owner in self._input_owner.items() if owner is connection]:
                    del self._input_owner[name]
                self._input_owner.update(dict.fromkeys(names, connection))
        recipe_id = 0
        if accepted:
            recipe_id = self._new_recipe_id(connection)
            connection.input_recipe = Recipe(recipe_id, names, tuple(types))
        self._enqueue(connection, encode_setup_reply(PackageType.CONTROL_PACKAGE_SETUP_INPUTS, recipe_id, types))

    def _new_recipe_id(self, connection: _Connection) -> int:
        recipe_id = connection.next_recipe_id
        connection.next_recipe_id = recipe_id % 255 + 1
        return recipe_id

    def _receive_inputs(self, connection: _Connection, payload: bytes) -> None:
        recipe = connection.input_recipe
        if recipe is None:
            raise RTDEError(f"U from {connection.peer[0]}:{connection.peer[1]} without an input recipe")
        values = recipe.unpack(payload)
        registers = {n: v for n, v in values.items() if n in OUTPUT_VARIABLES}  # readable back
        self._input_values.update(registers)
        with self._lock:
            self._counts["inputs"] += 1
        try:
            self._source.apply_inputs(values)
        except Exception:
            log.exception("robot state source refused inputs %s", values)
            with self._lock:
                self._counts["source_errors"] += 1
