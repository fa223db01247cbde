"""Time alignment against synthetic truth: device clocks with random delays, bursts, gaps, wraps and
resets; pose interpolation against analytic motion and scipy's Slerp."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from flexserve.core.timesync import (
    ClockConfig,
    ControllerClock,
    PoseInterpolator,
    RdtClock,
    hold_increasing,
)

pytestmark = pytest.mark.unit

T0_NS = 1_765_612_800_000_000_000  # host epoch time of the first sample


def rdt_stream(rng, seconds, rate_hz, seq0, mean_delay_s=80e-6, burst_every_s=0.25, burst_s=0.004, outage=None):
    """(ft_sequence u32, arrival_ns, true host time [s]) in arrival order.

    Delays are exponential; during the first ``burst_s`` of every ``burst_every_s`` the datagrams are
    held and released together (a stalled reader or switch); ``outage`` = (start, end) loses them.
    """
    k = np.arange(int(seconds * rate_hz))
    t = k / rate_hz
    arrival = t + rng.exponential(mean_delay_s, len(k))
    phase = t % burst_every_s
    held = phase < burst_s
    arrival[held] = np.maximum(arrival[held], t[held] - phase[held] + burst_s + rng.exponential(10e-6, held.sum()))
    keep = np.ones(len(k), bool) if outage is None else ~((t > outage[0]) & (t < outage[1]))
    order = np.argsort(arrival[keep], kind="stable")
    k, t, arrival = k[keep][order], t[keep][order], arrival[keep][order]
    return (seq0 + k) % 2**32, T0_NS + np.round(arrival * 1e9).astype(np.int64), t


def feed(clock, counter, arrival_ns, block):
    out = np.empty(len(counter), np.int64)
    for s in range(0, len(counter), block):
        out[s : s + block] = clock.update(counter[s : s + block], arrival_ns[s : s + block])
    return out


def test_rdt_clock_delays_bursts_outage_and_wrap():
    rng = np.random.default_rng(3)
    true_rate = 7812.5 * (1 + 30e-6)  # 64 ppm off the nominal 7812 Hz, plus 30 ppm host clock skew
    seq, arrival_ns, t_true = rdt_stream(rng, 20.0, true_rate, seq0=2**32 - 50_000, outage=(10.0, 10.5))
    assert seq.min() < 1000 and seq.max() > 2**32 - 1000  # the counter wrapped
    clock = RdtClock(nominal_rate_hz=7812.0)
    stamps = feed(clock, seq, arrival_ns, block=16)

    error_s = (stamps - T0_NS) * 1e-9 - t_true
    settled = t_true > 0.2
    assert np.all(stamps <= arrival_ns)  # never after the arrival (delay >= 0)
    assert np.abs(error_s[settled]).max() < 10e-6  # measured ~3 µs
    assert np.percentile(np.abs(error_s[settled]), 99) < 4e-6  # measured ~1 µs
    assert np.abs(error_s).max() < 0.5e-3  # the first 0.2 s run on the nominal prior
    assert clock.fitted and clock.resets == 0
    assert abs(clock.rate_hz / true_rate - 1) < 1e-5  # brief: 0.1 %; measured ~1e-9
    true_delay = (arrival_ns - T0_NS) * 1e-9 - t_true
    for percentile, jitter_ns in zip((50, 99), clock.jitter_ns(50, 99)):
        expected = np.percentile(true_delay[-8192:], percentile)
        assert jitter_ns * 1e-9 == pytest.approx(expected, abs=5e-6)


def test_rdt_clock_bridges_silence_and_restarts_on_sensor_reset():
    rng = np.random.default_rng(5)
    rate = 7812.0
    seq_a, arrival_a, t_a = rdt_stream(rng, 3.0, rate, seq0=123_456)
    # 2 s of silence with the counter running on: a gap, not a reset
    seq_b, arrival_b, t_b = rdt_stream(rng, 3.0, rate, seq0=123_456 + int(5.0 * rate))
    arrival_b += 5_000_000_000
    t_b = t_b + 5.0
    # sensor power cycle: 10 s off, counter restarts at 0
    seq_c, arrival_c, t_c = rdt_stream(rng, 3.0, rate, seq0=0)
    arrival_c += 18_000_000_000
    t_c = t_c + 18.0
    clock = RdtClock(nominal_rate_hz=rate)
    stamps_ab = feed(clock, np.concatenate([seq_a, seq_b]), np.concatenate([arrival_a, arrival_b]), block=32)
    assert clock.resets == 0
    error_ab = (stamps_ab - T0_NS) * 1e-9 - np.concatenate([t_a, t_b])
    assert np.abs(error_ab[np.concatenate([t_a, t_b]) > 0.2]).max() < 10e-6
    stamps_c = feed(clock, seq_c, arrival_c, block=32)
    assert clock.resets == 1
    error_c = (stamps_c - T0_NS) * 1e-9 - t_c
    assert np.all(stamps_c <= arrival_c)
    assert np.abs(error_c).max() < 0.5e-3 and np.abs(error_c[t_c > 18.2]).max() < 10e-6
    assert clock.offset_ns == pytest.approx(T0_NS + 18e9, abs=20e3)  # counter 0 of the new epoch


def test_rdt_clock_learns_a_rate_far_from_the_prior():
    """An older manual gives 7000 Hz for the internal counter: the fit must not depend on the 7812 Hz prior."""
    rng = np.random.default_rng(6)
    seq, arrival_ns, t_true = rdt_stream(rng, 4.0, 7000.0, seq0=42)
    clock = RdtClock(nominal_rate_hz=7812.0)
    stamps = feed(clock, seq, arrival_ns, block=16)
    error_s = (stamps - T0_NS) * 1e-9 - t_true
    assert clock.resets == 0 and clock.fitted
    assert abs(clock.rate_hz / 7000.0 - 1) < 1e-5
    assert np.abs(error_s[t_true > 1.0]).max() < 10e-6
    assert np.all(stamps <= arrival_ns)


def test_rdt_sequence_restart_after_a_short_stream_is_a_reset():
    """rdt_sequence restarts at 1 with each request: even 0.3 s in, that is a new epoch, not a late burst."""
    rng = np.random.default_rng(7)
    seq_a, arrival_a, t_a = rdt_stream(rng, 0.3, 1000.0, seq0=1, burst_s=0.0)
    seq_b, arrival_b, t_b = rdt_stream(rng, 0.3, 1000.0, seq0=1, burst_s=0.0)
    arrival_b += 400_000_000  # re-requested 0.1 s after the last record of the first stream
    clock = RdtClock(nominal_rate_hz=1000.0)
    stamps = feed(clock, np.concatenate([seq_a, seq_b]), np.concatenate([arrival_a, arrival_b]), block=4)
    assert clock.resets == 1
    error_s = (stamps - T0_NS) * 1e-9 - np.concatenate([t_a, t_b + 0.4])
    assert np.abs(error_s).max() < 0.5e-3  # the first delays of each epoch, never the 0.3 s rewind


def test_rdt_clock_duplicates_and_reordering_keep_times():
    clock = RdtClock(nominal_rate_hz=1000.0)
    seq = np.array([10, 11, 13, 12, 13, 14], dtype=np.uint32)  # 12 late, 13 duplicated
    arrival = T0_NS + np.array([0, 1, 3, 3, 3, 4]) * 1_000_000 + 50_000
    stamps = clock.update(seq, arrival)
    assert stamps[2] == stamps[4] and stamps[3] < stamps[2]
    assert np.all(np.diff(stamps[[0, 1, 3, 2, 5]]) == 1_000_000)  # nominal period before a fit
    assert np.all(stamps <= arrival)


def test_controller_clock_skew_bursts_and_reboot():
    rng = np.random.default_rng(4)
    skew = 1 + 20e-6  # host seconds per controller second
    k = np.arange(500 * 20)
    timestamp_s = 1234.5 + k * 0.002
    t_true = (timestamp_s - timestamp_s[0]) * skew
    arrival = t_true + rng.exponential(150e-6, len(k))
    phase = t_true % 1.0
    stalled = (phase > 0.5) & (phase < 0.506)  # reader stalled 6 ms once a second: packages burst
    arrival[stalled] = t_true[stalled] - phase[stalled] + 0.506 + rng.exponential(5e-6, stalled.sum())
    arrival_ns = T0_NS + np.round(arrival * 1e9).astype(np.int64)
    clock = ControllerClock()
    stamps = feed(clock, timestamp_s, arrival_ns, block=3)
    error_s = (stamps - T0_NS) * 1e-9 - t_true
    assert np.all(stamps <= arrival_ns)
    assert np.abs(error_s[t_true > 1.0]).max() < 5e-6  # measured ~0.7 µs
    assert np.abs(error_s).max() < 0.3e-3
    assert clock.rate_hz == pytest.approx(1 / skew, abs=1e-6)
    assert clock.offset_ns == pytest.approx(T0_NS - 1234.5 * skew * 1e9, abs=200e3)  # host time of timestamp 0

    # controller reboot: 40 s later its timestamp restarts near 0
    reboot_ts = 0.01 + np.arange(1000) * 0.002
    reboot_true = t_true[-1] + 40.0 + (reboot_ts - reboot_ts[0])
    reboot_arrival = T0_NS + np.round((reboot_true + rng.exponential(150e-6, 1000)) * 1e9).astype(np.int64)
    reboot_stamps = feed(clock, reboot_ts, reboot_arrival, block=3)
    assert clock.resets == 1
    reboot_error = (reboot_stamps - T0_NS) * 1e-9 - reboot_true
    assert np.abs(reboot_error).max() < 1e-3 and np.abs(reboot_error[-500:]).max() < 50e-6


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"nominal_rate_hz": 0.0}, "nominal_rate_hz"),
        ({"bin_s": -1.0}, "bin_s"),
        ({"window_s": 0.05}, "window_s"),
        ({"counter_bits": 16}, "counter_bits"),
        ({"jitter_samples": 0}, "jitter_samples"),
    ],
)
def test_clock_config_errors_name_the_field(kwargs, name):
    with pytest.raises(ValueError, match=name):
        ClockConfig(**({"nominal_rate_hz": 7812.0} | kwargs))


def test_clock_input_shapes_checked():
    with pytest.raises(ValueError, match="counter"):
        RdtClock().update(np.arange(3), np.arange(4))


# ---- pose interpolation ---------------------------------------------------------------------

AXIS = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
OMEGA = 0.8  # rad/s about AXIS (base frame)
VELOCITY = np.array([0.05, -0.02, 0.01])  # m/s
R0 = Rotation.from_rotvec([0.3, -2.8, 0.4])
P0 = np.array([0.4, -0.1, 0.3])


def analytic_motion(t_s):
    """TCP translating at constant velocity while rotating at constant rate about a fixed base axis."""
    rotation = Rotation.from_rotvec(np.outer(OMEGA * t_s, AXIS)) * R0
    position = P0 + np.outer(t_s, VELOCITY)
    speed = np.tile(np.r_[VELOCITY, OMEGA * AXIS], (len(t_s), 1))
    return np.hstack([position, rotation.as_rotvec()]), speed


def robot_states(seconds=1.0, seed=0):
    rng = np.random.default_rng(seed)
    jittered_s = np.arange(0, seconds, 0.002) + rng.uniform(-50e-6, 50e-6, round(seconds / 0.002))
    stamps = T0_NS + np.round(jittered_s * 1e9).astype(np.int64)
    t_s = (stamps - T0_NS) * 1e-9
    pose, speed = analytic_motion(t_s)
    return t_s, stamps, pose, speed


def angle_between(a: Rotation, b: Rotation) -> np.ndarray:
    return np.linalg.norm((a.inv() * b).as_rotvec(), axis=-1)


def test_slerp_matches_analytic_rotation_about_a_fixed_axis():
    _, stamps, pose, speed = robot_states()
    interpolator = PoseInterpolator()
    assert interpolator.add(stamps, pose, speed) == len(stamps)
    query_s = np.random.default_rng(1).uniform(0.001, 0.99, 2000)
    query_ns = T0_NS + np.round(query_s * 1e9).astype(np.int64)
    result = interpolator.interpolate(query_ns)
    true_pose, true_speed = analytic_motion((query_ns - T0_NS) * 1e-9)
    assert result.valid.all() and not result.extrapolated.any()
    assert angle_between(result.rotation_base, Rotation.from_rotvec(true_pose[:, 3:])).max() < 1e-9
    assert np.abs(result.position_base - true_pose[:, :3]).max() < 1e-9
    assert np.abs(np.hstack([result.linear_velocity_base, result.angular_velocity_base]) - true_speed).max() < 1e-12
    assert np.allclose(Rotation.from_rotvec(result.tcp_pose_base[:, 3:]).as_quat(), result.rotation_base.as_quat())


def test_slerp_matches_scipy_for_arbitrary_rotations():
    rng = np.random.default_rng(2)
    stamps = T0_NS + np.cumsum(rng.integers(1_500_000, 2_500_000, 50))
    rotations = Rotation.random(50, random_state=3)
    pose = np.hstack([rng.normal(size=(50, 3)), rotations.as_rotvec()])
    interpolator = PoseInterpolator(max_gap_s=0.01)
    interpolator.add(stamps, pose, np.zeros((50, 6)))
    query = rng.integers(stamps[0], stamps[-1], 500)
    reference = Slerp((stamps - stamps[0]) * 1e-9, rotations)((query - stamps[0]) * 1e-9)
    assert angle_between(interpolator.interpolate(query).rotation_base, reference).max() < 1e-9


def test_short_extrapolation_uses_the_twist_and_stale_queries_are_flagged():
    _, stamps, pose, speed = robot_states(seconds=0.2)
    interpolator = PoseInterpolator(max_gap_s=0.02, max_extrapolation_s=0.006)
    interpolator.add(stamps, pose, speed)
    newest = stamps[-1]
    query = np.array([newest + 3_000_000, newest + 7_000_000, stamps[0] - 1_000_000, newest])
    result = interpolator.interpolate(query)
    assert result.valid.tolist() == [True, False, False, True]
    assert result.extrapolated.tolist() == [True, False, False, False]
    true_pose, _ = analytic_motion((query[:1] - T0_NS) * 1e-9)
    assert np.abs(result.position_base[0] - true_pose[0, :3]).max() < 1e-12  # constant twist: exact
    assert angle_between(result.rotation_base[0], Rotation.from_rotvec(true_pose[0, 3:])) < 1e-12
    assert np.allclose(result.position_base[1], pose[-1, :3])  # stale: holds the newest, flagged invalid
    assert np.allclose(result.position_base[2], pose[0, :3])


def test_gap_in_robot_stream_is_not_interpolated_across():
    t_s, stamps, pose, speed = robot_states(seconds=0.4)
    lost = (t_s > 0.1) & (t_s < 0.15)  # 50 ms without RTDE packages
    interpolator = PoseInterpolator(max_gap_s=0.02)
    interpolator.add(stamps[~lost], pose[~lost], speed[~lost])
    query = T0_NS + np.array([0.05, 0.12, 0.3]) * 1e9
    assert interpolator.interpolate(query.astype(np.int64)).valid.tolist() == [True, False, True]


def test_buffer_rejects_old_states_and_keeps_capacity():
    _, stamps, pose, speed = robot_states(seconds=0.1)
    interpolator = PoseInterpolator(capacity=20)
    empty = interpolator.interpolate(stamps[:2])
    assert not empty.valid.any() and np.isnan(empty.position_base).all() and interpolator.span_ns is None
    interpolator.add(stamps[:30], pose[:30], speed[:30])
    assert interpolator.span_ns == (stamps[10], stamps[29])
    assert interpolator.add(stamps[[5, 29, 30]], pose[[5, 29, 30]], speed[[5, 29, 30]]) == 1
    assert interpolator.rejected == 2
    with pytest.raises(ValueError, match="tcp_pose_base"):
        interpolator.add(stamps[:3], pose[:2], speed[:3])


def test_rdt_clock_at_a_lower_output_rate_counts_internal_ticks():
    """At a 1953 Hz RDT output rate ft_sequence still advances at the 7812 Hz internal rate (4 ticks a
    record): the clock's nominal rate is the tick rate, and the records come out 0.512 ms apart."""
    rng = np.random.default_rng(8)
    seq, arrival_ns, t_true = rdt_stream(rng, 2.0, 7812.0, seq0=5)
    every_fourth = slice(None, None, 4)
    clock = RdtClock(nominal_rate_hz=7812.0)
    stamps = feed(clock, seq[every_fourth], arrival_ns[every_fourth], block=4)
    error_s = (stamps - T0_NS) * 1e-9 - t_true[every_fourth]
    assert clock.resets == 0
    assert np.median(np.diff(stamps)) == pytest.approx(4e9 / 7812.0, rel=1e-4)
    assert np.abs(error_s[t_true[every_fourth] > 1.0]).max() < 10e-6


def test_hold_increasing_moves_times_forward_by_at_least_the_step():
    """A fit that jumps back 3 ms inside a block: every later time is held one step after the one
    before (no two samples share a time) until the fit is ahead again; the first follows last_ns."""
    period = 500_000
    fitted = T0_NS + period * np.arange(12, dtype=np.int64)
    fitted[4:] -= 3_000_000
    held = hold_increasing(fitted, last_ns=T0_NS - period, min_step_ns=period // 2)
    assert np.all(np.diff(held) >= period // 2)
    assert np.all(held >= fitted) and held[0] == fitted[0]
    np.testing.assert_array_equal(held[:4], fitted[:4])
    np.testing.assert_array_equal(held[4:], held[3] + (period // 2) * np.arange(1, 9))  # still behind the held line
    again = hold_increasing(fitted[:2], last_ns=int(fitted[1]), min_step_ns=period // 2)
    np.testing.assert_array_equal(again, fitted[1] + (period // 2) * np.array([1, 2]))
    assert hold_increasing(np.zeros(0, np.int64), 0, 1).shape == (0,)


def test_buffer_keeps_the_newest_states_over_many_appends():
    """The buffer appends into twice its capacity and moves the newest states to the front when full:
    over batches of every size (some with old or non-finite states) it holds exactly the newest
    ``capacity`` accepted states, in order."""
    rng = np.random.default_rng(4)
    interpolator = PoseInterpolator(capacity=20)
    accepted_stamps: list[int] = []
    accepted_positions: list[np.ndarray] = []
    stamp = 0
    for _ in range(500):
        m = int(rng.integers(1, 30))
        stamps = stamp + np.cumsum(rng.integers(-2, 10, m))
        stamp = int(stamps.max())
        pose, speed = rng.normal(size=(m, 6)), rng.normal(size=(m, 6))
        if rng.random() < 0.1:
            pose[rng.integers(m), 2] = np.nan
        newest = accepted_stamps[-1] if accepted_stamps else -(2**62)
        expected = 0
        for i in range(m):  # newer than every state before it (kept or not), and finite
            if stamps[i] > max([newest, *stamps[:i].tolist()]) and np.isfinite(pose[i]).all():
                accepted_stamps.append(int(stamps[i]))
                accepted_positions.append(pose[i, :3])
                expected += 1
        assert interpolator.add(stamps, pose, speed) == expected
        accepted_stamps, accepted_positions = accepted_stamps[-20:], accepted_positions[-20:]
        assert interpolator.span_ns == (accepted_stamps[0], accepted_stamps[-1])
        position = interpolator.interpolate(np.array(accepted_stamps, dtype=np.int64)).position_base
        np.testing.assert_allclose(position, np.array(accepted_positions), rtol=0, atol=1e-12)
