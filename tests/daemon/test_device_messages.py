"""The daemon's raw-stream messages: one RobotState carries every package of a drain, as columns."""

import numpy as np
import pytest

from flexserve.bus.schema import RobotState, decode, encode
from flexserve.daemon.device_messages import robot_state
from flexserve.devices.rtde import RTDEBlock

pytestmark = pytest.mark.unit


def test_one_robot_state_holds_every_package_of_a_drain_in_order():
    n = 3
    pose = np.column_stack([np.linspace(0.4, 0.402, n), np.zeros((n, 2)), np.tile([np.pi, 0.0, 0.0], (n, 1))])
    block = RTDEBlock(np.array([10, 10, 20], np.int64), {
        "timestamp": np.array([1.000, 1.002, 1.004]), "actual_TCP_pose": pose, "actual_TCP_speed": np.zeros((n, 6)),
        "robot_mode": np.array([7, 7, 7], np.int32), "safety_mode": np.array([1, 1, 3], np.int32),
        "runtime_state": np.array([2, 2, 2], np.uint32),
    })
    msg = robot_state("ur5e", 99, block, np.array([5, 6, 7], np.int64), np.array([1, 2, 3], np.int64))
    back = decode(encode(msg), RobotState)
    assert back == msg and back.n_samples == n
    np.testing.assert_array_equal(back.tcp_pose_base, pose)
    np.testing.assert_array_equal(back.safety_mode, [1, 1, 3])
    np.testing.assert_array_equal(back.sample_stamp_ns, [1, 2, 3])
    assert len(encode(msg)) == 32 + 132 * n  # header + robot id padded to D = 32, then 132 bytes per package
