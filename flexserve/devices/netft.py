"""NetFT RDT client for the daemon: streams an ATI Axia80 and hands out timestamped blocks of wrenches.

No reader thread: :meth:`NetFTClient.read_block` reads the socket in the caller's thread. While the
stream runs it sleeps for as long as the records it waits for take to arrive (they queue in the
kernel's socket buffer meanwhile), then drains every queued datagram without blocking, each stamped
with its kernel arrival time (Linux ``SO_TIMESTAMPNS``), into a preallocated stage, and accounts for
the whole stage at once with numpy. So a consumer that asks for one estimation window wakes about
once per window, and no thread hands the GIL back and forth per datagram (``benchmarks/peers.py``
measures the client beside the ``NetFT`` package). The daemon takes everything that has arrived as
one :class:`WrenchBlock` (2-10 ms of samples per call is the intended use). Nothing is dropped
silently: malformed datagrams, lost / late / duplicate records and records that did not fit the
stage are counted in :class:`NetFTHealth`. A bad datagram never raises out of the client.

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
_STREAMING_NS = 20_000_000  # a datagram this recent: the stream is running, sleep for the missing records
_SILENT_POLL_S = 0.05  # a silent stream: poll this long at most between silence checks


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

    receive_time_ns: np.ndarray  # (n,) int64, host time.monotonic_ns() of the datagram's arrival (the kernel's stamp where it gives one)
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
    drain_errors: int  # unexpected exceptions while reading the socket (counted; the next read carries on)
    last_drain_error: str
    is_open: bool  # started and not closed
    pending: int  # records staged now
    receive_buffer_bytes: int  # SO_RCVBUF the kernel granted
    settings: NetFTSettings


class RecordIntake:
    """Stages datagrams as they arrive and accounts for them block by block (not thread-safe).

    Two halves, so that the per-datagram work is as small as possible:

    * :meth:`free_view` / :meth:`commit` (per datagram, under the client's lock): the socket reads
      straight into a preallocated buffer; commit keeps a well-sized datagram's length and arrival
      time, and counts a malformed one (not 36 k bytes, 1 <= k <= 40) or one that does not fit.
      :meth:`accept` does both for a datagram already in memory.
    * :meth:`take` (per block): swaps the buffer for its twin and accounts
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

    # --- per datagram --------------------------------------------------------------------------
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

    # --- per block ---------------------------------------------------------------------------
    def take(self) -> WrenchBlock:
        """Everything staged, accounted, as one block; the stage starts empty."""
        return self._account(self._swap())

    def _swap(self) -> tuple[int, int, int, int]:
        """Stage into the twin buffer from now on; the staged one's (buffer, bytes, datagrams, generation)."""
        staged = (self._active, self._bytes, self._datagrams_staged, self._generation)
        self._generation += 1
        self._active = 1 - self._active
        self._view = memoryview(self._buffers[self._active])
        self._bytes = self._datagrams_staged = 0
        return staged

    def _account(self, staged: tuple[int, int, int, int]) -> WrenchBlock:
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
        goes through the full accounting of :meth:`_account`, which counts the same way."""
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
    """Read-path bookkeeping that is not about record content."""

    start_commands_sent: int = 0
    send_errors: int = 0
    receive_errors: int = 0
    drain_errors: int = 0
    last_drain_error: str = ""
    rate_marks: collections.deque = field(default_factory=lambda: collections.deque(maxlen=11))


class NetFTClient:
    """Streams one Axia80; ``read_block`` drains the socket in the caller's thread and hands out a block.

    There is no reader thread: the kernel's socket buffer holds what arrives between two calls (the
    client asks for ``receive_buffer_bytes``), and each call reads it all without blocking. Call
    :meth:`read_block` (or :meth:`health`) at least every ``silence_timeout_s``: the silence check and
    the start re-sends run in those calls. Thread-safe: one lock guards the socket and the stage.

    >>> with NetFTClient(NetFTClientConfig(host="127.0.0.1", http_port=8080)) as ft:  # doctest: +SKIP
    ...     block = ft.read_block(timeout_s=0.01)
    """

    def __init__(self, config: NetFTClientConfig | None = None) -> None:
        self.config = config if config is not None else NetFTClientConfig()
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._sock: socket.socket | None = None
        self._poller: select.poll | None = None
        self._kernel_stamps = False
        self._intake: RecordIntake | None = None
        self._settings: NetFTSettings | None = None
        self._link = _LinkCounters()
        self._silence_ns = int(self.config.silence_timeout_s * _NS_PER_S)
        self._backoff_ns = self._silence_ns
        self._next_start_ns = 0
        self._next_mark_ns = 0

    # ------------------------------------------------------------------------------- lifecycle
    def start(self) -> "NetFTClient":
        """Read the calibration, open the socket and send the start command."""
        if self._sock is not None or self._closed.is_set():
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
        sock.setblocking(False)
        self._kernel_stamps = _kernel_stamps(sock)
        self._poller = select.poll()
        self._poller.register(sock, select.POLLIN)
        self._sock = sock
        self._next_start_ns = time.monotonic_ns() + self._silence_ns
        self._send_start()
        return self

    def close(self) -> None:
        """Send stop (0x0000) and close the socket; a waiting ``read_block`` returns. Idempotent."""
        self._closed.set()
        with self._lock:
            if self._sock is None:
                return
            self._send(RdtCommand.STOP)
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
        """Everything that has arrived as one block; waits up to ``timeout_s`` for ``min_records`` of it.

        Returns what has arrived (maybe an empty block) on timeout or after close. ``timeout_s=None``
        waits indefinitely. While records stream in, the wait is a sleep for the time all but the
        last missing record take to arrive (they queue in the kernel meanwhile), then ``poll`` for
        the last one, so a consumer that asks for a whole estimation window wakes about twice per
        window, not once per datagram, and gets the window as soon as it is complete; while the
        stream is silent it waits in ``poll`` for the next datagram.
        """
        intake = self._require_intake()
        deadline_ns = None if timeout_s is None else time.monotonic_ns() + int(timeout_s * _NS_PER_S)
        record_s = 1.0 / self.config.internal_rate_hz  # the shortest record period: never sleeps past a window's end
        while True:
            with self._lock:
                self._drain_and_check()
                missing = min_records - intake.pending
                if missing <= 0 or self._closed.is_set():
                    break
                now = time.monotonic_ns()
                left_s = math.inf if deadline_ns is None else (deadline_ns - now) / _NS_PER_S
                if left_s <= 0:
                    break
                last = intake.last_record_ns
                streaming = last is not None and now - last < _STREAMING_NS
            if streaming and missing > 1:  # sleep until the last record is due, then wait for it
                time.sleep(min(left_s, (missing - 1) * record_s))
            else:
                self._wait_readable(min(left_s, _SILENT_POLL_S))
        with self._lock:
            return intake.take()

    def set_bias(self) -> None:
        """Send 0x0042: the sensor subtracts its current reading from all later records."""
        with self._lock:
            self._send(RdtCommand.SET_SOFTWARE_BIAS)

    def health(self) -> NetFTHealth:
        """Counters and liveness now (reads what has arrived first, so the counts are current)."""
        intake = self._require_intake()
        with self._lock:
            self._drain_and_check()
            now = time.monotonic_ns()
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
                drain_errors=self._link.drain_errors,
                last_drain_error=self._link.last_drain_error,
                is_open=self._sock is not None,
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
        self._intake.expect_new_stream(self._silence_ns)
        self._send(self.config.start_command)
        self._link.start_commands_sent += 1

    def _wait_readable(self, timeout_s: float) -> None:
        """Block in ``poll`` until a datagram is queued or ``timeout_s`` passes (outside the lock)."""
        poller = self._poller
        if poller is not None and not self._closed.is_set():
            try:
                poller.poll(max(1, math.ceil(timeout_s * 1000)))
            except (OSError, ValueError):  # the socket closed meanwhile
                pass

    def _drain_and_check(self) -> None:
        """Under the lock: stage every queued datagram, then the silence check and the rate mark.

        Never raises: socket errors (ICMP port unreachable while the sensor is down, ...) and any
        unexpected error are counted; the next call reads on."""
        sock, intake = self._sock, self._intake
        if sock is None or intake is None:
            return
        try:
            self._drain(sock, intake)
        except OSError:
            self._link.receive_errors += 1
        except Exception as error:  # noqa: BLE001 - a read path that raises would lose all F/T data
            self._link.drain_errors += 1
            self._link.last_drain_error = f"{type(error).__name__}: {error}"
        now = time.monotonic_ns()
        last = intake.last_record_ns
        if last is not None and now - last < self._silence_ns:
            self._backoff_ns = self._silence_ns
            self._next_start_ns = last + self._silence_ns
        elif now >= self._next_start_ns:  # silence: the sensor rebooted or another client took the stream
            self._send_start()
            self._next_start_ns = now + self._backoff_ns
            self._backoff_ns = min(2 * self._backoff_ns, int(self.config.max_backoff_s * _NS_PER_S))
        if now >= self._next_mark_ns:
            self._link.rate_marks.append((now, intake.records))
            self._next_mark_ns = now + _NS_PER_S // 10

    def _drain(self, sock: socket.socket, intake: RecordIntake) -> None:
        """Stage every datagram queued in the kernel (read straight into the stage, no copy), each
        stamped with its kernel arrival time (:func:`_kernel_stamps`; ``time.monotonic_ns()`` at the
        read where the kernel cannot)."""
        kernel_stamps = self._kernel_stamps
        realtime_minus_monotonic = time.time_ns() - time.monotonic_ns()
        while True:
            try:
                if kernel_stamps:
                    n, ancillary, _flags, _address = sock.recvmsg_into([intake.free_view()], _TIMESPEC_SPACE)
                else:
                    n, ancillary = sock.recv_into(intake.free_view()), None
            except BlockingIOError:
                return
            if ancillary and len(ancillary[0][2]) >= _TIMESPEC.size:
                seconds, nanoseconds = _TIMESPEC.unpack_from(ancillary[0][2])
                intake.commit(n, seconds * _NS_PER_S + nanoseconds - realtime_minus_monotonic)
            else:
                intake.commit(n, time.monotonic_ns())
