"""The real-time rig: one plant behind the simulated Axia80 (UDP) and UR controller (RTDE), agreeing in time."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import replace

import numpy as np

from flexserve.control.registers import RegisterLayout, RegisterWriter
import pytest

from flexserve.devices.rdt import RdtCommand, decode_records, pack_request
from flexserve.devices.rtde import RTDEConnection
from flexserve.sim.cli import behind_line
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.rig import RigConfig, SimulatedRig, sensor_noise
from flexserve.sim.scenarios import FreeMotion
from flexserve.sim.sensor import SensorNoise

pytestmark = pytest.mark.live

RATE_HZ = 2000.0  # with 8 ms blocks: keeps the plant ahead of real time on a loaded 2-core machine
BLOCK_S = 0.008


def quiet_rig(host: str, scenario: object, **config: object) -> SimulatedRig:
    """A noise-free rig at RATE_HZ on its own loopback address, any free ports; scenario by name or object."""
    rig_config = RigConfig(
        host=host, ft_port=0, http_port=None, rtde_port=0, ft_rate_hz=RATE_HZ, noise="none", block_s=BLOCK_S, **config
    )  # type: ignore[arg-type]
    if isinstance(scenario, str):
        return SimulatedRig(replace(rig_config, scenario=scenario))
    return SimulatedRig(
        rig_config, Plant(scenario, PlantConfig(sample_rate_hz=RATE_HZ, noise=SensorNoise.noise_free()))
    )  # type: ignore[arg-type]


def receive_rdt(address: tuple[str, int], seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stream for `seconds`; (host receive time [s] per record, ft_sequence, counts (n, 6), status (n,))."""
    times, sequence, counts, status = [], [], [], []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # a starved reader must not lose records
        sock.bind((address[0], 0))
        sock.settimeout(0.5)
        sock.sendto(pack_request(RdtCommand.START_REALTIME, 0), address)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            data = sock.recv(2048)
            received = time.monotonic()
            records = decode_records(data)
            times.extend([received] * len(records))
            sequence.append(records.ft_sequence)
            counts.append(records.counts)
            status.append(records.status)
        sock.sendto(pack_request(RdtCommand.STOP, 0), address)
    return np.array(times), np.concatenate(sequence).astype(float), np.concatenate(counts), np.concatenate(status)


def receive_rtde(
    address: tuple[str, int], seconds: float, names: list[str]
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(host receive time [s] per package, values by name) of a 500 Hz output recipe."""
    connection = RTDEConnection(*address)
    try:
        assert connection.negotiate_protocol_version()
        recipe = connection.setup_outputs(names, 500.0)
        connection.start()
        times, payloads = [], []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for received_ns, package in connection.read(0.5):
                if package.payload[:1] == bytes([recipe.recipe_id]) and len(package.payload) == recipe.payload_size:
                    times.append(received_ns * 1e-9)
                    payloads.append(package.payload)
        rows = np.frombuffer(b"".join(payloads), dtype=recipe.dtype)
        return np.array(times), {name: rows[name].astype(float) for name in names}
    finally:
        connection.close()


def fresh(rows: np.ndarray) -> np.ndarray:
    """Mask of rows that differ from the one before: drops the repeats a late plant pads with."""
    return np.append(True, np.any(rows[1:] != rows[:-1], axis=1))


def truth_index(truth: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index of each row in the plant's truth (rows must all be plant samples)."""
    return np.array([int(np.flatnonzero(np.all(truth == row, axis=1))[0]) for row in rows])


def test_wrench_source_stream_sample_k_is_plant_sample_k0_plus_k() -> None:
    rig = quiet_rig("127.0.0.31", scenario=FreeMotion())
    rig.start(servers=False)
    try:
        rig.next_wrenches(5)  # aligns to now
        before = rig.stats()
        served = np.concatenate([rig.next_wrenches(7)[0] for _ in range(30)])
        stats = rig.stats()
        truth = rig.truth()
    finally:
        rig.close()
    # a late plant's sample is padded by repeating the last reading (and skipped when it comes),
    # so the fresh rows are plant samples, each at its own place in the stream
    real = fresh(served)
    index = truth_index(truth.wrench_sensor, served[real])
    np.testing.assert_array_equal(index - np.flatnonzero(real), index[0])
    assert stats.padded - before.padded == len(served) - real.sum()
    assert stats.delivered - before.delivered == real.sum() and stats.dropped == 0


def test_late_plant_pads_and_slow_consumer_drops() -> None:
    rig = quiet_rig("127.0.0.32", scenario=FreeMotion(), queue_s=0.05, wait_s=0.02)
    rig.start(servers=False)
    try:
        rig.next_wrenches(1)
        started = time.monotonic()
        wrench, status = rig.next_wrenches(int(RATE_HZ))  # a second's worth at once: the plant can't have it
        waited = time.monotonic() - started
        assert wrench.shape == (int(RATE_HZ), 6) and status.shape == (int(RATE_HZ),)
        padded = rig.stats().padded
        assert padded > 0 and waited < 1.0
        np.testing.assert_array_equal(wrench[-padded:], np.tile(wrench[-1], (padded, 1)))
        time.sleep(0.2)  # nobody reads for 0.2 s > queue_s
        rig.next_wrenches(1)
        assert rig.stats().dropped > 0
    finally:
        rig.close()


def test_rdt_stream_is_the_plant_reading_in_counts() -> None:
    # the tilt never peaks in the window, so consecutive samples always differ by many counts
    with quiet_rig("127.0.0.33", scenario=FreeMotion(period_s=8.0, tilt_rad=1.0)) as rig:
        before = rig.stats()
        _, _, counts, status = receive_rdt(rig.ft_address, 0.4)
        truth, stats = rig.truth(), rig.stats()
    assert len(counts) > 0.25 * RATE_HZ
    # record k is plant sample k0 + k, quantised to counts (1 count = 1 uN); a repeat is a reading
    # padded in for a late plant sample
    real = fresh(counts)
    index = truth_index(np.round(truth.wrench_sensor * 1e6).astype(np.int64), counts[real])
    np.testing.assert_array_equal(index - np.flatnonzero(real), index[0])
    assert len(counts) - real.sum() <= stats.padded - before.padded
    np.testing.assert_array_equal(status, 0)


def emission_host_time(device_clock_s: np.ndarray, received_s: np.ndarray) -> np.ndarray:
    """Host time each package left its device: its own clock plus the smallest observed delay.

    (Receive times themselves jitter by tens of ms on a loaded machine: packages wait for the GIL.)
    """
    return device_clock_s + np.min(received_s - device_clock_s)


def test_rtde_pose_and_rdt_wrench_agree_in_time() -> None:
    """Both devices send the plant's state of the moment they send it, so a pose and a wrench sent
    at the same host time are the same plant instant. Each device's send time comes from its own
    clock (RTDE ``timestamp``, RDT ``ft_sequence``), as a time-sync would map it."""
    # the circle makes every pose unique, and the tilt does not peak within the 1 s (no repeated counts)
    scenario = FreeMotion(period_s=8.0, tilt_rad=1.0)
    with quiet_rig("127.0.0.34", scenario=scenario, history_s=6.0) as rig:
        plant_t0 = time.monotonic() - rig.plant_time_now_s()  # host time of plant time 0
        result: dict[str, object] = {}
        reader = threading.Thread(target=lambda: result.update(rdt=receive_rdt(rig.ft_address, 1.0)))
        reader.start()
        rtde_received, values = receive_rtde(
            rig.rtde_address, 1.0, ["timestamp", "actual_TCP_pose", "actual_TCP_speed"]
        )
        reader.join(timeout=3.0)
        assert not reader.is_alive()
        truth = rig.truth()
    ft_received, ft_sequence, counts, _ = result["rdt"]  # type: ignore[misc]
    timestamp, pose = values["timestamp"], values["actual_TCP_pose"]
    assert len(timestamp) > 200 and len(counts) > 1000
    cycles = np.diff(timestamp) / 0.002  # RTDE timestamps step by the 500 Hz cycle
    np.testing.assert_allclose(cycles, np.round(cycles), atol=1e-6)
    assert np.all(np.round(cycles) >= 1)
    # RTDE: plant time of each pose (nearest truth sample) vs the plant time when it was sent. A
    # server thread that woke late serves all missed cycles with the state of *now*, and a plant
    # thread that is late serves its newest sample again: both repeat a pose, so only cycles whose
    # pose differs from the next one are timed (the last of a catch-up burst is the current cycle).
    nearest = np.argmin(np.linalg.norm(truth.tcp_position_m[None, :, :2] - pose[:, None, :2], axis=2), axis=1)
    np.testing.assert_allclose(pose, np.hstack([truth.tcp_position_m, truth.tcp_rotvec])[nearest], atol=1e-9)
    timed = np.append(np.any(pose[1:] != pose[:-1], axis=1), True)
    assert timed.sum() > 50
    rtde_sent = emission_host_time(timestamp, rtde_received) - plant_t0
    rtde_lag = np.median((rtde_sent - truth.time_s[nearest])[timed])
    # RDT: the same for each record (a repeat padded in for a late plant sample is skipped here)
    new = fresh(counts)
    index = truth_index(np.round(truth.wrench_sensor * 1e6).astype(np.int64), counts[new])
    ft_sent = emission_host_time(ft_sequence / 7812.0, ft_received) - plant_t0
    ft_lag = np.median(ft_sent[new] - truth.time_s[index])
    assert abs(rtde_lag) < 0.005 and abs(ft_lag) < 0.005, (
        f"pose {rtde_lag * 1e3:.1f} ms, wrench {ft_lag * 1e3:.1f} ms old"
    )
    assert np.abs(values["actual_TCP_speed"][:, 3:]).max() > 0.3  # the tool was turning


def test_twist_scenario_executes_the_register_command_path() -> None:
    """Twist registers + watchdog counter + enable, as the daemon writes them: the TCP moves with the
    commanded twist (after the executor's acceleration ramp) and stops when the counter stops."""
    twist = np.array([0.02, -0.01, 0.0, 0.0, 0.0, 0.1])  # (v [m/s], omega [rad/s]) in the base frame
    layout = RegisterLayout()
    writer = RegisterWriter(layout)
    with quiet_rig("127.0.0.35", scenario="twist") as rig:
        connection = RTDEConnection(*rig.rtde_address)
        try:
            assert connection.negotiate_protocol_version()
            recipe = connection.setup_inputs(layout.input_variables)
            deadline = time.monotonic() + 0.6
            while time.monotonic() < deadline:  # the daemon sends one command per block
                connection.send(recipe.encode_data_package(writer.registers(twist, True)))
                time.sleep(0.01)
            state = rig.robot_state()
            moving = rig.truth()
            time.sleep(0.4)  # no more commands: the watchdog must stop the robot
            stopped = rig.robot_state()
        finally:
            connection.close()
    np.testing.assert_allclose(state["actual_TCP_speed"], twist, atol=1e-9)
    assert state["robot_mode"] == 7 and state["safety_mode"] == 1
    recent = moving.time_s > moving.time_s[-1] - 0.2
    np.testing.assert_allclose(moving.tcp_velocity_m_s[recent], np.tile(twist[:3], (recent.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(stopped["actual_TCP_speed"], 0.0, atol=1e-12)
    assert rig.stats().watchdog_trips == 1


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ValueError, match="ft_rate_hz"):
        RigConfig(ft_rate_hz=9000.0)
    with pytest.raises(ValueError, match="noise"):
        sensor_noise("loud", 0)
    with pytest.raises(ValueError, match="lead_blocks"):
        RigConfig(lead_blocks=0)
    with pytest.raises(ValueError, match="ft_rate_hz"):
        SimulatedRig(RigConfig(ft_rate_hz=1000.0), Plant("free", replace(PlantConfig(), sample_rate_hz=2000.0)))


class SlowFreeMotion(FreeMotion):
    """Free motion whose every block costs 3 block periods of wall time: a plant that cannot keep up."""

    def motion(self, time_s: np.ndarray):  # type: ignore[no-untyped-def]
        time.sleep(3 * BLOCK_S)
        return super().motion(time_s)


def test_a_plant_behind_real_time_says_by_how_much() -> None:
    rig = quiet_rig("127.0.0.36", scenario=SlowFreeMotion(), lead_blocks=1)
    rig.start(servers=False)
    try:
        before = rig.stats()
        time.sleep(0.3)
        after = rig.stats()
    finally:
        rig.close()
    assert after.late_blocks > before.late_blocks
    assert after.max_behind_s > BLOCK_S and after.behind_s > BLOCK_S  # ~2 block periods lost per block
    line = behind_line(before, after, 0.3)
    assert line is not None and "behind real time" in line and f"{after.late_blocks - before.late_blocks} late" in line
    assert behind_line(after, after, 0.3) is not None  # still far behind: said again
    assert behind_line(after, replace(after, behind_s=0.0), 0.3) is None  # caught up, nothing padded: no line
