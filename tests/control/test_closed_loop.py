"""Closed loop offline at 500 Hz: plant (CommandedTwist, 7812 Hz, one estimation window per cycle) →
estimation pipeline → controller → input registers with the watchdog counter → RegisterExecutor → plant.

Bounds stated here, judged against the plant's truth (true normal force along the true normal):
on the 20 deg plane and on the membrane's 20-40 deg slope, with the live loop's 14 ms transport delay
(and on the plane with twice that), after 0.5 s of settling, RMS force error
< 0.3 N at a 2 N set point (max < 0.5 N), path (cross-track) error < 0.3 mm. Lift-off over a 2 mm
step down and re-contact (RMS < 0.3 N again 0.4 s later); a 0.5 mm step up (an obstacle) drives the
force past the 6 N limit and stops the robot; a stale robot stream, stalled estimates and a lost
watchdog each stop it.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from flexserve.experiments.closed_loop import LIVE_DELAY_CYCLES, ClosedLoop, LoopConfig, commanded_twist_above
from flexserve.experiments.control_experiment import closed_loop_experiment
from flexserve.control.reference import PathReference
from flexserve.estimation.surfaces import angle_between_deg
from flexserve.sim.plant import PlantConfig
from flexserve.sim.sensor import SensorNoise

pytestmark = pytest.mark.experiment

X0 = 0.45
STEP_UP_M = 0.0005
STEP_DOWN_M = 0.002
X_STEP_UP = X0 - 0.004  # the surface is STEP_UP_M higher for x below this
X_STEP_DOWN = X0 + 0.004  # and STEP_DOWN_M lower for x above this
RATE = 500


class SteppedFloor:
    """Horizontal floor z = 0 between a 0.5 mm step up (x < X_STEP_UP) and a 2 mm step down (x > X_STEP_DOWN)."""

    def height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        x = np.asarray(x_m, dtype=float) + 0.0 * np.asarray(y_m, dtype=float)
        return np.where(x < X_STEP_UP, STEP_UP_M, np.where(x > X_STEP_DOWN, -STEP_DOWN_M, 0.0))

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        shape = np.broadcast_shapes(np.shape(x_m), np.shape(y_m))
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), shape + (3,)).copy()


@pytest.fixture(scope="module")
def settled() -> ClosedLoop:
    """Pressing 2 N on the floor between the steps, at rest (a 1 mm path at 1 mm/s), 0.3 s after contact."""
    reference = PathReference.line((X0, 0.0, 0.0), (X0 + 0.001, 0.0, 0.0), speed_m_s=0.001)
    loop = ClosedLoop(commanded_twist_above(SteppedFloor(), (X0, 0.0), 0.0003), reference, LoopConfig())
    loop.run(0.15)  # 0.3 mm at the 3 mm/s approach speed
    assert loop.trace().true_in_contact[-1], "no contact after 0.15 s"
    loop.run(0.3)
    trace = loop.trace()
    assert abs(trace.true_normal_force_N[-1] - 2.0) < 0.2 and all(trace.active[-100:])
    return loop


def follow(loop: ClosedLoop, end_x: float, speed: float = 0.012) -> int:
    """Give the loop a straight path from the tip to ``end_x``; returns the cycle it starts at."""
    tip = loop.trace().tip_m[-1]
    loop.controller.set_reference(PathReference.line((tip[0], 0.0, 0.0), (end_x, 0.0, 0.0), speed_m_s=speed))
    return loop.cycles


def test_lift_off_over_a_step_and_re_contact(settled: ClosedLoop) -> None:
    loop = copy.deepcopy(settled)
    start = follow(loop, X_STEP_DOWN + 0.008)
    loop.run(1.6)
    trace = loop.trace()
    after = slice(start, None)
    contact, modes = trace.true_in_contact[after], np.array(trace.mode[after])
    lost = np.flatnonzero(~contact)
    assert lost.size > 10, "the tip never left the surface"
    regained = lost[-1] + 1
    assert regained < contact.size - RATE // 2, "no re-contact"
    assert trace.tip_m[after][lost[0], 0] > X_STEP_DOWN - 0.0005  # it left at the edge
    assert "approach" in modes[lost[0]:regained + 1]  # the controller approached again
    speed_in = -loop.trace().executed_twist[after][regained - 5:regained + 5, 2]
    assert np.all(np.abs(np.diff(speed_in)) < 2e-3)  # and met the surface without a jump (bumpless)
    assert all(trace.active[after]), [r for r in trace.stop_reason if r]
    settled_again = slice(start + regained + int(0.4 * RATE), None)
    error = trace.true_normal_force_N[settled_again] - 2.0
    assert np.sqrt(np.mean(error**2)) < 0.3 and np.max(np.abs(error)) < 0.5
    assert trace.tip_m[-1, 2] == pytest.approx(-STEP_DOWN_M, abs=2e-4)  # pressing on the lower level
    assert trace.tip_m[-1, 0] > X_STEP_DOWN + 0.002  # and the path went on


def test_force_spike_at_an_obstacle_stops_the_robot(settled: ClosedLoop) -> None:
    loop = copy.deepcopy(settled)
    start = follow(loop, X_STEP_UP - 0.008)
    loop.run(0.7)
    trace = loop.trace()
    reasons = [r for r in trace.stop_reason[start:] if r]
    assert reasons and reasons[0].startswith("contact force") and "above the limit 6 N" in reasons[0]
    stop = start + trace.stop_reason[start:].index(reasons[0])
    assert trace.true_normal_force_N[stop] > 5.0  # the estimate saw a real spike
    speed = np.linalg.norm(trace.executed_twist[:, :3], axis=1)
    ramp = int(np.ceil(speed[stop] / (loop.config.executor.stop_deceleration_m_s2 / RATE))) + 2
    assert np.all(speed[stop + ramp:] == 0.0)  # decelerated at the stop rate, then stood still
    assert np.all(np.diff(speed[stop:stop + ramp]) <= 1e-12)
    np.testing.assert_allclose(trace.tcp_m[-1], trace.tcp_m[stop + ramp], atol=1e-12)


def test_stale_robot_stream_stops(settled: ClosedLoop) -> None:
    loop = copy.deepcopy(settled)
    follow(loop, X_STEP_DOWN - 0.001)
    loop.run(0.1)
    moving = np.linalg.norm(loop.trace().executed_twist[-1, :3])
    assert moving > 0.005
    loop.run(0.1, robot_stale=True)
    trace = loop.trace()
    assert trace.stop_reason[-1] == "invalid estimate: robot stream stale"
    assert trace.executor_reason[-1] == "disabled" and np.all(trace.executed_twist[-1] == 0.0)


def test_stalled_estimates_stop(settled: ClosedLoop) -> None:
    loop = copy.deepcopy(settled)
    follow(loop, X_STEP_DOWN - 0.001)
    loop.run(0.1)
    loop.run(0.06, estimates=False)  # 30 cycles without an estimate: longer than max_estimate_age_s, shorter than the watchdog
    assert loop.executor.state == "running"
    loop.run(0.05)
    assert loop.controller.state.stop_reason.startswith("estimate gap")
    assert np.all(loop.trace().executed_twist[-1] == 0.0)


def test_lost_watchdog_stops_the_robot_until_re_armed(settled: ClosedLoop) -> None:
    loop = copy.deepcopy(settled)
    follow(loop, X_STEP_DOWN - 0.001)
    loop.run(0.1)
    first_silent = loop.cycles
    loop.run(0.2, send=False)  # the daemon's commands stop reaching the robot
    trace = loop.trace()
    watchdog = loop.config.executor.watchdog_cycles
    assert all(trace.executor_running[first_silent:first_silent + watchdog])
    assert not any(trace.executor_running[first_silent + watchdog + 1:])
    assert trace.executor_reason[-1].startswith("watchdog") and np.all(trace.executed_twist[-1] == 0.0)
    assert all(trace.active[first_silent:])  # the controller did not notice: the robot side stopped
    loop.run(0.05)  # commands flow again, enable still 1: stays stopped
    assert not loop.trace().executor_running[-1]
    loop.writer = type(loop.writer)(first_counter=loop.writer.counter)  # re-armed: enable 0, then 1
    loop.run(0.02)
    assert loop.trace().executor_running[-1]


def test_plane_tracking() -> None:
    result = closed_loop_experiment("plane", path_length_m=0.02)
    f = result.figures
    assert f["path_completed"] and f["stop_reason"] == "" and f["contact_fraction"] > 0.99
    assert f["force_rms_error_N"] < 0.3 and f["force_max_error_N"] < 0.5
    assert f["path_max_error_mm"] < 0.3
    assert f["normal_mean_error_deg"] < 2.0  # adapted from the tool axis, 20 deg off at contact
    tilt = angle_between_deg(result.trace.normal_estimate[-1], [0.0, 0.0, 1.0])
    assert tilt == pytest.approx(20.0, abs=2.0)  # the last estimate, as noisy as the fast default law is


def test_plane_tracking_keeps_its_margin_at_twice_the_live_delay() -> None:
    """The force gains leave a 32 ms delay margin on the stiff contact: at 2 x 14 ms it still tracks."""
    config = LoopConfig(plant=PlantConfig(noise=SensorNoise(seed=0)), delay_cycles=2 * LIVE_DELAY_CYCLES)
    f = closed_loop_experiment("plane", path_length_m=0.02, config=config).figures
    assert f["transport_delay_ms"] == pytest.approx(28.0)
    assert f["path_completed"] and f["stop_reason"] == ""
    assert f["force_rms_error_N"] < 0.3 and f["force_max_error_N"] < 0.5


def test_membrane_tracking_while_the_normal_turns() -> None:
    """Up the membrane's far side, where the true normal tilts from 20 to 40 deg."""
    result = closed_loop_experiment("membrane", start_offset_m=0.065, path_length_m=0.03, speed_m_s=0.015)
    f = result.figures
    assert f["path_completed"] and f["stop_reason"] == "" and f["contact_fraction"] > 0.99
    assert f["force_rms_error_N"] < 0.3 and f["force_max_error_N"] < 0.5
    assert f["path_max_error_mm"] < 0.3
    assert f["normal_mean_error_deg"] < 10.0
    trace, judged = result.trace, result.judged
    true_tilt = angle_between_deg(trace.true_normal[judged], [0.0, 0.0, 1.0])
    estimated_tilt = angle_between_deg(trace.normal_estimate[judged], [0.0, 0.0, 1.0])
    assert true_tilt.max() - true_tilt.min() > 10.0  # the surface really turned under the tool
    assert estimated_tilt.max() - estimated_tilt.min() > 10.0  # and the estimate (the force direction) followed
