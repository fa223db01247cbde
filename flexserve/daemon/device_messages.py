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


def robot_state(robot_id: str, stamp_ns: int, block: RTDEBlock, receive_ns: np.ndarray, sample_ns: np.ndarray) -> RobotState:
    """Every RTDE package of one drain (one loop iteration), as columns."""
    return RobotState.trusted(
        robot_id=robot_id, stamp_ns=stamp_ns, controller_timestamp_s=np.asarray(block.timestamp_s, np.float64),
        host_receive_ns=receive_ns, sample_stamp_ns=sample_ns, tcp_pose_base=np.asarray(block.tcp_pose, np.float64),
        tcp_speed_base=np.asarray(block.tcp_speed, np.float64), robot_mode=np.asarray(block.robot_mode, np.int32),
        safety_mode=np.asarray(block.safety_mode, np.int32), runtime_state=np.asarray(block.runtime_state, np.uint32),
    )
