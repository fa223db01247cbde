"""The real-time rig: one plant behind the simulated Axia80 (UDP) and UR controller (RTDE), agreeing in time."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexserve.devices.rdt import RdtCommand, decode_records, pack_request
from flexserve.devices.rtde import RTDEConnection
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.rig import RigConfig, SimulatedRig, sensor_noise
from flexserve.sim.scenarios import FreeMotion
from flexserve.sim.sensor import SensorNoise

RATE_HZ = 2000.0  # keeps the plant far ahead of real time on a loaded 2-core machine


def quiet_rig(host: str, scenario: object, **config: object) -> SimulatedRig:
    """A noise-free rig at RATE_HZ on its own loopback address, any free ports; scenario by name or object."""
    rig_config = RigConfig(host=host, ft_port=0, http_port=None, rtde_port=0, ft_rate_hz=RATE_HZ, noise="none", **config)  # type: ignore[arg-type]
    if isinstance(scenario, str):
        return SimulatedRig(replace(rig_config, scenario=scenario))
    return SimulatedRig(rig_config, Plant(scenario, PlantConfig(sample_rate_hz=RATE_HZ, noise=SensorNoise.noise_free())))  # type: ignore[arg-type]


def receive_rdt(address: tuple[str, int], seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stream for `seconds`; (host receive time [s] per record, ft_sequence, counts (n, 6), status (n,))."""
    times, sequence, counts, status = [], [], [], []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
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


def receive_rtde(address: tuple[str, int], seconds: float, names: list[str]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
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


def test_wrench_source_hands_out_every_sample_in_order() -> None:
    rig = quiet_rig("127.0.0.31", scenario=FreeMotion())
    rig.start(servers=False)
    try:
        first = rig.next_wrenches(5)[0]  # aligns to now
        taken = [first] + [rig.next_wrenches(7)[0] for _ in range(30)]
        stats = rig.stats()
        truth = rig.truth()
    finally:
        rig.close()
    served = np.concatenate(taken)
    start = int(np.flatnonzero(np.all(truth.wrench_sensor == served[0], axis=1))[0])
    np.testing.assert_array_equal(served, truth.wrench_sensor[start : start + len(served)])
    assert stats.delivered == len(served) and stats.padded == 0 and stats.dropped == 0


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
    with quiet_rig("127.0.0.33", scenario=FreeMotion(period_s=2.0, tilt_rad=0.6)) as rig:
        _, _, counts, status = receive_rdt(rig.ft_address, 0.4)
        truth = rig.truth()
    assert len(counts) > 0.3 * RATE_HZ
    expected = np.round(truth.wrench_sensor * 1e6).astype(np.int64)
    start = int(np.argmin(np.abs(expected - counts[0]).sum(axis=1)))
    np.testing.assert_array_equal(counts, expected[start : start + len(counts)])
    np.testing.assert_array_equal(status, 0)


def test_rtde_pose_and_rdt_wrench_agree_in_time() -> None:
    """Each device's own clock (RTDE ``timestamp``, RDT ``ft_sequence``) maps to the plant's clock
    with the same offset: a pose and a wrench stamped alike by a time-sync are the same instant.
    Host receive times are not used: on a loaded machine they jitter by tens of ms."""
    scenario = FreeMotion(period_s=4.0, tilt_rad=0.6)  # the circle makes every pose unique for 4 s
    with quiet_rig("127.0.0.34", scenario=scenario, history_s=6.0) as rig:
        result: dict[str, object] = {}
        reader = threading.Thread(target=lambda: result.update(rdt=receive_rdt(rig.ft_address, 1.0)))
        reader.start()
        _, values = receive_rtde(rig.rtde_address, 1.0, ["timestamp", "actual_TCP_pose", "actual_TCP_speed"])
        reader.join(timeout=3.0)
        assert not reader.is_alive()
        truth = rig.truth()
    _, ft_sequence, counts, _ = result["rdt"]  # type: ignore[misc]
    timestamp, pose = values["timestamp"], values["actual_TCP_pose"]
    assert len(timestamp) > 200 and len(counts) > 1000
    cycles = np.diff(timestamp) / 0.002  # RTDE timestamps step by the 500 Hz cycle
    np.testing.assert_allclose(cycles, np.round(cycles), atol=1e-6)
    assert np.all(np.round(cycles) >= 1)
    # RTDE: plant time of each pose (nearest truth sample) minus its timestamp. A server thread that
    # woke late serves all missed cycles with the state of *now*, and a plant thread that is late
    # serves its newest sample again: both repeat a pose, so only cycles whose pose differs from the
    # next one are timed (the last of a catch-up burst is the current cycle).
    nearest = np.argmin(np.linalg.norm(truth.tcp_position_m[None, :, :2] - pose[:, None, :2], axis=2), axis=1)
    np.testing.assert_allclose(pose, np.hstack([truth.tcp_position_m, truth.tcp_rotvec])[nearest], atol=1e-9)
    timed = np.append(np.any(pose[1:] != pose[:-1], axis=1), True)
    assert timed.sum() > 100
    rtde_offset = np.median((truth.time_s[nearest] - timestamp)[timed])
    # RDT: the records are consecutive plant samples; plant time minus ft_sequence / internal rate
    expected = np.round(truth.wrench_sensor * 1e6).astype(np.int64)
    n = len(counts)
    starts = [k for k in np.flatnonzero(np.all(expected == counts[0], axis=1)) if k + n <= len(expected) and np.array_equal(expected[k : k + n], counts)]
    assert len(starts) == 1, "the RDT records are not one run of consecutive plant samples"
    ft_offset = truth.time_s[starts[0] : starts[0] + n] - ft_sequence / 7812.0
    assert np.ptp(ft_offset) < 1.5 / RATE_HZ  # the sensor clock runs with the plant's
    lag = np.median(ft_offset) - rtde_offset
    assert abs(lag) < 0.005, f"pose and wrench are {lag * 1e3:.1f} ms apart"
    assert np.abs(values["actual_TCP_speed"][:, 3:]).max() > 0.3  # the tool was turning


def test_twist_scenario_follows_input_registers() -> None:
    with quiet_rig("127.0.0.35", scenario="twist") as rig:
        names = [f"input_double_register_{24 + i}" for i in range(6)]
        connection = RTDEConnection(*rig.rtde_address)
        try:
            assert connection.negotiate_protocol_version()
            recipe = connection.setup_inputs(names)
            start = rig.robot_state()["actual_TCP_pose"][:3].copy()
            command = {name: value for name, value in zip(names, [0.02, -0.01, 0.0, 0.0, 0.0, 0.1])}
            connection.send(recipe.encode_data_package(command))
            deadline = time.monotonic() + 2.0
            while rig.inputs.get(names[0]) != 0.02 and time.monotonic() < deadline:
                time.sleep(0.01)
            commanded_at = time.monotonic()
            time.sleep(0.5)
            state = rig.robot_state()
            elapsed = time.monotonic() - commanded_at
        finally:
            connection.close()
    np.testing.assert_allclose(state["actual_TCP_speed"], [0.02, -0.01, 0.0, 0.0, 0.0, 0.1], atol=1e-12)
    moved = state["actual_TCP_pose"][:3] - start
    assert moved[0] == pytest.approx(0.02 * elapsed, abs=0.02 * 0.1)  # within 0.1 s of clock slack
    assert moved[1] == pytest.approx(-0.01 * elapsed, abs=0.01 * 0.1)
    assert state["robot_mode"] == 7 and state["safety_mode"] == 1


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ValueError, match="ft_rate_hz"):
        RigConfig(ft_rate_hz=9000.0)
    with pytest.raises(ValueError, match="noise"):
        sensor_noise("loud", 0)
    with pytest.raises(ValueError, match="ft_rate_hz"):
        SimulatedRig(RigConfig(ft_rate_hz=1000.0), Plant("free", replace(PlantConfig(), sample_rate_hz=2000.0)))
