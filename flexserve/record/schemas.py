"""MCAP schemas generated from the bus message definitions: one generic function per encoding.

The message dataclasses of :mod:`flexserve.bus.schema` (their ``SPECS``) are the only source:

* :func:`json_schema` — JSON Schema (draft 2020-12) of a message's JSON encoding, for the
  ``jsonschema`` schema encoding that Foxglove and the MCAP tools read;
* :func:`sample_json_schema` — the same for one *sample* of a batched message (every ``(n, ...)``
  array loses its leading axis), the per-sample view written beside the raw F/T batches so that
  Foxglove can plot every sample;
* :func:`binary_layout` — a machine-readable description of the little-endian binary encoding
  (:class:`~flexserve.bus.schema.WrenchBatch`), stored as the schema of the raw batch channel.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from flexserve.bus.schema import _BINARY_HEADER, BINARY_MAGIC, SCHEMA_VERSION, Message

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
#: MCAP schema encoding of the raw batches (a custom one: the data is :func:`binary_layout`)
BINARY_SCHEMA_ENCODING = "flexserve-binary"
#: MCAP message encoding of the raw batches
BINARY_MESSAGE_ENCODING = "flexserve.binary"

_DTYPE_TYPES = {"f": "number", "i": "integer", "u": "integer", "b": "boolean", "U": "string"}


def _element_schema(dtype: str) -> dict[str, Any]:
    kind = "U" if dtype == "<U" else np.dtype(dtype).kind
    if kind == "f":
        return {"type": ["number", "null"]}  # null = NaN / inf (schema.py, JSON encoding)
    return {"type": _DTYPE_TYPES[kind]}


def _array_schema(dtype: str, shape: tuple[int | str, ...]) -> dict[str, Any]:
    schema = _element_schema(dtype)
    for size in reversed(shape):
        schema = {"type": "array", "items": schema}
        if isinstance(size, int):
            schema["minItems"] = schema["maxItems"] = size
    return schema


_SCALAR_SCHEMAS: dict[str, dict[str, Any]] = {
    "int": {"type": "integer"},
    "float": {"type": ["number", "null"]},
    "bool": {"type": "boolean"},
    "str": {"type": "string"},
    "strings": {"type": "array", "items": {"type": "string"}},
    "object": {"type": "object"},
}


def _document(cls: type[Message], properties: dict[str, Any], required: list[str], title: str, description: str) -> dict[str, Any]:
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": {"message_type": {"type": "string", "const": cls.__name__}, **properties},
        "required": ["message_type", *required],
    }


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema of ``cls``'s JSON encoding (flexserve schema :data:`SCHEMA_VERSION`)."""
    properties = {}
    for spec in cls.SPECS:
        properties[spec.name] = _array_schema(spec.array.dtype, spec.array.shape) if spec.array else dict(_SCALAR_SCHEMAS[spec.kind])
    required = [s.name for s in cls.SPECS if s.required or s.name == "schema_version"]
    return _document(cls, properties, required, f"flexserve.{cls.__name__}",
                     f"{(cls.__doc__ or '').strip()}\n\nflexserve schema {SCHEMA_VERSION}.")


def _is_batched(spec: Any) -> bool:
    return spec.array is not None and spec.array.shape[:1] == ("n",)


def sample_json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema of one sample of the batched message ``cls`` (see :func:`sample_documents`)."""
    if not any(_is_batched(s) for s in cls.SPECS):
        raise ValueError(f"{cls.__name__} has no (n, ...) fields: it is not a batch")
    properties = {}
    for spec in cls.SPECS:
        if _is_batched(spec):
            properties[spec.name] = _array_schema(spec.array.dtype, spec.array.shape[1:]) if len(spec.array.shape) > 1 else _element_schema(spec.array.dtype)
        elif spec.array is not None:
            properties[spec.name] = _array_schema(spec.array.dtype, spec.array.shape)
        else:
            properties[spec.name] = dict(_SCALAR_SCHEMAS[spec.kind])
    required = [s.name for s in cls.SPECS]
    return _document(cls, properties, required, f"flexserve.{cls.__name__}.sample",
                     f"One sample of flexserve.{cls.__name__} (the batch's arrays without their leading n axis; "
                     f"the header fields repeated). flexserve schema {SCHEMA_VERSION}.")


def _sample_template(cls: type[Message]) -> tuple[list[str], str] | None:
    """printf template of one sample's batched fields (``"name":%d`` / ``%r`` per number), or None
    when a field is not a fixed-shape number array (then the JSON encoder does each sample)."""
    names, parts = [], []
    for spec in cls.SPECS:
        if not _is_batched(spec):
            continue
        row = spec.array.shape[1:]
        kind = "U" if spec.array.dtype == "<U" else np.dtype(spec.array.dtype).kind
        if kind not in "iuf" or not all(isinstance(d, int) for d in row):
            return None
        value = "%d" if kind in "iu" else "%r"  # float repr: shortest exact round trip, valid JSON when finite
        for size in reversed(row):
            value = "[" + ",".join([value] * size) + "]"
        names.append(spec.name)
        parts.append(f'"{spec.name}":{value}')
    return names, ",".join(parts)


def sample_documents(msg: Message) -> list[bytes]:
    """One compact JSON document per sample of a batched message, in the :func:`sample_json_schema` layout.

    Number-only batches (WrenchBatch) are formatted with one printf template per sample (half the
    cost of the JSON encoder; NaN and ±inf fall back to it, written as null like the bus's JSON).
    Cost: benchmarks/recorder.py.
    """
    cls = type(msg)
    n = msg.n_samples or 0
    header: dict[str, Any] = {"message_type": cls.__name__}
    columns: dict[str, np.ndarray] = {}
    for spec in cls.SPECS:
        value = getattr(msg, spec.name)
        if _is_batched(spec):
            columns[spec.name] = value
        elif spec.array is not None:
            header[spec.name] = np.where(np.isfinite(value), value, None).tolist() if value.dtype.kind == "f" else value.tolist()
        else:
            header[spec.name] = None if spec.kind == "float" and not np.isfinite(value) else list(value) if spec.kind == "strings" else value
    encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
    prefix = encoder.encode(header)[:-1]
    template = _sample_template(cls)
    finite = all(np.isfinite(v).all() for v in columns.values() if v.dtype.kind == "f")
    if template is not None and finite:
        names, body = template
        text = f"{prefix},{body}}}"
        flat = [columns[name].reshape(n, -1).tolist() for name in names]
        return [(text % tuple(x for column in flat for x in column[i])).encode() for i in range(n)]
    listed = {name: (np.where(np.isfinite(v), v, None) if v.dtype.kind == "f" else v).tolist() for name, v in columns.items()}
    return [f"{prefix},{encoder.encode({name: column[i] for name, column in listed.items()})[1:]}".encode() for i in range(n)]


def binary_layout(cls: type[Message]) -> dict[str, Any]:
    """Description of ``cls``'s binary encoding (header, then the (n, row) arrays in order)."""
    if not cls.FIXED_LAYOUT:
        raise ValueError(f"{cls.__name__} has no fixed-layout binary encoding")
    return {
        "title": f"flexserve.{cls.__name__}",
        "schema_version": SCHEMA_VERSION,
        "byte_order": "little",
        "header": {
            "struct": _BINARY_HEADER.format,
            "fields": ["magic", "schema_major", "schema_minor", "message_type_id", "robot_id_length",
                       "n", "data_offset", "stamp_ns"],
            "magic": BINARY_MAGIC.decode(),
            "message_type_id": cls.MESSAGE_TYPE_ID,
            "then": "robot_id (ASCII, robot_id_length bytes), zero padding up to data_offset (a multiple of 8)",
        },
        "arrays": [{"name": name, "dtype": dtype.str, "row_shape": list(row)} for name, dtype, row in cls.BINARY_LAYOUT],
        "description": "see flexserve/bus/schema.py, 'Binary encoding'",
    }
