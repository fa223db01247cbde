"""Device blocks → bus messages: the raw F/T batch and the robot states, as the daemon publishes them.

Built with :meth:`~flexserve.bus.schema.Message.trusted`: the arrays come from our own decoders,
already of the declared dtypes and shapes.
"""

from __future__ import annotations

import numpy as np

from flexserve.bus.schema import RobotState, WrenchBatch
from flexserve.devices.netft import WrenchBlock
from flexserve.devices.rtde import RTDEBlock


def wrench_batch(robot_id: str, stamp_ns: int, block: WrenchBlock, receive_ns: np.ndarray, sample_ns: np.ndarray) -> WrenchBatch:
    """Every raw sample of one block, with host-clock (epoch ns) arrival and reconstructed sample times."""
    return WrenchBatch.trusted(
        robot_id=robot_id, stamp_ns=stamp_ns, host_receive_ns=receive_ns, sample_stamp_ns=sample_ns,
        wrench_sensor=block.wrench_sensor, rdt_sequence=block.rdt_sequence, ft_sequence=block.ft_sequence,
        status=block.status,
    )


def robot_states(robot_id: str, stamp_ns: int, block: RTDEBlock, receive_ns: np.ndarray, sample_ns: np.ndarray) -> list[RobotState]:
    """One message per RTDE package (500 Hz)."""
    pose, speed = np.asarray(block.tcp_pose, np.float64), np.asarray(block.tcp_speed, np.float64)
    timestamp, modes = block.timestamp_s.tolist(), (block.robot_mode.tolist(), block.safety_mode.tolist(), block.runtime_state.tolist())
    receive, sample = receive_ns.tolist(), sample_ns.tolist()
    return [
        RobotState.trusted(
            robot_id=robot_id, stamp_ns=stamp_ns, controller_timestamp_s=timestamp[i], host_receive_ns=receive[i],
            sample_stamp_ns=sample[i], tcp_pose_base=pose[i], tcp_speed_base=speed[i], robot_mode=modes[0][i],
            safety_mode=modes[1][i], runtime_state=modes[2][i],
        )
        for i in range(len(block))
    ]
