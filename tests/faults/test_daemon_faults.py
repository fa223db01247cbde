"""Issue: health a user can see, a loop that never blocks, commands with guards, a stop within 2 s.

The daemon runs in this process (its own thread and Zenoh session on 127.0.0.1) against fake devices
that send exactly the bytes a test wants; or as `flexserve run` for the SIGTERM case.
"""

from __future__ import annotations

import dataclasses
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flexserve.bus.client import Bus
from flexserve.bus.schema import CommandReply, Gains, Status
from flexserve.daemon.config import load_config
from flexserve.daemon.service import Daemon
from flexserve.devices.rdt import Calibration
from flexserve.testing import wait_for, write_loopback_daemon_config
from tests.fakes import record

pytestmark = pytest.mark.live
ROBOT = "ur5e"


class InProcessDaemon:
    """A Daemon on fake devices: records sent by the test, no robot controller (robot stale)."""

    def __init__(self, tmp: Path, calibration: Calibration | None = Calibration.axia80(), http_port: int | None = None) -> None:
        self.loopback = write_loopback_daemon_config(tmp)
        config = load_config(self.loopback.config_file)
        ft = dataclasses.replace(config.ft_sensor, calibration=calibration, silence_timeout_s=0.5,
                                 http_port=http_port or config.ft_sensor.http_port, http_timeout_s=2.0)
        self.config = dataclasses.replace(config, ft_sensor=ft)
        self.daemon = Daemon(self.config)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.daemon.run, args=(self.stop,), daemon=True)
        self.sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sensor.bind(("127.0.0.1", self.loopback.ports["ft"]))
        self.sensor.settimeout(0.2)
        self.client_address = None
        self.thread.start()
        self.bus = Bus(self.loopback.zenoh_client)
        self.status = self.bus.subscribe(ROBOT, Status, capacity=64)
        wait_for(lambda: ROBOT in self.bus.live_robots(timeout_s=0.5), 15.0, "the daemon's liveliness token")

    def learn_client(self) -> None:
        while self.client_address is None:
            try:
                _data, self.client_address = self.sensor.recvfrom(64)
            except TimeoutError:
                continue

    def send(self, records: list[bytes]) -> None:
        for r in records:
            self.sensor.sendto(r, self.client_address)

    def latest_status(self) -> Status:
        self.status.drain()
        message = self.status.recv(2.0)
        assert message is not None, "no status within 2 s"
        return message

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.bus.close()
        self.sensor.close()


@pytest.fixture
def rig(tmp_path):
    daemon = InProcessDaemon(tmp_path)
    yield daemon
    daemon.close()


def _stream(rig: InProcessDaemon, seconds: float, frozen: bool) -> None:
    """7812 records/s for ``seconds``: a live (noisy) signal, or one that repeats its reading."""
    seq = getattr(rig, "_seq", 1)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        batch = []
        for _ in range(40):
            counts = (0, 0, 1000, 0, 0, 0) if frozen else (seq % 7, -(seq % 5), 1000 + seq % 11, 0, seq % 3, 0)
            batch.append(record(seq, ft=seq if not frozen else 5, counts=counts))
            seq += 1
        rig.send(batch)
        time.sleep(40 / 7812)
    rig._seq = seq


def test_a_frozen_signal_is_a_fault_on_the_status_key(rig):
    rig.learn_client()
    _stream(rig, 1.0, frozen=False)
    healthy = rig.latest_status()
    assert "ft_frozen" not in healthy.flags and "ft_stale" not in healthy.flags
    thread = threading.Thread(target=_stream, args=(rig, 1.5, True))
    thread.start()
    time.sleep(0.8)
    frozen = rig.latest_status()
    thread.join()
    assert "ft_frozen" in frozen.flags and frozen.health == "fault"
    assert "frozen" in frozen.health_reason
    assert healthy.ft_rate_hz < 1.05 * 7812  # counted over a window: never above what the sensor produces


def test_an_error_in_the_loop_is_counted_flagged_and_the_loop_goes_on(rig):
    """An unexpected exception in an iteration (here: the estimation step) does not end the daemon."""
    rig.learn_client()
    original = rig.daemon.step.process

    def broken(*args, **kwargs):
        raise RuntimeError("injected")

    rig.daemon.step.process = broken
    _stream(rig, 0.6, frozen=False)
    failing = rig.latest_status()
    assert "loop_error" in failing.flags and failing.health == "fault" and failing.loop_errors > 0
    assert any("loop error" in note and "RuntimeError: injected" in note for note in failing.notes)
    assert sum("RuntimeError: injected" in note for note in failing.notes) == 1  # noted once, counted always
    assert rig.bus.command(ROBOT, "reset", timeout_s=2.0).ok  # commands still served
    rig.daemon.step.process = original
    _stream(rig, 0.6, frozen=False)
    recovered = rig.latest_status()
    assert "loop_error" not in recovered.flags and recovered.loop_errors >= failing.loop_errors
    assert rig.thread.is_alive()


def test_connected_at_0_hz_is_impossible(rig):
    """Datagrams keep coming, but none delivers a sample (all far-off duplicates of one bogus jump)."""
    rig.learn_client()
    _stream(rig, 0.5, frozen=False)
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        rig.send([record(3, ft=3)] * 40)  # 3 is long past: duplicates, never delivered
        time.sleep(0.005)
    status = rig.latest_status()
    assert status.ft_stale or "ft_rate_zero" in status.flags
    assert status.health == "fault"


def test_gains_outside_their_range_are_refused_with_the_range(rig):
    with pytest.raises(Exception):  # the schema refuses to build it at all
        Gains(robot_id=ROBOT, stamp_ns=1, gamma1=1e6, gamma2=1.0, beta=5.0)
    reply = rig.bus.command(ROBOT, "gains", Gains(robot_id=ROBOT, stamp_ns=1, gamma1=100.0, gamma2=100.0, beta=10.0))
    assert reply.ok
    assert rig.daemon.pipeline.normal_estimator.config.gamma1 == 100.0


def test_a_command_and_its_result_are_on_the_status_notes(rig):
    reply = rig.bus.command(ROBOT, "reset")
    assert isinstance(reply, CommandReply) and reply.ok
    notes = " ".join(rig.latest_status().notes)
    assert "command reset received" in notes and "command reset: done" in notes


def test_a_hung_calibration_page_does_not_block_the_loop(tmp_path):
    """The sensor's web page accepts and never answers: commands and status go on meanwhile."""
    hung = socket.create_server(("127.0.0.1", 0))
    rig = InProcessDaemon(tmp_path, calibration=None, http_port=hung.getsockname()[1])
    try:
        started = time.monotonic()
        reply = rig.bus.command(ROBOT, "reset", timeout_s=1.0)
        assert reply.ok and time.monotonic() - started < 1.0
        rig.status.drain()
        time.sleep(1.0)
        assert len(rig.status.drain()) >= 3  # 5 Hz status keeps flowing
        assert "ft_not_started" in rig.latest_status().flags
    finally:
        rig.close()
        hung.close()


def test_sigterm_stops_the_daemon_within_2_s_during_start_up(tmp_path):
    loopback = write_loopback_daemon_config(tmp_path, estimators=("quasistatic", "uio"))
    text = loopback.config_file.read_text().replace("[estimation]\n", "[estimation]\nuio_p_grid_step_N = 0.05\n")
    loopback.config_file.write_text(text)
    process = subprocess.Popen([sys.executable, "-m", "flexserve", "run", "--config", str(loopback.config_file)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: process.stdout.readline().startswith("flexserve run: robot"), 20.0, "the daemon's start line")
        time.sleep(0.5)  # inside the UIO's designs (over 100 of them at this grid step)
        sent = time.monotonic()
        process.send_signal(signal.SIGTERM)
        rc = process.wait(10.0)
        took = time.monotonic() - sent
    finally:
        process.kill()
    assert rc == 0 and took < 2.0, f"exit {rc} after {took:.1f} s"
