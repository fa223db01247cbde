"""UR RTDE protocol version 2: package framing, data types, variable tables and recipes.

Pure byte handling for both ends of the link (our client `devices/rtde.py` and the simulated
controller `sim/rtde_server.py`); no sockets, no clocks. Everything is big-endian. Layouts are
those of docs/protocols.md §2:

* every package is ``uint16 size`` (including the 3-byte header) + ``uint8 type`` + payload;
* ``U`` data packages carry ``uint8 recipe_id`` and then the recipe's fields in recipe order;
* recipe ``O``/``I`` replies carry ``uint8 recipe_id`` + comma-separated type names, where an
  unknown name gives ``NOT_FOUND`` and an input already owned by another client gives ``IN_USE``.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from types import MappingProxyType
from typing import Any

import numpy as np

RTDE_PORT = 30004
PROTOCOL_VERSION = 2
HEADER = struct.Struct(">HB")
HEADER_SIZE = HEADER.size
MAX_PACKAGE_SIZE = 0xFFFF  # the size field is a uint16
DEFAULT_MAX_PACKAGE_SIZE = 16384  # framer limit; a full 2048-byte name list gives < 8 kB packages
MAX_NAMES_BYTES = 2048  # UR manual: limit of the comma-separated variable-name list
MIN_FREQUENCY_HZ = 1.0
MAX_FREQUENCY_HZ = 500.0  # e-Series control loop; CB3 would be 125 Hz
CONTROL_PERIOD_S = 0.002  # one 500 Hz controller cycle: the step of `timestamp`

NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"


class PackageType(IntEnum):
    """Package type byte (an ASCII letter)."""

    REQUEST_PROTOCOL_VERSION = ord("V")
    GET_URCONTROL_VERSION = ord("v")
    TEXT_MESSAGE = ord("M")
    DATA_PACKAGE = ord("U")
    CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
    CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
    CONTROL_PACKAGE_START = ord("S")
    CONTROL_PACKAGE_PAUSE = ord("P")


_PACKAGE_TYPES = frozenset(int(t) for t in PackageType)


class MessageLevel(IntEnum):
    """Severity of a v2 ``M`` text message."""

    EXCEPTION = 0
    ERROR = 1
    WARNING = 2
    INFO = 3


# ---------------------------------------------------------------------------------------------
# errors


class RTDEError(Exception):
    """Base of every RTDE error."""


class RTDEFramingError(RTDEError):
    """The byte stream cannot be split into packages any more (bad header): drop the link.

    `packages` holds the complete packages that arrived before the bad header in the same chunk.
    """

    def __init__(self, message: str, packages: Sequence[Package] = ()) -> None:
        super().__init__(message)
        self.packages = tuple(packages)


class RTDEMalformedPackage(RTDEError):
    """One package has a payload that does not fit its type; the message names the field."""


class RTDEFrequencyError(RTDEError, ValueError):
    """An output frequency outside [MIN_FREQUENCY_HZ, MAX_FREQUENCY_HZ]; refused before sending."""


class RTDEVariableNotFound(RTDEError):
    """The controller answered ``NOT_FOUND`` for these variable names."""

    def __init__(self, names: Sequence[str], direction: str = "output") -> None:
        self.names = tuple(names)
        super().__init__(f"controller does not know {direction} variable(s): {', '.join(self.names)}")


class RTDEInputInUse(RTDEError):
    """The controller answered ``IN_USE``: another client (or a fieldbus) owns these inputs."""

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        super().__init__(f"input variable(s) already in use by another client: {', '.join(self.names)}")


class RTDERecipeRefused(RTDEError):
    """The controller refused a recipe (recipe id 0), usually explained by a text message."""


# ---------------------------------------------------------------------------------------------
# data types (docs/protocols.md §2.3)


@dataclass(frozen=True)
class DataType:
    """One RTDE wire type: struct code (no byte order), element count, numpy dtype."""

    name: str
    code: str
    count: int
    numpy_base: str

    @property
    def struct_format(self) -> str:
        return f"{self.count}{self.code}" if self.count > 1 else self.code

    @property
    def size(self) -> int:
        return struct.calcsize(">" + self.struct_format)

    @property
    def numpy_field(self) -> str | tuple[str, tuple[int]]:
        return (self.numpy_base, (self.count,)) if self.count > 1 else self.numpy_base


DATA_TYPES: Mapping[str, DataType] = MappingProxyType(
    {
        t.name: t
        for t in (
            DataType("BOOL", "?", 1, "?"),
            DataType("UINT8", "B", 1, "u1"),
            DataType("UINT32", "I", 1, ">u4"),
            DataType("UINT64", "Q", 1, ">u8"),
            DataType("INT32", "i", 1, ">i4"),
            DataType("DOUBLE", "d", 1, ">f8"),
            DataType("VECTOR3D", "d", 3, ">f8"),
            DataType("VECTOR6D", "d", 6, ">f8"),
            DataType("VECTOR6INT32", "i", 6, ">i4"),
            DataType("VECTOR6UINT32", "I", 6, ">u4"),
        )
    }
)


# ---------------------------------------------------------------------------------------------
# variable tables (names and types as in the UR Client Library type table and ur-rtde, §2.4/2.9)


def _numbered(prefix: str, type_name: str, indices: Iterable[int]) -> dict[str, str]:
    return {f"{prefix}{i}": type_name for i in indices}


def _register_block(kind: str) -> dict[str, str]:
    """The general-purpose registers of one direction ('input' or 'output')."""
    return {
        f"{kind}_bit_registers0_to_31": "UINT32",
        f"{kind}_bit_registers32_to_63": "UINT32",
        **_numbered(f"{kind}_bit_register_", "BOOL", range(64, 128)),
        **_numbered(f"{kind}_int_register_", "INT32", range(48)),
        **_numbered(f"{kind}_double_register_", "DOUBLE", range(48)),
    }


_V6 = "VECTOR6D"
_STATE_OUTPUTS: dict[str, str] = {
    "timestamp": "DOUBLE",
    **{n: _V6 for n in ("target_q", "target_qd", "target_qdd", "target_current", "target_moment")},
    **{n: _V6 for n in ("actual_q", "actual_qd", "actual_current", "actual_current_window")},
    "joint_control_output": _V6,
    **{n: _V6 for n in ("actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force")},
    "target_TCP_pose": _V6,
    "target_TCP_speed": _V6,
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6,
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE",
    "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": _V6,
    "script_control_line": "UINT32",
    "ft_raw_wrench": _V6,
    "actual_current_as_torque": _V6,
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "INT32",
    "tcp_offset": _V6,
}

# Controller -> client. Input registers are readable as outputs too (they echo the last write).
OUTPUT_VARIABLES: Mapping[str, str] = MappingProxyType(
    {**_STATE_OUTPUTS, **_register_block("output"), **_register_block("input")}
)

# Client -> controller.
INPUT_VARIABLES: Mapping[str, str] = MappingProxyType(
    {
        **_register_block("input"),
        "speed_slider_mask": "UINT32",
        "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8",
        "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8",
        "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8",
        "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8",
        "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE",
        "standard_analog_output_1": "DOUBLE",
    }
)

# What ur-rtde 1.6.5 `RTDEReceiveInterface(host)` asks for from a 5.23 controller (§2.9): 59 names.
UR_RTDE_DEFAULT_OUTPUTS_5_23: tuple[str, ...] = (
    "timestamp", "target_q", "target_qd", "target_qdd", "target_current", "target_moment",
    "actual_q", "actual_qd", "actual_current", "joint_control_output", "actual_TCP_pose",
    "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed",
    "actual_digital_input_bits", "joint_temperatures", "actual_execution_time", "robot_mode",
    "joint_mode", "safety_mode", "actual_tool_accelerometer", "speed_scaling",
    "target_speed_fraction", "actual_momentum", "actual_main_voltage", "actual_robot_voltage",
    "actual_robot_current", "actual_joint_voltage", "actual_digital_output_bits", "runtime_state",
    "standard_analog_input0", "standard_analog_input1", "standard_analog_output0",
    "standard_analog_output1", "robot_status_bits", "safety_status_bits",
    "actual_current_as_torque", "ft_raw_wrench", "payload", "payload_cog", "payload_inertia",
    "output_int_register_2", *(f"output_int_register_{i}" for i in range(12, 20)),
    *(f"output_double_register_{i}" for i in range(12, 20)),
)  # fmt: skip

# The flexserve recipe: TCP pose/twist, joints, wrench and the three state words (312-byte `U`).
FLEXSERVE_OUTPUTS: tuple[str, ...] = (
    "timestamp", "actual_TCP_pose", "actual_TCP_speed", "actual_q", "actual_qd",
    "actual_TCP_force", "target_TCP_pose", "robot_mode", "safety_mode", "runtime_state",
)  # fmt: skip


def lookup_types(names: Sequence[str], table: Mapping[str, str], unavailable: Iterable[str] = ()) -> tuple[str, ...]:
    """Type name of each variable, ``NOT_FOUND`` for names not in `table` or in `unavailable`."""
    hidden = frozenset(unavailable)
    return tuple(NOT_FOUND if n in hidden else table.get(n, NOT_FOUND) for n in names)


# ---------------------------------------------------------------------------------------------
# packages and framing


@dataclass(frozen=True, slots=True)
class Package:
    """One framed package: its type byte and the payload after the 3-byte header."""

    type: int
    payload: bytes


def encode_package(package_type: int, payload: bytes = b"") -> bytes:
    """Header (size including the header, type) + payload."""
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKAGE_SIZE:
        raise ValueError(f"package of {size} bytes exceeds the uint16 size field")
    return HEADER.pack(size, package_type) + payload


class PackageFramer:
    """Incremental splitter: TCP bytes in, complete packages out.

    Handles any fragmentation (down to 1 byte) and many packages per chunk. A header with a size
    below 3 or above `max_package_size`, or an unknown type byte, means the stream has lost sync:
    :class:`RTDEFramingError` is raised (carrying the good packages before the bad header) and
    every later `feed` raises again: the caller drops the connection, since a TCP stream cannot
    be resynchronised reliably.
    """

    def __init__(self, max_package_size: int = DEFAULT_MAX_PACKAGE_SIZE) -> None:
        if not HEADER_SIZE <= max_package_size <= MAX_PACKAGE_SIZE:
            raise ValueError(f"max_package_size must be in [3, 65535], got {max_package_size}")
        self._max = max_package_size
        self._buffer = bytearray()
        self._error: RTDEFramingError | None = None

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete package still waiting (non-zero at EOF = truncated package)."""
        return len(self._buffer)

    def feed(self, data: bytes) -> list[Package]:
        if self._error is not None:
            raise self._error
        buffer = self._buffer
        buffer += data
        packages: list[Package] = []
        position, available = 0, len(buffer)
        while available - position >= HEADER_SIZE:
            size, package_type = HEADER.unpack_from(buffer, position)
            if size < HEADER_SIZE or size > self._max or package_type not in _PACKAGE_TYPES:
                message = (
                    f"bad package header at stream offset +{position}: size={size} "
                    f"(allowed 3..{self._max}), type=0x{package_type:02x}"
                )
                self._error = RTDEFramingError(message)
                buffer.clear()
                raise RTDEFramingError(message, packages)
            if available - position < size:
                break
            packages.append(Package(package_type, bytes(buffer[position + HEADER_SIZE : position + size])))
            position += size
        del buffer[:position]
        return packages


# ---------------------------------------------------------------------------------------------
# control packages (payload codecs; `encode_*` return whole packages, `decode_*` take payloads)


def _expect_length(payload: bytes, length: int, what: str) -> None:
    if len(payload) != length:
        raise RTDEMalformedPackage(f"{what}: payload must be {length} byte(s), got {len(payload)}")


@dataclass(frozen=True)
class ControllerVersion:
    """PolyScope / URControl version reported by ``v``."""

    major: int
    minor: int
    bugfix: int
    build: int

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.bugfix}.{self.build}"


@dataclass(frozen=True)
class TextMessage:
    """A v2 ``M`` package: message, source and level."""

    message: str
    source: str = ""
    level: MessageLevel = MessageLevel.INFO


def encode_protocol_version_request(version: int = PROTOCOL_VERSION) -> bytes:
    return encode_package(PackageType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", version))


def decode_protocol_version_request(payload: bytes) -> int:
    _expect_length(payload, 2, "V request protocol_version")
    return struct.unpack(">H", payload)[0]


def encode_accepted(package_type: int, accepted: bool) -> bytes:
    """The 1-byte reply to ``V``, ``S`` and ``P``."""
    return encode_package(package_type, b"\x01" if accepted else b"\x00")


def decode_accepted(payload: bytes, package_type: int) -> bool:
    _expect_length(payload, 1, f"{chr(package_type)} reply accepted")
    return payload[0] != 0


_VERSION = struct.Struct(">IIII")


def encode_controller_version(version: ControllerVersion) -> bytes:
    return encode_package(
        PackageType.GET_URCONTROL_VERSION,
        _VERSION.pack(version.major, version.minor, version.bugfix, version.build),
    )


def decode_controller_version(payload: bytes) -> ControllerVersion:
    _expect_length(payload, _VERSION.size, "v reply major/minor/bugfix/build")
    return ControllerVersion(*_VERSION.unpack(payload))


def _join_names(names: Sequence[str], field_name: str) -> bytes:
    if not names:
        raise ValueError(f"{field_name}: at least one variable is needed")
    encoded = ",".join(names).encode("ascii")
    if len(encoded) > MAX_NAMES_BYTES:
        raise ValueError(f"{field_name}: {len(encoded)} bytes exceed the {MAX_NAMES_BYTES}-byte limit")
    return encoded


def _split_names(raw: bytes, what: str) -> tuple[str, ...]:
    """Split a comma-separated list, dropping empty items (ur-rtde sends a trailing comma)."""
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as error:
        raise RTDEMalformedPackage(f"{what}: not ASCII ({error})") from None
    return tuple(item for item in text.split(",") if item)


def check_frequency(frequency_hz: float) -> float:
    """Refuse an output frequency outside [1, 500] Hz (docs/protocols.md §2.5) before anything is sent."""
    if not MIN_FREQUENCY_HZ <= frequency_hz <= MAX_FREQUENCY_HZ:
        raise RTDEFrequencyError(
            f"output frequency_hz={frequency_hz!r} outside [{MIN_FREQUENCY_HZ:g}, {MAX_FREQUENCY_HZ:g}] Hz"
        )
    return float(frequency_hz)


def encode_setup_outputs_request(frequency_hz: float, names: Sequence[str]) -> bytes:
    """``O`` request: double output_frequency + names joined by ',' (no terminator)."""
    payload = struct.pack(">d", check_frequency(frequency_hz)) + _join_names(names, "output variables")
    return encode_package(PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS, payload)


def decode_setup_outputs_request(payload: bytes) -> tuple[float, tuple[str, ...]]:
    """(frequency, names) of an ``O`` request; the frequency is *not* range-checked here."""
    if len(payload) < 8:
        raise RTDEMalformedPackage(f"O request output_frequency: needs 8 bytes, got {len(payload)}")
    (frequency,) = struct.unpack_from(">d", payload)
    return frequency, _split_names(payload[8:], "O request variable_names")


def encode_setup_inputs_request(names: Sequence[str]) -> bytes:
    return encode_package(PackageType.CONTROL_PACKAGE_SETUP_INPUTS, _join_names(names, "input variables"))


def decode_setup_inputs_request(payload: bytes) -> tuple[str, ...]:
    return _split_names(payload, "I request variable_names")


def encode_setup_reply(package_type: int, recipe_id: int, types: Sequence[str]) -> bytes:
    """``O``/``I`` reply: uint8 recipe_id + types joined by ',' with no trailing comma."""
    return encode_package(package_type, bytes([recipe_id]) + ",".join(types).encode("ascii"))


def decode_setup_reply(payload: bytes, package_type: int) -> tuple[int, tuple[str, ...]]:
    if len(payload) < 1:
        raise RTDEMalformedPackage(f"{chr(package_type)} reply recipe_id: empty payload")
    return payload[0], _split_names(payload[1:], f"{chr(package_type)} reply variable_types")


def encode_start_request() -> bytes:
    return encode_package(PackageType.CONTROL_PACKAGE_START)


def encode_pause_request() -> bytes:
    return encode_package(PackageType.CONTROL_PACKAGE_PAUSE)


def encode_controller_version_request() -> bytes:
    return encode_package(PackageType.GET_URCONTROL_VERSION)


def _short_string(text: str, what: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > 255:
        raise ValueError(f"{what}: {len(raw)} bytes exceed the 255-byte uint8 length")
    return bytes([len(raw)]) + raw


def encode_text_message(message: TextMessage) -> bytes:
    """v2 ``M``: uint8 msg_len, msg, uint8 src_len, src, uint8 level."""
    payload = (
        _short_string(message.message, "M message")
        + _short_string(message.source, "M source")
        + bytes([int(message.level)])
    )
    return encode_package(PackageType.TEXT_MESSAGE, payload)


def decode_text_message(payload: bytes) -> TextMessage:
    try:
        msg_len = payload[0]
        message = payload[1 : 1 + msg_len]
        src_len = payload[1 + msg_len]
        source = payload[2 + msg_len : 2 + msg_len + src_len]
        level = payload[2 + msg_len + src_len]
    except IndexError:
        raise RTDEMalformedPackage(f"M message: payload of {len(payload)} bytes too short for its lengths") from None
    if len(payload) != 3 + msg_len + src_len or len(message) != msg_len or len(source) != src_len:
        raise RTDEMalformedPackage(f"M message: lengths {msg_len}+{src_len} do not match payload {len(payload)}")
    if level > MessageLevel.INFO:
        raise RTDEMalformedPackage(f"M level: {level} is not 0..3")
    return TextMessage(message.decode("utf-8", "replace"), source.decode("utf-8", "replace"), MessageLevel(level))


# ---------------------------------------------------------------------------------------------
# recipes and data packages


@dataclass(frozen=True)
class Recipe:
    """An accepted recipe: id, names and wire types, with the codec of its ``U`` payload.

    The payload is ``uint8 recipe_id`` followed by the fields in recipe order (no padding).
    """

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    _struct: struct.Struct = field(init=False, repr=False, compare=False)
    _offsets: Mapping[str, int] = field(init=False, repr=False, compare=False)
    _dtype: np.dtype = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 1 <= self.recipe_id <= 255:
            raise ValueError(f"recipe_id must be 1..255, got {self.recipe_id}")
        if len(self.names) != len(self.types) or not self.names:
            raise RTDEMalformedPackage(f"recipe: {len(self.names)} names but {len(self.types)} types")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"recipe: duplicate variable names in {self.names}")
        unknown = [t for t in self.types if t not in DATA_TYPES]
        if unknown:
            raise RTDEMalformedPackage(f"recipe variable_types: unknown type(s) {unknown}")
        data_types = [DATA_TYPES[t] for t in self.types]
        offsets, position = {}, 1
        for name, data_type in zip(self.names, data_types, strict=True):
            offsets[name] = position
            position += data_type.size
        object.__setattr__(self, "_struct", struct.Struct(">B" + "".join(t.struct_format for t in data_types)))
        object.__setattr__(self, "_offsets", MappingProxyType(offsets))
        object.__setattr__(
            self,
            "_dtype",
            np.dtype([("recipe_id", "u1")] + [(n, t.numpy_field) for n, t in zip(self.names, data_types, strict=True)]),
        )
        assert self._struct.size == self._dtype.itemsize == position

    @classmethod
    def from_table(cls, recipe_id: int, names: Sequence[str], table: Mapping[str, str]) -> Recipe:
        types = lookup_types(names, table)
        missing = [n for n, t in zip(names, types, strict=True) if t == NOT_FOUND]
        if missing:
            raise RTDEVariableNotFound(missing)
        return cls(recipe_id, tuple(names), types)

    @property
    def payload_size(self) -> int:
        """Bytes of a ``U`` payload (recipe id included, header excluded)."""
        return self._struct.size

    @property
    def dtype(self) -> np.dtype:
        """Big-endian numpy structured dtype of one payload (field ``recipe_id`` first)."""
        return self._dtype

    def offset(self, name: str) -> int:
        """Byte offset of variable `name` inside the payload."""
        return self._offsets[name]

    def pack(self, values: Mapping[str, Any]) -> bytes:
        """``U`` payload (recipe id + fields) from values by name; vectors as sequences."""
        flat: list[Any] = [self.recipe_id]
        for name, type_name in zip(self.names, self.types, strict=True):
            try:
                value = values[name]
            except KeyError:
                raise ValueError(f"recipe {self.recipe_id}: no value for variable {name!r}") from None
            if DATA_TYPES[type_name].count > 1:
                flat.extend(value)
            else:
                flat.append(value)
        try:
            return self._struct.pack(*flat)
        except struct.error as error:
            raise ValueError(f"recipe {self.recipe_id}: values do not fit the types {self.types}: {error}") from None

    def encode_data_package(self, values: Mapping[str, Any]) -> bytes:
        return encode_package(PackageType.DATA_PACKAGE, self.pack(values))

    def check_payload(self, payload: bytes) -> None:
        """Raise :class:`RTDEMalformedPackage` unless `payload` is a ``U`` payload of this recipe."""
        if len(payload) != self.payload_size:
            raise RTDEMalformedPackage(
                f"U payload for recipe {self.recipe_id}: {len(payload)} bytes, expected {self.payload_size}"
            )
        if payload[0] != self.recipe_id:
            raise RTDEMalformedPackage(f"U recipe_id: got {payload[0]}, expected {self.recipe_id}")

    def unpack(self, payload: bytes) -> dict[str, Any]:
        """Values by name (scalars as Python numbers, vectors as tuples) from one ``U`` payload."""
        self.check_payload(payload)
        flat = self._struct.unpack(payload)
        values: dict[str, Any] = {}
        position = 1
        for name, type_name in zip(self.names, self.types, strict=True):
            count = DATA_TYPES[type_name].count
            values[name] = flat[position] if count == 1 else tuple(flat[position : position + count])
            position += count
        return values

    def unpack_block(self, payloads: Sequence[bytes]) -> dict[str, np.ndarray]:
        """Vectorised decode of many checked payloads: name -> native-endian array (n,) or (n, k)."""
        rows = np.frombuffer(b"".join(payloads), dtype=self._dtype)
        return {name: rows[name].astype(rows[name].dtype.newbyteorder("=")) for name in self.names}
