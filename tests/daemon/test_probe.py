"""`flexserve probe`: the pure verdict for every failure mode, and the I/O against the simulated devices.

The judge tests build measurements by hand (one field changed from a healthy one per failure mode);
the I/O tests run the real probe against SimulatedAxia80 / SimulatedURController on 127.0.0.x with
faults injected (silence, status bits, a second RDT client, NOT_FOUND, protective stop, nothing
listening). Every device and thread a test starts is closed by the test; streaming is 0.4 s.
"""

from __future__ import annotations

import argparse
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flexserve import testing
from flexserve.daemon import probe
from flexserve.daemon.probe import (
    Reachability,
    RobotMeasurement,
    RobotTarget,
    SafetyMode,
    SensorExpectation,
    SensorMeasurement,
    SensorTarget,
    Severity,
    fit_rate_hz,
    judge_robot,
    judge_sensor,
    measure_robot,
    measure_sensor,
)
from flexserve.devices.rdt import (
    Calibration,
    NetFTSettings,
    RdtCommand,
    RdtStatus,
    pack_request,
)
from flexserve.devices.rtde_protocol import FLEXSERVE_OUTPUTS, ControllerVersion
from flexserve.sim.netft_server import (
    Axia80Faults,
    ConstantWrenchSource,
    SimulatedAxia80,
    SimulatedAxia80Config,
    SinusoidWrenchSource,
)
from flexserve.sim.rtde_server import (
    RTDEFaults,
    SimulatedURConfig,
    SimulatedURController,
    StaticRobotSource,
)

pytestmark = pytest.mark.live

LISTEN_S = 0.4
#: amplitude of the simulated sensor's sinusoidal "noise" per axis [N, N m]: a live signal, not a frozen one
NOISE_AMPLITUDE = (0.02, 0.02, 0.03, 5e-4, 5e-4, 3e-4)
SIM_RATE_HZ = 2000.0  # the simulated sensor's RDT rate in the I/O tests (light on 2 shared cores)
WRENCH = (0.5, -0.2, -2.0, 0.01, 0.0, 0.002)  # the simulated sensor's constant load [N, N m]

# ------------------------------------------------------------------------------- pure verdicts

SETTINGS = NetFTSettings(Calibration.axia80(), "Axia80-M20", rdt_rate_hz=7812.0, rdt_buffer_size=1)
HEALTHY_SENSOR = SensorMeasurement(
    SensorTarget("192.168.1.1"), listen_s=1.0, http=Reachability.OK, settings=SETTINGS,
    records=7800, delivered=7800, first_arrival_s=0.001, last_arrival_s=0.999, max_gap_s=0.002,
    ft_step=1.0, received_rate_hz=7812.0, sensor_rate_hz=7812.0, wrench_std=(0.02, 0.02, 0.03, 5e-4, 5e-4, 3e-4),
)
SILENT_SENSOR = replace(HEALTHY_SENSOR, records=0, delivered=0, first_arrival_s=None, last_arrival_s=None,
                        max_gap_s=0.0, ft_step=None, received_rate_hz=None, sensor_rate_hz=None)
HEALTHY_ROBOT = RobotMeasurement(
    RobotTarget("192.168.1.10", variables=("timestamp", *FLEXSERVE_OUTPUTS)), listen_s=1.0,
    connect=Reachability.OK, protocol_accepted=True, controller_version=ControllerVersion(5, 23, 0, 0),
    packages=500, distinct_timestamps=500, first_arrival_s=0.002, last_arrival_s=0.999, rate_hz=500.0,
    robot_modes=(7,), safety_modes=(1,),
)


def only(verdict: probe.DeviceVerdict) -> probe.Finding:
    assert len(verdict.findings) == 1, verdict.findings
    return verdict.findings[0]


@pytest.mark.unit
def test_healthy_devices_have_no_findings() -> None:
    assert judge_sensor(HEALTHY_SENSOR).findings == ()
    assert judge_sensor(HEALTHY_SENSOR).ok
    assert judge_robot(HEALTHY_ROBOT).findings == ()
    assert judge_robot(HEALTHY_ROBOT).ok


@pytest.mark.parametrize(
    ("change", "code", "words"),
    [
        ({"http": Reachability.UNRESOLVED, "http_error": "Name or service not known"}, "no_answer", "resolve"),
        ({"http": Reachability.TIMEOUT}, "no_answer", "timeout"),
        ({"http": Reachability.UNREACHABLE}, "no_answer", "unreachable"),
        ({"http": Reachability.REFUSED}, "no_answer", "refuses tcp/80"),
        ({"http": Reachability.OK, "udp_error": "Network is unreachable"}, "no_answer", "cannot send"),
        ({"http": Reachability.REFUSED, "receive_errors": 3}, "nothing_listening", "ICMP port unreachable"),
        ({"http": Reachability.OK}, "firewall", "no RDT datagram arrived"),
    ],
)
@pytest.mark.unit
def test_silent_sensor_is_explained_by_what_else_answered(change: dict, code: str, words: str) -> None:
    verdict = judge_sensor(replace(SILENT_SENSOR, **change))
    finding = only(verdict)
    assert not verdict.ok and finding.severity is Severity.PROBLEM
    assert finding.code == code and words in finding.what and finding.fix


@pytest.mark.unit
def test_firewall_fix_names_the_sensor_and_udp() -> None:
    finding = only(judge_sensor(SILENT_SENSOR))
    assert "192.168.1.1" in finding.fix and "udp" in finding.fix


@pytest.mark.unit
def test_loopback_bind_host_for_a_lan_sensor() -> None:
    m = replace(SILENT_SENSOR, target=replace(SILENT_SENSOR.target, bind_host="127.0.0.1"), udp_error="Invalid argument")
    finding = only(judge_sensor(m))
    assert finding.code == "bind_host" and 'bind_host = "0.0.0.0"' in finding.fix
    assert judge_sensor(replace(HEALTHY_SENSOR, target=replace(HEALTHY_SENSOR.target, bind_host="0.0.0.0"))).ok


@pytest.mark.unit
def test_calibration_unreadable_while_data_flows_is_a_problem() -> None:
    m = replace(HEALTHY_SENSOR, settings=None, http=Reachability.REFUSED, http_error="connection refused")
    finding = only(judge_sensor(m))
    assert finding.code == "http_unreadable" and finding.severity is Severity.PROBLEM and "--http-port" in finding.fix


@pytest.mark.unit
def test_stream_that_stops_early_was_taken_by_another_client() -> None:
    verdict = judge_sensor(replace(HEALTHY_SENSOR, last_arrival_s=0.3))
    finding = only(verdict)
    assert finding.code == "stream_taken" and not verdict.ok
    assert "another RDT client" in finding.what and "systemctl stop flexserve-daemon" in finding.fix
    assert judge_sensor(replace(HEALTHY_SENSOR, last_arrival_s=0.8)).ok  # 0.2 s quiet: a hiccup, not a takeover


@pytest.mark.unit
def test_a_pause_mid_stream_is_a_warning() -> None:
    verdict = judge_sensor(replace(HEALTHY_SENSOR, max_gap_s=0.08))
    assert only(verdict).code == "stream_paused" and verdict.ok


@pytest.mark.unit
def test_rate_setting_differs_from_what_the_daemon_expects() -> None:
    m = replace(HEALTHY_SENSOR, settings=replace(SETTINGS, rdt_rate_hz=1000.0),
                received_rate_hz=1000.0, sensor_rate_hz=1000.0)
    finding = only(judge_sensor(m))
    assert finding.code == "rate_setting" and "1000 Hz" in finding.what and "7812" in finding.what
    assert "sensor_rate_hz = 1000" in finding.fix
    assert judge_sensor(m, SensorExpectation(rate_hz=1000.0)).ok  # the daemon configured for it: fine


@pytest.mark.unit
def test_sensor_streaming_at_another_rate_than_its_setting() -> None:
    m = replace(HEALTHY_SENSOR, received_rate_hz=7000.0, sensor_rate_hz=7000.0)
    finding = only(judge_sensor(m, SensorExpectation(rate_hz=7812.0)))
    assert finding.code == "rate_not_setting" and "7000" in finding.what and "7812" in finding.what


@pytest.mark.unit
@pytest.mark.parametrize(("measured", "suggested"), [(2966.0, None), (3900.0, "3906"), (1000.0, "976")])
def test_only_rates_the_axia80_offers_are_suggested(measured: float, suggested: str | None) -> None:
    # the sensor set to 7812 Hz streams slower (e.g. a simulator behind real time)
    m = replace(HEALTHY_SENSOR, received_rate_hz=measured, sensor_rate_hz=measured)
    fix = only(judge_sensor(m, SensorExpectation(rate_hz=7812.0, rate_tolerance=0.05))).fix
    if suggested is None:
        assert "sensor_rate_hz = 2966" not in fix and "not an Axia80 rate" in fix and "3906" in fix
    else:
        assert f"sensor_rate_hz = {suggested}" in fix


@pytest.mark.unit
def test_a_frozen_signal_is_a_problem_and_the_noise_line_says_so() -> None:
    m = replace(HEALTHY_SENSOR, wrench_mean=(1.0, 2.0, 3.0, 0.0, 0.0, 0.0), wrench_std=(0.0,) * 6)
    verdict = judge_sensor(m)
    assert only(verdict).code == "ft_frozen" and not verdict.ok and "frozen" in only(verdict).what
    assert any("FROZEN" in line for line in probe.sensor_lines(m))
    assert not any("FROZEN" in line for line in probe.sensor_lines(HEALTHY_SENSOR))


@pytest.mark.unit
@pytest.mark.parametrize(("lost", "severity"), [(5, Severity.WARNING), (400, Severity.PROBLEM)])
def test_loss_is_a_warning_then_a_problem(lost: int, severity: Severity) -> None:
    m = replace(HEALTHY_SENSOR, delivered=7800 - lost, lost=lost, received_rate_hz=7812.0 * (7800 - lost) / 7800)
    finding = only(judge_sensor(m))
    assert finding.code == "loss" and finding.severity is severity and f"{lost} of 7800" in finding.what


@pytest.mark.unit
def test_reorder_duplicates_and_malformed_are_warnings() -> None:
    verdict = judge_sensor(replace(HEALTHY_SENSOR, out_of_order=2, duplicate=1, malformed=4))
    assert set(verdict.codes) == {"reorder", "malformed"} and verdict.ok


@pytest.mark.unit
def test_saturation_bits_are_named_and_a_problem() -> None:
    word = int(RdtStatus.FT_OUT_OF_RANGE | RdtStatus.ANY_ERROR)
    assert word == 0xC0000000
    finding = only(judge_sensor(replace(HEALTHY_SENSOR, status_or=word, status_records=12, saturated_records=12)))
    assert finding.code == "saturation" and finding.severity is Severity.PROBLEM
    assert "0xc0000000" in finding.what and "FT_OUT_OF_RANGE" in finding.what and "12 of 7800" in finding.what


@pytest.mark.unit
def test_gage_saturation_and_a_broken_gage_are_both_reported() -> None:
    word = int(RdtStatus.GAGE_OUT_OF_RANGE | RdtStatus.BROKEN_GAGE | RdtStatus.ANY_ERROR)
    verdict = judge_sensor(replace(HEALTHY_SENSOR, status_or=word, status_records=1))
    assert verdict.codes == ("saturation", "sensor_error") and "BROKEN_GAGE" in verdict.findings[1].what


@pytest.mark.unit
def test_error_summary_bit_alone_is_a_sensor_error() -> None:
    assert only(judge_sensor(replace(HEALTHY_SENSOR, status_or=0x80000000, status_records=1))).code == "sensor_error"


@pytest.mark.unit
def test_latched_monitor_condition_is_a_warning() -> None:
    verdict = judge_sensor(replace(HEALTHY_SENSOR, status_or=0x00010000, status_records=7800))
    assert only(verdict).code == "status_warning" and "MONITOR_CONDITION_LATCHED" in only(verdict).what
    assert verdict.ok


@pytest.mark.unit
def test_ft_sequence_stalls_are_a_warning() -> None:
    verdict = judge_sensor(replace(HEALTHY_SENSOR, ft_stalls=10))
    assert only(verdict).code == "ft_stall" and verdict.ok


@pytest.mark.parametrize(
    ("connect", "code"),
    [(Reachability.REFUSED, "refused"), (Reachability.TIMEOUT, "no_answer"), (Reachability.UNREACHABLE, "no_answer"),
     (Reachability.UNRESOLVED, "no_answer")],
)
@pytest.mark.unit
def test_unreachable_controller(connect: Reachability, code: str) -> None:
    m = RobotMeasurement(HEALTHY_ROBOT.target, 1.0, connect, connect_error="boom")
    finding = only(judge_robot(m))
    assert finding.code == code and finding.severity is Severity.PROBLEM and "192.168.1.10" in finding.what


@pytest.mark.unit
def test_something_else_answering_on_the_rtde_port() -> None:
    m = RobotMeasurement(HEALTHY_ROBOT.target, 1.0, Reachability.OK, speaks_rtde=False,
                         handshake_error="RTDEFramingError: bad package header")
    finding = only(judge_robot(m))
    assert finding.code == "not_rtde" and "does not speak RTDE" in finding.what


@pytest.mark.unit
def test_web_server_on_the_rtde_port_is_not_rtde() -> None:
    """A server that answers anything with an HTTP error (what a proxy or web server does)."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.4", 0))
        listener.listen(1)
        listener.settimeout(2.0)

        def answer_http() -> None:
            connection, _ = listener.accept()
            with connection:
                connection.sendall(b"HTTP/1.0 400 Bad Request\r\n\r\n")
                connection.recv(64)

        thread = threading.Thread(target=answer_http)
        thread.start()
        try:
            m = measure_robot(RobotTarget("127.0.0.4", listener.getsockname()[1], timeout_s=0.5), LISTEN_S)
        finally:
            thread.join(3.0)
    assert not thread.is_alive()
    assert m.connect is Reachability.OK and not m.speaks_rtde and "RTDEFramingError" in m.handshake_error
    assert judge_robot(m).codes == ("not_rtde",)


@pytest.mark.unit
def test_silent_server_on_the_rtde_port_fails_the_handshake(sensor: SimulatedAxia80) -> None:
    m = measure_robot(RobotTarget("127.0.0.2", sensor.http_port, timeout_s=0.3), LISTEN_S)  # waits for a line
    assert m.protocol_accepted is None and "no V reply" in m.handshake_error
    finding = only(judge_robot(m))
    assert finding.code == "handshake" and "does not answer the RTDE handshake" in finding.fix


@pytest.mark.unit
def test_refused_protocol_stops_the_verdict_there() -> None:
    m = RobotMeasurement(HEALTHY_ROBOT.target, 1.0, Reachability.OK, protocol_accepted=False)
    assert only(judge_robot(m)).code == "protocol"


@pytest.mark.unit
def test_not_found_names_every_missing_variable_and_the_version() -> None:
    m = replace(HEALTHY_ROBOT, controller_version=ControllerVersion(5, 3, 0, 0),
                not_found=("actual_TCP_force", "runtime_state"))
    finding = only(judge_robot(m))
    assert finding.code == "not_found" and finding.severity is Severity.PROBLEM
    assert "5.3.0.0" in finding.what and "actual_TCP_force, runtime_state" in finding.what
    assert "update PolyScope" in finding.fix


@pytest.mark.unit
def test_handshake_failure_and_no_data() -> None:
    failed = replace(HEALTHY_ROBOT, handshake_error="TimeoutError: no S reply", packages=0)
    assert only(judge_robot(failed)).code == "handshake"
    silent = replace(HEALTHY_ROBOT, packages=0, distinct_timestamps=0, first_arrival_s=None, last_arrival_s=None,
                     rate_hz=None, robot_modes=(), safety_modes=())
    assert only(judge_robot(silent)).code == "no_data"


@pytest.mark.unit
def test_controller_stops_sending() -> None:
    verdict = judge_robot(replace(HEALTHY_ROBOT, last_arrival_s=0.4, stream_error="ConnectionError: closed"))
    assert "data_stopped" in verdict.codes and not verdict.ok


@pytest.mark.unit
def test_rate_below_the_requested_frequency() -> None:
    finding = only(judge_robot(replace(HEALTHY_ROBOT, rate_hz=125.0, distinct_timestamps=125)))
    assert finding.code == "rate" and "125 distinct samples/s" in finding.what and "500" in finding.what


@pytest.mark.unit
def test_cb3_controller_is_a_warning() -> None:
    verdict = judge_robot(replace(HEALTHY_ROBOT, controller_version=ControllerVersion(3, 15, 0, 0)))
    assert only(verdict).code == "cb3" and verdict.ok


@pytest.mark.unit
def test_protective_stop_is_a_problem() -> None:
    verdict = judge_robot(replace(HEALTHY_ROBOT, safety_modes=(1, int(SafetyMode.PROTECTIVE_STOP))))
    finding = only(verdict)
    assert finding.code == "protective_stop" and "PROTECTIVE_STOP" in finding.what and "teach pendant" in finding.fix
    assert not verdict.ok


@pytest.mark.unit
def test_emergency_stop_is_a_problem_and_reduced_mode_a_warning() -> None:
    assert only(judge_robot(replace(HEALTHY_ROBOT, safety_modes=(7,)))).code == "safety_stop"
    reduced = judge_robot(replace(HEALTHY_ROBOT, safety_modes=(2,)))
    assert only(reduced).code == "safety_mode" and reduced.ok


@pytest.mark.unit
def test_robot_not_running_is_a_warning_with_the_mode_name() -> None:
    verdict = judge_robot(replace(HEALTHY_ROBOT, robot_modes=(3,)))
    assert only(verdict).code == "robot_not_running" and "POWER_OFF" in only(verdict).what and verdict.ok


@pytest.mark.unit
def test_rate_fit_is_unbiased_by_bursts() -> None:
    # 8 records per 1 ms tick, arriving together: 8000 records/s; (n - 1) / span would say 8007
    arrival = 1e-3 * (1 + np.arange(8000) // 8)
    assert fit_rate_hz(arrival, range(8000)) == pytest.approx(8000.0, rel=1e-3)
    assert fit_rate_hz([0.1], [0]) is None


# --------------------------------------------------------------------------------- I/O: devices


@pytest.fixture
def sensor(request: pytest.FixtureRequest) -> Iterator[SimulatedAxia80]:
    faults = getattr(request, "param", Axia80Faults())
    config = SimulatedAxia80Config(host="127.0.0.2", port=0, http_port=0, rate_hz=SIM_RATE_HZ, faults=faults)
    with SimulatedAxia80(SinusoidWrenchSource(WRENCH, NOISE_AMPLITUDE, 37.0, SIM_RATE_HZ), config) as device:
        yield device


@pytest.fixture
def frozen_sensor() -> Iterator[SimulatedAxia80]:
    """A sensor that repeats one reading (as a simulator behind real time did)."""
    config = SimulatedAxia80Config(host="127.0.0.2", port=0, http_port=0, rate_hz=SIM_RATE_HZ)
    with SimulatedAxia80(ConstantWrenchSource(WRENCH), config) as device:
        yield device


@pytest.fixture
def robot(request: pytest.FixtureRequest) -> Iterator[SimulatedURController]:
    faults = getattr(request, "param", RTDEFaults())
    with SimulatedURController(StaticRobotSource(), SimulatedURConfig(host="127.0.0.3", port=0), faults) as device:
        yield device


def sensor_target(device: SimulatedAxia80) -> SensorTarget:
    return SensorTarget("127.0.0.2", device.address[1], device.http_port, timeout_s=1.0)


def robot_target(device: SimulatedURController) -> RobotTarget:
    return RobotTarget("127.0.0.3", device.address[1], timeout_s=0.5)


def free_port(kind: int) -> int:
    return testing.free_port(kind, "127.0.0.4")


def cli(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    probe.add_arguments(parser)
    return parser.parse_args(["--duration", str(LISTEN_S), "--timeout", "1.0", *argv])


@pytest.mark.live
def test_healthy_simulated_devices_pass(sensor: SimulatedAxia80, robot: SimulatedURController,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    args = cli("--ft-host", "127.0.0.2", "--ft-port", str(sensor.address[1]), "--http-port", str(sensor.http_port),
               "--ft-rate", str(SIM_RATE_HZ), "--robot-host", "127.0.0.3", "--rtde-port", str(robot.address[1]))
    sent_before = robot.stats().data_packages_sent
    code = probe.run(args)
    sent_per_s = (robot.stats().data_packages_sent - sent_before) / LISTEN_S  # it streams only while the probe listens
    out = capsys.readouterr().out
    if code != 0 and "distinct samples/s" in out and out.count("VERDICT      OK") == 1 and sent_per_s < 0.9 * 500:
        # the simulated controller itself fell behind (a busy machine starves its thread): the probe was
        # right to say so, and that is all this run can show
        pytest.skip(f"the simulated controller sent {sent_per_s:.0f} packages/s over the probe; the probe flagged it")
    assert code == 0, out
    assert out.count("VERDICT      OK") == 2 and "RESULT: all OK" in out
    assert "5.23.0.0" in out and "1000000 counts/N" in out and "RUNNING" in out and "NORMAL" in out
    assert not sensor.stats().streaming  # the probe sent stop


@pytest.mark.live
def test_sensor_measurement_matches_the_simulated_device(sensor: SimulatedAxia80) -> None:
    m = measure_sensor(sensor_target(sensor), LISTEN_S)
    assert m.settings is not None and m.settings.calibration == Calibration.axia80()
    assert m.settings.rdt_rate_hz == SIM_RATE_HZ and m.settings.product_name == sensor.config.product_name
    assert m.records == m.delivered > 0.5 * SIM_RATE_HZ * LISTEN_S
    assert (m.lost, m.out_of_order, m.duplicate, m.malformed, m.status_or) == (0, 0, 0, 0, 0)
    assert m.ft_step == pytest.approx(sensor.config.internal_rate_hz / SIM_RATE_HZ, rel=0.01)  # 7812 / 2000
    assert m.sensor_rate_hz == pytest.approx(SIM_RATE_HZ, rel=0.1)
    assert m.wrench_mean == pytest.approx(WRENCH, abs=0.2 * max(NOISE_AMPLITUDE))
    assert m.wrench_std == pytest.approx(np.asarray(NOISE_AMPLITUDE) / np.sqrt(2), rel=0.3)  # a sine's sd
    assert judge_sensor(m, SensorExpectation(rate_hz=SIM_RATE_HZ)).ok


@pytest.mark.live
def test_probe_flags_a_frozen_simulated_sensor(frozen_sensor: SimulatedAxia80, capsys: pytest.CaptureFixture[str]) -> None:
    args = cli("--only", "sensor", "--ft-host", "127.0.0.2", "--ft-port", str(frozen_sensor.address[1]),
               "--http-port", str(frozen_sensor.http_port), "--ft-rate", str(SIM_RATE_HZ))
    assert probe.run(args) == 1
    out = capsys.readouterr().out
    assert "PROBLEM: all" in out and "the signal is frozen" in out and "FROZEN" in out


@pytest.mark.unit
def test_the_shipped_config_is_read_by_default() -> None:
    sensor_target, expectation, robot_target = probe._targets(cli())
    from flexserve.daemon.config import DEFAULT_CONFIG, load_config

    shipped = load_config(DEFAULT_CONFIG)
    assert (sensor_target.host, sensor_target.rdt_port, sensor_target.bind_host) == (
        shipped.ft_sensor.host, shipped.ft_sensor.port, shipped.ft_sensor.bind_host)
    assert expectation.rate_hz == shipped.estimation.sensor_rate_hz
    assert robot_target.frequency_hz == shipped.robot_controller.frequency_hz


@pytest.mark.live
def test_rate_setting_found_against_the_daemon_default(sensor: SimulatedAxia80) -> None:
    verdict = judge_sensor(measure_sensor(sensor_target(sensor), LISTEN_S))  # daemon expects 7812 Hz
    assert verdict.codes == ("rate_setting",)


@pytest.mark.live
@pytest.mark.parametrize("sensor", [Axia80Faults(silent=True)], indirect=True)
def test_silent_sensor_with_a_web_server_means_firewall(sensor: SimulatedAxia80) -> None:
    m = measure_sensor(sensor_target(sensor), LISTEN_S)
    assert m.settings is not None and m.records == 0 and m.receive_errors == 0
    assert judge_sensor(m).codes == ("firewall",)


@pytest.mark.live
@pytest.mark.parametrize("sensor", [Axia80Faults(status_bits=0xC0000000)], indirect=True)
def test_saturation_bits_from_the_device(sensor: SimulatedAxia80) -> None:
    m = measure_sensor(sensor_target(sensor), LISTEN_S)
    assert m.status_or == 0xC0000000 and m.saturated_records == m.status_records == m.delivered > 0
    assert judge_sensor(m, SensorExpectation(rate_hz=SIM_RATE_HZ)).codes == ("saturation",)


@pytest.mark.live
def test_another_client_taking_the_stream(sensor: SimulatedAxia80) -> None:
    """A second client sends a start command 0.1 s into a 0.6 s probe: the stream moves to it."""
    stop = threading.Event()
    received = []

    def thief() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            sock.settimeout(0.05)
            if stop.wait(0.1):
                return
            sock.sendto(pack_request(RdtCommand.START_REALTIME), sensor.address)
            while not stop.is_set():
                try:
                    received.append(len(sock.recv(2048)))
                except TimeoutError:
                    pass
            sock.sendto(pack_request(RdtCommand.STOP), sensor.address)

    thread = threading.Thread(target=thief)
    thread.start()
    try:
        m = measure_sensor(sensor_target(sensor), 0.6)
    finally:
        stop.set()
        thread.join(2.0)
    assert not thread.is_alive() and received  # the thief got the stream
    assert m.records > 0 and m.last_arrival_s is not None and m.last_arrival_s < 0.3
    verdict = judge_sensor(m, SensorExpectation(rate_hz=SIM_RATE_HZ))
    assert "stream_taken" in verdict.codes and not verdict.ok


@pytest.mark.live
def test_nothing_listening_anywhere(capsys: pytest.CaptureFixture[str]) -> None:
    args = cli("--ft-host", "127.0.0.4", "--ft-port", str(free_port(socket.SOCK_DGRAM)),
               "--http-port", str(free_port(socket.SOCK_STREAM)), "--robot-host", "127.0.0.4",
               "--rtde-port", str(free_port(socket.SOCK_STREAM)))
    assert probe.run(args) == 1
    out = capsys.readouterr().out
    assert "nothing listens on UDP port" in out and "refuses tcp/" in out
    assert "RESULT: PROBLEM with F/T sensor 127.0.0.4 and UR controller 127.0.0.4" in out


@pytest.mark.live
def test_measurements_when_nothing_listens() -> None:
    sensor_m = measure_sensor(SensorTarget("127.0.0.4", free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM),
                                           timeout_s=1.0), LISTEN_S)
    assert sensor_m.http is Reachability.REFUSED and sensor_m.records == 0 and sensor_m.receive_errors > 0
    assert judge_sensor(sensor_m).codes == ("nothing_listening",)
    robot_m = measure_robot(RobotTarget("127.0.0.4", free_port(socket.SOCK_STREAM), timeout_s=1.0), LISTEN_S)
    assert robot_m.connect is Reachability.REFUSED and judge_robot(robot_m).codes == ("refused",)


@pytest.mark.live
def test_robot_measurement_matches_the_simulated_controller(robot: SimulatedURController) -> None:
    m = measure_robot(robot_target(robot), LISTEN_S)
    assert m.protocol_accepted and m.controller_version == ControllerVersion(5, 23, 0, 0) and m.not_found == ()
    assert m.robot_modes == (7,) and m.safety_modes == (1,)
    assert m.distinct_timestamps == m.packages > 0.5 * 500 * LISTEN_S and m.timestamp_regressions == 0
    assert m.rate_hz == pytest.approx(500.0, rel=0.1)
    assert judge_robot(m).ok
    requested = robot.stats().output_requests[-1]
    assert requested.frequency_hz == 500.0 and requested.raw_names.split(",") == list(RobotTarget().variables)


@pytest.mark.live
@pytest.mark.parametrize("robot", [RTDEFaults(not_found=frozenset({"actual_TCP_force", "runtime_state"}))],
                         indirect=True)
def test_not_found_is_named_and_the_rest_still_measured(robot: SimulatedURController) -> None:
    m = measure_robot(robot_target(robot), LISTEN_S)
    assert m.not_found == ("actual_TCP_force", "runtime_state")
    assert m.packages > 0 and m.safety_modes == (1,)  # streamed with the variables the controller knows
    assert judge_robot(m).codes == ("not_found",)


@pytest.mark.live
@pytest.mark.parametrize("robot", [RTDEFaults(protective_stop_after_s=0.0)], indirect=True)
def test_protective_stop_from_the_controller(robot: SimulatedURController, capsys: pytest.CaptureFixture[str]) -> None:
    assert probe.run(cli("--only", "robot", "--robot-host", "127.0.0.3", "--rtde-port", str(robot.address[1]))) == 1
    out = capsys.readouterr().out
    assert "PROTECTIVE_STOP" in out and "F/T sensor" not in out  # --only robot: the sensor is not probed


@pytest.mark.live
@pytest.mark.parametrize("robot", [RTDEFaults(stall_after_s=0.0)], indirect=True)
def test_controller_that_serves_no_request(robot: SimulatedURController) -> None:
    m = measure_robot(robot_target(robot), LISTEN_S)
    assert m.connect is Reachability.OK and m.protocol_accepted is None and m.packages == 0
    assert "TimeoutError" in m.handshake_error
    assert judge_robot(m).codes == ("handshake",)


@pytest.mark.live
@pytest.mark.parametrize("robot", [RTDEFaults(stall_after_s=0.1)], indirect=True)
def test_controller_that_stops_sending(robot: SimulatedURController) -> None:
    m = measure_robot(robot_target(robot), 0.6)
    assert m.packages > 0 and m.last_arrival_s is not None and m.last_arrival_s < 0.3
    assert "data_stopped" in judge_robot(m).codes


@pytest.mark.live
def test_addresses_and_rates_come_from_the_daemon_config(tmp_path: Path, sensor: SimulatedAxia80,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("flexserve.daemon.config")
    config = tmp_path / "flexserve.toml"
    config.write_text(
        f'[ft_sensor]\nhost = "127.0.0.2"\nport = {sensor.address[1]}\nhttp_port = {sensor.http_port}\n'
        'bind_host = "127.0.0.1"\n'
        f"[estimation]\nsensor_rate_hz = {SIM_RATE_HZ}\n"
    )
    assert probe.run(cli("--config", str(config), "--only", "sensor")) == 0
    assert "VERDICT      OK" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [(("--ft-port", "70000"), "port"), (("--rtde-frequency", "1000"), "frequency"), (("--duration", "0"), "duration")],
)
@pytest.mark.live
def test_bad_arguments_exit_2(argv: tuple[str, ...], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert probe.run(cli(*argv)) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""  # refused before anything was probed
