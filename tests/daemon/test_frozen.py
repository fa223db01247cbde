"""The daemon's frozen-signal check: the longest run of bit-identical readings, across block edges."""

from __future__ import annotations

import numpy as np
import pytest

from flexserve.daemon.config import load_config
from flexserve.daemon.service import FROZEN_MIN_SAMPLES, Daemon

pytestmark = pytest.mark.unit


def _longest_identical_run(stream: np.ndarray) -> int:
    """Identical steps in a row, the plain way: readings equal to the one before."""
    longest = run = 0
    for same in np.all(stream[1:] == stream[:-1], axis=1):
        run = run + 1 if same else 0
        longest = max(longest, run)
    return longest


@pytest.mark.parametrize("seed", range(6))  # even: frozen stretches beyond the limit; odd: none
def test_the_check_finds_the_longest_run_whatever_the_block_edges(seed: int) -> None:
    rng = np.random.default_rng(seed)
    readings = [rng.normal(size=6)]
    for _ in range(2000):  # noise with frozen stretches of every length, some longer than the limit
        readings.append(readings[-1] if rng.random() < 0.97 - 0.9 * (seed % 2) else rng.normal(size=6))
    stream = np.array(readings)
    # blocks of 1-3 readings in half the cases, so that a frozen stretch spans many block edges
    small = np.cumsum(rng.integers(1, 4, size=len(stream)))
    edges = small[small < len(stream)] if seed < 3 else np.sort(rng.choice(np.arange(1, len(stream)), size=120, replace=False))
    daemon = Daemon(load_config())
    frozen = False
    for block in np.split(stream, edges):
        daemon._check_frozen(block)
        frozen |= daemon.period.frozen
    assert frozen == (_longest_identical_run(stream) >= FROZEN_MIN_SAMPLES)
    tail = np.all(stream[1:] == stream[:-1], axis=1)[::-1]
    assert daemon._identical_run == (len(tail) if tail.all() else int(np.argmin(tail)))
