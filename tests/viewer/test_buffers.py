"""The plot history ring: keeps the newest rows, in time order, and decimates to a plot's width."""

from __future__ import annotations

import numpy as np
import pytest

from flexserve.viewer.buffers import History

pytestmark = pytest.mark.unit


def test_ring_keeps_the_newest_rows_in_order() -> None:
    history = History(capacity=5, width=2)
    for start in range(0, 12, 3):  # 12 rows in blocks of 3: the last 5 are kept
        t = np.arange(start, start + 3, dtype=float)
        history.extend(t, np.column_stack([t, -t]))
    time_s, values = history.between(-np.inf)
    np.testing.assert_array_equal(time_s, [7, 8, 9, 10, 11])
    np.testing.assert_array_equal(values[:, 1], -time_s)
    np.testing.assert_array_equal(history.between(9.0)[0], [9, 10, 11])
    history.extend(np.arange(20.0, 28.0), np.zeros((8, 2)))  # a block larger than the ring
    np.testing.assert_array_equal(history.between(-np.inf)[0], np.arange(23.0, 28.0))


def test_decimation_spans_the_window_and_ends_at_the_newest_row() -> None:
    history = History(capacity=1000, width=1)
    history.extend(np.arange(1000.0), np.arange(1000.0)[:, None])
    time_s, values = history.between(100.0, max_rows=90)
    assert len(time_s) <= 90 and time_s[-1] == 999.0 and time_s[0] < 112.0
    assert np.all(np.diff(time_s) == np.diff(time_s)[0])  # evenly strided
    np.testing.assert_array_equal(values[:, 0], time_s)


def test_empty_and_invalid() -> None:
    history = History(capacity=3, width=1)
    assert history.between(0.0)[0].shape == (0,)
    with pytest.raises(ValueError, match="capacity = 0"):
        History(capacity=0, width=1)


def test_between_ends_the_window_before_the_newest_row() -> None:
    history = History(100, 1)
    history.extend(np.arange(50.0), np.arange(50.0)[:, None])
    time_s, values = history.between(10.0, 20.0)
    np.testing.assert_array_equal(time_s, np.arange(10.0, 21.0))
    np.testing.assert_array_equal(values[:, 0], time_s)
