"""RateWindow: the rates on the status key, measured as the daemon's loop feeds and reads them."""

from __future__ import annotations

import numpy as np
import pytest

from flexserve.daemon.service import RateWindow

pytestmark = pytest.mark.unit

RATE_HZ = 7812.0


def _fed(read_delay_s: float, seconds: float = 6.0, seed: int = 0) -> list[float]:
    """A loop that adds what arrived each ~2 ms (with stalls) and asks for the rate ``read_delay_s`` later."""
    rng = np.random.default_rng(seed)
    window, t, counted, rates = RateWindow(), 0.0, 0, []
    while t < seconds:
        t += 0.002 + (rng.exponential(0.02) if rng.random() < 0.02 else rng.uniform(0.0, 0.0005))
        arrived = int(t * RATE_HZ)
        window.add(arrived - counted, t)
        counted = arrived
        if t > 2.0:
            rates.append(window.rate_hz(t + read_delay_s))
    return rates


@pytest.mark.parametrize("read_delay_s", [0.0, 0.0013, 0.005])
def test_the_rate_is_not_lowered_by_the_time_between_the_add_and_the_status(read_delay_s: float) -> None:
    """The daemon adds a block's samples, estimates, publishes, then builds the status: the samples
    that arrived meanwhile are not counted yet, so neither is that time."""
    rates = _fed(read_delay_s)
    assert np.mean(rates) == pytest.approx(RATE_HZ, rel=2e-4)


def test_a_stopped_stream_falls_towards_zero() -> None:
    window = RateWindow()
    for k in range(1, 1001):  # 2 s at 500 adds/s
        window.add(16, k * 0.002)
    assert window.rate_hz(2.001) == pytest.approx(8000.0, rel=1e-2)
    assert window.rate_hz(2.0 + 0.5) < 0.7 * 8000.0
    assert window.rate_hz(2.0 + 10.0) < 0.1 * 8000.0
