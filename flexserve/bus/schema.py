"""Every message on the flexserve bus, defined once; both codecs follow from these definitions.

Each message is a frozen dataclass. Its fields and type hints ARE the schema: scalars (``int``,
``float``, ``bool``, ``str``, ``tuple[str, ...]``, ``dict``) and numpy arrays declared as
``Annotated[np.ndarray, Array(dtype, shape)]``, where a shape entry is a fixed size or a dimension
name shared between fields (``"n"`` = samples in the batch). Construction coerces and checks every
field (errors name ``Message.field``); :func:`encode` / :func:`decode` walk the same definitions, so
there is no per-message codec to keep in step.

Common header (every message)
-----------------------------
``schema_version`` "MAJOR.MINOR" (this module: :data:`SCHEMA_VERSION`), ``robot_id`` (a safe key
chunk, :func:`flexserve.bus.keys.validate_robot_id`), ``stamp_ns`` = host wall-clock time at which
the message was produced, ns since the Unix epoch (never a monotonic clock: users of other F/T drivers report unusable stamps from per-process monotonic clocks).
Per-sample times are separate fields (``sample_stamp_ns``, ``host_receive_ns``), also epoch ns.
``stamp_ns`` minus ``host_receive_ns`` is the daemon's processing latency; a subscriber's own
clock minus ``stamp_ns`` the transport latency (same host, or hosts in NTP/PTP sync).

Versioning
----------
A decoder accepts any message of its own MAJOR version. A newer MINOR may add fields (always with
defaults): a decoder ignores fields it does not know and fills defaults for missing optional ones;
a missing required field is an error naming the message and the fields. A different MAJOR is an
error naming the message and both versions.

JSON encoding (every message; the bus form of all but the binary ones)
------------------------------------------------------------------------
One UTF-8 JSON object: ``{"message_type": "<class name>", "schema_version": "2.0", "robot_id": ...,
"stamp_ns": ..., <fields>}``. Arrays are nested lists in C (row-major) order with the documented
shape; booleans are JSON booleans; NaN and ±inf (unknown / unavailable) are ``null`` (decoders read
``null`` in a float field as NaN). ns stamps exceed 2^53: JavaScript readers need a BigInt-aware
parser or accept a rounding of about 256 ns. :func:`encode_json` gives this form of any message
(``flexserve echo`` prints it; recordings store it for every message but the fixed-layout ones).

Binary encoding (the streams: :class:`WrenchBatch` at 7.8 kHz, :class:`RobotState`, :class:`Estimate`, :class:`PlantTruth`)
---------------------------------------------------------------------------------------------------------------------------
Little-endian throughout::

    offset  type      field
    0       4 bytes   magic b"FXSB"
    4       u8        schema major
    5       u8        schema minor
    6       u8        message type id (1 = WrenchBatch, 2 = RobotState, 3 = Estimate, 64 = PlantTruth)
    7       u8        L = length of robot_id in bytes
    8       u32       n = number of samples
    12      u32       D = offset of the first array (a multiple of 8)
    16      i64       stamp_ns
    24      L bytes   robot_id (ASCII)
    24+L    only for messages with fields other than (n, fixed sizes...) number arrays (Estimate):
            u32 J, then J bytes of UTF-8 JSON {"dims": {name: size}, "fields": {name: value}}: the
            sizes of named dimensions (Estimate: "n_dof" = 2N) and the other fields in their JSON
            form (Estimate: estimator, n_elements, invalid_reason as a list of n strings)
    ...     zero padding up to D
    D       the (n, row) number arrays, each C order, in declaration order:
            WrenchBatch: i64[n] host_receive_ns, i64[n] sample_stamp_ns, f64[n,6] wrench_sensor,
                         u32[n] rdt_sequence, u32[n] ft_sequence, u32[n] status
            RobotState:  f64[n] controller_timestamp_s, i64[n] host_receive_ns, i64[n] sample_stamp_ns,
                         f64[n,6] tcp_pose_base, f64[n,6] tcp_speed_base, i32[n] robot_mode,
                         i32[n] safety_mode, u32[n] runtime_state
            Estimate:    i64[n] sample_stamp_ns, u32[n] ft_sequence, f64[n,2,n_dof] q,
                         f64[n,3] tip_position_nozzle, tip_position_world, tip_force_nozzle,
                         tip_force_world, f64[n] axial_force_N, f64[n,3] contact_point_world,
                         contact_velocity_world, normal_world, bool[n] in_contact, bool[n] valid
                         (bool = one byte, 0 or 1)

WrenchBatch: size = D + 76 n bytes (1 248 B for n = 16 and robot id "ur5e"); RobotState: D + 132 n
bytes. The arrays are 8-byte aligned where their element size is 8, so C, Rust or numpy readers can view them in place
(``np.frombuffer(buf, "<i8", n, D)`` ...). A newer minor version may append arrays after the last
one and header fields before D: readers use D and ignore trailing bytes.

Why binary: JSON's cost grows with n and is paid again by every subscriber (a WrenchBatch of 16
samples costs ~20x more to encode as JSON than in binary, an Estimate ~5x); the daemon publishes
~500 of each per second. The daemon builds its own messages with :meth:`Message.trusted` (no
coercion: its arrays already have the declared types); decoding foreign bytes checks every field.
"""

from __future__ import annotations

import itertools
import json
import math
import struct
import typing
from collections.abc import Collection, Sequence
from dataclasses import MISSING, dataclass, fields
from typing import Annotated, Any, ClassVar, Self

import numpy as np

from flexserve.bus.keys import validate_robot_id

SCHEMA_VERSION = "2.0"  # 2.0: RobotState became a columnar batch (binary); 1.x RobotState was one JSON package
BINARY_MAGIC = b"FXSB"
_BINARY_HEADER = struct.Struct("<4sBBBBIIq")  # magic, major, minor, type id, L, n, D, stamp_ns
_SECTION_LENGTH = struct.Struct("<I")  # length of the JSON section of a binary message


def _parse_version(text: object, where: str) -> tuple[int, int]:
    try:
        major, minor = str(text).split(".")
        return int(major), int(minor)
    except (ValueError, AttributeError):
        raise SchemaError(f"{where}: schema_version = {text!r} is not 'MAJOR.MINOR'") from None


_OWN_VERSION = _parse_version(SCHEMA_VERSION, "flexserve.bus.schema")


class SchemaError(ValueError):
    """A payload or message that does not follow the schema (the text names message and field)."""


@dataclass(frozen=True)
class Array:
    """Declares a numpy field: dtype (numpy name, e.g. "float64", "<U" for strings) and shape.

    A shape entry is a fixed size (int) or a dimension name (str) that must agree across all
    array fields of one message (e.g. "n" samples).
    """

    dtype: str
    shape: tuple[int | str, ...]


@dataclass(frozen=True)
class _FieldSpec:
    name: str
    kind: str  # "array", "int", "float", "bool", "str", "strings", "object"
    array: Array | None
    required: bool


_SCALAR_KINDS: dict[Any, str] = {int: "int", float: "float", bool: "bool", str: "str", dict: "object"}
_REGISTRY_BY_NAME: dict[str, type[Message]] = {}
_REGISTRY_BY_ID: dict[int, type[Message]] = {}


def _field_specs(cls: type) -> tuple[_FieldSpec, ...]:
    hints = typing.get_type_hints(cls, include_extras=True)
    specs = []
    for f in fields(cls):
        hint = hints[f.name]
        required = f.default is MISSING and f.default_factory is MISSING
        if typing.get_origin(hint) is Annotated:
            base, *extra = typing.get_args(hint)
            arrays = [e for e in extra if isinstance(e, Array)]
            if base is not np.ndarray or len(arrays) != 1:
                raise TypeError(f"{cls.__name__}.{f.name}: Annotated fields must be np.ndarray with one Array(...)")
            specs.append(_FieldSpec(f.name, "array", arrays[0], required))
        elif hint == tuple[str, ...]:
            specs.append(_FieldSpec(f.name, "strings", None, required))
        elif hint in _SCALAR_KINDS:
            specs.append(_FieldSpec(f.name, _SCALAR_KINDS[hint], None, required))
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported schema type {hint!r}")
    return tuple(specs)


def _coerce_scalar(spec: _FieldSpec, value: Any, where: str) -> Any:
    if spec.kind == "float":
        if value is None:  # JSON null = NaN
            return math.nan
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise SchemaError(f"{where} = {value!r}: expected a number")
        return float(value)
    if spec.kind == "int":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise SchemaError(f"{where} = {value!r}: expected an integer")
        return int(value)
    if spec.kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise SchemaError(f"{where} = {value!r}: expected a boolean")
        return bool(value)
    if spec.kind == "str":
        if not isinstance(value, str):
            raise SchemaError(f"{where} = {value!r}: expected a string")
        return value
    if spec.kind == "strings":
        if isinstance(value, str) or not all(isinstance(v, str) for v in value):
            raise SchemaError(f"{where} = {value!r}: expected a sequence of strings")
        return tuple(value)
    if not isinstance(value, dict):  # "object"
        raise SchemaError(f"{where} = {value!r}: expected a JSON object (dict)")
    return value


def _coerce_array(spec: _FieldSpec, value: Any, where: str, dims: dict[str, int]) -> np.ndarray:
    declared = spec.array
    assert declared is not None
    try:
        if declared.dtype == "<U":
            array = np.asarray(value, dtype=str)
        else:
            array = np.asarray(value, dtype=np.dtype(declared.dtype))
            if array.dtype.kind in "iu":  # integers must arrive as integers: no silent truncation or wrap-around
                given = np.asarray(value)
                if given.dtype != array.dtype and given.size and not np.array_equal(given, array):
                    raise SchemaError(f"{where}: values must be integers in the range of {declared.dtype}")
    except (TypeError, ValueError, OverflowError) as error:
        raise SchemaError(f"{where}: cannot convert to {declared.dtype} ({error})") from None
    if array.size == 0 and array.ndim != len(declared.shape):  # JSON [] for an empty batch
        array = array.reshape(tuple(d if isinstance(d, int) else 0 for d in declared.shape))
    if array.ndim != len(declared.shape):
        raise SchemaError(f"{where}: shape {array.shape}, expected {declared.shape}")
    for axis, (size, expected) in enumerate(zip(array.shape, declared.shape)):
        if isinstance(expected, int):
            if size != expected:
                raise SchemaError(f"{where}: shape {array.shape}, expected {declared.shape} (axis {axis})")
        elif dims.setdefault(expected, size) != size:
            raise SchemaError(
                f"{where}: shape {array.shape} has {expected} = {size}, other fields have {dims[expected]}"
            )
    return array


@dataclass(frozen=True, kw_only=True, eq=False)
class Message:
    """Common header of every message (see the module docstring)."""

    MESSAGE_TYPE_ID: ClassVar[int] = 0
    SPECS: ClassVar[tuple[_FieldSpec, ...]] = ()
    BINARY: ClassVar[bool] = False  # travels in the binary encoding (else JSON)
    BINARY_LAYOUT: ClassVar[tuple[tuple[str, np.dtype, tuple[int | str, ...]], ...]] = ()  # (field, dtype, row shape)
    BINARY_EXTRAS: ClassVar[tuple[str, ...]] = ()  # binary: the fields carried in the JSON section
    FIXED_LAYOUT: ClassVar[bool] = False  # binary with only (n, fixed sizes...) number arrays: no JSON section

    robot_id: str
    stamp_ns: int
    schema_version: str = SCHEMA_VERSION

    def __post_init__(self) -> None:
        self._validate({}, ())

    def _validate(self, dims: dict[str, int], exact: Collection[str]) -> None:
        """Coerce and check every field but those named in ``exact``, which are arrays already of
        their declared dtype and shape, with the sizes of named dimensions given in ``dims``."""
        name = type(self).__name__
        try:
            validate_robot_id(self.robot_id)
        except ValueError as error:
            raise SchemaError(f"{name}.{error}") from None
        for spec in self.SPECS:
            if spec.name in exact:
                continue
            where = f"{name}.{spec.name}"
            value = getattr(self, spec.name)
            if spec.kind == "array":
                coerced = _coerce_array(spec, value, where, dims)
            else:
                coerced = _coerce_scalar(spec, value, where)
            object.__setattr__(self, spec.name, coerced)
        _parse_version(self.schema_version, name)
        if not -(2**63) <= self.stamp_ns < 2**63:
            raise SchemaError(f"{name}.stamp_ns = {self.stamp_ns}: outside int64")
        self._check()

    def _check(self) -> None:
        """Message-specific constraints beyond types and shapes (override; raise SchemaError)."""

    @classmethod
    def trusted(cls, **values: Any) -> Self:
        """Build a message from values already of the declared types and shapes, without coercing or
        checking them: for the messages the daemon makes from its own arrays at hundreds per second.
        Foreign bytes never take this path: :func:`decode` checks every field."""
        message = object.__new__(cls)
        for f in fields(cls):
            if f.name in values:
                value = values[f.name]
            elif f.default is not MISSING:
                value = f.default
            elif f.default_factory is not MISSING:
                value = f.default_factory()
            else:
                raise SchemaError(f"{cls.__name__}: missing required field {f.name!r}")
            object.__setattr__(message, f.name, value)
        return message

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_values_equal(getattr(self, s.name), getattr(other, s.name)) for s in self.SPECS)

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    @property
    def n_samples(self) -> int | None:
        """Size of the "n" dimension, for batched messages (None otherwise)."""
        for spec in self.SPECS:
            if spec.array is not None and spec.array.shape[:1] == ("n",):
                return int(getattr(self, spec.name).shape[0])
        return None


def _values_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def message(type_id: int, *, binary: bool = False):
    """Class decorator: make a frozen keyword-only dataclass of a Message subclass and register it.

    ``binary=True`` selects the binary codec: number arrays with a leading "n" dimension are stored
    in declaration order; everything else (scalars, string arrays, the sizes of named dimensions)
    goes in the JSON section (see the module docstring).
    """

    def register(cls: type[Message]) -> type[Message]:
        cls = dataclass(frozen=True, kw_only=True, eq=False)(cls)
        cls.MESSAGE_TYPE_ID = type_id
        cls.SPECS = _field_specs(cls)
        cls.BINARY = binary
        if binary:
            body = [s for s in cls.SPECS if s.name not in _HEADER_FIELDS]
            arrays = [s for s in body if s.kind == "array" and s.array.dtype != STR and s.array.shape[:1] == ("n",)]
            if not arrays:
                raise TypeError(f"{cls.__name__}: a binary message needs at least one (n, ...) number array")
            cls.BINARY_LAYOUT = tuple((s.name, np.dtype(s.array.dtype), s.array.shape[1:]) for s in arrays)
            cls.BINARY_EXTRAS = tuple(s.name for s in body if s not in arrays)
            cls.FIXED_LAYOUT = not cls.BINARY_EXTRAS and all(isinstance(d, int) for _, _, row in cls.BINARY_LAYOUT for d in row)
        if any(s.name == _TYPE_KEY for s in cls.SPECS):
            raise TypeError(f"{cls.__name__}: field name {_TYPE_KEY!r} is reserved")
        if cls.__name__ in _REGISTRY_BY_NAME or type_id in _REGISTRY_BY_ID:
            raise TypeError(f"{cls.__name__}: duplicate message name or type id {type_id}")
        _REGISTRY_BY_NAME[cls.__name__] = cls
        _REGISTRY_BY_ID[type_id] = cls
        return cls

    return register


_HEADER_FIELDS = ("robot_id", "stamp_ns", "schema_version")
_TYPE_KEY = "message_type"  # the JSON member naming the message class

F64 = "<f8"
I64 = "<i8"
I32 = "<i4"
U32 = "<u4"
BOOL = "bool"
STR = "<U"


# --------------------------------------------------------------------------------------------
# The messages
# --------------------------------------------------------------------------------------------


@message(type_id=1, binary=True)
class WrenchBatch(Message):
    """n raw F/T samples of one read block, as received (after counts -> SI, before tare).

    host_receive_ns (n,)    host wall-clock arrival of each record's datagram [ns]
    sample_stamp_ns (n,)    reconstructed sample time (:class:`flexserve.core.timesync.RdtClock`) [ns]
    wrench_sensor   (n, 6)  (Fx, Fy, Fz [N], Tx, Ty, Tz [N m]) in the sensor frame
    rdt_sequence    (n,)    RDT record counter (restarts with each stream request)
    ft_sequence     (n,)    sensor's internal sample counter (u32, wraps)
    status          (n,)    sensor status word (bit 30 = F/T out of range, docs/protocols.md §1.6)
    """

    host_receive_ns: Annotated[np.ndarray, Array(I64, ("n",))]
    sample_stamp_ns: Annotated[np.ndarray, Array(I64, ("n",))]
    wrench_sensor: Annotated[np.ndarray, Array(F64, ("n", 6))]
    rdt_sequence: Annotated[np.ndarray, Array(U32, ("n",))]
    ft_sequence: Annotated[np.ndarray, Array(U32, ("n",))]
    status: Annotated[np.ndarray, Array(U32, ("n",))]


@message(type_id=2, binary=True)
class RobotState(Message):
    """The n RTDE data packages of one daemon loop iteration (500 Hz in all), oldest first.

    controller_timestamp_s  (n,)    controller time since its start [s] (RTDE ``timestamp``)
    host_receive_ns         (n,)    host wall-clock arrival of each package [ns]
    sample_stamp_ns         (n,)    controller time mapped to host time (ControllerClock) [ns]
    tcp_pose_base           (n, 6)  (x, y, z) [m] and rotation vector (rx, ry, rz) [rad], base frame
    tcp_speed_base          (n, 6)  (vx, vy, vz) [m/s] and angular velocity (wx, wy, wz) [rad/s], base frame
    robot_mode, safety_mode, runtime_state  (n,)  as in docs/protocols.md §2.4 (7 RUNNING, 1 NORMAL, 2 PLAYING)

    One message per loop iteration rather than per package: the bus's cost is per put, and a
    subscriber that wants single packages indexes the columns (the newest is row -1).
    """

    controller_timestamp_s: Annotated[np.ndarray, Array(F64, ("n",))]
    host_receive_ns: Annotated[np.ndarray, Array(I64, ("n",))]
    sample_stamp_ns: Annotated[np.ndarray, Array(I64, ("n",))]
    tcp_pose_base: Annotated[np.ndarray, Array(F64, ("n", 6))]
    tcp_speed_base: Annotated[np.ndarray, Array(F64, ("n", 6))]
    robot_mode: Annotated[np.ndarray, Array(I32, ("n",))]
    safety_mode: Annotated[np.ndarray, Array(I32, ("n",))]
    runtime_state: Annotated[np.ndarray, Array(U32, ("n",))]


@message(type_id=3, binary=True)
class Estimate(Message):
    """The n estimates of one processing block (500 Hz samples), all from one estimator.

    estimator                   "quasistatic", "uio", ...
    n_elements                  N, beam elements of the estimator's model (2N DOFs per plane)
    sample_stamp_ns     (n,)    host time of the F/T sample each estimate belongs to [ns]
    ft_sequence         (n,)    its sensor ft_sequence
    q            (n, 2, 2N)     deflection-shape coefficients (w_i [m], theta_i [rad]) per plane [y, z]
    tip_position_nozzle (n, 3)  tip position e_r in the nozzle frame [m] (eq. 22/25)
    tip_position_world  (n, 3)  the same in the robot base ("world") frame [m]
    tip_force_nozzle    (n, 3)  contact force on the tool tip, nozzle frame = (-p, f_y, f_z) [N]
    tip_force_world     (n, 3)  the same in the world frame [N]
    axial_force_N       (n,)    p, compression positive [N]
    contact_point_world (n, 3)  contact point [m] (NaN when not in contact)
    contact_velocity_world (n, 3)  its velocity [m/s]
    normal_world        (n, 3)  estimated unit surface normal (eq. 30-32)
    in_contact          (n,)    contact detected
    valid               (n,)    the estimate can be used
    invalid_reason      (n,)    why not ("" when valid), e.g. "saturated", "robot stream stale"
    """

    estimator: str
    n_elements: int
    sample_stamp_ns: Annotated[np.ndarray, Array(I64, ("n",))]
    ft_sequence: Annotated[np.ndarray, Array(U32, ("n",))]
    q: Annotated[np.ndarray, Array(F64, ("n", 2, "n_dof"))]
    tip_position_nozzle: Annotated[np.ndarray, Array(F64, ("n", 3))]
    tip_position_world: Annotated[np.ndarray, Array(F64, ("n", 3))]
    tip_force_nozzle: Annotated[np.ndarray, Array(F64, ("n", 3))]
    tip_force_world: Annotated[np.ndarray, Array(F64, ("n", 3))]
    axial_force_N: Annotated[np.ndarray, Array(F64, ("n",))]
    contact_point_world: Annotated[np.ndarray, Array(F64, ("n", 3))]
    contact_velocity_world: Annotated[np.ndarray, Array(F64, ("n", 3))]
    normal_world: Annotated[np.ndarray, Array(F64, ("n", 3))]
    in_contact: Annotated[np.ndarray, Array(BOOL, ("n",))]
    valid: Annotated[np.ndarray, Array(BOOL, ("n",))]
    invalid_reason: Annotated[np.ndarray, Array(STR, ("n",))]

    def _check(self) -> None:
        if self.n_elements < 1:
            raise SchemaError(f"Estimate.n_elements = {self.n_elements}: must be >= 1")
        if self.q.shape[0] and self.q.shape[2] != 2 * self.n_elements:
            raise SchemaError(
                f"Estimate.q: shape {self.q.shape}, expected (n, 2, {2 * self.n_elements}) for n_elements = {self.n_elements}"
            )


@message(type_id=4)
class ReferenceNormal(Message):
    """The configured surface model's normal at the current contact point (ground truth for viewers).

    contact_point_world (3,) [m], normal_world (3,) unit vector, surface = model name ("plane", ...).
    """

    surface: str
    contact_point_world: Annotated[np.ndarray, Array(F64, (3,))]
    normal_world: Annotated[np.ndarray, Array(F64, (3,))]


@message(type_id=5)
class Status(Message):
    """Daemon diagnostics at 1-10 Hz. Flat; every field has a default (NaN / 0 = not measured).

    Rates over the last status period [Hz] (``ft_rate_fit_hz``: the sensor's sample rate as fitted
    by the RDT clock); counters are totals since start. ``*_time_offset_s``: host wall-clock time
    of the device counter's zero (its boot, :attr:`flexserve.core.timesync.SequenceClock.offset_ns`)
    [s since the epoch]; it drifts if the device and host clocks disagree. Jitter: arrival minus
    fitted sample time, p50/p99 [s]. Latency: F/T datagram arrival -> estimate published [s].
    sensor_status_last / _or: the last status word and the OR of all words since the last Status.
    Rejected input, counted since start: ``rdt_bogus`` (far-off rdt_sequence values not confirmed by
    the next record), ``rdt_implausible`` (readings beyond the plausible range), ``rdt_ft_stalls``
    (ft_sequence not advancing), ``rtde_rejected`` (packages with non-finite or absurd values);
    ``loop_errors``, unexpected exceptions in the daemon's loop (each noted; the loop goes on).

    Estimator health: ``tare_force_noise_std_N`` / ``tare_torque_noise_std_Nm``, the largest per-axis
    1-sigma noise the last tare measured (it weights the estimators); ``tool_residual_ratio``, the
    WLS residual over the sensor noise (~1 when the tool matches its configuration).

    ``flags``: short machine names of what is wrong now (see :data:`STATUS_FLAGS`); ``health``
    "ok" | "degraded" | "fault" and ``health_reason``, one sentence on the worst flag.
    ``control_state``: "off" (control disabled) | "armed" | "pressing" | "following" | "stopped",
    with ``control_stop_reason`` while stopped.
    """

    uptime_s: float = math.nan
    ft_rate_hz: float = math.nan
    ft_rate_fit_hz: float = math.nan
    rtde_rate_hz: float = math.nan
    estimate_rate_hz: float = math.nan
    rdt_lost: int = 0
    rdt_out_of_order: int = 0
    rdt_duplicate: int = 0
    rdt_malformed: int = 0
    rdt_clock_resets: int = 0
    rtde_gaps: int = 0
    rtde_reconnects: int = 0
    rtde_clock_resets: int = 0
    sensor_status_last: int = 0
    sensor_status_or: int = 0
    saturated: bool = False
    ft_stale: bool = False
    robot_stale: bool = False
    ft_time_offset_s: float = math.nan
    ft_jitter_p50_s: float = math.nan
    ft_jitter_p99_s: float = math.nan
    rtde_time_offset_s: float = math.nan
    rtde_jitter_p50_s: float = math.nan
    rtde_jitter_p99_s: float = math.nan
    latency_p50_s: float = math.nan
    latency_p99_s: float = math.nan
    estimator_name: str = ""
    estimator_force_noise_std_N: float = math.nan
    estimator_valid_fraction: float = math.nan
    control_active: bool = False
    notes: tuple[str, ...] = ()
    rdt_bogus: int = 0
    rdt_implausible: int = 0
    rdt_ft_stalls: int = 0
    rtde_rejected: int = 0
    loop_errors: int = 0
    tare_force_noise_std_N: float = math.nan
    tare_torque_noise_std_Nm: float = math.nan
    tool_residual_ratio: float = math.nan
    flags: tuple[str, ...] = ()
    health: str = ""
    health_reason: str = ""
    control_state: str = "off"
    control_stop_reason: str = ""


# What each Status flag means, in the words a status line or the viewer shows; "fault" flags make
# the estimates unusable, "degraded" ones make them less trustworthy.
STATUS_FLAGS: dict[str, tuple[str, str]] = {
    "ft_not_started": ("fault", "The F/T sensor could not be started."),
    "reader_dead": ("fault", "The robot (RTDE) reader thread has stopped."),
    "loop_error": ("fault", "The daemon's loop raised an error (see the notes); it keeps running."),
    "ft_stale": ("fault", "No F/T data is arriving."),
    "ft_rate_zero": ("fault", "The F/T sensor is connected but no usable samples arrive."),
    "ft_frozen": ("fault", "The F/T signal is frozen: the sensor repeats the same reading."),
    "sensor_error": ("fault", "The F/T sensor reports an error in its status word."),
    "robot_stale": ("degraded", "The robot pose is out of date."),
    "saturated": ("degraded", "The F/T sensor is saturated."),
    "input_rejected": ("degraded", "Bad data from a device was rejected."),
    "rate_mismatch": ("degraded", "The F/T sensor's output rate differs from the configuration."),
    "tool_mismatch": ("degraded", "The tool does not behave like its configuration."),
    "control_stopped": ("degraded", "The controller stopped."),
}

# The documented ranges of the normal law's gains (eq. 30-32): beyond them the law overshoots
# (an 87 deg error at gamma = 1e6) or its state overflows.
GAIN_RANGE = (0.0, 1e4)
FORGETTING_RATE_RANGE_PER_S = (1e-3, 1e3)


@message(type_id=6)
class Gains(Message):
    """Normal-estimator gains (eq. 30-32), the payload of a ``cmd/gains`` query.

    gamma1, gamma2 in :data:`GAIN_RANGE` (not both 0); beta in :data:`FORGETTING_RATE_RANGE_PER_S` [1/s].
    """

    gamma1: float
    gamma2: float
    beta: float

    def _check(self) -> None:
        low, high = GAIN_RANGE
        for name in ("gamma1", "gamma2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise SchemaError(f"Gains.{name} = {value!r}: must be in [{low:g}, {high:g}]")
        low, high = FORGETTING_RATE_RANGE_PER_S
        if not (math.isfinite(self.beta) and low <= self.beta <= high):
            raise SchemaError(f"Gains.beta = {self.beta!r}: must be in [{low:g}, {high:g}] 1/s (forgetting rate)")
        if self.gamma1 == self.gamma2 == 0:
            raise SchemaError("Gains.gamma1 = Gains.gamma2 = 0.0: at least one must be > 0")


@message(type_id=7)
class CommandReply(Message):
    """The reply of every ``cmd/*`` queryable: ok, and a human-readable message."""

    ok: bool
    message: str = ""


@message(type_id=8)
class ConfigSnapshot(Message):
    """The reply of the ``config`` queryable: the daemon's effective configuration as a JSON object."""

    config: dict


@message(type_id=9)
class SimStatus(Message):
    """The simulator's own health at ~1 Hz: whether its plant keeps real time.

    realtime_ok            no padded F/T sample in the last period and at most ~10 ms behind now (late
                           blocks within the plant's lead only delay some datagrams)
    behind_s               how far the plant is behind real time now [s] (<= 0: ahead)
    max_behind_s           the worst lag since start [s]
    late_blocks, padded    in the last period: plant blocks finished after their first sample was
                           due, and F/T readings repeated because the plant was late beyond its wait
    ft_rate_hz             F/T records served per second over the last period [Hz]
    scenario               the scenario name ("membrane", "plane", ...)
    """

    realtime_ok: bool
    behind_s: float
    max_behind_s: float
    late_blocks: int
    padded: int
    ft_rate_hz: float
    scenario: str


@message(type_id=64, binary=True)
class PlantTruth(Message):
    """What the plant really did at n F/T samples (world = robot base frame; NaN where undefined).

    sample_stamp_ns        (n,)    host time of each sample, the same stamps as the WrenchBatch [ns]
    tip_force_nozzle_N     (n, 3)  external force on the tip, nozzle frame (-p, f_y, f_z) [N]
    tip_force_world_N      (n, 3)  the same in the world frame [N]
    tip_world_m            (n, 3)  tip position [m]
    contact_point_world_m  (n, 3)  contact point (NaN out of contact) [m]
    normal_world           (n, 3)  true surface normal under the tip (NaN without a surface)
    in_contact             (n,)    the surface pushes on the tip
    """

    sample_stamp_ns: Annotated[np.ndarray, Array(I64, ("n",))]
    tip_force_nozzle_N: Annotated[np.ndarray, Array(F64, ("n", 3))]
    tip_force_world_N: Annotated[np.ndarray, Array(F64, ("n", 3))]
    tip_world_m: Annotated[np.ndarray, Array(F64, ("n", 3))]
    contact_point_world_m: Annotated[np.ndarray, Array(F64, ("n", 3))]
    normal_world: Annotated[np.ndarray, Array(F64, ("n", 3))]
    in_contact: Annotated[np.ndarray, Array(BOOL, ("n",))]


# --------------------------------------------------------------------------------------------
# Codecs
# --------------------------------------------------------------------------------------------


def _json_value(spec: _FieldSpec, value: Any) -> Any:
    if spec.kind == "array":
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            return np.where(np.isfinite(value), value, None).tolist()
        return value.tolist()
    if spec.kind == "float" and not math.isfinite(value):
        return None
    if spec.kind == "strings":
        return list(value)
    return value


def encode(msg: Message) -> bytes:
    """Bytes of ``msg``: binary for :class:`WrenchBatch`, compact UTF-8 JSON for the others."""
    return _encode_binary(msg) if type(msg).BINARY else encode_json(msg)


def encode_json(msg: Message) -> bytes:
    """JSON of any message, including WrenchBatch (for debugging and the cost comparison)."""
    return _dumps(_json_document(msg))


def _json_document(msg: Message) -> dict[str, Any]:
    """The JSON form of ``msg`` as Python values (type key first, then the fields in declaration order)."""
    document: dict[str, Any] = {_TYPE_KEY: type(msg).__name__}
    document.update((s.name, _json_value(s, getattr(msg, s.name))) for s in msg.SPECS)
    return document


def _dumps(document: dict[str, Any]) -> bytes:
    return _json_text(document).encode()


def _json_text(value: Any) -> str:
    """The compact JSON text of a JSON-ready value (NaN and inf already None)."""
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


def encode_json_rows(msg: Message, parts: Sequence[tuple[int, int, int]]) -> list[bytes]:
    """:func:`encode_json` of ``msg`` cut into row ranges, one document per (start, stop, stamp_ns):
    the message holding rows start:stop of every per-sample field, stamped ``stamp_ns``.

    Replay writes a live recording's hundreds of batches per pipeline call, most of a row or two,
    so the cost per document is what counts. Each per-sample field is encoded once for the whole
    message and cut into rows, the other members are encoded once, and a part only joins the
    texts of its rows between those fixed texts. The bytes equal those of :func:`encode_json` on
    the cut messages: every value still goes through :func:`_json_text`, and a compact JSON array
    or object is the texts of its items joined by commas."""
    if not parts:
        return []
    document = _json_document(msg)
    per_row = {s.name for s in msg.SPECS if s.array is not None and s.array.shape[:1] == ("n",)}
    fixed, varying = ["{"], []  # a document is fixed[0] varying[0][part] fixed[1] ... varying[-1][part] fixed[-1]
    for i, (name, value) in enumerate(document.items()):
        fixed[-1] += ("," if i else "") + _json_text(name) + ":"
        if name == "stamp_ns":  # all stamps encoded at once, cut at their commas
            varying.append(_json_text([stamp_ns for _start, _stop, stamp_ns in parts])[1:-1].split(","))
            fixed.append("")
        elif name in per_row:
            array = getattr(msg, name)
            rows = _string_rows(array) if array.dtype.kind == "U" else _number_rows(value)
            varying.append([rows[start] if stop - start == 1 else ",".join(rows[start:stop]) for start, stop, _stamp_ns in parts])
            fixed[-1] += "["
            fixed.append("]")
        else:
            fixed[-1] += _json_text(value)
    fixed[-1] += "}"
    columns = [itertools.repeat(fixed[0])]
    for texts, after in zip(varying, fixed[1:]):
        columns += [texts, itertools.repeat(after)]
    return list(map(str.encode, map("".join, zip(*columns))))


def _number_rows(values: list[Any]) -> list[str]:
    """The JSON text of each row of a JSON-ready array of numbers, booleans and nulls: the whole
    array encoded at once and cut at the commas between rows. With d the depth of the text's first
    brackets, those are the only commas with d - 1 brackets on each side (the commas inside a row
    have fewer, and no string can hide one); each becomes a newline, which such a text never
    holds, and the text is split there."""
    if not values:
        return []
    text = _json_text(values)
    depth = len(text) - len(text.lstrip("["))
    close, open_ = "]" * (depth - 1), "[" * (depth - 1)
    return text[1:-1].replace(f"{close},{open_}", f"{close}\n{open_}").split("\n")


def _string_rows(array: np.ndarray) -> list[str]:
    """The JSON text of each row of a string array: each distinct row encoded on its own (a string
    may hold any bracket or comma, so a text of many rows cannot be cut; a batch's rows repeat)."""
    distinct, inverse = np.unique(array, axis=0, return_inverse=True)
    texts = [_json_text(row) for row in distinct.tolist()]
    return [texts[i] for i in inverse.tolist()]


def decode(payload: bytes | bytearray | memoryview, expected: type[Message] | None = None) -> Message:
    """Message from bytes (binary or JSON, told apart by the magic). SchemaError on any problem.

    ``expected``: the message class the key carries; a payload of another type is an error.
    """
    data = bytes(payload)
    if data[:4] == BINARY_MAGIC:
        msg = _decode_binary(data)
    else:
        msg = _decode_json(data)
    if expected is not None and type(msg) is not expected:
        raise SchemaError(f"expected a {expected.__name__} message, got {type(msg).__name__}")
    return msg


def _check_version(name: str, version: object) -> None:
    major, _minor = _parse_version(version, name)
    if major != _OWN_VERSION[0]:
        newer = "newer" if major > _OWN_VERSION[0] else "older"
        raise SchemaError(
            f"{name}: schema version {version} is {newer} than this decoder's {SCHEMA_VERSION} "
            f"(major {major} != {_OWN_VERSION[0]}); update the {'decoder' if newer == 'newer' else 'publisher'}"
        )


def _decode_json(data: bytes) -> Message:
    try:
        document = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise SchemaError(f"payload is neither flexserve binary nor JSON ({error})") from None
    if not isinstance(document, dict) or not isinstance(document.get(_TYPE_KEY), str):
        raise SchemaError(f"JSON payload has no '{_TYPE_KEY}' name")
    name = document[_TYPE_KEY]
    cls = _REGISTRY_BY_NAME.get(name)
    if cls is None:
        raise SchemaError(f"unknown message {name!r} (known: {', '.join(sorted(_REGISTRY_BY_NAME))})")
    if "schema_version" not in document:
        raise SchemaError(f"{name}: missing required field 'schema_version'")
    _check_version(name, document["schema_version"])
    missing = [s.name for s in cls.SPECS if s.required and s.name not in document]
    if missing:
        raise SchemaError(
            f"{name} (schema {document['schema_version']}): missing required field(s) {', '.join(map(repr, missing))}"
        )
    known = {s.name: document[s.name] for s in cls.SPECS if s.name in document}
    try:
        return cls(**known)
    except SchemaError:
        raise
    except (TypeError, ValueError) as error:
        raise SchemaError(f"{name}: {error}") from None


def _encode_binary(msg: Message) -> bytes:
    cls = type(msg)
    robot = msg.robot_id.encode("ascii")
    n = msg.n_samples
    arrays = [np.ascontiguousarray(getattr(msg, name), dtype=dtype) for name, dtype, _row in cls.BINARY_LAYOUT]
    section = b""
    if not cls.FIXED_LAYOUT:
        dims = {d: size for (_, _, row), a in zip(cls.BINARY_LAYOUT, arrays) for d, size in zip(row, a.shape[1:]) if isinstance(d, str)}
        specs = {s.name: s for s in cls.SPECS}
        fields_ = {name: _json_value(specs[name], getattr(msg, name)) for name in cls.BINARY_EXTRAS}
        blob = json.dumps({"dims": dims, "fields": fields_}, separators=(",", ":"), allow_nan=False).encode()
        section = _SECTION_LENGTH.pack(len(blob)) + blob
    data_offset = -(-(_BINARY_HEADER.size + len(robot) + len(section)) // 8) * 8
    major, minor = _parse_version(msg.schema_version, cls.__name__)
    header = _BINARY_HEADER.pack(BINARY_MAGIC, major, minor, msg.MESSAGE_TYPE_ID, len(robot), n, data_offset, msg.stamp_ns)
    padding = bytes(data_offset - len(header) - len(robot) - len(section))
    return b"".join([header, robot, section, padding, *(a.tobytes() for a in arrays)])


def _decode_binary(data: bytes) -> Message:
    if len(data) < _BINARY_HEADER.size:
        raise SchemaError(f"binary payload of {len(data)} bytes is shorter than its {_BINARY_HEADER.size}-byte header")
    _magic, major, minor, type_id, robot_len, n, data_offset, stamp_ns = _BINARY_HEADER.unpack_from(data)
    cls = _REGISTRY_BY_ID.get(type_id)
    if cls is None or not cls.BINARY:
        raise SchemaError(f"binary payload: unknown message type id {type_id}")
    name = cls.__name__
    _check_version(name, f"{major}.{minor}")
    robot_end = _BINARY_HEADER.size + robot_len
    if data_offset < robot_end or data_offset % 8 or data_offset > len(data):
        raise SchemaError(f"{name}: data offset {data_offset} inconsistent with robot_id length {robot_len}")
    try:
        robot_id = data[_BINARY_HEADER.size : robot_end].decode("ascii")
    except UnicodeDecodeError:
        raise SchemaError(f"{name}: robot_id is not ASCII") from None
    dims: dict[str, int] = {}
    extras: dict[str, Any] = {}
    if not cls.FIXED_LAYOUT:
        dims, extras = _decode_section(data, robot_end, data_offset, name)
    arrays = {}
    offset = data_offset
    for field_name, dtype, row in cls.BINARY_LAYOUT:
        if cls.FIXED_LAYOUT:  # every row size is a number of the layout itself
            shape = row
        else:
            shape = tuple(dims.get(d, -1) if isinstance(d, str) else d for d in row)
            if any(not isinstance(d, int) or d < 0 for d in shape):
                raise SchemaError(f"{name}: the JSON section gives no valid size for the dimensions of {field_name} {row}")
        count = n * math.prod(shape)
        end = offset + count * dtype.itemsize
        if end > len(data):
            raise SchemaError(
                f"{name}: payload of {len(data)} bytes ends inside {field_name} (needs {end} for n = {n})"
            )
        arrays[field_name] = np.frombuffer(data, dtype, count, offset).reshape((n, *shape))
        offset = end
    if offset != len(data) and (major, minor) <= _OWN_VERSION:
        raise SchemaError(f"{name}: {len(data) - offset} trailing bytes after the arrays for n = {n}")
    missing = [f for f in cls.BINARY_EXTRAS if f not in extras and next(s for s in cls.SPECS if s.name == f).required]
    if missing:
        raise SchemaError(f"{name}: the JSON section lacks the required field(s) {', '.join(map(repr, missing))}")
    known = {f: extras[f] for f in cls.BINARY_EXTRAS if f in extras}
    try:
        # the arrays were cut from the bytes by the layout, so they have their declared dtypes and
        # shapes already; every other field is coerced and checked as for any constructed message
        msg = cls.trusted(robot_id=robot_id, stamp_ns=stamp_ns, schema_version=f"{major}.{minor}", **arrays, **known)
        msg._validate({"n": n, **dims}, arrays.keys())
        return msg
    except SchemaError:
        raise
    except (TypeError, ValueError) as error:
        raise SchemaError(f"{name}: {error}") from None


def _decode_section(data: bytes, start: int, data_offset: int, name: str) -> tuple[dict[str, int], dict[str, Any]]:
    """The JSON section of a binary message: u32 length, then {"dims": {...}, "fields": {...}}."""
    if start + _SECTION_LENGTH.size > data_offset:
        raise SchemaError(f"{name}: no room for the JSON section before the data offset {data_offset}")
    (length,) = _SECTION_LENGTH.unpack_from(data, start)
    begin = start + _SECTION_LENGTH.size
    if begin + length > data_offset:
        raise SchemaError(f"{name}: the JSON section of {length} bytes runs past the data offset {data_offset}")
    try:
        document = json.loads(data[begin : begin + length])
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise SchemaError(f"{name}: the JSON section is not JSON ({error})") from None
    if not isinstance(document, dict) or not isinstance(document.get("dims", {}), dict) or not isinstance(document.get("fields", {}), dict):
        raise SchemaError(f"{name}: the JSON section must be an object with 'dims' and 'fields' objects")
    dims = document.get("dims", {})
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**31 for v in dims.values()):
        raise SchemaError(f"{name}: the JSON section's dims must be sizes (integers >= 0)")
    return dims, document.get("fields", {})


def message_types() -> dict[str, type[Message]]:
    """Every registered message class by name."""
    return dict(_REGISTRY_BY_NAME)
