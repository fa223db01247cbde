"""Our RTDE client against our simulated controller (each fault) and a hand-scripted bad one."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from flexserve.devices.rtde import RTDEClient, RTDEClientConfig, RTDEConnection
from flexserve.devices.rtde_protocol import (
    FLEXSERVE_OUTPUTS,
    PackageFramer,
    RTDEFrequencyError,
    RTDEVariableNotFound,
)
from flexserve.sim.rtde_server import RTDEFaults, SimulatedURConfig, SimulatedURController, StaticRobotSource
from tests.fakes import ScriptedController, h, u_package as _u

pytestmark = pytest.mark.live

# Catch up on every late cycle (never skip) so timestamp steps stay exact on a loaded machine.
CATCH_UP = 10_000
POSE = (0.52, 0.11, 0.27, 2.9, -0.3, 0.05)
FORCE = (1.0, -2.0, 3.5, 0.1, 0.2, -0.3)


@pytest.fixture
def source() -> StaticRobotSource:
    return StaticRobotSource(POSE, values={"actual_TCP_force": FORCE, "runtime_state": 4})


@pytest.fixture
def server(source) -> Iterator[SimulatedURController]:
    with SimulatedURController(source, SimulatedURConfig(port=0, max_catch_up_cycles=CATCH_UP)) as srv:
        yield srv


def _config(srv: SimulatedURController, **overrides) -> RTDEClientConfig:
    host, port = srv.address
    return RTDEClientConfig(host=host, port=port, **overrides)


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_streams_the_flexserve_recipe_with_source_values_and_times(server):
    with RTDEClient(_config(server)) as client:
        assert client.wait_streaming(2.0)
        client.drain()
        time.sleep(0.4)
        block = client.drain()
        assert client.status().state == "streaming"
    status = client.status()
    assert len(block) >= 150
    assert tuple(block.values) == FLEXSERVE_OUTPUTS
    np.testing.assert_allclose(np.diff(block.timestamp_s), 0.002, atol=1e-9)
    np.testing.assert_array_equal(block.tcp_pose, np.tile(POSE, (len(block), 1)))
    np.testing.assert_array_equal(block.tcp_position_m[-1], POSE[:3])
    np.testing.assert_array_equal(block.tcp_rotvec_rad[-1], POSE[3:])
    np.testing.assert_array_equal(block.values["actual_TCP_force"][0], FORCE)
    np.testing.assert_array_equal(block.values["target_TCP_pose"][0], POSE)  # server mirrors actual
    assert set(block.robot_mode) == {7} and set(block.safety_mode) == {1} and set(block.runtime_state) == {4}
    assert block.runtime_state.dtype == np.uint32 and block.robot_mode.dtype == np.int32
    assert np.all(np.diff(block.host_monotonic_ns) >= 0)
    assert block.host_monotonic_ns[-1] <= time.monotonic_ns()
    assert status.state == "closed" and status.timestamp_gaps == 0 and status.malformed == 0
    assert status.controller_version is not None and str(status.controller_version) == "5.23.0.0"
    assert server.stats().requests.get("P") == 1  # close pauses the stream first
    assert not any(t.name == "rtde-reader" and t.is_alive() for t in threading.enumerate())


def test_lower_rate_and_a_custom_variable_list(server):
    config = _config(server, frequency_hz=125.0, variables=("actual_q", "safety_status_bits"))
    with RTDEClient(config) as client:
        assert client.wait_streaming(2.0)
        time.sleep(0.3)
        block = client.drain()
        latest = client.latest()
    assert tuple(block.values) == ("timestamp", "actual_q", "safety_status_bits")
    np.testing.assert_allclose(np.diff(block.timestamp_s), 0.008, atol=1e-9)
    assert latest.timestamp_s[0] == block.timestamp_s[-1] and len(latest) == 1
    with pytest.raises(KeyError, match="actual_TCP_pose"):
        _ = block.tcp_pose


@pytest.mark.parametrize("frequency", [501.0, 0.5])
def test_frequency_outside_1_to_500_refused_before_sending(server, frequency):
    with pytest.raises(RTDEFrequencyError, match="frequency_hz"):
        _config(server, frequency_hz=frequency)
    connection = RTDEConnection(*server.address)
    try:
        assert connection.negotiate_protocol_version()
        with pytest.raises(RTDEFrequencyError, match=str(frequency)):
            connection.setup_outputs(FLEXSERVE_OUTPUTS, frequency)
        assert connection.pause()  # the link is still in order: nothing half-sent
    finally:
        connection.close()
    assert "O" not in server.stats().requests


def test_not_found_reported_by_name_and_not_retried(server):
    server.set_faults(RTDEFaults(not_found=frozenset({"actual_TCP_force"})))
    client = RTDEClient(_config(server, variables=(*FLEXSERVE_OUTPUTS, "no_such_output")))
    with client:
        with pytest.raises(RTDEVariableNotFound) as error:
            client.wait_streaming(2.0)
        assert error.value.names == ("actual_TCP_force", "no_such_output")
        time.sleep(0.2)
        status = client.status()
    assert status.state == "failed" and status.not_found == ("actual_TCP_force", "no_such_output")
    assert "actual_TCP_force" in status.last_error
    assert server.stats().connections_accepted == 1


def test_stall_is_detected_and_the_client_reconnects(server):
    with RTDEClient(_config(server, silence_timeout_s=0.15, reply_timeout_s=0.2)) as client:
        assert client.wait_streaming(2.0)
        server.set_faults(RTDEFaults(stall_after_s=0.1, stall_duration_s=0.5))
        assert _wait(lambda: client.status().reconnects >= 1 and client.status().state == "streaming", 3.0)
        status = client.status()
        before = status.packets
        assert _wait(lambda: client.status().packets > before + 20, 1.0)
    assert status.disconnects >= 1  # the last failure: silence, or a handshake unanswered during the stall
    assert "no data package" in status.last_error or "reply within" in status.last_error
    assert server.stats().connections_accepted >= 2


def test_abrupt_close_is_detected_and_the_client_reconnects(server):
    with RTDEClient(_config(server)) as client:
        assert client.wait_streaming(2.0)
        server.set_faults(RTDEFaults(close_after_s=0.05))
        assert _wait(lambda: client.status().reconnects == 1 and client.status().state == "streaming", 2.0)
        client.drain()
        time.sleep(0.1)
        block = client.drain()
        status = client.status()
    assert len(block) > 20 and "closed the connection" in status.last_error
    assert status.disconnects == 1 and status.timestamp_gaps == 0  # no gap counted across connections


def test_protective_stop_is_visible_in_safety_mode(server):
    with RTDEClient(_config(server)) as client:
        assert client.wait_streaming(2.0)
        client.drain()
        server.set_faults(RTDEFaults(protective_stop_after_s=0.1, protective_stop_duration_s=0.2))
        time.sleep(0.45)
        block = client.drain()
    modes = block.safety_mode
    stopped = block.timestamp_s[modes == 3]
    assert modes[0] == 1 and modes[-1] == 1
    assert 0.18 < stopped[-1] - stopped[0] + 0.002 < 0.22  # 0.2 s of protective stop, contiguous
    np.testing.assert_allclose(np.diff(stopped), 0.002, atol=1e-9)


def test_reconnects_with_backoff_until_a_controller_appears():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    config = RTDEClientConfig(port=port, backoff_initial_s=0.02, backoff_max_s=0.1)
    with RTDEClient(config) as client:
        assert _wait(lambda: client.status().disconnects >= 3, 2.0)  # refused, refused, ...
        assert not client.wait_streaming(0.01)
        with SimulatedURController(StaticRobotSource(POSE), SimulatedURConfig(port=port, max_catch_up_cycles=CATCH_UP)):
            assert client.wait_streaming(2.0)
            assert client.wait_for_samples(1.0)
            np.testing.assert_array_equal(client.latest().tcp_pose[0], POSE)


def test_input_recipe_writes_registers_and_in_use_is_retried(server, source):
    inputs = ("input_double_register_24", "input_int_register_24")
    owner = RTDEClient(_config(server, input_variables=inputs, variables=("timestamp", *inputs)))
    rival = RTDEClient(_config(server, input_variables=inputs[1:], backoff_initial_s=0.05, backoff_max_s=0.05))
    try:
        with owner:
            assert owner.wait_streaming(2.0)
            rival.start()  # only now: the first to claim the register owns it
            assert owner.send_inputs({"input_double_register_24": -1.25, "input_int_register_24": 42})
            assert _wait(lambda: list(owner.latest().values["input_int_register_24"]) == [42], 1.0)
            assert owner.latest().values["input_double_register_24"][0] == -1.25
            assert source.inputs == {"input_double_register_24": -1.25, "input_int_register_24": 42}
            assert _wait(lambda: "RTDEInputInUse" in str(rival.status().last_error), 1.0)
            assert rival.status().state != "streaming"
            with pytest.raises(ValueError, match="input_int_register_24"):
                owner.send_inputs({"input_double_register_24": 0.0})
            owner.close()
            assert rival.wait_streaming(2.0)  # the register was released with the owner's connection
            assert rival.send_inputs({"input_int_register_24": 7})
            assert _wait(lambda: source.inputs["input_int_register_24"] == 7, 1.0)
    finally:
        rival.close()
    assert owner.status().inputs_sent == 1 and not owner.send_inputs({"input_double_register_24": 1.0})


def test_buffer_overflow_is_counted_and_drain_keeps_the_newest(server):
    with RTDEClient(_config(server, buffer_samples=20)) as client:
        assert client.wait_streaming(2.0)
        time.sleep(0.2)
        block = client.drain(max_samples=50)
        status = client.status()
    assert len(block) == 20 and status.overflow_dropped >= 50
    np.testing.assert_allclose(np.diff(block.timestamp_s), 0.002, atol=1e-9)


# --- a hand-scripted controller that misbehaves ---------------------------------------------------

def test_bad_packages_are_counted_never_raised_and_garbage_forces_a_reconnect():
    script = [
        _u(1, 1.000),
        _u(1, 1.002)[:-8].replace(b"\x00\x3c", b"\x00\x34", 1),  # consistent header, short payload
        h("0007 4d 05 6869 00"),  # M whose lengths do not add up
        _u(9, 1.004),  # unknown recipe id
        _u(1, 1.006),
        _u(1, 1.014),  # 3 packages missing
        _u(1, 1.012),  # timestamp going backwards
        h("0008 4d 02 6f6b 00 03"),  # a valid M: "ok", INFO
        h("ffff 55") + b"\x00" * 16,  # oversized header: the stream is lost
    ]
    controller = ScriptedController(script)
    try:
        with RTDEClient(RTDEClientConfig(*controller.address, variables=("actual_TCP_pose",))) as client:
            assert _wait(lambda: client.status().reconnects == 1 and client.status().packets > 20, 3.0)
            status = client.status()
            rows = client.drain()
    finally:
        controller.close()
    assert status.malformed == 4  # short U, bad M, wrong recipe id, framing error
    # 1.000 -> 1.006 (two bad packages in between) and 1.006 -> 1.014: 2 + 3 samples missing
    assert status.timestamp_gaps == 2 and status.missed_samples == 5 and status.timestamp_regressions == 1
    assert status.text_messages == 1 and status.last_message.message == "ok"
    assert status.disconnects == 1 and "bad package header" in status.last_error
    np.testing.assert_allclose(rows.timestamp_s[:4], [1.000, 1.006, 1.014, 1.012])
    np.testing.assert_array_equal(rows.tcp_pose[0], POSE)


def test_defaults_and_config_errors_name_the_key():
    config = RTDEClientConfig()
    assert (config.host, config.port, config.frequency_hz) == ("127.0.0.1", 30004, 500.0)
    assert RTDEClientConfig(variables=("actual_q",)).recipe_variables == ("timestamp", "actual_q")
    with pytest.raises(ValueError, match="silence_timeout_s"):
        RTDEClientConfig(frequency_hz=1.0, silence_timeout_s=1.5)
    with pytest.raises(ValueError, match="variables"):
        RTDEClientConfig(variables=("actual_q", "actual_q"))
    with pytest.raises(ValueError, match="reply_timeout_s"):
        RTDEClientConfig(reply_timeout_s=0.0)
