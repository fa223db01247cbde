"""The replay's input side: a recording's robot states and F/T batches, in the daemon's processing
order, decoded window by window into columns.

Order. The daemon adds the robot states it has received to its pose buffer before it processes
each F/T block and publishes both right away, so their ``stamp_ns`` order is the order in which it
did the work. MCAP publish time = the message's ``stamp_ns`` (:mod:`.mcap_io`), so that order is
restored without decoding: messages are sorted by (stamp, robot state first) within a window that
trails the arrival order by :data:`REORDER_NS` (transport reorders far less), stable so that file
order breaks the remaining ties.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from flexserve.bus.schema import RobotState, WrenchBatch, decode
from flexserve.record.columns import binary_columns
from flexserve.record.mcap_io import Recording
from flexserve.record.truth import PlantTruth

REORDER_NS = 2_000_000_000


@dataclass(frozen=True)
class DecodedWindow:
    """A few seconds of inputs in processing order.

    is_wrench (k,): the events in order, True = the next F/T batch, False = the next RobotState message.
    robot: RobotState columns (packages concatenated) and ``robot_counts`` (messages,) packages per
    message; wrench: WrenchBatch columns (samples concatenated) and ``counts`` (batches,) samples per batch; truth: PlantTruth messages read
    meanwhile; log_end_ns: arrival time of the window's last message (progress).
    """

    is_wrench: np.ndarray
    robot: dict[str, np.ndarray]
    robot_counts: np.ndarray
    wrench: dict[str, np.ndarray]
    counts: np.ndarray
    log_end_ns: int
    truth: list[PlantTruth] = field(default_factory=list)


def decoded_windows(recording: Recording) -> Iterator[DecodedWindow]:
    """The recording's robot states and F/T batches in processing order (module docstring), decoded
    into columns window by window; PlantTruth messages are decoded as they are read.

    Chunks are read as columns (:meth:`Recording.chunk_messages`); the order is one stable numpy
    sort per window on (stamp, F/T batch after robot state)."""
    is_wrench, publish_ns, log_ns, payloads = np.zeros(0, bool), np.zeros(0, np.int64), np.zeros(0, np.int64), []
    truth: list[PlantTruth] = []
    released_to: int | None = None  # everything stamped before this log time has been released
    for chunk in recording.chunk_messages({WrenchBatch, RobotState, PlantTruth}):
        kinds = [recording.message_type(cid) for cid in chunk.channel_id.tolist()]
        truth.extend(decode(p, PlantTruth) for p, kind in zip(chunk.payloads, kinds) if kind is PlantTruth)
        inputs = np.array([kind is not PlantTruth for kind in kinds], bool)
        is_wrench = np.concatenate([is_wrench, np.array([kind is WrenchBatch for kind in kinds], bool)[inputs]])
        publish_ns = np.concatenate([publish_ns, chunk.publish_time_ns[inputs]])
        log_ns = np.concatenate([log_ns, chunk.log_time_ns[inputs]])
        payloads.extend(p for p, keep in zip(chunk.payloads, inputs.tolist()) if keep)
        if not len(log_ns):
            continue
        released_to = int(log_ns[0]) if released_to is None else released_to
        if int(log_ns[-1]) - released_to > 2 * REORDER_NS:
            cutoff = int(log_ns[-1]) - REORDER_NS
            order = _processing_order(publish_ns, is_wrench)
            split = int(np.searchsorted(publish_ns[order], cutoff, side="left"))
            yield _decoded(order[:split], is_wrench, log_ns, payloads, truth)
            rest = order[split:]
            is_wrench, publish_ns, log_ns, payloads = is_wrench[rest], publish_ns[rest], log_ns[rest], [payloads[i] for i in rest.tolist()]
            released_to, truth = cutoff, []
    yield _decoded(_processing_order(publish_ns, is_wrench), is_wrench, log_ns, payloads, truth)


def _processing_order(publish_ns: np.ndarray, is_wrench: np.ndarray) -> np.ndarray:
    """Indices in the daemon's order: by stamp, a robot state before an F/T batch of the same stamp,
    file order among the rest (a stable sort; publish ns < 2**62, so the key cannot overflow)."""
    return np.argsort(2 * publish_ns + is_wrench, kind="stable")


def _decoded(order: np.ndarray, is_wrench: np.ndarray, log_ns: np.ndarray, payloads: list[bytes],
             truth: list[PlantTruth]) -> DecodedWindow:
    """The messages ``order`` picks, in that order, decoded."""
    wrench_flags = is_wrench[order]
    picked = [payloads[i] for i in order.tolist()]
    robot, robot_counts = binary_columns([p for p, w in zip(picked, wrench_flags.tolist()) if not w], RobotState)
    wrench, counts = binary_columns([p for p, w in zip(picked, wrench_flags.tolist()) if w], WrenchBatch)
    return DecodedWindow(wrench_flags, robot, robot_counts, wrench, counts, int(log_ns[order].max()) if len(order) else 0, truth)
