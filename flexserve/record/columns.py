"""Many messages of one type decoded at once into columns: what replay and calibration read.

:func:`flexserve.bus.schema.decode` builds and checks one message object (15-50 µs); a replay of
a 7.8 kHz recording needs ~1000 messages per recorded second, so at 50x real time that alone
would take the whole budget. Here the payloads of one type are parsed together and every field
becomes one numpy array over all messages, checked once (dtype and shape). Payloads whose header
is not plainly this decoder's (another message type, another schema version, anything unusual)
go through :func:`~flexserve.bus.schema.decode`, which raises its precise :class:`SchemaError`
(naming the message and both versions) or yields the message to take the fields from.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import numpy as np

from flexserve.bus.schema import (
    _BINARY_HEADER,
    BINARY_MAGIC,
    SCHEMA_VERSION,
    Message,
    SchemaError,
    decode,
)

_HEADER_FIELDS = ("robot_id", "stamp_ns", "schema_version")
_OWN_MAJOR, _OWN_MINOR = (int(v) for v in SCHEMA_VERSION.split("."))


def _stack(cls: type[Message], name: str, values: list, count: int) -> np.ndarray:
    spec = next(s for s in cls.SPECS if s.name == name)
    dtype = np.dtype(spec.array.dtype) if spec.array is not None and spec.array.dtype != "<U" else None
    if spec.kind in ("int", "float", "bool"):
        dtype = {"int": np.int64, "float": np.float64, "bool": np.bool_}[spec.kind]
    try:
        column = np.array(values, dtype=dtype if dtype is not None else object)
    except (TypeError, ValueError) as error:
        raise SchemaError(f"{cls.__name__}.{name}: {error}") from None
    if spec.array is not None:
        expected = tuple(d if isinstance(d, int) else None for d in spec.array.shape)
        if column.ndim != 1 + len(expected) or any(e is not None and e != got for e, got in zip(expected, column.shape[1:])):
            raise SchemaError(f"{cls.__name__}.{name}: shape {column.shape[1:]} per message, expected {spec.array.shape}")
    return column.reshape((count, *column.shape[1:])) if count else column


def json_columns(payloads: Sequence[bytes], cls: type[Message], names: Sequence[str]) -> dict[str, np.ndarray]:
    """Fields ``names`` of JSON messages of type ``cls`` (one per payload) as arrays (m, ...).

    Fixed-shape fields only (arrays with a named dimension differ between messages).
    """
    own = f"{_OWN_MAJOR}.{_OWN_MINOR}"
    columns: dict[str, list] = {name: [] for name in names}
    for payload in payloads:
        try:
            document = json.loads(payload)
            plain = document.get("message_type") == cls.__name__ and document.get("schema_version") == own
            values = [document[name] for name in names] if plain else None
        except (ValueError, AttributeError, KeyError):
            values = None
        if values is None:  # unusual: the full decoder raises its precise error or gives the message
            msg = decode(payload, cls)
            values = [getattr(msg, name) for name in names]
        for name, value in zip(names, values):
            columns[name].append(value)
    return {name: _stack(cls, name, column, len(payloads)) for name, column in columns.items()}


#: the binary header (:data:`flexserve.bus.schema._BINARY_HEADER`) as a numpy record, to read many at once
_HEADER_DTYPE = np.dtype([("magic", "S4"), ("major", "u1"), ("minor", "u1"), ("type_id", "u1"), ("robot_len", "u1"),
                          ("n", "<u4"), ("offset", "<u4"), ("stamp_ns", "<i8")])
assert _HEADER_DTYPE.itemsize == _BINARY_HEADER.size


def binary_columns(payloads: Sequence[bytes], cls: type[Message]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """All fields of binary messages of type ``cls``, the (n, ...) arrays concatenated over the
    messages, plus ``counts`` (m,): the n of each message. Header fields become (m,) arrays.

    Messages of one layout (the same n and data offset) are read together as the rows of one 2-D
    byte array, each field a column range of it; payloads that are not plainly this decoder's go
    through :func:`~flexserve.bus.schema.decode` one by one (:func:`_message_columns`)."""
    m = len(payloads)
    lengths = np.fromiter(map(len, payloads), np.int64, m)
    if m == 0 or lengths.min() < _BINARY_HEADER.size:
        return _message_columns(payloads, cls)
    layout = [(name, dtype, row, math.prod(row) * dtype.itemsize) for name, dtype, row in cls.BINARY_LAYOUT]
    bytes_per_sample = sum(size for *_rest, size in layout)
    blob = b"".join(payloads)
    starts = np.cumsum(lengths) - lengths
    raw = np.frombuffer(blob, np.uint8)
    header = raw[starts[:, None] + np.arange(_BINARY_HEADER.size)].view(_HEADER_DTYPE)[:, 0]
    counts = header["n"].astype(np.int64)
    offsets = header["offset"].astype(np.int64)
    plain = ((header["magic"] == BINARY_MAGIC) & (header["type_id"] == cls.MESSAGE_TYPE_ID) & (header["major"] == _OWN_MAJOR)
             & (header["minor"] == _OWN_MINOR) & (offsets + counts * bytes_per_sample == lengths)
             & (offsets >= _BINARY_HEADER.size + header["robot_len"]))
    if not plain.all():
        return _message_columns(payloads, cls)
    first_row = np.cumsum(counts) - counts
    columns = {name: np.empty((int(counts.sum()), *row), dtype) for name, dtype, row, _size in layout}
    robot_ids = np.empty(m, object)
    robot_lengths = header["robot_len"].astype(np.int64)
    layouts = (counts << 40) | (offsets << 8) | robot_lengths  # n < 2**32, offset < 2**32, length < 2**8
    shapes, group = np.unique(layouts, return_inverse=True)
    for g, key in enumerate(shapes.tolist()):
        n, offset, robot_len = key >> 40, (key >> 8) & 0xFFFFFFFF, key & 0xFF
        members = np.flatnonzero(group.reshape(-1) == g)
        rows = np.frombuffer(blob if len(members) == m else b"".join([payloads[i] for i in members.tolist()]),
                             np.uint8).reshape(len(members), offset + n * bytes_per_sample)
        at = (first_row[members][:, None] + np.arange(n)).reshape(-1)
        for name, dtype, row, size in layout:
            columns[name][at] = np.ascontiguousarray(rows[:, offset : offset + n * size]).view(dtype).reshape(-1, *row)
            offset += n * size
        names = rows[:, _BINARY_HEADER.size : _BINARY_HEADER.size + robot_len]
        try:
            if (names == names[0]).all():  # one robot, the usual case
                robot_ids[members] = bytes(names[0]).decode("ascii")
            else:
                names, which = np.unique(names, axis=0, return_inverse=True)
                robot_ids[members] = np.array([bytes(name).decode("ascii") for name in names], object)[which.reshape(-1)]
        except UnicodeDecodeError:
            raise SchemaError(f"{cls.__name__}: robot_id is not ASCII") from None
    columns.update(robot_id=robot_ids.astype(str), stamp_ns=header["stamp_ns"].astype(np.int64),
                   schema_version=np.full(m, f"{_OWN_MAJOR}.{_OWN_MINOR}"))
    return columns, counts


def _message_columns(payloads: Sequence[bytes], cls: type[Message]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """:func:`binary_columns` message by message: plain payloads read in place, any other through
    :func:`~flexserve.bus.schema.decode` (which raises its precise :class:`SchemaError` or gives
    the message to take the fields from)."""
    layout = [(name, dtype, row, math.prod(row)) for name, dtype, row in cls.BINARY_LAYOUT]
    bytes_per_sample = sum(dtype.itemsize * per_row for _name, dtype, _row, per_row in layout)
    parts: dict[str, list[np.ndarray]] = {name: [] for name, _dtype, _row, _per_row in layout}
    header: dict[str, list] = {name: [] for name in _HEADER_FIELDS}
    counts = np.empty(len(payloads), dtype=np.int64)
    for k, payload in enumerate(payloads):
        if len(payload) < _BINARY_HEADER.size:
            raise SchemaError(f"{cls.__name__}: payload of {len(payload)} bytes is shorter than its {_BINARY_HEADER.size}-byte header")
        magic, major, minor, type_id, robot_len, n, offset, stamp_ns = _BINARY_HEADER.unpack_from(payload)
        plain = magic == BINARY_MAGIC and type_id == cls.MESSAGE_TYPE_ID and (major, minor) == (_OWN_MAJOR, _OWN_MINOR)
        if not plain or offset + n * bytes_per_sample != len(payload):
            msg = decode(payload, cls)
            for name, values in parts.items():
                values.append(getattr(msg, name))
            for name in _HEADER_FIELDS:
                header[name].append(getattr(msg, name))
            counts[k] = msg.n_samples
            continue
        for name, dtype, row, per_row in layout:
            count = n * per_row
            parts[name].append(np.frombuffer(payload, dtype, count, offset).reshape((n, *row)))
            offset += count * dtype.itemsize
        header["robot_id"].append(payload[_BINARY_HEADER.size : _BINARY_HEADER.size + robot_len].decode("ascii"))
        header["stamp_ns"].append(stamp_ns)
        header["schema_version"].append(f"{major}.{minor}")
        counts[k] = n
    columns = {name: np.concatenate(values) if values else np.zeros((0, *row), dtype)
               for (name, dtype, row), values in zip(cls.BINARY_LAYOUT, parts.values())}
    columns.update({name: np.array(values) for name, values in header.items()})
    return columns, counts
