"""Recordings made offline from the physics plant: what the daemon would have published, plus the truth.

No sockets and no real time: the plant is stepped in F/T blocks, each block becomes the
:class:`~flexserve.bus.schema.WrenchBatch` the daemon publishes (host stamps = a fixed epoch plus
plant time; a fixed 50 µs transport delay), the TCP becomes :class:`~flexserve.bus.schema.RobotState`
at the controller rate, and the plant's truth a :class:`~flexserve.record.truth.PlantTruth` per
block. The daemon configuration goes into the metadata as the recorder stores it. Used by the
calibration tests, the replay tests and the benchmarks; scripted scenarios only (their motion is
a pure function of time).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from flexserve.bus.schema import ConfigSnapshot, RobotState, WrenchBatch
from flexserve.daemon.config import DaemonConfig
from flexserve.record.configs import config_snapshot
from flexserve.record.mcap_io import RecordingWriter
from flexserve.record.truth import PlantTruth
from flexserve.sim.plant import Plant, PlantBlock

EPOCH_NS = 1_800_000_000_000_000_000  # host time of plant time 0 (2027-01-15)
TRANSPORT_DELAY_NS = 50_000
ROBOT_MODE_RUNNING, SAFETY_MODE_NORMAL, RUNTIME_PLAYING = 7, 1, 2


def write_plant_recording(path: str | Path, plant: Plant, duration_s: float, config: DaemonConfig, *,
                          block_samples: int = 16, robot_rate_hz: float = 500.0, truth: bool = True,
                          truth_block_s: float = 0.1, samples: bool = False) -> int:
    """Run ``plant`` for ``duration_s`` and write what the daemon (and the rig's truth) would publish.

    Returns the number of F/T samples written. ``samples``: also the per-sample Foxglove view.
    The truth is written per ``truth_block_s`` (a JSON message per F/T block would cost replay more
    to decode than the estimation itself).
    """
    robot_id = config.robot.id
    rate = plant.config.sample_rate_hz
    n_total = round(duration_s * rate)
    robot_period_s = 1.0 / robot_rate_hz
    next_robot = 0  # index of the next robot state (at k / robot_rate_hz)
    with RecordingWriter(path, robot_id=robot_id, source="simulation", samples=samples) as writer:
        writer.write_config(ConfigSnapshot(robot_id=robot_id, stamp_ns=EPOCH_NS, config=config_snapshot(config)))
        produced = 0
        pending_truth: list = []
        while produced < n_total:
            n = min(block_samples, n_total - produced)
            block = plant.step(n)
            sample_ns = EPOCH_NS + np.rint(block.time_s * 1e9).astype(np.int64)
            # robot states sampled up to this block's end arrive before the block is read
            times = np.arange(next_robot, int(np.floor(block.time_s[-1] / robot_period_s)) + 1) * robot_period_s
            if len(times):
                motion = plant.scenario.motion(times)
                robot_ns = EPOCH_NS + np.rint(times * 1e9).astype(np.int64)
                received_ns = robot_ns + TRANSPORT_DELAY_NS
                count = len(times)
                state = RobotState(robot_id=robot_id, stamp_ns=int(received_ns[-1]), controller_timestamp_s=times,
                                   host_receive_ns=received_ns, sample_stamp_ns=robot_ns,
                                   tcp_pose_base=np.column_stack([motion.position_m, motion.rotvec]),
                                   tcp_speed_base=np.column_stack([motion.velocity_m_s, motion.angular_velocity_rad_s]),
                                   robot_mode=np.full(count, ROBOT_MODE_RUNNING), safety_mode=np.full(count, SAFETY_MODE_NORMAL),
                                   runtime_state=np.full(count, RUNTIME_PLAYING))
                writer.write(state, int(received_ns[-1]))
                next_robot += len(times)
            stamp = int(sample_ns[-1]) + 2 * TRANSPORT_DELAY_NS
            sequence = produced + 1 + np.arange(n)
            writer.write(WrenchBatch(robot_id=robot_id, stamp_ns=stamp, host_receive_ns=sample_ns + TRANSPORT_DELAY_NS,
                                     sample_stamp_ns=sample_ns, wrench_sensor=block.wrench_sensor,
                                     rdt_sequence=sequence, ft_sequence=sequence + 1000, status=block.status), stamp)
            produced += n
            if truth:
                pending_truth.append((sample_ns, block))
                span_s = (int(sample_ns[-1]) - int(pending_truth[0][0][0])) * 1e-9
                if span_s >= truth_block_s or produced >= n_total:
                    writer.write(_truth(robot_id, stamp, pending_truth), stamp)
                    pending_truth = []
        writer.close({"wrench_samples": produced, "drops": 0, "written_by": "flexserve.record.simulate", "at_ns": time.time_ns()})
    return produced


def _truth(robot_id: str, stamp_ns: int, blocks: list[tuple[np.ndarray, PlantBlock]]) -> PlantTruth:
    """One PlantTruth of consecutive plant blocks and their host sample stamps."""
    merged = PlantBlock.concatenate([block for _, block in blocks])
    return PlantTruth(robot_id=robot_id, stamp_ns=stamp_ns, sample_stamp_ns=np.concatenate([ns for ns, _ in blocks]),
                      tip_force_nozzle_N=merged.tip_force_nozzle_N, tip_force_world_N=merged.tip_force_world_N,
                      tip_world_m=merged.tip_world_m, contact_point_world_m=merged.contact_point_world_m,
                      normal_world=merged.normal_world, in_contact=merged.in_contact)
