"""Messages of every type with known contents, for the recording tests."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from flexserve.bus.schema import (
    Estimate,
    ReferenceNormal,
    RobotState,
    Status,
    WrenchBatch,
)
from flexserve.record.truth import PlantTruth

ROBOT = "ur5e"
EPOCH = 1_800_000_000_000_000_000


def wrench_batch(k: int, n: int = 16, rng: np.random.Generator | None = None) -> WrenchBatch:
    rng = rng if rng is not None else np.random.default_rng(k)
    sequence = k * n + 1 + np.arange(n)
    stamps = EPOCH + sequence * 128_000
    wrench = rng.normal(0.0, 0.02, (n, 6))
    return WrenchBatch(robot_id=ROBOT, stamp_ns=int(stamps[-1]) + 90_000, host_receive_ns=stamps + 40_000, sample_stamp_ns=stamps,
                       wrench_sensor=wrench, rdt_sequence=sequence, ft_sequence=sequence + 7, status=np.zeros(n, np.uint32))


def robot_state(k: int) -> RobotState:
    t = k / 500.0
    return RobotState(robot_id=ROBOT, stamp_ns=EPOCH + k * 2_000_000 + 50_000, controller_timestamp_s=[t], host_receive_ns=[EPOCH + k * 2_000_000 + 50_000],
                      sample_stamp_ns=[EPOCH + k * 2_000_000], tcp_pose_base=np.array([[0.45, 0.01 * t, 0.1, np.pi, 0.0, 0.0]]),
                      tcp_speed_base=np.array([[0.0, 0.01, 0.0, 0.0, 0.0, 0.0]]), robot_mode=[7], safety_mode=[1], runtime_state=[2])


def estimate(k: int, n: int = 2) -> Estimate:
    rng = np.random.default_rng(100 + k)
    stamps = EPOCH + (k * n + np.arange(n)) * 2_000_000
    point = rng.normal(size=(n, 3))
    point[0] = np.nan  # not in contact: NaN travels as null
    return Estimate(robot_id=ROBOT, stamp_ns=int(stamps[-1]) + 1, estimator="quasistatic", n_elements=1, sample_stamp_ns=stamps,
                    ft_sequence=np.arange(n) + k, q=rng.normal(size=(n, 2, 2)), tip_position_nozzle=rng.normal(size=(n, 3)),
                    tip_position_world=rng.normal(size=(n, 3)), tip_force_nozzle=rng.normal(size=(n, 3)),
                    tip_force_world=rng.normal(size=(n, 3)), axial_force_N=rng.normal(size=n), contact_point_world=point,
                    contact_velocity_world=rng.normal(size=(n, 3)), normal_world=rng.normal(size=(n, 3)),
                    in_contact=np.array([False, True][:n]), valid=np.ones(n, bool), invalid_reason=np.array([""] * n))


def truth(k: int, n: int = 16) -> PlantTruth:
    rng = np.random.default_rng(200 + k)
    return PlantTruth(robot_id=ROBOT, stamp_ns=EPOCH + k, sample_stamp_ns=EPOCH + np.arange(n) * 128_000,
                      tip_force_nozzle_N=rng.normal(size=(n, 3)), tip_force_world_N=rng.normal(size=(n, 3)),
                      tip_world_m=rng.normal(size=(n, 3)), contact_point_world_m=rng.normal(size=(n, 3)),
                      normal_world=rng.normal(size=(n, 3)), in_contact=rng.random(n) > 0.5)


def every_message() -> list:
    messages = []
    for k in range(20):
        messages += [robot_state(k), wrench_batch(k)]
        if k % 5 == 0:
            messages += [estimate(k), truth(k)]
    messages.append(Status(robot_id=ROBOT, stamp_ns=EPOCH + 5, ft_rate_hz=7812.0, notes=("tared",)))
    messages.append(ReferenceNormal(robot_id=ROBOT, stamp_ns=EPOCH + 6, surface="plane", contact_point_world=np.array([0.45, 0.0, 0.0]),
                                    normal_world=np.array([0.0, 0.0, 1.0])))
    return messages


KILLED_WRITER = """
import sys, time
sys.path.insert(0, {tests!r})
from factories import wrench_batch, ROBOT, EPOCH
from flexserve.record.mcap_io import RecordingWriter
writer = RecordingWriter({path!r}, robot_id=ROBOT, source="test", flush_interval_s=0.05)
k = 0
while True:
    writer.write(wrench_batch(k), EPOCH + k)
    k += 1
    if k % 50 == 0:
        print(k, flush=True)
    time.sleep(0.001)
"""


def killed_recording(path: Path, batches: int = 300) -> None:
    """A recording whose writer was killed with SIGKILL after at least ``batches`` WrenchBatch messages."""
    code = KILLED_WRITER.format(tests=str(Path(__file__).parent), path=str(path))
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        deadline, written = time.monotonic() + 20.0, 0
        while written < batches and time.monotonic() < deadline:
            line = process.stdout.readline()
            written = int(line) if line.strip() else written
        assert written >= batches, "the writer did not get going"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
        process.stdout.close()
