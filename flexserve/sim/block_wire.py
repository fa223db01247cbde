"""The plant process's wire format: one :class:`~flexserve.sim.plant.PlantBlock` and its progress
counters as one flat message, instead of a pickled tuple of dataclasses.

A message is a fixed header followed by the block's samples as records of one numpy structured
dtype (one record per sample, every :class:`PlantBlock` field a field of the record, in
declaration order; float64 and uint32 little-endian, bool one byte; ``align=True``, so each
record is padded to a multiple of 8 bytes). Header, little-endian, :data:`HEADER`:

====== ======= =====================================================================
offset type    field
====== ======= =====================================================================
0      4 bytes kind: ``b"BLK1"`` (a block follows) or ``b"FAIL"`` (UTF-8 text follows)
4      uint32  n: samples in the block (0 for FAIL)
8      uint32  n_dof: beam coordinates per plane, 2N (sizes the q and qdot fields)
12     4 bytes padding
16     float64 t0_monotonic_s: when plant time 0 was (``time.monotonic()``) [s]
24     int64   samples: samples made so far
32     float64 time_s: plant time of the newest sample [s]
40     float64 late_s: > 0: the block's first sample was due this long before it was ready [s]
48     int64   axial_clips
56     int64   unconverged_blocks
64     int64   watchdog_trips
====== ======= =====================================================================

The child fills one preallocated buffer per block (:class:`BlockEncoder`) and sends it with
``Connection.send_bytes``; the parent decodes the received bytes into read-only views
(:func:`decode`), one copy in the kernel's pipe and none in Python. Decoding checks the kind and
that the size matches n and n_dof, and says which does not.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass, fields

import numpy as np

from flexserve.sim.plant import PlantBlock

HEADER = struct.Struct("<4sII4xdqddqqq")
BLOCK_KIND = b"BLK1"
FAILURE_KIND = b"FAIL"

#: Per-sample shape and type of each PlantBlock field; ``None`` in a shape is n_dof (2N).
_FIELDS: dict[str, tuple[str, tuple[int | None, ...]]] = {
    "time_s": ("<f8", ()),
    "tcp_position_m": ("<f8", (3,)),
    "tcp_rotvec": ("<f8", (3,)),
    "tcp_velocity_m_s": ("<f8", (3,)),
    "tcp_angular_velocity_rad_s": ("<f8", (3,)),
    "q": ("<f8", (2, None)),
    "qdot": ("<f8", (2, None)),
    "tip_world_m": ("<f8", (3,)),
    "contact_point_world_m": ("<f8", (3,)),
    "normal_world": ("<f8", (3,)),
    "penetration_m": ("<f8", ()),
    "in_contact": ("?", ()),
    "tip_force_world_N": ("<f8", (3,)),
    "tip_force_nozzle_N": ("<f8", (3,)),
    "axial_clipped": ("?", ()),
    "root_reaction": ("<f8", (2, 2)),
    "wrench_true_sensor": ("<f8", (6,)),
    "wrench_sensor": ("<f8", (6,)),
    "status": ("<u4", ()),
}
assert tuple(_FIELDS) == tuple(f.name for f in fields(PlantBlock)), "block_wire: PlantBlock's fields changed"


@dataclass(frozen=True)
class PlantProgress:
    """The plant's counters after one block, and whether that block was late (the header's fields)."""

    t0_monotonic_s: float  # when plant time 0 was (``time.monotonic()``, any process of the host) [s]
    samples: int  # samples made so far
    time_s: float  # plant time of the newest sample [s]
    late_s: float  # > 0: the block's first sample was due this long before it was ready [s]
    axial_clips: int
    unconverged_blocks: int
    watchdog_trips: int


@functools.lru_cache(maxsize=8)
def record_dtype(n_dof: int) -> np.dtype:
    """The structured dtype of one sample for beams of ``n_dof`` (2N) coordinates per plane (kept
    per n_dof: building it costs more than decoding a block)."""
    if not 1 <= n_dof <= 4096:
        raise ValueError(f"block_wire: n_dof = {n_dof!r}, must be in 1..4096")
    return np.dtype(
        [(name, kind, tuple(n_dof if d is None else d for d in shape)) for name, (kind, shape) in _FIELDS.items()],
        align=True,
    )


class BlockEncoder:
    """Encodes blocks of exactly ``samples`` samples into one reused buffer (the child's side)."""

    def __init__(self, samples: int, n_dof: int) -> None:
        if samples < 1:
            raise ValueError(f"BlockEncoder: samples = {samples!r}, must be >= 1")
        self._dtype = record_dtype(n_dof)
        self._n, self._n_dof = samples, n_dof
        self.buffer = bytearray(HEADER.size + samples * self._dtype.itemsize)
        self._records = np.frombuffer(self.buffer, dtype=self._dtype, count=samples, offset=HEADER.size)

    def encode(self, block: PlantBlock, progress: PlantProgress) -> memoryview:
        """The message of ``block`` (a view of the reused buffer: send it before the next call)."""
        if len(block) != self._n:
            raise ValueError(f"BlockEncoder.encode: block of {len(block)} samples, the encoder's is {self._n}")
        records = self._records
        for name in _FIELDS:
            records[name] = getattr(block, name)
        HEADER.pack_into(self.buffer, 0, BLOCK_KIND, self._n, self._n_dof, progress.t0_monotonic_s, progress.samples,
                         progress.time_s, progress.late_s, progress.axial_clips, progress.unconverged_blocks,
                         progress.watchdog_trips)  # fmt: skip
        return memoryview(self.buffer)


def encode_failure(text: str) -> bytes:
    """The message that says the plant raised, with its traceback ``text``."""
    return HEADER.pack(FAILURE_KIND, 0, 0, 0.0, 0, 0.0, 0.0, 0, 0, 0) + text.encode("utf-8", errors="replace")


def decode(message: bytes) -> tuple[PlantBlock, PlantProgress] | str:
    """(block of read-only views into ``message``, progress), or the failure text of a FAIL message.

    ValueError naming the header field when the message is not one of ours (kind, n, n_dof, size).
    """
    if len(message) < HEADER.size:
        raise ValueError(f"block_wire: message of {len(message)} bytes, shorter than the {HEADER.size}-byte header")
    kind, n, n_dof, *counters = HEADER.unpack_from(message)
    if kind == FAILURE_KIND:
        return bytes(message[HEADER.size :]).decode("utf-8", errors="replace")
    if kind != BLOCK_KIND:
        raise ValueError(f"block_wire: kind = {kind!r}, must be {BLOCK_KIND!r} or {FAILURE_KIND!r}")
    if n < 1:
        raise ValueError(f"block_wire: n = {n}, a block has >= 1 sample")
    dtype = record_dtype(n_dof)
    if len(message) != HEADER.size + n * dtype.itemsize:
        raise ValueError(
            f"block_wire: {len(message)} bytes, but n = {n} samples of n_dof = {n_dof} take "
            f"{HEADER.size + n * dtype.itemsize}"
        )
    records = np.frombuffer(message, dtype=dtype, count=n, offset=HEADER.size)
    block = PlantBlock(**{name: records[name] for name in _FIELDS})
    return block, PlantProgress(*counters)
