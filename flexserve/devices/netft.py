"""NetFT RDT client for the daemon: streams an ATI Axia80 and hands out timestamped blocks of wrenches.

One dedicated reader thread per sensor (see ``benchmarks/devices_netft.py`` for the measurement
against an asyncio datagram protocol): it waits in ``poll``, lets up to ``drain_period_s`` of
datagrams queue in the kernel, then drains them all without blocking, each stamped with its kernel
arrival time (Linux ``SO_TIMESTAMPNS``), and stages their records in a bounded buffer. Waking about
once per millisecond instead of once per datagram is what keeps the client cheap in Python: each
wake-up is a GIL hand-over. The daemon takes everything staged as one :class:`WrenchBlock` with :meth:`NetFTClient.read_block`
(2-10 ms of samples per call is the intended use). Nothing is dropped silently: malformed datagrams,
lost / late / duplicate records and records that did not fit the buffer are counted in
:class:`NetFTHealth`. A bad datagram never raises out of the reader.

Protocol details (docs/protocols.md §1): cpf/cpt come from ``GET /netftapi2.xml`` (fallback
``/netftcalapi.xml``); the stream is started with 0x0002 count 0, re-started after silence with
exponential backoff (the sensor may have rebooted or another client took the stream), and stopped
with 0x0000 on close. The UDP socket is ``connect()``-ed to the sensor, so the kernel discards
datagrams from any other source.
"""

from __future__ import annotations

import collections
import math
import select
import socket
import struct
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field

import numpy as np

from flexserve.devices.rdt import (
    MAX_RECORDS_PER_DATAGRAM,
    RDT_PORT,
    RECORD_SIZE,
    SATURATION_BITS,
    SEQUENCE_MODULUS,
    START_COMMANDS,
    Calibration,
    NetFTSettings,
    RdtCommand,
    RdtFormatError,
    RdtRecords,
    RdtSequenceTracker,
    decode_records,
    pack_request,
    parse_netftapi2,
    parse_netftcalapi,
)

_NS_PER_S = 1_000_000_000
_MAX_DATAGRAM = 65536  # larger than any UDP payload: a datagram is never truncated by the read
# Linux's SO_TIMESTAMPNS (not in Python's socket module): every datagram carries its kernel arrival
# time (CLOCK_REALTIME) as a struct timespec in the ancillary data of recvmsg.
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")
_TIMESPEC_SPACE = socket.CMSG_SPACE(_TIMESPEC.size)


def _kernel_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram on arrival; False where it cannot (other systems)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


class NetFTCalibrationError(RuntimeError):
    """cpf/cpt could not be read from the sensor's web server (message names the URLs tried)."""


@dataclass(frozen=True)
class NetFTClientConfig:
    """Where the sensor is and how the client reads it. Times in s, sizes in records or bytes."""

    host: str = "127.0.0.1"  # sensor address
    port: int = RDT_PORT  # sensor RDT port
    http_port: int = 80  # sensor web server (netftapi2.xml)
    bind_host: str = "127.0.0.1"  # local address of the client socket
    bind_port: int = 0
    internal_rate_hz: float = 7812.0  # the rate ft_sequence advances at: the internal sample rate, whatever the RDT output rate
    calibration: Calibration | None = None  # None: read from the sensor over HTTP (ATI's advice)
    start_command: RdtCommand = RdtCommand.START_REALTIME
    http_timeout_s: float = 2.0
    silence_timeout_s: float = 0.2  # no record for this long: not connected, re-send start
    max_backoff_s: float = 2.0  # re-send interval doubles from silence_timeout_s up to this
    max_pending_records: int = 65536  # staged records waiting for read_block (8 s at 7812 Hz)
    receive_buffer_bytes: int = 4 << 20  # SO_RCVBUF request (the kernel may cap it at rmem_max)
    drain_period_s: float = 0.001  # the reader drains the socket at most this often (datagrams queue in the kernel meanwhile)
    reorder_window: int = 1024  # recently missing rdt_sequence numbers remembered to spot late records
    # A reading beyond these is not a measurement (the Axia80 saturates at ~1.05x its 500 N / 900 N /
    # 20 N m range and flags it): such records are counted as implausible and dropped.
    max_plausible_force_N: float = 2000.0
    max_plausible_torque_Nm: float = 100.0

    def __post_init__(self) -> None:
        for name in ("port", "http_port"):
            if not 1 <= getattr(self, name) <= 65535:
                raise ValueError(f"NetFTClientConfig.{name}: {getattr(self, name)} is not a port number 1..65535")
        if not 0 <= self.bind_port <= 65535:
            raise ValueError(f"NetFTClientConfig.bind_port: {self.bind_port} is not a port number 0..65535")
        if self.start_command not in START_COMMANDS:
            raise ValueError(f"NetFTClientConfig.start_command: {self.start_command!r} is not a start command")
        if not (math.isfinite(self.internal_rate_hz) and self.internal_rate_hz > 0):
            raise ValueError(f"NetFTClientConfig.internal_rate_hz: {self.internal_rate_hz!r} must be a finite rate > 0 Hz")
        if not (isinstance(self.drain_period_s, (int, float)) and 0 <= self.drain_period_s <= 0.01):
            raise ValueError(f"NetFTClientConfig.drain_period_s: {self.drain_period_s!r} must be in [0, 0.01] s")
        for name in ("http_timeout_s", "silence_timeout_s", "max_backoff_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"NetFTClientConfig.{name}: must be > 0 s")
        if self.max_backoff_s < self.silence_timeout_s:
            raise ValueError("NetFTClientConfig.max_backoff_s: must be >= silence_timeout_s")
        for name in ("max_plausible_force_N", "max_plausible_torque_Nm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"NetFTClientConfig.{name}: {getattr(self, name)!r} must be > 0")
        for name in ("max_pending_records", "receive_buffer_bytes", "reorder_window"):
            if getattr(self, name) < 1:
                raise ValueError(f"NetFTClientConfig.{name}: must be >= 1")


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class WrenchBlock:
    """Consecutive samples of one sensor, oldest first, strictly increasing rdt_sequence within a stream.

    All arrays have the same length n and are read-only. Records of one buffered datagram share a
    receive time. Late and duplicate records are counted in :class:`NetFTHealth`, never delivered.
    """

    receive_time_ns: np.ndarray  # (n,) int64, host time.monotonic_ns() when the datagram was read
    rdt_sequence: np.ndarray  # (n,) uint32, position in the current request, starts at 1
    ft_sequence: np.ndarray  # (n,) uint32, the sensor's internal sample counter (wraps at 2**32)
    status: np.ndarray  # (n,) uint32 status word (flexserve.devices.rdt.RdtStatus bits)
    wrench_sensor: np.ndarray  # (n, 6) float64: Fx Fy Fz [N], Tx Ty Tz [N m], sensor frame, applied to the sensor

    def __len__(self) -> int:
        return len(self.rdt_sequence)

    @property
    def force_sensor_N(self) -> np.ndarray:
        """(n, 3) view: Fx Fy Fz [N]."""
        return self.wrench_sensor[:, :3]

    @property
    def torque_sensor_Nm(self) -> np.ndarray:
        """(n, 3) view: Tx Ty Tz [N m]."""
        return self.wrench_sensor[:, 3:]

    @classmethod
    def empty(cls) -> "WrenchBlock":
        return cls(
            receive_time_ns=_readonly(np.empty(0, np.int64)),
            rdt_sequence=_readonly(np.empty(0, np.uint32)),
            ft_sequence=_readonly(np.empty(0, np.uint32)),
            status=_readonly(np.empty(0, np.uint32)),
            wrench_sensor=_readonly(np.empty((0, 6), np.float64)),
        )


@dataclass(frozen=True)
class NetFTHealth:
    """Counters and liveness of one client (monotonic counts since start)."""

    connected: bool  # a valid record arrived within silence_timeout_s
    last_receive_age_s: float | None  # since the last valid record; None before the first
    receive_rate_hz: float  # valid records per second over about the last second
    datagrams: int  # every datagram read, malformed ones included
    records: int  # well-formed records, including late and duplicate ones
    delivered: int  # records accounted and handed out by read_block (staged ones are counted when taken)
    lost: int  # rdt_sequence gaps not (yet) filled by late records
    out_of_order: int  # late records (arrived after a successor; not delivered)
    duplicate: int  # records behind the stream not known to be missing (not delivered)
    bogus: int  # far-off rdt_sequence values that the next record did not confirm (not delivered)
    resyncs: int  # far-off jumps that the next record confirmed: the stream followed them
    implausible: int  # records beyond max_plausible_force_N / _torque_Nm (not delivered)
    malformed: int  # datagrams whose length is not 36 * k, 1 <= k <= 40
    overflow: int  # records discarded because max_pending_records were waiting
    ft_stalls: int  # in-order records whose ft_sequence did not advance
    saturated: int  # in-order records with F/T or gage out of range (bits 30 / 27)
    status_nonzero: int  # in-order records with any status bit set
    last_status: int  # status word of the newest in-order record
    streams: int  # streams begun (rdt_sequence restarted) since start
    start_commands_sent: int
    send_errors: int
    receive_errors: int  # socket errors on read (e.g. ICMP port unreachable while the sensor is down)
    reader_errors: int  # unexpected exceptions in the reader thread (it carries on after each)
    last_reader_error: str
    reader_alive: bool  # the reader thread is running
    pending: int  # records staged now
    receive_buffer_bytes: int  # SO_RCVBUF the kernel granted
    settings: NetFTSettings


class RecordIntake:
    """Stages datagrams as they arrive and accounts for them block by block (not thread-safe).

    Two halves, so that the reader thread does as little as possible while it holds the GIL:

    * :meth:`free_view` / :meth:`commit` (the reader thread, under the client's lock): the socket reads
      straight into a preallocated buffer; commit keeps a well-sized datagram's length and arrival
      time, and counts a malformed one (not 36 k bytes, 1 <= k <= 40) or one that does not fit.
      :meth:`accept` does both for a datagram already in memory.
    * :meth:`take` (the consumer, under the same lock): swaps the buffer for its twin and accounts
      for everything staged at once with numpy: sequence accounting (gaps, late, duplicates, bogus
      records, resynchronisation: :class:`~flexserve.devices.rdt.RdtSequenceTracker`), ft_sequence
      stalls, status bits, implausible values, counts -> SI.

    Kept apart from the socket so its rules can be tested and fuzzed without one.
    """

    def __init__(self, calibration: Calibration, capacity: int, reorder_window: int = 1024,
                 max_force_N: float = math.inf, max_torque_Nm: float = math.inf) -> None:
        self._si_per_count = calibration.si_per_count()
        self._limits = np.array([max_force_N] * 3 + [max_torque_Nm] * 3)
        self._capacity = capacity  # records
        self._buffers = [bytearray(capacity * RECORD_SIZE + _MAX_DATAGRAM) for _ in range(2)]
        self._datagram_records = [np.empty(capacity, np.int64) for _ in range(2)]
        self._datagram_ns = [np.empty(capacity, np.int64) for _ in range(2)]
        self._active = 0
        self._view = memoryview(self._buffers[0])
        self._bytes = 0  # staged bytes in the active buffer
        self._datagrams_staged = 0
        self._generation = 0  # stages swapped out so far
        self._new_stream_mark: tuple[int, int, int] | None = None  # (stage, its datagrams when a start went out, grace ns)
        self._new_stream_until_ns: int | None = None
        self._last_ft: int | None = None
        self.tracker = RdtSequenceTracker(reorder_window)
        self.last_record_ns: int | None = None  # arrival of the newest well-sized datagram
        self.last_delivered_ns: int | None = None  # arrival of the newest record delivered
        self.datagrams = 0
        self.records = 0
        self.delivered = 0
        self.malformed = 0
        self.overflow = 0
        self.ft_stalls = 0
        self.saturated = 0
        self.status_nonzero = 0
        self.implausible = 0
        self.last_status = 0

    @property
    def pending(self) -> int:
        """Records staged and not yet taken."""
        return self._bytes // RECORD_SIZE

    def expect_new_stream(self, grace_ns: int) -> None:
        """A start command was sent: a backwards rdt_sequence begins a new stream, until ``grace_ns``
        after the first record that follows (however long the sensor takes to answer). Records of the
        old stream still in flight arrive within that grace; a stream that simply continues closes it.
        Records staged before this call are accounted before it takes effect."""
        self._new_stream_mark = (self._generation, self._datagrams_staged, grace_ns)

    # --- the reader thread's half -------------------------------------------------------------
    def free_view(self) -> memoryview:
        """Where the next datagram goes (room for the largest UDP payload)."""
        return self._view[self._bytes : self._bytes + _MAX_DATAGRAM]

    def commit(self, length: int, receive_time_ns: int) -> int:
        """The datagram of ``length`` bytes just written at :meth:`free_view` arrived at
        ``receive_time_ns``; returns the records staged (0 for a malformed or overflowing one)."""
        self.datagrams += 1
        count, rest = divmod(length, RECORD_SIZE)
        if rest or not 1 <= count <= MAX_RECORDS_PER_DATAGRAM:
            self.malformed += 1
            return 0
        self.records += count
        self.last_record_ns = receive_time_ns
        if self.pending + count > self._capacity:
            self.overflow += count
            return 0
        k = self._datagrams_staged
        self._datagram_records[self._active][k] = count
        self._datagram_ns[self._active][k] = receive_time_ns
        self._datagrams_staged = k + 1
        self._bytes += length
        return count

    def accept(self, datagram: bytes | bytearray | memoryview, receive_time_ns: int) -> int:
        """Stage one datagram already in memory (copies it); returns the records staged."""
        length = len(datagram)
        if length <= _MAX_DATAGRAM:
            self.free_view()[:length] = datagram
        return self.commit(length, receive_time_ns)

    # --- the consumer's half ------------------------------------------------------------------
    def take(self) -> WrenchBlock:
        """Everything staged, accounted, as one block; the stage starts empty."""
        return self.account(self.swap())

    def swap(self) -> tuple[int, int, int, int]:
        """Hand the staged buffer to the consumer and stage into its twin (O(1); under the lock).

        The result goes to :meth:`account`, which may run outside the lock: only the consumer swaps.
        """
        staged = (self._active, self._bytes, self._datagrams_staged, self._generation)
        self._generation += 1
        self._active = 1 - self._active
        self._view = memoryview(self._buffers[self._active])
        self._bytes = self._datagrams_staged = 0
        return staged

    def account(self, staged: tuple[int, int, int, int]) -> WrenchBlock:
        """Sequence, status and plausibility accounting of a swapped-out stage; the records to deliver."""
        active, n_bytes, n_datagrams, generation = staged
        if n_bytes == 0:
            if self._new_stream_mark is not None and self._new_stream_mark[0] == generation:
                self._new_stream_mark = (generation + 1, 0, self._new_stream_mark[2])
            return WrenchBlock.empty()
        records = decode_records(memoryview(self._buffers[active])[:n_bytes])
        receive_ns = np.repeat(self._datagram_ns[active][:n_datagrams], self._datagram_records[active][:n_datagrams])
        wrench = records.counts * self._si_per_count
        clean = self._clean_block(records, receive_ns, wrench, generation)
        if clean is not None:
            return clean
        keep = self._observe_sequences(records.rdt_sequence, receive_ns, active, generation)
        plausible = np.all(np.abs(wrench) <= self._limits, axis=1)
        self.implausible += int(np.count_nonzero(keep & ~plausible))
        keep &= plausible
        ft, status = records.ft_sequence[keep], records.status[keep]
        if ft.shape[0]:
            previous = ft[0] if self._last_ft is None else self._last_ft
            steps = np.diff(ft.astype(np.int64), prepend=int(previous)) % SEQUENCE_MODULUS
            stalled = (steps == 0) | (steps >= SEQUENCE_MODULUS // 2)
            if self._last_ft is None:
                stalled[0] = False
            self.ft_stalls += int(np.count_nonzero(stalled))
            self._last_ft = int(ft[-1])
            nonzero = status != 0
            self.status_nonzero += int(np.count_nonzero(nonzero))
            self.saturated += int(np.count_nonzero(status & np.uint32(SATURATION_BITS)))
            self.last_status = int(status[-1])
        self.delivered += int(ft.shape[0])
        if ft.shape[0]:
            self.last_delivered_ns = int(receive_ns[keep][-1])
        return WrenchBlock(
            receive_time_ns=_readonly(receive_ns[keep]),
            rdt_sequence=_readonly(records.rdt_sequence[keep]),
            ft_sequence=_readonly(ft),
            status=_readonly(status),
            wrench_sensor=_readonly(wrench[keep]),
        )

    def _clean_block(self, records: RdtRecords, receive_ns: np.ndarray, wrench: np.ndarray, generation: int) -> WrenchBlock | None:
        """The normal case in a few numpy calls: rdt_sequence consecutive and continuing the stream,
        every reading plausible, ft_sequence advancing, every status word 0. Anything else (None)
        goes through the full accounting of :meth:`account`, which counts the same way."""
        mark = self._new_stream_mark
        if self._last_ft is None or (mark is not None and mark[0] == generation) or records.status.any():
            return None
        seq, ft = records.rdt_sequence, records.ft_sequence
        n = seq.shape[0]
        first_ft_step = (int(ft[0]) - self._last_ft) % SEQUENCE_MODULUS
        if not 1 <= first_ft_step < SEQUENCE_MODULUS // 2:
            return None
        # uint32 differences wrap modulo 2**32, as the counters do
        if n > 1 and not ((seq[1:] - seq[:-1] == 1).all() and ((ft[1:] - ft[:-1] - np.uint32(1)) < np.uint32(SEQUENCE_MODULUS // 2 - 1)).all()):
            return None
        if not (np.abs(wrench) <= self._limits).all() or not self.tracker.continue_with(int(seq[0]), n):
            return None
        self._last_ft = int(ft[-1])
        self.last_status = 0
        self.delivered += n
        self.last_delivered_ns = int(receive_ns[-1])
        return WrenchBlock(receive_time_ns=_readonly(receive_ns), rdt_sequence=_readonly(seq), ft_sequence=_readonly(ft),
                           status=_readonly(records.status), wrench_sensor=_readonly(wrench))

    def _observe_sequences(self, rdt_sequence: np.ndarray, receive_ns: np.ndarray, buffer: int, generation: int) -> np.ndarray:
        """Sequence accounting of one stage, in order: records before a start command was sent, then
        the new-stream window (opening at the first record after the command, closing ``grace`` later)."""
        tracker = self.tracker
        keep = np.empty(rdt_sequence.shape[0], bool)
        first = 0
        mark = self._new_stream_mark
        if mark is not None and mark[0] == generation:
            _, at_datagram, grace_ns = mark
            split = int(self._datagram_records[buffer][:at_datagram].sum())
            keep[:split] = tracker.observe_block(rdt_sequence[:split])
            first = split
            if split < rdt_sequence.shape[0]:
                self._new_stream_mark = None
                tracker.expect_new_stream()
                self._new_stream_until_ns = int(receive_ns[split]) + grace_ns
            else:  # nothing arrived after the command in this stage: it applies from the next one
                self._new_stream_mark = (generation + 1, 0, grace_ns)
        if tracker.new_stream_expected and self._new_stream_until_ns is not None:
            close = first + int(np.searchsorted(receive_ns[first:], self._new_stream_until_ns, side="right"))
            keep[first:close] = tracker.observe_block(rdt_sequence[first:close])
            if close < rdt_sequence.shape[0]:
                tracker.new_stream_expected = False
                self._new_stream_until_ns = None
            first = close
        keep[first:] = tracker.observe_block(rdt_sequence[first:])
        return keep


def fetch_settings(host: str, http_port: int, timeout_s: float) -> NetFTSettings:
    """Read the active calibration from ``/netftapi2.xml``, else from ``/netftcalapi.xml``."""
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never via a proxy
    failures = []
    for document, parse in (("netftapi2.xml", parse_netftapi2), ("netftcalapi.xml", parse_netftcalapi)):
        url = f"http://{host}:{http_port}/{document}"
        try:
            with opener.open(url, timeout=timeout_s) as response:
                parsed = parse(response.read())
        except (OSError, urllib.error.URLError, RdtFormatError) as exc:
            failures.append(f"{url}: {exc}")
            continue
        return parsed if isinstance(parsed, NetFTSettings) else NetFTSettings(calibration=parsed)
    raise NetFTCalibrationError("could not read cpf/cpt from the sensor: " + "; ".join(failures))


@dataclass
class _LinkCounters:
    """Reader-thread bookkeeping that is not about record content."""

    start_commands_sent: int = 0
    send_errors: int = 0
    receive_errors: int = 0
    reader_errors: int = 0
    last_reader_error: str = ""
    rate_marks: collections.deque = field(default_factory=lambda: collections.deque(maxlen=11))


class NetFTClient:
    """Streams one Axia80 in a reader thread; ``read_block`` hands out what has arrived.

    >>> with NetFTClient(NetFTClientConfig(host="127.0.0.1", http_port=8080)) as ft:  # doctest: +SKIP
    ...     block = ft.read_block(timeout_s=0.01)
    """

    def __init__(self, config: NetFTClientConfig | None = None) -> None:
        self.config = config if config is not None else NetFTClientConfig()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._intake: RecordIntake | None = None
        self._settings: NetFTSettings | None = None
        self._link = _LinkCounters()
        self._started_ns = 0
        self._wanted = math.inf  # records a waiting read_block needs before the reader wakes it

    # ------------------------------------------------------------------------------- lifecycle
    def start(self) -> "NetFTClient":
        """Read the calibration, open the socket, send the start command, start the reader thread."""
        if self._thread is not None:
            raise RuntimeError("NetFTClient already started")
        cfg = self.config
        self._settings = (
            NetFTSettings(calibration=cfg.calibration)
            if cfg.calibration is not None
            else fetch_settings(cfg.host, cfg.http_port, cfg.http_timeout_s)
        )
        self._intake = RecordIntake(self._settings.calibration, cfg.max_pending_records, cfg.reorder_window,
                                    cfg.max_plausible_force_N, cfg.max_plausible_torque_Nm)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.receive_buffer_bytes)
            sock.bind((cfg.bind_host, cfg.bind_port))
            sock.connect((cfg.host, cfg.port))
        except OSError as exc:
            sock.close()
            raise OSError(
                exc.errno,
                f"NetFTClientConfig.bind_host/bind_port {cfg.bind_host}:{cfg.bind_port} -> sensor "
                f"{cfg.host}:{cfg.port}: {exc.strerror or exc} (a sensor off loopback needs bind_host "
                f"'0.0.0.0' or the interface address)",
            ) from exc
        self._sock = sock
        self._started_ns = time.monotonic_ns()
        self._send_start()
        self._thread = threading.Thread(target=self._read_loop, name=f"netft-reader-{cfg.host}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Send stop (0x0000), end the reader thread, close the socket. Idempotent."""
        if self._sock is None:
            return
        self._send(RdtCommand.STOP)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._cond:
            self._cond.notify_all()
        self._sock.close()
        self._sock = None

    def __enter__(self) -> "NetFTClient":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------------- the API
    @property
    def settings(self) -> NetFTSettings:
        """The calibration (and, if read over HTTP, the RDT rate and product name) in use."""
        if self._settings is None:
            raise RuntimeError("NetFTClient not started")
        return self._settings

    def read_block(self, timeout_s: float | None = 0.0, min_records: int = 1) -> WrenchBlock:
        """All records staged so far as one block; waits up to ``timeout_s`` for ``min_records`` of them.

        Returns what has arrived (maybe an empty block) on timeout or after close. ``timeout_s=None``
        waits indefinitely. ``min_records`` lets a consumer wake once per unit of work (the daemon: once
        per estimation window) instead of once per datagram.
        """
        intake = self._require_intake()
        with self._cond:
            if intake.pending < min_records and timeout_s != 0.0:
                self._wanted = min_records  # the reader wakes us when this many records are staged
                try:
                    self._cond.wait_for(lambda: intake.pending >= min_records or self._stop.is_set(), timeout=timeout_s)
                finally:
                    self._wanted = math.inf
            staged = intake.swap()
        return intake.account(staged)  # outside the lock: the reader keeps reading meanwhile

    def set_bias(self) -> None:
        """Send 0x0042: the sensor subtracts its current reading from all later records."""
        self._send(RdtCommand.SET_SOFTWARE_BIAS)

    def health(self) -> NetFTHealth:
        intake = self._require_intake()
        now = time.monotonic_ns()
        with self._cond:
            last = intake.last_record_ns
            age_s = None if last is None else (now - last) / _NS_PER_S
            marks = self._link.rate_marks
            rate = 0.0
            if marks:
                t0, records0 = marks[0]
                if now > t0:
                    rate = (intake.records - records0) * _NS_PER_S / (now - t0)
            return NetFTHealth(
                # connected = datagrams keep arriving AND records keep being delivered (garbage or
                # a wedged stream that delivers nothing is not a connection)
                connected=age_s is not None and age_s < self.config.silence_timeout_s and (
                    intake.pending > 0 or (intake.last_delivered_ns is not None
                                           and now - intake.last_delivered_ns < _NS_PER_S)),
                last_receive_age_s=age_s,
                receive_rate_hz=rate,
                datagrams=intake.datagrams,
                records=intake.records,
                delivered=intake.delivered,
                lost=intake.tracker.lost,
                out_of_order=intake.tracker.out_of_order,
                duplicate=intake.tracker.duplicate,
                bogus=intake.tracker.bogus,
                resyncs=intake.tracker.resyncs,
                implausible=intake.implausible,
                malformed=intake.malformed,
                overflow=intake.overflow,
                ft_stalls=intake.ft_stalls,
                saturated=intake.saturated,
                status_nonzero=intake.status_nonzero,
                last_status=intake.last_status,
                streams=intake.tracker.streams,
                start_commands_sent=self._link.start_commands_sent,
                send_errors=self._link.send_errors,
                receive_errors=self._link.receive_errors,
                reader_errors=self._link.reader_errors,
                last_reader_error=self._link.last_reader_error,
                reader_alive=self._thread is not None and self._thread.is_alive(),
                pending=intake.pending,
                receive_buffer_bytes=self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) if self._sock else 0,
                settings=self.settings,
            )

    # ------------------------------------------------------------------------------ internals
    def _require_intake(self) -> RecordIntake:
        if self._intake is None:
            raise RuntimeError("NetFTClient not started")
        return self._intake

    def _send(self, command: RdtCommand) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            sock.send(pack_request(command, 0))
        except OSError:
            self._link.send_errors += 1

    def _send_start(self) -> None:
        assert self._intake is not None
        with self._cond:
            self._intake.expect_new_stream(int(self.config.silence_timeout_s * _NS_PER_S))
        self._send(self.config.start_command)
        self._link.start_commands_sent += 1

    def _drain(self, sock: socket.socket, intake: RecordIntake, kernel_stamps: bool) -> None:
        """Stage every datagram queued in the kernel (read straight into the stage, no copy)."""
        with self._cond:
            realtime_minus_monotonic = time.time_ns() - time.monotonic_ns()
            while True:
                try:
                    if kernel_stamps:
                        n, ancillary, _flags, _address = sock.recvmsg_into([intake.free_view()], _TIMESPEC_SPACE)
                    else:
                        n, ancillary = sock.recv_into(intake.free_view()), None
                except BlockingIOError:
                    break
                if ancillary and len(ancillary[0][2]) >= _TIMESPEC.size:
                    seconds, nanoseconds = _TIMESPEC.unpack_from(ancillary[0][2])
                    intake.commit(n, seconds * _NS_PER_S + nanoseconds - realtime_minus_monotonic)
                else:
                    intake.commit(n, time.monotonic_ns())
            if intake.pending >= self._wanted:
                self._cond.notify()

    def _read_loop(self) -> None:
        """The reader thread: never dies of an exception (counted, kept in ``last_reader_error``, retried)."""
        while not self._stop.is_set():
            try:
                self._read_until_stopped()
            except Exception as error:  # noqa: BLE001 - a reader that dies silently loses all F/T data
                self._link.reader_errors += 1
                self._link.last_reader_error = f"{type(error).__name__}: {error}"
                self._stop.wait(0.01)

    def _read_until_stopped(self) -> None:
        """Wait in ``poll`` for the first datagram, let the rest of the consumer's window (at most
        ``drain_period_s``) queue in the kernel, then drain every queued datagram without blocking,
        each stamped with its kernel arrival time (:func:`_kernel_stamps`; ``time.monotonic_ns()`` at
        the read where the kernel cannot). So the thread takes the GIL about once per millisecond, not
        once per datagram, and the stamps do not depend on when it got the GIL. A waiting consumer is
        woken once enough records are staged. Silence / restart bookkeeping runs every millisecond or so."""
        sock, intake, cfg = self._sock, self._intake, self.config
        assert sock is not None and intake is not None
        sock.setblocking(False)
        kernel_stamps = _kernel_stamps(sock)
        poller = select.poll()
        poller.register(sock, select.POLLIN)
        poll_ms = max(1, min(50, int(cfg.silence_timeout_s * 500)))
        record_s = 1.0 / cfg.internal_rate_hz  # the shortest record period: never sleeps past a window's end
        silence_ns = int(cfg.silence_timeout_s * _NS_PER_S)
        backoff_ns = silence_ns
        next_start_ns = self._started_ns + silence_ns
        next_mark_ns = next_housekeeping_ns = 0
        while not self._stop.is_set():
            try:
                if poller.poll(poll_ms):
                    missing = self._wanted - intake.pending  # a racy read is fine: it only sets the pause
                    pause = cfg.drain_period_s if missing == math.inf else min(cfg.drain_period_s, (missing - 1) * record_s)
                    if pause > 0:
                        time.sleep(pause)
                    self._drain(sock, intake, kernel_stamps)
            except OSError:  # ICMP port unreachable while the sensor is down, etc.
                self._link.receive_errors += 1
                self._stop.wait(0.001)
            now = time.monotonic_ns()
            if now < next_housekeeping_ns:
                continue
            next_housekeeping_ns = now + _NS_PER_S // 1000
            last = intake.last_record_ns
            if last is not None and now - last < silence_ns:
                backoff_ns = silence_ns
                next_start_ns = last + silence_ns
            elif now >= next_start_ns:
                self._send_start()
                next_start_ns = now + backoff_ns
                backoff_ns = min(2 * backoff_ns, int(cfg.max_backoff_s * _NS_PER_S))
            if now >= next_mark_ns:
                with self._cond:
                    self._link.rate_marks.append((now, intake.records))
                next_mark_ns = now + _NS_PER_S // 10
