"""Columnar CDR: k messages of one fixed layout written with numpy, never a Python object per message.

A topic's messages differ only in numbers when their strings (frame ids, marker namespace) and
sequence lengths are fixed, which holds for everything the node publishes at the estimation rate.
:class:`FixedLayout` serialises one *prototype* message with rosbags (the bytes every message starts
from), walks the type's fields the way XCDR1 lays them out to find the byte offset of each numeric
field (each primitive aligned to its size, at most 8, counted from the end of the 4-byte
encapsulation header; strings as uint32 length + bytes + NUL; sequences as uint32 count +
elements). Encoding a block takes one ``tolist`` per column and one precompiled ``struct`` pack per
column and message into a copy of the template: the daemon's blocks hold one to a few estimates,
where this costs a few µs per message against tens for numpy's per-call overhead or for building
a rosbags message object. The walk is checked against
rosbags when the layout is made: sentinel values written at the found offsets must deserialise into
the named fields, so a wrong offset fails at start-up, not on the ROS side.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

ENCAPSULATION_SIZE = 4  # 00 01 00 00: CDR, little endian
_STRUCT_CODES = {"|u1": "B", "|i1": "b", "<i2": "h", "<u2": "H", "<i4": "i", "<u4": "I", "<i8": "q", "<u8": "Q",
                 "<f4": "f", "<f8": "d"}
_PRIMITIVES = {
    "bool": "u1", "byte": "u1", "char": "u1", "int8": "i1", "uint8": "u1", "int16": "<i2", "uint16": "<u2",
    "int32": "<i4", "uint32": "<u4", "int64": "<i8", "uint64": "<u8", "float32": "<f4", "float64": "<f8",
}


@dataclass(frozen=True)
class Column:
    """``count`` consecutive values of one dtype starting at byte ``offset`` of each message."""

    offset: int
    dtype: np.dtype
    count: int


def _align(offset: int, size: int) -> int:
    body = offset - ENCAPSULATION_SIZE
    step = min(size, 8)
    return offset + (-body % step)


def _walk(store: Typestore, type_name: str, value: object, offset: int, path: str, out: dict[str, tuple[int, np.dtype]]) -> int:
    """Offsets of every numeric leaf of ``value`` (a ``type_name`` message) from ``offset``; the end offset."""
    _constants, fields = store.fielddefs[type_name]
    for name, description in fields:
        offset = _walk_field(store, description, getattr(value, name), offset, f"{path}{name}", out)
    return offset


def _walk_field(store: Typestore, description: tuple, value: object, offset: int, path: str,
                out: dict[str, tuple[int, np.dtype]]) -> int:
    kind, detail = description
    if kind == Nodetype.BASE:
        base, _bound = detail
        if base == "string":
            offset = _align(offset, 4)
            return offset + 4 + len(value.encode()) + 1
        dtype = np.dtype(_PRIMITIVES[base])
        offset = _align(offset, dtype.itemsize)
        out[path] = (offset, dtype)
        return offset + dtype.itemsize
    if kind == Nodetype.NAME:
        return _walk(store, detail, value, offset, f"{path}.", out)
    element, _count = detail
    if kind == Nodetype.SEQUENCE:
        offset = _align(offset, 4) + 4
    if element[0] == Nodetype.BASE and element[1][0] != "string":  # numpy array of primitives
        dtype = np.dtype(_PRIMITIVES[element[1][0]])
        values = np.asarray(value)
        if len(values):
            offset = _align(offset, dtype.itemsize)
        for i in range(len(values)):
            out[f"{path}[{i}]"] = (offset + i * dtype.itemsize, dtype)
        return offset + len(values) * dtype.itemsize
    for i, item in enumerate(value):
        offset = _walk_field(store, element, item, offset, f"{path}[{i}]", out)
    return offset


class FixedLayout:
    """Encoder of ``type_name`` messages shaped like ``prototype``, with the numeric ``columns`` filled per message.

    A column is a field path (``header.stamp.sec``, ``wrench``, ``transforms[1].transform.rotation``,
    ``points``): every numeric leaf under it, which must be consecutive and of one dtype.
    """

    def __init__(self, store: Typestore, type_name: str, prototype: object, columns: tuple[str, ...]) -> None:
        self.type_name = type_name
        self._store = store
        self.template = np.frombuffer(bytes(store.serialize_cdr(prototype, type_name)), np.uint8)
        leaves: dict[str, tuple[int, np.dtype]] = {}
        end = _walk(store, type_name, prototype, ENCAPSULATION_SIZE, "", leaves)
        if end != len(self.template):
            raise ValueError(f"{type_name}: CDR walk ends at byte {end}, rosbags wrote {len(self.template)}")
        self.columns = {path: _column(type_name, path, leaves) for path in columns}
        self._template_bytes = self.template.tobytes()
        self._packers = [(path, c.offset, struct.Struct(f"<{c.count}{_STRUCT_CODES[c.dtype.str]}"), c.count)
                         for path, c in self.columns.items()]
        self._check(prototype)

    @property
    def size(self) -> int:
        return int(self.template.shape[0])

    def encode(self, values: dict[str, np.ndarray]) -> list[bytes]:
        """One payload per row: ``values[column]`` is (k,) or (k, count) for each declared column."""
        columns = [np.asarray(values[path]).reshape(-1, count).tolist() for path, _offset, _packer, count in self._packers]
        return [self.pack(row) for row in zip(*columns)]

    def pack(self, row: tuple[list, ...]) -> bytes:
        """One payload: ``row`` holds each declared column's values as a list, in declaration order."""
        message = bytearray(self._template_bytes)
        for (_path, offset, packer, _count), values in zip(self._packers, row):
            packer.pack_into(message, offset, *values)
        return bytes(message)

    def _check(self, prototype: object) -> None:
        sentinels = {path: np.arange(1, c.count + 1, dtype=c.dtype).reshape(1, c.count) for path, c in self.columns.items()}
        decoded = self._store.deserialize_cdr(self.encode(sentinels)[0], self.type_name)
        for path, expected in sentinels.items():
            got = _leaf_values(decoded, path)
            if not np.array_equal(got, expected.ravel().astype(got.dtype)):
                raise ValueError(f"{self.type_name}.{path}: CDR offsets disagree with rosbags ({got} != {expected.ravel()})")


def _column(type_name: str, path: str, leaves: dict[str, tuple[int, np.dtype]]) -> Column:
    under = [(offset, dtype) for name, (offset, dtype) in leaves.items()
             if name == path or name.startswith(f"{path}.") or name.startswith(f"{path}[")]
    if not under:
        raise ValueError(f"{type_name}: no numeric field {path!r}")
    start, dtype = under[0]
    expected = [(start + i * dtype.itemsize, dtype) for i in range(len(under))]
    if under != expected:
        raise ValueError(f"{type_name}.{path}: its numeric fields are not consecutive values of one dtype")
    return Column(start, dtype, len(under))


def _leaf_values(message: object, path: str) -> np.ndarray:
    """Every numeric leaf of ``message`` under ``path``, flattened in field order."""
    node = message
    for part in path.replace("[", ".[").split("."):
        node = node[int(part[1:-1])] if part.startswith("[") else getattr(node, part)
    return np.asarray(_flatten(node))


def _flatten(node: object) -> list:
    if isinstance(node, (int, float, bool, np.integer, np.floating)):
        return [node]
    if isinstance(node, np.ndarray):
        return node.ravel().tolist()
    if isinstance(node, (list, tuple)):
        return [v for item in node for v in _flatten(item)]
    return [v for name in node.__dataclass_fields__ if name != "__msgtype__" for v in _flatten(getattr(node, name))]
