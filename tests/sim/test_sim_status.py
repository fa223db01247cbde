"""`flexserve sim` says on a status key when it is behind real time (SimStatus), and only when asked."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from flexserve.bus.client import Bus
from flexserve.bus.schema import SimStatus
from flexserve.sim.cli import LAG_TOLERANCE_S, sim_status
from flexserve.sim.rig import RigStats
from flexserve.testing import free_port

ROBOT = "simtest"
CALM = RigStats(produced=0, delivered=0, dropped=0, skipped=0, padded=0, late_blocks=0, behind_s=-0.002,
                max_behind_s=0.0, axial_clips=0, unconverged_blocks=0, watchdog_trips=0, plant_time_s=0.0)


def _sim_command(*extra: str) -> list[str]:
    ports = ("--ft-port", str(free_port(socket.SOCK_DGRAM, "127.0.0.1")), "--rtde-port", str(free_port()))
    return [sys.executable, "-m", "flexserve", "sim", "--scenario", "free", "--no-http", *ports, *extra]


@pytest.mark.unit
def test_sim_status_is_late_exactly_when_a_reading_was_padded_or_the_plant_lags_beyond_the_tolerance() -> None:
    after = replace(CALM, delivered=7812, plant_time_s=1.0)
    calm = sim_status(CALM, after, 1.0, ROBOT, "membrane")
    assert calm.realtime_ok and calm.late_blocks == 0 and calm.padded == 0
    assert calm.ft_rate_hz == pytest.approx(7812.0) and calm.scenario == "membrane" and calm.robot_id == ROBOT
    late = sim_status(CALM, replace(after, late_blocks=3, padded=40, behind_s=0.012, max_behind_s=0.02), 2.0, ROBOT,
                      "membrane")
    assert not late.realtime_ok and (late.late_blocks, late.padded) == (3, 40)
    assert late.behind_s == pytest.approx(0.012) and late.max_behind_s == pytest.approx(0.02)
    assert late.ft_rate_hz == pytest.approx(7812.0 / 2.0)  # per second of the measured period
    absorbed = sim_status(CALM, replace(after, late_blocks=3, behind_s=0.002), 1.0, ROBOT, "membrane")
    assert absorbed.realtime_ok and absorbed.late_blocks == 3  # late blocks the lead absorbed: counted, not behind
    lagging = sim_status(CALM, replace(after, behind_s=LAG_TOLERANCE_S + 0.001), 1.0, ROBOT, "membrane")
    assert not lagging.realtime_ok


@pytest.mark.live
def test_sim_with_a_bus_publishes_sim_status_to_a_plain_subscriber(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = tmp_path / "zenoh-sim.json5"
    config.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": [endpoint]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    with Bus({"listen": {"endpoints": [endpoint]}}) as bus:
        subscription = bus.subscribe(ROBOT, SimStatus)
        sim = subprocess.Popen(_sim_command("--duration", "6", "--zenoh-config", str(config), "--robot-id", ROBOT),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            first = subscription.recv(timeout_s=15.0)
            out, _ = sim.communicate(timeout=20.0)
        finally:
            if sim.poll() is None:
                sim.kill()
                sim.wait()
    assert first is not None, f"no SimStatus within 15 s; the simulator said:\n{out}"
    assert first.robot_id == ROBOT and first.scenario == "free"
    assert first.realtime_ok == (first.padded == 0 and first.behind_s <= LAG_TOLERANCE_S)
    assert math.isfinite(first.behind_s) and first.max_behind_s >= 0.0 and first.ft_rate_hz > 0.0
    assert f"flexserve/{ROBOT}/sim/status" in out and sim.returncode == 0


@pytest.mark.live
def test_a_bare_sim_opens_no_zenoh_session() -> None:
    probe = ("import sys; from flexserve.sim import cli; import argparse; p = argparse.ArgumentParser(); "
             "cli.add_arguments(p); code = cli.run(p.parse_args(sys.argv[1:])); "
             "print('zenoh loaded' if 'zenoh' in sys.modules else 'no zenoh'); sys.exit(code)")
    command = _sim_command("--duration", "0.5")
    done = subprocess.run([sys.executable, "-c", probe, *command[4:]], capture_output=True, text=True, timeout=30.0)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "no zenoh" in done.stdout and "sim/status" not in done.stdout
