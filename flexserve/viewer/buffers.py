"""The plots' memory: a fixed-size ring of time-stamped rows, oldest rows overwritten.

Filled by the update loop from the drained subscriptions (the newest-wins hand-over itself is
Zenoh's RingChannel, see :mod:`flexserve.viewer.app`); locked so that another thread may read it.
"""

from __future__ import annotations

import threading

import numpy as np


class History:
    """Ring buffer of ``capacity`` rows: a time [s since the epoch] and ``width`` float values."""

    def __init__(self, capacity: int, width: int) -> None:
        if capacity < 1 or width < 1:
            raise ValueError(f"History: capacity = {capacity}, width = {width}; both must be >= 1")
        self._lock = threading.Lock()
        self._time_s = np.zeros(capacity)
        self._values = np.zeros((capacity, width))
        self._count = 0  # rows ever appended
        self.width = width

    @property
    def capacity(self) -> int:
        return self._time_s.shape[0]

    def extend(self, time_s: np.ndarray, values: np.ndarray) -> None:
        """Append rows (n,) and (n, width); only the newest ``capacity`` are kept."""
        time_s = np.asarray(time_s, dtype=float).reshape(-1)
        values = np.asarray(values, dtype=float).reshape(len(time_s), self.width)
        capacity = self.capacity
        if len(time_s) > capacity:
            skipped = len(time_s) - capacity
            time_s, values = time_s[skipped:], values[skipped:]
        else:
            skipped = 0
        with self._lock:
            index = (self._count + skipped + np.arange(len(time_s))) % capacity
            self._time_s[index] = time_s
            self._values[index] = values
            self._count += skipped + len(time_s)

    def between(self, start_s: float, end_s: float = np.inf, max_rows: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the rows with ``start_s <= time <= end_s``, oldest first; at most ``max_rows`` of
        them, evenly strided and always ending at the newest row picked (a plot of the whole window)."""
        with self._lock:
            kept = min(self._count, self.capacity)
            order = (self._count - kept + np.arange(kept)) % self.capacity
            time_s, values = self._time_s[order], self._values[order]
        first = int(np.searchsorted(time_s, start_s, side="left"))
        last = int(np.searchsorted(time_s, end_s, side="right"))
        time_s, values = time_s[first:last], values[first:last]
        if max_rows is not None and len(time_s) > max_rows:
            stride = -(-len(time_s) // max_rows)
            pick = np.arange(len(time_s) - 1, -1, -stride)[::-1]
            time_s, values = time_s[pick], values[pick]
        return time_s, values
