"""The daemon end to end on loopback: simulated rig (this process) → `flexserve run` (a subprocess) → Zenoh → here.

Everything binds to 127.0.0.1 on free ports; every wait is bounded; the fixture ends the daemon and
the rig. Tests run in file order: accuracy first, then commands, then injected faults.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flexserve.bus.client import Bus
from flexserve.bus.schema import (
    CommandReply,
    Estimate,
    Gains,
    ReferenceNormal,
    Status,
    WrenchBatch,
    decode,
)
from flexserve.daemon.service import sensor_rate_note
from flexserve.devices.rdt import RdtStatus
from flexserve.estimation.surfaces import angle_between_deg
from flexserve.sim.netft_server import Axia80Faults
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.rig import RigConfig, SimulatedRig
from flexserve.sim.rtde_server import RTDEFaults
from flexserve.sim.scenarios import make_scenario
from flexserve.testing import wait_for, write_loopback_daemon_config

pytestmark = pytest.mark.live

ROBOT = "ur5e"
APPROACH_S = 3.0  # the daemon boots and tares while the tip is still in the air
PLANE_NORMAL = np.array([np.sin(np.radians(20)), 0.0, np.cos(np.radians(20))])


class Harness:
    def __init__(self, tmp: Path) -> None:
        self.loopback = loopback = write_loopback_daemon_config(tmp)
        self.ports, self.config_file = loopback.ports, loopback.config_file
        self.daemon = subprocess.Popen([sys.executable, "-m", "flexserve", "run", "--config", str(self.config_file)],
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.bus = Bus(loopback.zenoh_client)
        self.rig: SimulatedRig | None = None
        self.estimates = self.bus.subscribe(ROBOT, Estimate, capacity=4096)
        self.status = self.bus.subscribe(ROBOT, Status, capacity=256)
        self.reference = self.bus.subscribe(ROBOT, ReferenceNormal, newest_only=True)
        wait_for(lambda: ROBOT in self.bus.live_robots(timeout_s=0.5), 30.0, "the daemon's liveliness token")
        scenario = dataclasses.replace(make_scenario("plane"), approach_s=APPROACH_S)
        rig_config = RigConfig(scenario="plane", ft_port=self.ports["ft"], http_port=self.ports["http"], rtde_port=self.ports["rtde"])
        self.rig = SimulatedRig(rig_config, plant=Plant(scenario, PlantConfig(noise=rig_config.plant_config().noise))).start()

    def plant_progress_s(self) -> float:
        """How far the plant has actually got (it falls behind the wall clock on a loaded machine)."""
        return self.rig.stats().plant_time_s

    def collect(self, seconds: float) -> list[Estimate]:
        self.estimates.drain()
        deadline = time.monotonic() + seconds
        out = []
        while time.monotonic() < deadline:
            message = self.estimates.recv(0.1)
            if message is not None:
                out.append(message)
        return out

    def latest_status(self, after_s: float = 0.5) -> Status:
        """The newest status published at least ``after_s`` from now."""
        self.status.drain()
        time.sleep(after_s)
        message = self.status.recv(2.0)
        assert message is not None, "no status message within 2 s"
        return ([message] + self.status.drain())[-1]

    def close(self) -> str:
        output = ""
        if self.daemon.poll() is None:
            self.daemon.terminate()
            try:
                output, _ = self.daemon.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                output, _ = self.daemon.communicate()
        self.bus.close()
        if self.rig is not None:
            self.rig.close()
        return output


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    h = Harness(tmp_path_factory.mktemp("daemon"))
    try:
        yield h
    finally:
        h.close()


def in_contact_estimates(h: Harness, seconds: float) -> Estimate:
    wait_for(lambda: h.rig.truth().in_contact[-1], 15.0, "the tip to touch the plane")
    return [m for m in h.collect(seconds) if m.n_samples]


def test_estimates_arrive_at_the_estimation_rate(harness):
    wait_for(lambda: harness.plant_progress_s() > APPROACH_S - 0.5, 15.0, "the approach")
    messages = harness.collect(2.0)
    stamps = np.concatenate([m.sample_stamp_ns for m in messages])
    assert len(stamps) > 2.0 * 300, f"only {len(stamps)} estimates in 2 s"
    assert np.median(np.diff(stamps)) * 1e-9 == pytest.approx(0.002, rel=0.1)
    assert all(m.estimator == "quasistatic" for m in messages)


def test_contact_point_lies_on_the_surface_and_the_path(harness):
    """The estimated contact point (deflection and foreshortening included) sits on the plane, on the path.

    Both checks are independent of time alignment: the path is a straight line y = 0 on the plane.
    """
    messages = in_contact_estimates(harness, 1.5)
    valid = np.concatenate([m.valid & m.in_contact for m in messages])
    point = np.concatenate([m.contact_point_world for m in messages])[valid]
    surface = harness.rig.plant.scenario.surface
    assert len(point) > 300
    height_mm = 1e3 * np.abs(surface.height_above(point))
    assert np.median(height_mm) < 0.25, f"contact point {np.median(height_mm):.3f} mm off the plane"
    assert np.median(np.abs(point[:, 1])) * 1e3 < 0.25


def test_normal_converges_on_the_plane(harness):
    wait_for(lambda: harness.plant_progress_s() > APPROACH_S + 0.3 + 2.0, 20.0, "2 s of sliding")
    messages = harness.collect(0.5)
    normals = np.concatenate([m.normal_world for m in messages])
    errors = angle_between_deg(normals, np.tile(PLANE_NORMAL, (len(normals), 1)))
    assert np.median(errors) < 3.0, f"normal error {np.median(errors):.2f} deg"
    reference = harness.reference.recv(1.0)
    assert reference is not None and reference.surface == "plane"
    assert angle_between_deg(reference.normal_world[None], PLANE_NORMAL[None])[0] < 1e-6


def test_reset_and_gains_through_queryables(harness):
    reply = harness.bus.command(ROBOT, "reset")
    assert reply.ok and "reset" in reply.message
    assert any("reset" in note for note in harness.latest_status().notes)
    reply = harness.bus.command(ROBOT, "gains", Gains(robot_id=ROBOT, stamp_ns=time.time_ns(), gamma1=30.0, gamma2=30.0, beta=5.0))
    assert reply.ok and "gamma1=30" in reply.message
    assert not harness.bus.command(ROBOT, "gains", None).ok  # no payload
    bad = json.dumps({"message_type": "Gains", "schema_version": "2.0", "robot_id": ROBOT, "stamp_ns": 0,
                      "gamma1": 30.0, "gamma2": 30.0, "beta": -1.0}).encode()
    replies = list(harness.bus.session.get(f"flexserve/{ROBOT}/@cmd/gains", payload=bad, timeout=3.0))
    reply = decode(replies[0].ok.payload.to_bytes(), CommandReply)
    assert not reply.ok and "Gains.beta" in reply.message
    snapshot = harness.bus.get_config(ROBOT)
    assert snapshot.config["robot_controller"]["port"] == harness.ports["rtde"]


def test_saturation_marks_estimates_invalid(harness):
    harness.rig.ft_server.set_faults(Axia80Faults(status_bits=int(RdtStatus.FT_OUT_OF_RANGE)))
    try:
        time.sleep(0.3)
        messages = harness.collect(0.5)
        status = harness.latest_status()
    finally:
        harness.rig.ft_server.set_faults(Axia80Faults())
    reasons = set(np.concatenate([m.invalid_reason for m in messages]))
    assert reasons == {"sensor saturated"} and not any(m.valid.any() for m in messages)
    assert status.saturated


def test_malformed_datagrams_are_counted_and_estimates_continue(harness):
    before = harness.latest_status(0.3).rdt_malformed
    harness.rig.ft_server.set_faults(Axia80Faults(seed=1, wrong_length_probability=0.05))
    try:
        messages = harness.collect(1.0)
    finally:
        harness.rig.ft_server.set_faults(Axia80Faults())
    assert harness.latest_status().rdt_malformed > before
    assert sum(m.n_samples for m in messages) > 300 and all(m.valid.all() for m in messages[-5:])


def test_sensor_silence_then_recovery(harness):
    harness.rig.ft_server.set_faults(Axia80Faults(silent=True))
    try:
        wait_for(lambda: any(s.ft_stale for s in harness.status.drain()), 5.0, "ft_stale on the status key")
    finally:
        harness.rig.ft_server.set_faults(Axia80Faults())
    wait_for(lambda: any(not s.ft_stale and s.estimate_rate_hz > 300 for s in harness.status.drain()), 10.0, "recovery")


def test_robot_stream_drop_then_reconnect(harness):
    before = harness.latest_status(0.2).rtde_reconnects
    harness.rig.rtde_server.set_faults(RTDEFaults(close_after_s=0.0))
    time.sleep(0.3)
    harness.rig.rtde_server.set_faults(RTDEFaults())
    wait_for(lambda: any(s.rtde_reconnects > before and not s.robot_stale for s in harness.status.drain()), 10.0, "the RTDE reconnect")
    wait_for(lambda: any(s.rtde_rate_hz > 400 for s in harness.status.drain()), 5.0, "the full RTDE rate again")


def test_slow_subscriber_does_not_stall_the_daemon(harness):
    """A subscriber (its own session, as another process would be) that never reads its queue."""
    slow_bus = Bus(harness.loopback.zenoh_client)
    try:
        slow_bus.subscribe(ROBOT, WrenchBatch, capacity=1)  # fills at once, then blocks its session
        slow_bus.subscribe(ROBOT, Estimate, capacity=1)
        time.sleep(1.5)
        assert harness.latest_status().estimate_rate_hz > 300
        assert harness.collect(0.5)  # the other subscribers are still served
    finally:
        slow_bus.close()


def test_tare_through_queryable(harness):
    wait_for(lambda: harness.latest_status() is not None and "Taring" not in " ".join(harness.latest_status().notes),
             10.0, "the start-up tare")
    in_contact = bool(harness.collect(0.3)[-1].in_contact[-1])
    reply = harness.bus.command(ROBOT, "tare", timeout_s=3.0)
    if in_contact:  # guarded: the contact force would become the bias
        assert not reply.ok and "in contact" in reply.message
        reply = harness.bus.command(ROBOT, "tare", timeout_s=3.0, force=True)
    assert reply.ok and "tared over" in reply.message
    status = harness.latest_status()
    assert any("command tare" in note for note in status.notes)  # every command and its result is on the status


def test_sigterm_shuts_down_cleanly(harness):
    output = harness.close()
    assert harness.daemon.returncode == 0, output
    assert "stopped" in output


def test_config_error_names_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[ft_sensor]\nport = 70000\n[estimation]\nestimators = ['magic']\n")
    result = subprocess.run([sys.executable, "-m", "flexserve", "run", "--config", str(bad)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "port" in result.stderr and "70000" in result.stderr
    typo = tmp_path / "typo.toml"
    typo.write_text("[normal]\ngama1 = 3.0\n")
    result = subprocess.run([sys.executable, "-m", "flexserve", "run", "--config", str(typo)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "gama1" in result.stderr


def test_a_sensor_rate_other_than_the_configured_one_is_told_on_status():
    assert sensor_rate_note(7812.0, 7812.0) == "" and sensor_rate_note(None, 7812.0) == ""
    note = sensor_rate_note(3906.0, 7812.0)
    assert "3906 Hz" in note and "sensor_rate_hz = 7812" in note and "--ft-rate" in note
