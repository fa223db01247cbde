"""The ATI NetFT RDT wire protocol (Ethernet Axia / Axia80): packets, status word, calibration.

Pure codec, no I/O. Byte layouts follow the ATI Ethernet Axia manual (§12, Table 4.7/4.9;
summarised in docs/protocols.md):

* request, client -> sensor, 8 bytes ``>HHI``: header 0x1234, command, sample count (0 = infinite);
* record, sensor -> client, 36 bytes ``>IIIiiiiii``: rdt_sequence, ft_sequence, status, Fx Fy Fz Tx Ty Tz
  in counts. A datagram carries one record (commands 0x0001 / 0x0002) or several back to back (0x0003);
* counts -> SI through counts-per-force / counts-per-torque and the unit strings the sensor reports in
  ``netftapi2.xml`` (``cfgcpf``, ``cfgcpt``, ``scfgfu``, ``scfgtu``) or ``netftcalapi.xml``
  (``calcpf``, ``calcpt``, ``scalfu``, ``scaltu``).
"""

from __future__ import annotations

import enum
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

RDT_PORT = 49152
REQUEST_HEADER = 0x1234
REQUEST_SIZE = 8
RECORD_SIZE = 36
MAX_RECORDS_PER_DATAGRAM = 40  # "RDT Buffer Size (1 to 40)" (Net F/T web UI); larger datagrams are malformed
SEQUENCE_MODULUS = 1 << 32  # rdt_sequence and ft_sequence are uint32 and wrap
# Counts per force / torque unit a real calibration can have (the Axia80's is 1e6; 1e-300 or 1e300
# would turn every reading into 0 or inf): outside this, the calibration document is rejected.
COUNTS_PER_UNIT_RANGE = (1.0, 1e9)

_REQUEST = struct.Struct(">HHI")
_RECORD_HEAD = struct.Struct(">III")

RECORD_DTYPE = np.dtype(
    [("rdt_sequence", ">u4"), ("ft_sequence", ">u4"), ("status", ">u4"), ("counts", ">i4", (6,))]
)
assert RECORD_DTYPE.itemsize == RECORD_SIZE


class RdtFormatError(ValueError):
    """A packet or XML document that does not follow the RDT layout; the message names the field."""


class RdtCommand(enum.IntEnum):
    """Request command codes of the Ethernet Axia (Table 12.1) plus the Net F/T bias code."""

    STOP = 0x0000
    START_SINGLE_BLOCK = 0x0001  # one record per datagram regardless of the buffer-size setting
    START_REALTIME = 0x0002  # the Net F/T "high-speed real-time" code every public client sends
    START_BUFFERED = 0x0003  # "RDT buffer size" records per datagram
    SET_SOFTWARE_BIAS = 0x0042  # tare inside the sensor; sample count ignored


START_COMMANDS = frozenset({RdtCommand.START_SINGLE_BLOCK, RdtCommand.START_REALTIME, RdtCommand.START_BUFFERED})


class RdtStatus(enum.IntFlag):
    """Bits of the 32-bit status word of an Ethernet Axia record (docs/protocols.md §1.6)."""

    GAGE_TEMPERATURE = 1 << 0
    SUPPLY_VOLTAGE = 1 << 1
    BROKEN_GAGE = 1 << 2
    BUSY = 1 << 3
    COMMON_ERROR = 1 << 5
    CALIBRATION_NOT_ACCESSIBLE = 1 << 7
    MONITOR_CONDITION_LATCHED = 1 << 16
    GAGE_OUT_OF_RANGE = 1 << 27  # raw gage saturation
    SIMULATED_ERROR = 1 << 28
    CALIBRATION_CHECKSUM = 1 << 29
    FT_OUT_OF_RANGE = 1 << 30  # > 105 % of the calibrated range (combined rule): the saturation flag
    ANY_ERROR = 1 << 31  # summary bit


SATURATION_BITS = int(RdtStatus.FT_OUT_OF_RANGE | RdtStatus.GAGE_OUT_OF_RANGE)


def decode_status(word: int) -> RdtStatus:
    """Status word -> named flags. Reserved bits are kept (IntFlag keeps unknown bits as a value)."""
    if not 0 <= word < SEQUENCE_MODULUS:
        raise RdtFormatError(f"status: {word} is not a uint32")
    return RdtStatus(word)


def status_names(word: int) -> tuple[str, ...]:
    """Names of the documented bits set in ``word``, low bit first (empty for a healthy sensor)."""
    flags = decode_status(word)
    return tuple(bit.name for bit in RdtStatus if bit in flags)


def is_saturated(status: np.ndarray) -> np.ndarray:
    """Per record: F/T out of range (bit 30) or gage out of range (bit 27). Vectorised over records."""
    return (np.asarray(status, dtype=np.uint32) & np.uint32(SATURATION_BITS)) != 0


# ----------------------------------------------------------------------------------------- requests


@dataclass(frozen=True)
class RdtRequest:
    """One 8-byte request: ``command`` (any uint16; see :class:`RdtCommand`) and ``sample_count``."""

    command: int
    sample_count: int = 0  # records to send; 0 = until stopped or replaced

    def __post_init__(self) -> None:
        if not 0 <= self.command <= 0xFFFF:
            raise RdtFormatError(f"command: {self.command} is not a uint16")
        if not 0 <= self.sample_count < SEQUENCE_MODULUS:
            raise RdtFormatError(f"sample_count: {self.sample_count} is not a uint32")


def pack_request(command: int, sample_count: int = 0) -> bytes:
    """``>HHI`` = 0x1234, command, sample_count (the count as a true uint32, unlike some old drivers)."""
    request = RdtRequest(command, sample_count)
    return _REQUEST.pack(REQUEST_HEADER, request.command, request.sample_count)


def parse_request(datagram: bytes) -> RdtRequest:
    """Validate and decode a request datagram (length 8, header 0x1234); unknown commands pass through."""
    if len(datagram) != REQUEST_SIZE:
        raise RdtFormatError(f"request length: {len(datagram)} bytes, expected {REQUEST_SIZE}")
    header, command, sample_count = _REQUEST.unpack(datagram)
    if header != REQUEST_HEADER:
        raise RdtFormatError(f"command_header: 0x{header:04x}, expected 0x{REQUEST_HEADER:04x}")
    return RdtRequest(command, sample_count)


# ------------------------------------------------------------------------------------------ records


@dataclass(frozen=True)
class RdtRecords:
    """Records decoded into native arrays: sequences and status (n,) uint32, counts (n, 6) int32."""

    rdt_sequence: np.ndarray
    ft_sequence: np.ndarray
    status: np.ndarray
    counts: np.ndarray  # Fx Fy Fz Tx Ty Tz

    def __len__(self) -> int:
        return len(self.rdt_sequence)


def record_count(datagram_length: int) -> int:
    """Records in a datagram of this length; RdtFormatError unless 1..40 whole 36-byte records."""
    k, rest = divmod(datagram_length, RECORD_SIZE)
    if rest or not 1 <= k <= MAX_RECORDS_PER_DATAGRAM:
        raise RdtFormatError(
            f"record datagram length: {datagram_length} bytes, expected 36 * k with 1 <= k <= "
            f"{MAX_RECORDS_PER_DATAGRAM}"
        )
    return k


def unpack_record_head(buffer: bytes | bytearray | memoryview, offset: int = 0) -> tuple[int, int, int]:
    """(rdt_sequence, ft_sequence, status) of the record at ``offset`` without decoding the counts."""
    return _RECORD_HEAD.unpack_from(buffer, offset)


def decode_records(data: bytes | bytearray | memoryview) -> RdtRecords:
    """Any number of back-to-back 36-byte records -> arrays (vectorised). Length must be a multiple of 36."""
    if len(data) % RECORD_SIZE:
        raise RdtFormatError(f"records length: {len(data)} bytes is not a multiple of {RECORD_SIZE}")
    raw = np.frombuffer(data, dtype=RECORD_DTYPE)
    return RdtRecords(
        rdt_sequence=raw["rdt_sequence"].astype(np.uint32),
        ft_sequence=raw["ft_sequence"].astype(np.uint32),
        status=raw["status"].astype(np.uint32),
        counts=raw["counts"].astype(np.int32),
    )


def encode_records(
    rdt_sequence: np.ndarray, ft_sequence: np.ndarray, status: np.ndarray, counts: np.ndarray
) -> bytes:
    """Arrays of n records -> n * 36 bytes, big-endian. Sequences and status are taken modulo 2**32."""
    counts = np.asarray(counts)
    n = len(counts)
    if counts.shape != (n, 6):
        raise RdtFormatError(f"counts: shape {counts.shape}, expected (n, 6)")
    if np.any(counts < np.iinfo(np.int32).min) or np.any(counts > np.iinfo(np.int32).max):
        raise RdtFormatError("counts: value outside int32")
    out = np.empty(n, dtype=RECORD_DTYPE)
    for name, values in (("rdt_sequence", rdt_sequence), ("ft_sequence", ft_sequence), ("status", status)):
        out[name] = np.asarray(values, dtype=np.int64) % SEQUENCE_MODULUS
    out["counts"] = counts
    return out.tobytes()


# -------------------------------------------------------------------------------- sequence tracking


class SequenceVerdict(enum.Enum):
    """What one record's rdt_sequence says about the stream (see :class:`RdtSequenceTracker`)."""

    IN_ORDER = "in_order"
    GAP = "gap"  # records were skipped before this one (counted as lost until they turn up)
    LATE = "late"  # a record counted lost arrived after its successors: out of order
    DUPLICATE = "duplicate"  # a little behind the stream and not known to be missing
    NEW_STREAM = "new_stream"  # first record of a stream (after a start command)
    SUSPECT = "suspect"  # a jump too far to be a gap: held back until the next record says what it was
    RESYNC = "resync"  # the record after a suspect one continued it: the stream follows the new sequence


DELIVERED_VERDICTS = frozenset({SequenceVerdict.IN_ORDER, SequenceVerdict.GAP, SequenceVerdict.NEW_STREAM, SequenceVerdict.RESYNC})

# A forward step of rdt_sequence beyond this many records (8 s at 7812 Hz) is not a gap: the client
# re-sends the start command after 0.2 s of silence, and a new request restarts the count at 1.
MAX_PLAUSIBLE_GAP = 1 << 16


class RdtSequenceTracker:
    """Loss / reorder / duplicate accounting from rdt_sequence (uint32, starts at 1 per request, wraps).

    Differences are taken modulo 2**32. A forward step of up to :data:`MAX_PLAUSIBLE_GAP` is a gap of
    that many lost records; a step back of up to that many is *late* if the sequence is in the window of
    recently missing ones (``lost`` decreases, ``out_of_order`` increases), else a duplicate. After
    :meth:`expect_new_stream` (the client sent a start command) the first backwards jump starts a new
    stream instead, because the sensor restarts rdt_sequence at 1 on every request.

    Any larger jump, either way, is *suspect*: one corrupt or foreign record must not drag the stream
    off (everything after it would look like duplicates). A suspect record is held back; if the next
    record is its successor, the sensor really moved on (a restart we did not ask for): the stream
    *resynchronises* to it (``resyncs`` counts it; the held record counts as lost). If the next record
    continues the old stream, the suspect one was bogus (``bogus`` counts it) and is dropped. Either way
    a bad record costs at most itself. ``IN_ORDER``, ``GAP``, ``NEW_STREAM`` and ``RESYNC`` records are
    delivered; the others are not.
    """

    def __init__(self, reorder_window: int = 1024) -> None:
        if reorder_window < 1:
            raise ValueError("reorder_window must be >= 1")
        self._window = reorder_window
        self._expected: int | None = None  # next rdt_sequence in order; None before the first record
        self._missing: dict[int, None] = {}  # insertion-ordered set of recently skipped sequences
        self._suspect: int | None = None  # a far-off sequence held back, see the class docstring
        self.new_stream_expected = True
        self.lost = 0
        self.out_of_order = 0
        self.duplicate = 0
        self.streams = 0
        self.resyncs = 0
        self.bogus = 0

    def expect_new_stream(self) -> None:
        """A start command went out: the next backwards jump of rdt_sequence begins a new stream."""
        self.new_stream_expected = True

    def continue_with(self, first: int, count: int) -> bool:
        """``count`` records numbered ``first``, ``first + 1``, ... (the caller checked that they are
        consecutive): if they simply continue the stream, the normal case, account them and return
        True; otherwise change nothing and return False (then use :meth:`observe_block`)."""
        if self._expected != first or self.new_stream_expected or self._suspect is not None:
            return False
        self._expected = (first + count) % SEQUENCE_MODULUS
        return True

    def observe_block(self, rdt_sequence: np.ndarray) -> np.ndarray:
        """Account for consecutive records at once; (n,) bool: which to deliver.

        A block that only steps forward by plausible amounts (the normal case) is accounted with numpy;
        anything else record by record with :meth:`observe`.
        """
        seq = np.asarray(rdt_sequence, dtype=np.int64)
        n = seq.shape[0]
        if n == 0:
            return np.zeros(0, bool)
        if self._expected is not None and not self.new_stream_expected and self._suspect is None:
            steps = np.diff(seq, prepend=self._expected - 1) % SEQUENCE_MODULUS
            if np.all((steps >= 1) & (steps <= MAX_PLAUSIBLE_GAP)):
                skipped = steps - 1
                total = int(skipped.sum())
                if total:
                    for i in np.flatnonzero(skipped):
                        self._note_missing(int(seq[i] - skipped[i]) % SEQUENCE_MODULUS, int(skipped[i]))
                    self.lost += total
                self._expected = int(seq[-1] + 1) % SEQUENCE_MODULUS
                return np.ones(n, bool)
        return np.fromiter((self.observe(int(s)) in DELIVERED_VERDICTS for s in seq), dtype=bool, count=n)

    def observe(self, rdt_sequence: int) -> SequenceVerdict:
        expected = self._expected
        if expected is None:
            return self._start_stream(rdt_sequence)
        ahead = (rdt_sequence - expected) % SEQUENCE_MODULUS
        behind = (expected - rdt_sequence) % SEQUENCE_MODULUS
        backwards = ahead >= SEQUENCE_MODULUS // 2
        if self.new_stream_expected and backwards:
            self._suspect = None
            return self._start_stream(rdt_sequence)
        if self._suspect is not None:
            suspect, self._suspect = self._suspect, None
            if rdt_sequence == (suspect + 1) % SEQUENCE_MODULUS:  # the far-off record was real
                self._missing.clear()
                self.resyncs += 1
                self.lost += 1
                self._expected = (rdt_sequence + 1) % SEQUENCE_MODULUS
                return SequenceVerdict.RESYNC
            self.bogus += 1
        if ahead == 0:
            self._expected = (rdt_sequence + 1) % SEQUENCE_MODULUS
            return SequenceVerdict.IN_ORDER
        if not backwards and ahead <= MAX_PLAUSIBLE_GAP:
            self._note_missing(expected, ahead)
            self.lost += ahead
            self._expected = (rdt_sequence + 1) % SEQUENCE_MODULUS
            return SequenceVerdict.GAP
        if backwards and behind <= MAX_PLAUSIBLE_GAP:
            if rdt_sequence in self._missing:
                del self._missing[rdt_sequence]
                self.lost -= 1
                self.out_of_order += 1
                return SequenceVerdict.LATE
            self.duplicate += 1
            return SequenceVerdict.DUPLICATE
        self._suspect = rdt_sequence
        return SequenceVerdict.SUSPECT

    def _start_stream(self, rdt_sequence: int) -> SequenceVerdict:
        # Records 1 .. rdt_sequence-1 of the new request never arrived (0 after a wrap counts none).
        skipped = (rdt_sequence - 1) % SEQUENCE_MODULUS
        self._missing.clear()
        if skipped <= MAX_PLAUSIBLE_GAP:
            self._note_missing(1, skipped)
            self.lost += skipped
        self._expected = (rdt_sequence + 1) % SEQUENCE_MODULUS
        self.new_stream_expected = False
        self.streams += 1
        return SequenceVerdict.NEW_STREAM

    def _note_missing(self, first: int, count: int) -> None:
        start = max(0, count - self._window)
        for i in range(start, count):
            self._missing[(first + i) % SEQUENCE_MODULUS] = None
        while len(self._missing) > self._window:
            del self._missing[next(iter(self._missing))]


# -------------------------------------------------------------------------------------- calibration

# Unit strings as sensors spell them, normalised (lower case, no '-', '·', ' ', '.'), -> SI factor.
_FORCE_UNIT_TO_N = {
    "n": 1.0,
    "kn": 1e3,
    "lbf": 4.4482216152605,
    "lb": 4.4482216152605,
    "klbf": 4448.2216152605,
    "kgf": 9.80665,
    "kg": 9.80665,
    "g": 9.80665e-3,
    "gf": 9.80665e-3,
}
_TORQUE_UNIT_TO_NM = {
    "nm": 1.0,
    "nmm": 1e-3,
    "knm": 1e3,
    "lbfin": 0.1129848290276167,
    "lbin": 0.1129848290276167,
    "inlb": 0.1129848290276167,
    "inlbf": 0.1129848290276167,
    "lbfft": 1.3558179483314004,
    "lbft": 1.3558179483314004,
    "ftlb": 1.3558179483314004,
    "ftlbf": 1.3558179483314004,
    "kgcm": 0.0980665,
    "kgfcm": 0.0980665,
}


def _normalise_unit(unit: str) -> str:
    return "".join(ch for ch in unit.lower() if ch not in "-·*. _")


@dataclass(frozen=True)
class Calibration:
    """Active calibration: counts per force / torque unit and the unit strings, as the sensor reports.

    Axia80 today: 1 000 000 counts per N and per N m (:meth:`axia80`), but read it off the sensor.
    """

    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "Nm"

    def __post_init__(self) -> None:
        for name in ("counts_per_force", "counts_per_torque"):
            value = getattr(self, name)
            if not (np.isfinite(value) and COUNTS_PER_UNIT_RANGE[0] <= value <= COUNTS_PER_UNIT_RANGE[1]):
                raise RdtFormatError(f"{name}: {value!r} is not a plausible calibration: must be in "
                                     f"[{COUNTS_PER_UNIT_RANGE[0]:g}, {COUNTS_PER_UNIT_RANGE[1]:g}] counts per unit")
        if _normalise_unit(self.force_unit) not in _FORCE_UNIT_TO_N:
            raise RdtFormatError(f"force_unit: unknown unit {self.force_unit!r}")
        if _normalise_unit(self.torque_unit) not in _TORQUE_UNIT_TO_NM:
            raise RdtFormatError(f"torque_unit: unknown unit {self.torque_unit!r}")

    @classmethod
    def axia80(cls) -> "Calibration":
        """The Ethernet Axia manual's calibration parameters: cpf = cpt = 1e6, N and N m."""
        return cls(1_000_000.0, 1_000_000.0, "N", "Nm")

    def si_per_count(self) -> np.ndarray:
        """(6,) factors: counts -> N (Fx Fy Fz) and N m (Tx Ty Tz), unit conversion included."""
        force = _FORCE_UNIT_TO_N[_normalise_unit(self.force_unit)] / self.counts_per_force
        torque = _TORQUE_UNIT_TO_NM[_normalise_unit(self.torque_unit)] / self.counts_per_torque
        return np.array([force] * 3 + [torque] * 3)

    def counts_to_si(self, counts: np.ndarray) -> np.ndarray:
        """(n, 6) counts -> (n, 6) float64 wrench in N and N m."""
        return np.asarray(counts, dtype=np.float64) * self.si_per_count()

    def si_to_counts(self, wrench: np.ndarray) -> np.ndarray:
        """(n, 6) wrench in N and N m -> int64 counts, rounded to nearest (what the sensor quantises to)."""
        return np.rint(np.asarray(wrench, dtype=np.float64) / self.si_per_count()).astype(np.int64)


@dataclass(frozen=True)
class NetFTSettings:
    """What ``netftapi2.xml`` says about the active configuration and the RDT output."""

    calibration: Calibration
    product_name: str | None = None
    rdt_rate_hz: float | None = None  # comrdtrate
    rdt_buffer_size: int | None = None  # comrdtbsiz


def _xml_fields(text: str | bytes, document: str) -> dict[str, str]:
    """Flat tag -> text map of an XML document, whatever its root element is called."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RdtFormatError(f"{document}: not well-formed XML ({exc})") from None
    return {element.tag: (element.text or "").strip() for element in root.iter()}


def _number(fields: dict[str, str], tag: str, document: str, low: float = -np.inf, high: float = np.inf) -> float:
    """The finite number in <tag>, within [low, high]; RdtFormatError naming the tag otherwise."""
    if tag not in fields:
        raise RdtFormatError(f"{document}: missing <{tag}>")
    try:
        value = float(fields[tag])
    except ValueError:
        raise RdtFormatError(f"{document}: <{tag}> is {fields[tag]!r}, not a number") from None
    if not (np.isfinite(value) and low <= value <= high):
        raise RdtFormatError(f"{document}: <{tag}> is {fields[tag]!r}: must be a finite number in [{low:g}, {high:g}]")
    return value


def _calibration(fields: dict[str, str], document: str, cpf: str, cpt: str, fu: str, tu: str) -> Calibration:
    for tag in (fu, tu):
        if not fields.get(tag):
            raise RdtFormatError(f"{document}: missing <{tag}>")
    try:
        return Calibration(_number(fields, cpf, document), _number(fields, cpt, document), fields[fu], fields[tu])
    except RdtFormatError as exc:
        raise RdtFormatError(f"{document}: {exc}") from None


def parse_netftapi2(text: str | bytes) -> NetFTSettings:
    """``GET /netftapi2.xml``: cfgcpf, cfgcpt, scfgfu, scfgtu (required), prodname, comrdtrate, comrdtbsiz."""
    document = "netftapi2.xml"
    fields = _xml_fields(text, document)
    rate = _number(fields, "comrdtrate", document, 1.0, 1e5) if "comrdtrate" in fields else None
    buffer_size = (int(_number(fields, "comrdtbsiz", document, 1, MAX_RECORDS_PER_DATAGRAM))
                   if "comrdtbsiz" in fields else None)
    return NetFTSettings(
        calibration=_calibration(fields, document, "cfgcpf", "cfgcpt", "scfgfu", "scfgtu"),
        product_name=fields.get("prodname"),
        rdt_rate_hz=rate,
        rdt_buffer_size=buffer_size,
    )


def parse_netftcalapi(text: str | bytes) -> Calibration:
    """``GET /netftcalapi.xml``: calcpf, calcpt and the unit strings scalfu, scaltu."""
    return _calibration(_xml_fields(text, "netftcalapi.xml"), "netftcalapi.xml", "calcpf", "calcpt", "scalfu", "scaltu")
