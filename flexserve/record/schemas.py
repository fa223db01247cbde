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

from flexserve.bus.schema import BINARY_MAGIC, SCHEMA_VERSION, Message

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


def sample_documents(msg: Message) -> list[bytes]:
    """One compact JSON document per sample of a batched message, in the :func:`sample_json_schema` layout.

    Built from one ``tolist()`` per field (NaN and ±inf as null, as the bus's JSON encoding), so the
    per-sample cost stays a few µs (measured in benchmarks/recorder.py).
    """
    cls = type(msg)
    n = msg.n_samples or 0
    header = {"message_type": cls.__name__}
    columns: dict[str, list[Any]] = {}
    for spec in cls.SPECS:
        value = getattr(msg, spec.name)
        if _is_batched(spec):
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                columns[spec.name] = np.where(np.isfinite(value), value, None).tolist()
            else:
                columns[spec.name] = value.tolist()
        elif spec.array is not None:
            header[spec.name] = value.tolist()
        else:
            header[spec.name] = value if spec.kind != "strings" else list(value)
    prefix = json.dumps(header, separators=(",", ":"), allow_nan=False)[:-1]
    names = list(columns)
    encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
    out = []
    for i in range(n):
        body = ",".join(f'"{name}":{encoder.encode(columns[name][i])}' for name in names)
        out.append(f"{prefix},{body}}}".encode())
    return out


def binary_layout(cls: type[Message]) -> dict[str, Any]:
    """Description of ``cls``'s binary encoding (header, then the (n, row) arrays in order)."""
    if not cls.BINARY:
        raise ValueError(f"{cls.__name__} has no binary encoding")
    return {
        "title": f"flexserve.{cls.__name__}",
        "schema_version": SCHEMA_VERSION,
        "byte_order": "little",
        "header": {
            "struct": "<4sBBBBIIq",
            "fields": ["magic", "schema_major", "schema_minor", "message_type_id", "robot_id_length",
                       "n", "data_offset", "stamp_ns"],
            "magic": BINARY_MAGIC.decode(),
            "message_type_id": cls.MESSAGE_TYPE_ID,
            "then": "robot_id (ASCII, robot_id_length bytes), zero padding up to data_offset (a multiple of 8)",
        },
        "arrays": [{"name": name, "dtype": dtype.str, "row_shape": list(row)} for name, dtype, row in cls.BINARY_LAYOUT],
        "description": "see flexserve/bus/schema.py, 'Binary encoding'",
    }
