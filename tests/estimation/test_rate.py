"""The filtered derivative behind the differentiated contact velocity (eq. 23 as the rate of eq. 21)."""

import numpy as np
import pytest

from flexserve.estimation.rate import FilteredRate

pytestmark = pytest.mark.unit

DT = 0.002


def _ramp(n, velocity=(0.012, -0.003, 0.0), start=0.0):
    t = start + np.arange(n) * DT
    return t, np.outer(t, velocity) + np.array([0.4, 0.1, 0.2])


def test_a_constant_velocity_is_exact_and_the_first_sample_is_not_ready():
    rate, ready = FilteredRate(0.005, DT).update(*_ramp(50), np.zeros(50, bool))
    assert not ready[0] and ready[1:].all()
    np.testing.assert_allclose(rate[1:], np.tile([0.012, -0.003, 0.0], (49, 1)), atol=1e-12)


def test_blocks_continue_the_stream_as_one_call_does():
    t, x = _ramp(60)
    x[:, 0] += 1e-3 * np.sin(40 * t)  # not a ramp: the filter's state matters
    whole, _ = FilteredRate(0.005, DT).update(t, x, np.zeros(60, bool))
    split = FilteredRate(0.005, DT)
    parts = [split.update(t[a:b], x[a:b], np.zeros(b - a, bool))[0] for a, b in ((0, 7), (7, 8), (8, 8), (8, 60))]
    np.testing.assert_allclose(np.concatenate(parts), whole, atol=1e-15)


def test_noise_on_the_value_is_divided_by_about_tau():
    rng = np.random.default_rng(3)
    t = np.arange(20000) * DT
    noise = 1e-6 * rng.standard_normal((20000, 3))
    rate, _ = FilteredRate(0.005, DT).update(t, noise, np.zeros(20000, bool))
    assert 0.5e-6 / 0.005 < rate[10:].std() < 1.5e-6 / 0.005


def test_uneven_spacing_uses_the_stamps():
    t = np.cumsum(np.r_[0.0, np.tile([0.00192, 0.00205], 30)])
    x = np.outer(t, [0.01, 0.0, 0.0])
    rate, _ = FilteredRate(0.005, DT).update(t, x, np.zeros(t.shape[0], bool))
    np.testing.assert_allclose(rate[1:, 0], 0.01, rtol=1e-9)


def test_a_restart_or_a_bad_sample_starts_again_without_a_spike():
    t, x = _ramp(40)
    x[20:] += 0.05  # the pose jumps (e.g. after a stale stream), flagged at sample 20
    restart = np.zeros(40, bool)
    restart[20] = True
    x[30] = np.nan
    rate, ready = FilteredRate(0.005, DT).update(t, x, restart)
    assert not ready[[0, 20, 30, 31]].any() and ready[[1, 19, 21, 29, 32]].all()
    np.testing.assert_allclose(rate[ready], np.tile([0.012, -0.003, 0.0], (int(ready.sum()), 1)), atol=1e-12)
    assert np.all(rate[~ready] == 0.0)


def test_a_time_step_that_does_not_advance_restarts():
    t, x = _ramp(10)
    t[5] = t[4]
    rate, ready = FilteredRate(0.005, DT).update(t, x, np.zeros(10, bool))
    assert not ready[5] and ready[6:].all() and np.isfinite(rate).all()


@pytest.mark.parametrize("key, value", [("time_constant_s", 0.0), ("sample_time_s", float("nan")), ("time_constant_s", True)])
def test_settings_are_checked_by_name(key, value):
    kwargs = {"time_constant_s": 0.005, "sample_time_s": DT, key: value}
    with pytest.raises(ValueError, match=key):
        FilteredRate(**kwargs)


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="FilteredRate.update"):
        FilteredRate(0.005, DT).update(np.zeros(3), np.zeros((4, 3)), np.zeros(3, bool))
