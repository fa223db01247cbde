"""Our simulated UR controller read by an outside client: ur-rtde's `RTDEReceiveInterface`.

ur-rtde hard-codes port 30004, so every test serves on its own loopback address (127.0.0.31..).
The simulated controller runs in this process; ur-rtde runs in a child process (its C++ threads
stay out of pytest) with a hard timeout, killed in `finally`. Acceptance criteria R1, R2, R4, R6 of
docs/protocols.md §4.2.
"""

from __future__ import annotations

import importlib.util
import json
import queue
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from flexserve.devices.rtde_protocol import FLEXSERVE_OUTPUTS, UR_RTDE_DEFAULT_OUTPUTS_5_23
from flexserve.sim.rtde_server import RTDEFaults, SimulatedURConfig, SimulatedURController, StaticRobotSource

pytestmark = [pytest.mark.live, pytest.mark.skipif(
    importlib.util.find_spec("rtde_receive") is None, reason="ur-rtde (test extra) is not installed"
)]

POSE = (0.45, -0.13, 0.29, 2.8, 0.4, -0.1)
VALUES = {
    "actual_q": (0.1, -1.2, 1.3, -1.4, -1.5, 0.6),
    "actual_TCP_force": (1.5, -2.5, 3.5, 0.15, -0.25, 0.35),
    "ft_raw_wrench": (4.0, 5.0, 6.0, 0.4, 0.5, 0.6),
    "robot_mode": 5,
    "safety_mode": 2,
    "runtime_state": 4,
    "actual_digital_input_bits": 2**40 + 5,  # UINT64: wrong width would shift every later field
    "actual_digital_output_bits": 2**33 + 3,
    "joint_mode": (250, 251, 252, 253, 254, 255),
    "actual_tool_accelerometer": (0.1, 0.2, 9.7),
    "speed_scaling": 0.75,
    "standard_analog_output1": 0.33,
    "robot_status_bits": 0b0011,
    "safety_status_bits": 0b0010,
    "payload": 1.5,
    "payload_cog": (0.01, 0.02, 0.03),
    "payload_inertia": (0.1, 0.2, 0.3, 0.01, 0.02, 0.03),
    "output_int_register_12": -12,
    "output_double_register_19": 19.5,
}

CHILD = r"""
import json, sys, time
import rtde_receive

def emit(**kw):
    print(json.dumps(kw), flush=True)

mode, host = sys.argv[1], sys.argv[2]
if mode == "default":
    r = rtde_receive.RTDEReceiveInterface(host)
    emit(connected=r.isConnected(), pose=r.getActualTCPPose(), q=r.getActualQ(), force=r.getActualTCPForce(),
         ft_raw=r.getFtRawWrench(), robot_mode=r.getRobotMode(), safety_mode=r.getSafetyMode(),
         runtime_state=r.getRuntimeState(), din=r.getActualDigitalInputBits(), dout=r.getActualDigitalOutputBits(),
         joint_mode=r.getJointMode(), acc=r.getActualToolAccelerometer(), speed_scaling=r.getSpeedScaling(),
         aout1=r.getStandardAnalogOutput1(), robot_status=r.getRobotStatus(), safety_bits=r.getSafetyStatusBits(),
         payload=r.getPayload(), cog=r.getPayloadCog(), inertia=r.getPayloadInertia(),
         int12=r.getOutputIntRegister(12), double19=r.getOutputDoubleRegister(19), timestamp=r.getTimestamp())
    r.disconnect()
elif mode == "rate":
    r = rtde_receive.RTDEReceiveInterface(host, 500.0, sys.argv[3].split(","))
    seen, t_end = set(), time.monotonic() + 3.0
    while time.monotonic() < t_end:
        seen.add(r.getTimestamp())
        time.sleep(0.0005)  # each sample stays visible for 2 ms
    emit(connected=r.isConnected(), timestamps=sorted(seen), pose=r.getActualTCPPose(), qd=r.getActualQd(),
         robot_mode=r.getRobotMode(), runtime_state=r.getRuntimeState(), target=r.getTargetTCPPose())
    r.disconnect()
elif mode == "not_found":
    try:
        rtde_receive.RTDEReceiveInterface(host, 500.0, sys.argv[3].split(","))
        emit(raised=None)
    except RuntimeError as error:
        emit(raised=str(error))
elif mode == "restart":
    r = rtde_receive.RTDEReceiveInterface(host)
    emit(connected=r.isConnected(), timestamp=r.getTimestamp())
    sys.stdin.readline()  # the controller is being shut down
    t0 = time.monotonic()
    while r.isConnected() and time.monotonic() - t0 < 2.0:
        time.sleep(0.005)
    emit(connected=r.isConnected(), after_s=time.monotonic() - t0)
    sys.stdin.readline()  # a new controller listens
    ok = r.reconnect()
    time.sleep(0.2)
    emit(reconnected=ok, connected=r.isConnected(), timestamp=r.getTimestamp(), pose=r.getActualTCPPose())
    r.disconnect()
"""


class Child:
    """ur-rtde in a child process; JSON lines out, plain lines in; every wait bounded."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.reader = threading.Thread(target=self._pump, daemon=True)
        self.reader.start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def result(self, timeout_s: float) -> dict:
        try:
            return json.loads(self.lines.get(timeout=timeout_s))
        except queue.Empty:
            raise AssertionError(f"ur-rtde child gave nothing in {timeout_s} s") from None

    def say(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def finish(self, timeout_s: float = 3.0) -> None:
        try:
            self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(2.0)
            self.reader.join(2.0)
            for pipe in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
                if pipe is not None:
                    pipe.close()


@contextmanager
def controller(host: str, faults: RTDEFaults | None = None) -> Iterator[SimulatedURController]:
    source = StaticRobotSource(POSE, values=VALUES)
    with SimulatedURController(source, SimulatedURConfig(host=host), faults or RTDEFaults()) as srv:
        yield srv


def test_default_recipe_every_value_lands_in_the_right_field():
    with controller("127.0.0.31") as srv:
        child = Child("default", "127.0.0.31")
        try:
            got = child.result(8.0)
        finally:
            child.finish()
        request = srv.stats().output_requests[0]
    assert got["connected"]
    assert request.frequency_hz == 500.0 and request.raw_names.endswith(",")
    assert tuple(request.raw_names.rstrip(",").split(",")) == UR_RTDE_DEFAULT_OUTPUTS_5_23
    assert got["pose"] == list(POSE)
    assert got["q"] == list(VALUES["actual_q"]) and got["force"] == list(VALUES["actual_TCP_force"])
    assert got["ft_raw"] == list(VALUES["ft_raw_wrench"])
    assert (got["robot_mode"], got["safety_mode"], got["runtime_state"]) == (5, 2, 4)
    assert got["din"] == VALUES["actual_digital_input_bits"] and got["dout"] == VALUES["actual_digital_output_bits"]
    assert got["joint_mode"] == list(VALUES["joint_mode"]) and got["acc"] == list(VALUES["actual_tool_accelerometer"])
    assert got["speed_scaling"] == 0.75 and got["aout1"] == 0.33
    assert got["robot_status"] == 0b0011 and got["safety_bits"] == 0b0010
    assert got["payload"] == 1.5 and got["cog"] == list(VALUES["payload_cog"])
    assert got["inertia"] == list(VALUES["payload_inertia"])
    assert got["int12"] == -12 and got["double19"] == 19.5  # the very last field of the 1228-byte package
    assert got["timestamp"] > 0.0


def test_flexserve_recipe_at_500_hz_reaches_ur_rtde():
    with controller("127.0.0.32") as srv:
        child = Child("rate", "127.0.0.32", ",".join(FLEXSERVE_OUTPUTS))
        try:
            got = child.result(12.0)
        finally:
            child.finish()
        stats = srv.stats()
    timestamps = np.array(got["timestamps"])
    timestamps = timestamps[timestamps > 0.0]  # 0.0 = before the first package
    assert got["connected"]
    # The server keeps 500 Hz (its own count); ur-rtde's getters are polled by a Python loop in the
    # child, which misses updates whenever it waits for a CPU (beside two busy loops it saw 81 %),
    # so the peer is asked for half of them, each a whole number of controller cycles apart.
    diagnosis = f"sent={stats.data_packages_sent} cycles_skipped={stats.cycles_skipped}"
    assert stats.data_packages_sent >= 480 * 3 and stats.cycles_skipped == 0, diagnosis
    assert 250 * 3 <= len(timestamps) <= 505 * 3, diagnosis
    cycles = np.diff(timestamps) / 0.002
    np.testing.assert_allclose(cycles, np.round(cycles), atol=1e-6)  # whole controller cycles
    assert got["pose"] == list(POSE) and got["target"] == list(POSE)
    assert got["qd"] == [0.0] * 6 and got["robot_mode"] == 5 and got["runtime_state"] == 4


def test_not_found_makes_ur_rtde_raise_naming_the_variable():
    with controller("127.0.0.33", RTDEFaults(not_found=frozenset({"actual_TCP_force"}))) as srv:
        child = Child("not_found", "127.0.0.33", ",".join(FLEXSERVE_OUTPUTS))
        try:
            got = child.result(8.0)
        finally:
            child.finish()
        assert srv.stats().output_requests[0].recipe_id == 0
    assert got["raised"] is not None and "actual_TCP_force" in got["raised"]


def test_ur_rtde_reconnects_after_a_controller_restart():
    child = Child("restart", "127.0.0.34")
    try:
        with controller("127.0.0.34"):
            first = child.result(8.0)
            assert first["connected"]
        child.say("closed")
        lost = child.result(4.0)
        with controller("127.0.0.34") as again:
            child.say("restarted")
            back = child.result(8.0)
            assert again.stats().requests.get("S") == 1
    finally:
        child.finish()
    assert not lost["connected"] and lost["after_s"] < 0.5
    assert back["reconnected"] and back["connected"] and back["pose"] == list(POSE)
    assert 0.0 < back["timestamp"] < 1.0  # a fresh controller clock: the data is new, not stale
