"""The daemon's ``[ros2]`` table: whether and how flexserve appears as a ROS 2 node (off by default)."""

from __future__ import annotations

import re
from dataclasses import dataclass

#: one ROS 2 name token (design.ros2.org "Topic and Service name mapping": letters, digits, '_', no leading digit)
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
#: a tf2 frame id: no leading '/', no whitespace (tf2 rejects both)
_FRAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./\-]*")
MAX_DOMAIN_ID = 232  # ROS_DOMAIN_ID range on the ROS side (rmw_zenoh puts it in every key)


def validate_namespace(namespace: str) -> str:
    """``namespace`` if it is an absolute ROS 2 namespace ("/" or "/a/b"), else ValueError naming it."""
    tokens = namespace.split("/")[1:]
    if not namespace.startswith("/") or (namespace != "/" and not all(_TOKEN.fullmatch(t) for t in tokens)):
        raise ValueError(f"namespace = {namespace!r}: must be '/' or '/token[/token...]' with tokens of "
                         "[A-Za-z0-9_] not starting with a digit")
    return namespace


def node_name(robot_id: str) -> str:
    """The ROS 2 node name of a robot id: '-' and '.' become '_', a leading digit gets ``robot_`` before it."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", robot_id)
    return name if _TOKEN.fullmatch(name) else f"robot_{name}"


@dataclass(frozen=True)
class Ros2Config:
    """``[ros2]``: the node ``<namespace>/<robot id>`` and its frames.

    ``domain_id`` must equal ``ROS_DOMAIN_ID`` on the ROS side (0 there by default). ``base_frame`` is
    the frame the robot reports the TCP pose in (ur_robot_driver calls the UR controller's base frame
    ``base``); the tool frames are ``<frame_prefix>tcp``, ``..ft_sensor``, ``..nozzle_root`` and
    ``..nozzle_tip``, prefixed so that they never collide with a robot driver's ``tool0``/``flange``.
    ``wrench_full_rate`` publishes every raw F/T sample on ``~/wrench/sensor`` instead of the
    estimation-rate window means (costs ~15 times as many messages). ``estimate_rate_hz`` bounds the
    estimate topics (tip wrench, contact point, normals, ``/tf``): the newest estimate when one is due
    (each message costs the daemon a Zenoh put; 500 Hz is every estimate, for a ROS 2 controller
    that needs them). ``visual_rate_hz`` bounds the
    RViz markers (nozzle line strip, normal arrows); ``nozzle_points`` is the line strip's resolution.
    """

    enabled: bool = False
    domain_id: int = 0
    namespace: str = "/flexserve"
    base_frame: str = "base"
    frame_prefix: str = "flexserve_"
    wrench_full_rate: bool = False
    estimate_rate_hz: float = 100.0
    visual_rate_hz: float = 30.0
    nozzle_points: int = 12

    def __post_init__(self) -> None:
        if not (isinstance(self.domain_id, int) and 0 <= self.domain_id <= MAX_DOMAIN_ID):
            raise ValueError(f"domain_id = {self.domain_id!r}: must be an integer in [0, {MAX_DOMAIN_ID}] (ROS_DOMAIN_ID)")
        validate_namespace(self.namespace)
        if not _FRAME.fullmatch(self.base_frame):
            raise ValueError(f"base_frame = {self.base_frame!r}: a tf2 frame id (no leading '/', no spaces)")
        if self.frame_prefix and not _FRAME.fullmatch(self.frame_prefix):
            raise ValueError(f"frame_prefix = {self.frame_prefix!r}: must make tf2 frame ids (no leading '/', no spaces)")
        if not 0.1 <= self.estimate_rate_hz <= 1000.0:
            raise ValueError(f"estimate_rate_hz = {self.estimate_rate_hz!r}: must be in [0.1, 1000] Hz")
        if not 0.1 <= self.visual_rate_hz <= 500.0:
            raise ValueError(f"visual_rate_hz = {self.visual_rate_hz!r}: must be in [0.1, 500] Hz")
        if not (isinstance(self.nozzle_points, int) and 2 <= self.nozzle_points <= 100):
            raise ValueError(f"nozzle_points = {self.nozzle_points!r}: must be an integer in [2, 100]")

    def frame(self, name: str) -> str:
        """A tool frame id: ``frame_prefix + name``."""
        return f"{self.frame_prefix}{name}"
