"""Samples missing from a recorded F/T stream, counted from its ``rdt_sequence``."""

from __future__ import annotations

import numpy as np


class RdtGaps:
    """rdt_sequence advances by 1 per record within one RDT stream request and restarts (steps back)
    with the next request: a step of k > 1 means k - 1 records missing, a step <= 0 a restart."""

    def __init__(self) -> None:
        self.missing = 0
        self.restarts = 0
        self._last: int | None = None

    def add(self, rdt_sequence: np.ndarray) -> None:
        """The next records' rdt_sequence values, in stream order."""
        if not len(rdt_sequence):
            return
        sequence = np.asarray(rdt_sequence).astype(np.int64)
        previous = np.concatenate([[sequence[0] - 1 if self._last is None else self._last], sequence[:-1]])
        step = sequence - previous
        self.missing += int(np.sum(np.where(step > 1, step - 1, 0)))
        self.restarts += int(np.sum(step <= 0))
        self._last = int(sequence[-1])
