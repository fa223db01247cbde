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

from flexserve.bus.schema import RobotState, WrenchBatch
from flexserve.record.columns import binary_columns
from flexserve.record.mcap_io import RecordedMessage, Recording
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


def ordered_windows(recording: Recording, truth: list[PlantTruth]) -> Iterator[list[RecordedMessage]]:
    """Robot states and F/T batches in processing order (module docstring), window by window;
    PlantTruth messages are decoded into ``truth`` as they are read."""
    pending: list[RecordedMessage] = []
    released_to: int | None = None  # everything stamped before this log time has been released

    def key(item: RecordedMessage) -> tuple[int, bool]:
        return item.publish_time_ns, item.message_type is WrenchBatch

    for item in recording.messages({WrenchBatch, RobotState, PlantTruth}):
        if item.message_type is PlantTruth:
            truth.append(item.decode())
            continue
        pending.append(item)
        released_to = item.log_time_ns if released_to is None else released_to
        if item.log_time_ns - released_to > 2 * REORDER_NS:
            cutoff = item.log_time_ns - REORDER_NS
            pending.sort(key=key)
            split = next((i for i, m in enumerate(pending) if m.publish_time_ns >= cutoff), len(pending))
            yield pending[:split]
            pending, released_to = pending[split:], cutoff
    pending.sort(key=key)
    yield pending


def decoded_windows(recording: Recording) -> Iterator[DecodedWindow]:
    """The recording's inputs, decoded in this process."""
    truth: list[PlantTruth] = []
    for window in ordered_windows(recording, truth):
        robot, robot_counts = binary_columns([m.payload for m in window if m.message_type is RobotState], RobotState)
        wrench, counts = binary_columns([m.payload for m in window if m.message_type is WrenchBatch], WrenchBatch)
        yield DecodedWindow(np.array([m.message_type is WrenchBatch for m in window], dtype=bool), robot, robot_counts, wrench, counts,
                            window[-1].log_time_ns if window else 0, truth)
        truth = []
