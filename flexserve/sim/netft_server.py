"""A simulated ATI Axia80 on the real wire protocol: NetFT RDT over UDP plus the calibration web page.

Behaviour follows docs/protocols.md §1.9 (and what the ``netft`` peer client needs):

* UDP on ``host:port`` (default 127.0.0.1:49152). Requests are 8 bytes ``>HHI`` with header 0x1234;
  anything else, unknown commands included, is ignored and counted. Records go out **from the bound
  socket** to the address the newest command came from (the newest command owns the stream).
* 0x0001 / 0x0002: one 36-byte record per datagram; 0x0003: ``buffer_size`` records per datagram;
  sample count N > 0 sends exactly N records, 0 streams until stop (0x0000) or a newer command.
  rdt_sequence restarts at 1 for every request; ft_sequence is a counter of the sensor's internal
  samples (``internal_rate_hz / rate_hz`` per record), never reset, never wall-clock derived.
* 0x0042: software bias - the newest raw reading is latched and subtracted from later records.
* One device thread samples the :class:`WrenchSource` at ``rate_hz`` on a ~1 ms tick (samples due =
  floor(elapsed * rate), so the average rate does not drift) and sends each tick's records as a burst.
  The source is sampled whether or not anyone streams, like the real sensor. The records are encoded
  into a preallocated buffer; without faults to inject each one goes out by a plain ``sendto`` of
  its 36-byte slice, in a tight loop.
* ``GET /netftapi2.xml`` and ``GET /netftcalapi.xml`` (cpf, cpt, unit strings, RDT rate and buffer
  size) from an ``http.server`` thread on ``host:http_port``.
* Seeded fault injection (:class:`Axia80Faults`): dropped, duplicated, reordered (swapped with the next)
  and extra wrong-length datagrams, forced status bits, a stalled ft_sequence, and silence (nothing sent,
  commands ignored, as if the cable were pulled; the stream keeps running inside).
"""

from __future__ import annotations

import collections
import http.server
import math
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol
from xml.sax.saxutils import escape

import numpy as np

from flexserve.devices.rdt import (
    RDT_PORT,
    RECORD_DTYPE,
    RECORD_SIZE,
    SEQUENCE_MODULUS,
    START_COMMANDS,
    Calibration,
    RdtCommand,
    RdtFormatError,
    encode_records,
    parse_request,
)

MAX_RDT_RATE_HZ = 7812.0  # Axia80 ADC / RDT ceiling (the manual's "7912 Hz" is a typo)
_NS_PER_S = 1_000_000_000
_INT32_MIN, _INT32_MAX = np.iinfo(np.int32).min, np.iinfo(np.int32).max


class WrenchSource(Protocol):
    """Where the simulated sensor's readings come from (the physics plant implements this)."""

    def next_wrenches(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The next n sensor samples: wrench (n, 6) float64 in N / N m (sensor frame, what the tool
        applies to the sensor), status (n,) uint32 bits the plant sets (saturation etc.)."""
        ...


class ConstantWrenchSource:
    """The same wrench and status word for every sample."""

    def __init__(self, wrench: np.ndarray | tuple[float, ...], status: int = 0) -> None:
        self.wrench = np.asarray(wrench, dtype=np.float64).reshape(6)
        self.status = int(status)

    def next_wrenches(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        return np.tile(self.wrench, (n, 1)), np.full(n, self.status, dtype=np.uint32)


class SinusoidWrenchSource:
    """wrench_k = mean + amplitude * sin(2 pi f t_k + phase), t_k = k / sample_rate_hz, k = 0, 1, ...

    Per-axis ``mean``, ``amplitude`` (6,) in N / N m. :meth:`wrench_at` gives sample k in closed form,
    so a test can check any received record against it.
    """

    def __init__(
        self,
        mean: np.ndarray | tuple[float, ...],
        amplitude: np.ndarray | tuple[float, ...],
        frequency_hz: float,
        sample_rate_hz: float,
        phase_rad: float = 0.0,
    ) -> None:
        self.mean = np.asarray(mean, dtype=np.float64).reshape(6)
        self.amplitude = np.asarray(amplitude, dtype=np.float64).reshape(6)
        self.frequency_hz = float(frequency_hz)
        self.sample_rate_hz = float(sample_rate_hz)
        self.phase_rad = float(phase_rad)
        self._k = 0

    def wrench_at(self, k: np.ndarray) -> np.ndarray:
        """(n, 6) wrench of samples with indices k (n,)."""
        t = np.asarray(k, dtype=np.float64)[:, None] / self.sample_rate_hz
        return self.mean + self.amplitude * np.sin(2 * np.pi * self.frequency_hz * t + self.phase_rad)

    def next_wrenches(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        wrench = self.wrench_at(np.arange(self._k, self._k + n))
        self._k += n
        return wrench, np.zeros(n, dtype=np.uint32)


@dataclass(frozen=True)
class Axia80Faults:
    """Seeded fault injection. Per datagram at most one of drop / duplicate / reorder / wrong-length
    applies (so every fault is visible and countable); the probabilities must sum to <= 1."""

    seed: int = 0
    drop_probability: float = 0.0
    duplicate_probability: float = 0.0  # the datagram is sent twice
    reorder_probability: float = 0.0  # the datagram is held and sent after the next one
    wrong_length_probability: float = 0.0  # an extra datagram of 1..71 bytes (not 36) precedes it
    status_bits: int = 0  # OR-ed into every record's status word
    stall_ft_sequence: bool = False  # ft_sequence stops advancing
    silent: bool = False  # send nothing and ignore commands (the stream keeps running inside)

    def __post_init__(self) -> None:
        probabilities = ("drop_probability", "duplicate_probability", "reorder_probability", "wrong_length_probability")
        for name in probabilities:
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"Axia80Faults.{name}: must be in [0, 1]")
        if sum(getattr(self, name) for name in probabilities) > 1.0:
            raise ValueError("Axia80Faults: drop/duplicate/reorder/wrong_length probabilities sum to more than 1")
        if not 0 <= self.status_bits < SEQUENCE_MODULUS:
            raise ValueError("Axia80Faults.status_bits: must be a uint32")


@dataclass(frozen=True)
class SimulatedAxia80Config:
    """Addresses, rates and calibration of the simulated sensor. Port 0 = any free port (tests)."""

    host: str = "127.0.0.1"
    port: int = RDT_PORT
    http_port: int | None = 0  # None: no web server; 0: any free port (see SimulatedAxia80.http_port)
    rate_hz: float = MAX_RDT_RATE_HZ  # RDT output rate (comrdtrate), records per second
    internal_rate_hz: float = MAX_RDT_RATE_HZ  # ft_sequence increments per second
    buffer_size: int = 1  # records per datagram for 0x0003 (comrdtbsiz)
    calibration: Calibration = field(default_factory=Calibration.axia80)
    product_name: str = "Axia80-M20 (flexserve simulation)"
    calibration_name: str = "SI-500-20"
    tick_s: float = 0.001  # sampling / sending period of the device thread
    faults: Axia80Faults = field(default_factory=Axia80Faults)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"SimulatedAxia80Config.port: {self.port} is not 0..65535")
        if self.http_port is not None and not 0 <= self.http_port <= 65535:
            raise ValueError(f"SimulatedAxia80Config.http_port: {self.http_port} is not 0..65535 or None")
        if not 0 < self.rate_hz <= MAX_RDT_RATE_HZ:
            raise ValueError(f"SimulatedAxia80Config.rate_hz: {self.rate_hz} is not in (0, {MAX_RDT_RATE_HZ}]")
        if not self.internal_rate_hz >= self.rate_hz:
            raise ValueError("SimulatedAxia80Config.internal_rate_hz: must be >= rate_hz")
        if not 1 <= self.buffer_size <= 40:
            raise ValueError(f"SimulatedAxia80Config.buffer_size: {self.buffer_size} is not 1..40")
        if not 0.0002 <= self.tick_s <= 0.01:
            raise ValueError(f"SimulatedAxia80Config.tick_s: {self.tick_s} is not in [0.0002, 0.01] s")


@dataclass(frozen=True)
class LoggedRequest:
    """A well-formed request the device received."""

    receive_time_ns: int  # time.monotonic_ns()
    address: tuple[str, int]
    command: int
    sample_count: int


@dataclass(frozen=True)
class Axia80ServerStats:
    """What the simulated device did (counters since start)."""

    samples: int  # samples taken from the source
    records_sent: int  # records in datagrams handed to the socket (duplicates counted once)
    datagrams_sent: int  # every sendto, duplicates and wrong-length extras included
    dropped: int
    duplicated: int
    reordered: int
    wrong_length: int
    ft_stalled_records: int  # records sent whose ft_sequence repeated the previous one
    requests: int  # well-formed requests received
    ignored_requests: int  # wrong length / header, unknown command, or received while silent
    send_errors: int
    streaming: bool
    stream_owner: tuple[str, int] | None


@dataclass
class _Stream:
    """The one active RDT request."""

    owner: tuple[str, int]
    command: int
    remaining: int | None  # None = infinite
    records_per_datagram: int
    next_rdt: int = 1
    carry: bytes = b""  # buffered mode: records waiting to fill a datagram


@dataclass
class _Counters:
    samples: int = 0
    records_sent: int = 0
    datagrams_sent: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    wrong_length: int = 0
    ft_stalled_records: int = 0
    requests: int = 0
    ignored_requests: int = 0
    send_errors: int = 0


def netftapi2_xml(config: SimulatedAxia80Config) -> str:
    """The device's configuration page: the tags real clients read (docs/protocols.md §1.5)."""
    cal = config.calibration
    fields = {
        "prodname": config.product_name,
        "runstat": "0x00000000",
        "cfgcalsel": "0",
        "cfgnam": config.calibration_name,
        "cfgcpf": _number_text(cal.counts_per_force),
        "cfgcpt": _number_text(cal.counts_per_torque),
        "scfgfu": cal.force_unit,
        "scfgtu": cal.torque_unit,
        "comrdte": "1",
        "comrdtrate": _number_text(config.rate_hz),
        "comrdtbsiz": str(config.buffer_size),
        "setrate": _number_text(config.internal_rate_hz),
    }
    return _xml("netft", fields)


def netftcalapi_xml(config: SimulatedAxia80Config) -> str:
    """The calibration page (what the ROS 2 net_ft_driver reads: calcpf, calcpt)."""
    cal = config.calibration
    fields = {
        "calsn": "FT-SIM-0001",
        "calpn": config.calibration_name,
        "calcpf": _number_text(cal.counts_per_force),
        "calcpt": _number_text(cal.counts_per_torque),
        "scalfu": cal.force_unit,
        "scaltu": cal.torque_unit,
    }
    return _xml("netftCalibration", fields)


def _number_text(value: float) -> str:
    """Integers without a decimal point or exponent (clients parse cfgcpf as an integer)."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def _xml(root: str, fields: dict[str, str]) -> str:
    body = "".join(f"<{tag}>{escape(value)}</{tag}>" for tag, value in fields.items())
    return f'<?xml version="1.0" encoding="utf-8"?>\n<{root}>{body}</{root}>\n'


class SimulatedAxia80:
    """The simulated sensor. ``with SimulatedAxia80(source, config) as dev:`` starts and stops it."""

    def __init__(self, source: WrenchSource, config: SimulatedAxia80Config | None = None) -> None:
        self.source = source
        self.config = config if config is not None else SimulatedAxia80Config()
        self._faults = self.config.faults
        self._rng = np.random.default_rng(self._faults.seed)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._counters = _Counters()
        self._log: collections.deque[LoggedRequest] = collections.deque(maxlen=1000)
        self._stream: _Stream | None = None
        self._held: tuple[bytes, tuple[str, int]] | None = None  # datagram waiting to be reordered
        self._bias = np.zeros(6, dtype=np.int64)
        self._last_raw = np.zeros(6, dtype=np.int64)
        self._last_ft_sent: int | None = None
        self._sock: socket.socket | None = None
        self._http: http.server.ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []
        self._failure: BaseException | None = None
        self._si_per_count = self.config.calibration.si_per_count()
        self._records = np.zeros(self._max_batch, dtype=RECORD_DTYPE)  # the send buffer
        record_bytes = memoryview(self._records.view(np.uint8))
        self._datagrams = [record_bytes[i : i + RECORD_SIZE] for i in range(0, len(record_bytes), RECORD_SIZE)]
        self._ramp = np.arange(self._max_batch, dtype=np.int64)  # record offsets within one batch
        self._ft_step = self.config.internal_rate_hz / self.config.rate_hz  # internal samples per record

    @property
    def _max_batch(self) -> int:
        """Records sampled per wake-up at most (bounded work; a late thread catches up over several)."""
        return max(1, int(self.config.rate_hz * 0.05))

    # ------------------------------------------------------------------------------- lifecycle
    def start(self) -> "SimulatedAxia80":
        if self._sock is not None:
            raise RuntimeError("SimulatedAxia80 already started")
        cfg = self.config
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((cfg.host, cfg.port))
            sock.setblocking(False)
            if cfg.http_port is not None:
                self._http = http.server.ThreadingHTTPServer((cfg.host, cfg.http_port), self._http_handler())
                self._http.daemon_threads = True
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._threads = [threading.Thread(target=self._device_loop, name="axia80-device", daemon=True)]
        if self._http is not None:
            self._threads.append(
                threading.Thread(
                    target=self._http.serve_forever, kwargs={"poll_interval": 0.05}, name="axia80-http", daemon=True
                )
            )
        for thread in self._threads:
            thread.start()
        return self

    def close(self) -> None:
        """Stop the threads and close the sockets. Re-raises a failure of the device thread."""
        if self._sock is None:
            return
        self._stop.set()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._sock.close()
        self._sock = None
        if self._failure is not None:
            raise RuntimeError("simulated Axia80 device thread failed") from self._failure

    def __enter__(self) -> "SimulatedAxia80":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------------- the API
    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the RDT socket is bound to."""
        if self._sock is None:
            raise RuntimeError("SimulatedAxia80 not started")
        return self._sock.getsockname()

    @property
    def http_port(self) -> int | None:
        return None if self._http is None else self._http.server_address[1]

    @property
    def failure(self) -> BaseException | None:
        """What stopped the device thread (e.g. a WrenchSource error), or None while it runs."""
        return self._failure

    def set_faults(self, faults: Axia80Faults) -> None:
        """Replace the fault set while running (the random stream continues, it is not re-seeded)."""
        with self._lock:
            self._faults = faults

    @property
    def faults(self) -> Axia80Faults:
        return self._faults

    def stats(self) -> Axia80ServerStats:
        with self._lock:
            c = self._counters
            return Axia80ServerStats(
                **{name: getattr(c, name) for name in c.__dataclass_fields__},
                streaming=self._stream is not None,
                stream_owner=None if self._stream is None else self._stream.owner,
            )

    def requests_log(self) -> tuple[LoggedRequest, ...]:
        """The last 1000 well-formed requests, oldest first."""
        with self._lock:
            return tuple(self._log)

    # --------------------------------------------------------------------------- device thread
    def _device_loop(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # surfaced by close(); a dead device must not go unnoticed
            self._failure = exc

    def _run(self) -> None:
        cfg, sock = self.config, self._sock
        assert sock is not None
        tick_ns = int(cfg.tick_s * _NS_PER_S)
        max_batch = self._max_batch
        t0 = time.monotonic_ns()
        produced = 0
        next_tick = t0 + tick_ns
        while not self._stop.is_set():
            now = time.monotonic_ns()
            readable, _, _ = select.select([sock], [], [], max(0, next_tick - now) / _NS_PER_S)
            with self._lock:
                if readable:
                    self._handle_requests(sock)
                now = time.monotonic_ns()
                due = math.floor((now - t0) * cfg.rate_hz / _NS_PER_S) - produced
                if due > 0:
                    n = min(due, max_batch)
                    self._sample_and_send(produced, n)
                    produced += n
            if now >= next_tick:
                next_tick = now - (now - t0) % tick_ns + tick_ns

    def _handle_requests(self, sock: socket.socket) -> None:
        c = self._counters
        while True:
            try:
                datagram, address = sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                c.ignored_requests += 1
                return
            if self._faults.silent:
                c.ignored_requests += 1
                continue
            try:
                request = parse_request(datagram)
            except RdtFormatError:
                c.ignored_requests += 1
                continue
            command = request.command
            if command not in START_COMMANDS and command not in (RdtCommand.STOP, RdtCommand.SET_SOFTWARE_BIAS):
                c.ignored_requests += 1
                continue
            c.requests += 1
            self._log.append(LoggedRequest(time.monotonic_ns(), address, command, request.sample_count))
            if command == RdtCommand.SET_SOFTWARE_BIAS:
                self._bias = self._last_raw.copy()
                continue
            self._end_stream()
            if command in START_COMMANDS:
                per_datagram = self.config.buffer_size if command == RdtCommand.START_BUFFERED else 1
                self._stream = _Stream(address, command, request.sample_count or None, per_datagram)

    def _end_stream(self) -> None:
        """Finish the current stream: flush a held (reordered) datagram and buffered leftovers."""
        stream = self._stream
        if stream is not None and stream.carry:
            self._emit(stream.carry, stream.owner)
            stream.carry = b""
        if self._held is not None:
            self._sendto(*self._held)
            self._held = None
        self._stream = None

    def _sample_and_send(self, first_sample: int, n: int) -> None:
        c = self._counters
        wrench, status = self.source.next_wrenches(n)
        wrench = np.asarray(wrench, dtype=np.float64)
        status = np.asarray(status, dtype=np.uint32)
        if wrench.shape != (n, 6) or status.shape != (n,):
            raise ValueError(f"WrenchSource.next_wrenches({n}) returned shapes {wrench.shape}, {status.shape}")
        raw = np.rint(wrench / self._si_per_count).astype(np.int64)  # Calibration.si_to_counts, factors kept
        self._last_raw = raw[-1]
        c.samples += n
        stream = self._stream
        if stream is None:
            return
        m = n if stream.remaining is None else min(n, stream.remaining)
        faults = self._faults
        ramp = self._ramp[:m]
        if self._ft_step == 1.0:  # one internal sample per record (the default): ft_sequence = sample index
            ft = (first_sample + ramp) % SEQUENCE_MODULUS
        else:
            ft = np.floor((first_sample + ramp) * self._ft_step).astype(np.int64) % SEQUENCE_MODULUS
        if faults.stall_ft_sequence:
            frozen = int(ft[0]) if self._last_ft_sent is None else self._last_ft_sent
            c.ft_stalled_records += m if self._last_ft_sent is not None else m - 1
            ft = np.full(m, frozen, dtype=np.int64)
        self._last_ft_sent = int(ft[-1])
        rdt = (stream.next_rdt + ramp) % SEQUENCE_MODULUS
        stream.next_rdt = int(rdt[-1] + 1) % SEQUENCE_MODULUS
        if stream.remaining is not None:
            stream.remaining -= m
        counts = np.minimum(np.maximum(raw[:m] - self._bias, _INT32_MIN), _INT32_MAX)
        status_words = status[:m] | np.uint32(faults.status_bits)
        if stream.records_per_datagram == 1 and self._held is None and not self._any_fault(faults):
            records = self._records[:m]
            records["rdt_sequence"], records["ft_sequence"], records["status"], records["counts"] = rdt, ft, status_words, counts
            self._send_each(m, stream.owner)
        else:
            self._send_through_faults(stream, encode_records(rdt, ft, status_words, counts))
        if stream.remaining == 0:
            self._end_stream()

    def _send_each(self, m: int, owner: tuple[str, int]) -> None:
        """The first m records of the send buffer, one datagram each, straight to the socket."""
        assert self._sock is not None
        sendto, c = self._sock.sendto, self._counters
        sent = 0
        for datagram in self._datagrams[:m]:
            try:
                sendto(datagram, owner)
                sent += 1
            except OSError:
                c.send_errors += 1
        c.records_sent += sent
        c.datagrams_sent += sent

    def _send_through_faults(self, stream: _Stream, records: bytes) -> None:
        """Encoded records through the buffered-datagram layout and the fault model."""
        payload = stream.carry + records
        size = RECORD_SIZE * stream.records_per_datagram
        whole = len(payload) - len(payload) % size
        stream.carry = payload[whole:]
        for start in range(0, whole, size):
            self._emit(payload[start : start + size], stream.owner)

    def _emit(self, datagram: bytes, owner: tuple[str, int]) -> None:
        """Send one record datagram through the fault model."""
        faults, c = self._faults, self._counters
        if faults.silent:
            return
        records = len(datagram) // RECORD_SIZE
        if self._held is not None:  # the held one goes after this one: a swap
            self._sendto(datagram, owner)
            self._sendto(*self._held)
            self._held = None
            c.reordered += 1
            c.records_sent += records
            return
        u = self._rng.random() if self._any_random_fault(faults) else 1.0
        if u < faults.drop_probability:
            c.dropped += 1
            return
        u -= faults.drop_probability
        if u < faults.duplicate_probability:
            self._sendto(datagram, owner)
            c.duplicated += 1
        else:
            u -= faults.duplicate_probability
            if u < faults.reorder_probability:
                self._held = (datagram, owner)
                c.records_sent += records
                return
            u -= faults.reorder_probability
            if u < faults.wrong_length_probability:
                length = int(self._rng.integers(1, 71))
                length += length >= RECORD_SIZE  # 1..35 or 37..71 bytes
                self._sendto((datagram * 2)[:length], owner)
                c.wrong_length += 1
        self._sendto(datagram, owner)
        c.records_sent += records

    @staticmethod
    def _any_random_fault(faults: Axia80Faults) -> bool:
        return (
            faults.drop_probability + faults.duplicate_probability + faults.reorder_probability
            + faults.wrong_length_probability
        ) > 0.0

    @classmethod
    def _any_fault(cls, faults: Axia80Faults) -> bool:
        """Whether any datagram could be dropped, doubled, held or preceded by junk, or nothing sent."""
        return faults.silent or cls._any_random_fault(faults)

    def _sendto(self, datagram: bytes, owner: tuple[str, int]) -> None:
        assert self._sock is not None
        try:
            self._sock.sendto(datagram, owner)
        except OSError:
            self._counters.send_errors += 1
            return
        self._counters.datagrams_sent += 1

    # -------------------------------------------------------------------------------- web pages
    def _http_handler(self) -> type[http.server.BaseHTTPRequestHandler]:
        pages = {"/netftapi2.xml": netftapi2_xml(self.config), "/netftcalapi.xml": netftcalapi_xml(self.config)}

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
                page = pages.get(self.path.split("?", 1)[0])
                if page is None:
                    self.send_error(404, "no such page on the simulated Axia80")
                    return
                body = page.encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/xml")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: object) -> None:  # quiet: tests and the CLI
                pass

        return Handler
