"""One daemon block → the CDR payloads of every ROS 2 topic. Pure: no sockets, no clock.

Topics (names relative to the node ``<namespace>/<node>``; frames: :mod:`flexserve.ros2.frames`):

=========================  =================================  ==================================================
topic                      type                               content
=========================  =================================  ==================================================
``~/wrench/sensor``        geometry_msgs/msg/WrenchStamped    tared wrench at the sensor (raw minus the tare's
                                                              bias), ``ft_sensor`` frame; mean of each estimation
                                                              window (the pipeline's own windows), or every raw
                                                              sample with ``wrench_full_rate``
``~/wrench/tip``           geometry_msgs/msg/WrenchStamped    estimated contact force on the tip, (-p, f_y, f_z)
                                                              in ``nozzle_tip`` (nozzle axes), torque 0
``~/contact_point``        geometry_msgs/msg/PointStamped     contact point in ``base_frame`` (in contact only)
``~/normal/estimated``     geometry_msgs/msg/Vector3Stamped   estimated unit surface normal (eq. 30-32), base
``~/normal/reference``     geometry_msgs/msg/Vector3Stamped   the known surface's normal under the contact point
``~/markers``              visualization_msgs/msg/Marker      ns ``nozzle``: deflected nozzle (LINE_STRIP);
                                                              ns ``normal_estimated`` / ``normal_reference``:
                                                              arrows at the contact point (``visual_rate_hz``)
``/tf``                    tf2_msgs/msg/TFMessage             base → tcp and nozzle_root → nozzle_tip
``/tf_static``             tf2_msgs/msg/TFMessage             tcp → ft_sensor → nozzle_root (transient local)
``/diagnostics``           diagnostic_msgs/msg/DiagnosticArray  the daemon's status: level from its health, flags
=========================  =================================  ==================================================

``~/wrench/sensor`` comes at the estimation rate (or the sensor's); the estimate topics
(``~/wrench/tip``, ``~/contact_point``, both normals and ``/tf``) at most ``estimate_rate_hz``, the
newest estimate when one is due: every message costs the daemon a Zenoh put. They carry the
Estimate's own ``sample_stamp_ns`` as header stamp and the values of the primary estimator, and are
written columnar (:class:`flexserve.ros2.cdr.FixedLayout`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexserve.bus.schema import Status
from flexserve.core.step import EstimationStep, StepOutput
from flexserve.estimation.decimation import Decimator
from flexserve.ros2 import types
from flexserve.ros2.cdr import FixedLayout
from flexserve.ros2.config import Ros2Config
from flexserve.ros2.frames import mount_transforms, nozzle_points, quaternion_xyzw
from flexserve.ros2.keys import DEFAULT_QOS, TF_QOS, TF_STATIC_QOS, QoS

ARROW_LENGTH_M = 0.05  # drawn length of a normal arrow
NOZZLE_LINE_WIDTH_M = 0.003
MARKER_LIFETIME_S = 1  # markers vanish this long after the daemon stops drawing them
_NS_PER_S = 1_000_000_000
_IDENTITY_XYZW = np.array([0.0, 0.0, 0.0, 1.0])
_IDENTITY = [0.0, 0.0, 0.0, 1.0]
# RGBA of the drawn things (the viewer's legend colours)
NOZZLE_RGBA = (1.0, 0.55, 0.0, 1.0)
ESTIMATED_NORMAL_RGBA = (0.1, 0.4, 1.0, 1.0)
REFERENCE_NORMAL_RGBA = (0.1, 0.8, 0.2, 1.0)


@dataclass(frozen=True)
class Topic:
    """A ROS 2 topic the node publishes: name (``~/`` = private to the node), type and QoS."""

    name: str
    type_name: str
    qos: QoS = DEFAULT_QOS


TOPICS: dict[str, Topic] = {
    "wrench_sensor": Topic("~/wrench/sensor", types.WRENCH_STAMPED),
    "wrench_tip": Topic("~/wrench/tip", types.WRENCH_STAMPED),
    "contact_point": Topic("~/contact_point", types.POINT_STAMPED),
    "normal_estimated": Topic("~/normal/estimated", types.VECTOR3_STAMPED),
    "normal_reference": Topic("~/normal/reference", types.VECTOR3_STAMPED),
    "markers": Topic("~/markers", types.MARKER),
    "tf": Topic("/tf", types.TF_MESSAGE, TF_QOS),
    "tf_static": Topic("/tf_static", types.TF_MESSAGE, TF_STATIC_QOS),
    "diagnostics": Topic("/diagnostics", types.DIAGNOSTIC_ARRAY),
}
#: std_srvs/srv/Trigger services: name → the daemon command they run
SERVICES: dict[str, str] = {"tare": "~/tare", "reset_normal": "~/reset_normal"}

_STAMP = ("header.stamp.sec", "header.stamp.nanosec")


def _stamps(stamp_ns: np.ndarray) -> list[tuple[int, int]]:
    """builtin_interfaces/Time (sec, nanosec) of epoch-ns stamps."""
    return [divmod(ns, _NS_PER_S) for ns in np.asarray(stamp_ns, np.int64).tolist()]


class _Prototypes:
    """Prototype messages (rosbags objects) whose shape the fixed layouts copy."""

    def __init__(self) -> None:
        self.store = types.typestore()
        self.t = self.store.types

    def header(self, frame: str) -> object:
        return self.t["std_msgs/msg/Header"](stamp=self.t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=frame)

    def vector3(self, x: float = 0.0, y: float = 0.0, z: float = 0.0, kind: str = "Vector3") -> object:
        return self.t[f"geometry_msgs/msg/{kind}"](x=x, y=y, z=z)

    def transform(self, parent: str, child: str, translation: np.ndarray, rotation_xyzw: np.ndarray) -> object:
        x, y, z, w = (float(v) for v in rotation_xyzw)
        return self.t["geometry_msgs/msg/TransformStamped"](
            header=self.header(parent), child_frame_id=child,
            transform=self.t["geometry_msgs/msg/Transform"](translation=self.vector3(*map(float, translation)),
                                                            rotation=self.t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)))

    def marker(self, frame: str, ns: str, marker_type: int, n_points: int, scale: tuple[float, float, float],
               rgba: tuple[float, float, float, float]) -> object:
        t = self.t
        empty_bytes = np.zeros(0, np.uint8)
        return t[types.MARKER](
            header=self.header(frame), ns=ns, id=0, type=marker_type, action=0,
            pose=t["geometry_msgs/msg/Pose"](position=self.vector3(kind="Point"),
                                             orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
            scale=self.vector3(*scale), color=t["std_msgs/msg/ColorRGBA"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
            lifetime=t["builtin_interfaces/msg/Duration"](sec=MARKER_LIFETIME_S, nanosec=0), frame_locked=False,
            points=[self.vector3(kind="Point") for _ in range(n_points)], colors=[], texture_resource="",
            texture=t["sensor_msgs/msg/CompressedImage"](header=self.header(""), format="", data=empty_bytes),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=t["visualization_msgs/msg/MeshFile"](filename="", data=empty_bytes), mesh_use_embedded_materials=False,
        )


class BlockEncoder:
    """Turns the daemon's per-block output into ROS 2 payloads, topic by topic (see the module docstring)."""

    def __init__(self, config: Ros2Config, step: EstimationStep) -> None:
        self.config = config
        self.step = step
        pipeline = step.config.pipeline
        self.mount = pipeline.mount
        self.model = step.pipeline.models[pipeline.estimators[0]]
        self.frames = {name: config.frame(name) for name in ("tcp", "ft_sensor", "nozzle_root", "nozzle_tip")}
        self._decimator = Decimator(pipeline.sensor_rate_hz, pipeline.estimation_rate_hz)  # the pipeline's windows
        self._visual_period_ns = int(_NS_PER_S / config.visual_rate_hz)
        self._next_visual_ns = np.iinfo(np.int64).min
        self._estimate_period_ns = int(_NS_PER_S / config.estimate_rate_hz)
        self._next_estimate_ns = np.iinfo(np.int64).min
        self.misaligned_blocks = 0  # blocks whose windows did not match the pipeline's (sensor wrench skipped)
        p = _Prototypes()
        self._proto = p
        f, base = self.frames, config.base_frame
        wrench = lambda frame: p.t[types.WRENCH_STAMPED](header=p.header(frame), wrench=p.t["geometry_msgs/msg/Wrench"](
            force=p.vector3(), torque=p.vector3()))
        self.wrench_sensor = FixedLayout(p.store, types.WRENCH_STAMPED, wrench(f["ft_sensor"]), (*_STAMP, "wrench"))
        self.wrench_tip = FixedLayout(p.store, types.WRENCH_STAMPED, wrench(f["nozzle_tip"]), (*_STAMP, "wrench"))
        self.point = FixedLayout(p.store, types.POINT_STAMPED, p.t[types.POINT_STAMPED](header=p.header(base), point=p.vector3(kind="Point")),
                                 (*_STAMP, "point"))
        self.vector = FixedLayout(p.store, types.VECTOR3_STAMPED, p.t[types.VECTOR3_STAMPED](header=p.header(base), vector=p.vector3()),
                                  (*_STAMP, "vector"))
        zero = np.zeros(3)
        tf = p.t[types.TF_MESSAGE](transforms=[p.transform(base, f["tcp"], zero, _IDENTITY_XYZW),
                                               p.transform(f["nozzle_root"], f["nozzle_tip"], zero, _IDENTITY_XYZW)])
        self.tf = FixedLayout(p.store, types.TF_MESSAGE, tf, tuple(
            f"transforms[{i}].{leaf}" for i in (0, 1) for leaf in (*_STAMP, "transform")))
        arrow = (0.004, 0.008, 0.012)  # shaft diameter, head diameter, head length [m]
        self.nozzle_marker = FixedLayout(p.store, types.MARKER, p.marker(f["nozzle_root"], "nozzle", 4, config.nozzle_points,
                                                                          (NOZZLE_LINE_WIDTH_M, 0.0, 0.0), NOZZLE_RGBA), (*_STAMP, "points"))
        self.arrows = {name: FixedLayout(p.store, types.MARKER, p.marker(base, name, 0, 2, arrow, rgba), (*_STAMP, "points"))
                       for name, rgba in (("normal_estimated", ESTIMATED_NORMAL_RGBA), ("normal_reference", REFERENCE_NORMAL_RGBA))}

    # --- per block -------------------------------------------------------------------------------
    def block(self, step: StepOutput, sample_ns: np.ndarray, wrench_sensor: np.ndarray) -> dict[str, list[bytes]]:
        """Payloads by topic key of one F/T block: ``sample_ns`` (n,) [epoch ns], raw ``wrench_sensor`` (n, 6).

        The numbers go through numpy once per block and are then packed message by message
        (:meth:`FixedLayout.pack`): a block holds one to a few estimates.
        """
        payloads: dict[str, list[bytes]] = {}
        tared = np.asarray(wrench_sensor, float) - self.step.pipeline.bias
        if self.config.wrench_full_rate and len(tared):
            layout = self.wrench_sensor
            payloads["wrench_sensor"] = [layout.pack(([s], [ns], w)) for (s, ns), w in zip(_stamps(sample_ns), tared.tolist())]
        out = step.pipeline
        if out is None:  # taring: the pipeline (and so its decimator) saw nothing
            return payloads
        windows = self._decimator.process(tared)
        if out.n_samples == 0:
            return payloads
        stamps = _stamps(step.window_ns)
        primary = out.estimates[out.primary]
        axial, tip_force = (-primary.axial_force_N).tolist(), primary.tip_force_N.tolist()
        tcp, tip = out.tcp_pose.tolist(), out.tip_nozzle_m.tolist()
        points, normals = out.contact.point_m.tolist(), out.normal_world.tolist()
        contact = (out.in_contact & np.isfinite(out.contact.point_m).all(axis=1)).tolist()
        wrench_tip, contact_points, normal_estimated, tf = [], [], [], []
        for i in self._due_estimates(step.window_ns):
            stamp = ([stamps[i][0]], [stamps[i][1]])
            wrench_tip.append(self.wrench_tip.pack((*stamp, [axial[i], *tip_force[i], 0.0, 0.0, 0.0])))
            if contact[i]:
                contact_points.append(self.point.pack((*stamp, points[i])))
            normal_estimated.append(self.vector.pack((*stamp, normals[i])))
            tf.append(self.tf.pack((*stamp, tcp[i][:3] + quaternion_xyzw(tcp[i][3:]), *stamp, tip[i] + _IDENTITY)))
        if tf:
            payloads.update(wrench_tip=wrench_tip, normal_estimated=normal_estimated, tf=tf)
        if contact_points:
            payloads["contact_point"] = contact_points
        if not self.config.wrench_full_rate:
            if windows.n_windows == out.n_samples:
                payloads["wrench_sensor"] = [self.wrench_sensor.pack(([s], [ns], w)) for (s, ns), w in zip(stamps, windows.values.tolist())]
            else:
                self.misaligned_blocks += 1
        reference = step.reference_normal_world
        last = ([stamps[-1][0]], [stamps[-1][1]])
        if reference is not None and tf:
            payloads["normal_reference"] = [self.vector.pack((*last, reference.tolist()))]
        if step.window_ns[-1] >= self._next_visual_ns:
            self._next_visual_ns = int(step.window_ns[-1]) + self._visual_period_ns
            payloads["markers"] = self._markers(last, primary.q[-1:], out.tip_nozzle_m[-1:],
                                                points[-1] if contact[-1] else None, normals[-1], reference)
        return payloads

    def _due_estimates(self, window_ns: np.ndarray) -> list[int]:
        """Indices of the estimates to publish: the first estimate at or after each tick of an
        ``estimate_rate_hz`` grid (so the average rate is that rate; the grid restarts after a gap)."""
        due = []
        for i, stamp in enumerate(window_ns.tolist()):
            if stamp >= self._next_estimate_ns:
                due.append(i)
                self._next_estimate_ns += self._estimate_period_ns
                if self._next_estimate_ns <= stamp:
                    self._next_estimate_ns = stamp + self._estimate_period_ns
        return due

    def _markers(self, stamp: tuple[list, list], q: np.ndarray, tip_nozzle_m: np.ndarray, contact_point: list | None,
                 normal: list, reference: np.ndarray | None) -> list[bytes]:
        """The nozzle's line strip and, in contact, an arrow for each normal (one stamp)."""
        line = nozzle_points(self.model, q, tip_nozzle_m, self.config.nozzle_points)[0]
        out = [self.nozzle_marker.pack((*stamp, line.ravel().tolist()))]
        if contact_point is not None:
            for name, vector in (("normal_estimated", normal), ("normal_reference", reference)):
                if vector is not None and np.isfinite(vector).all():
                    end = [c + ARROW_LENGTH_M * float(v) for c, v in zip(contact_point, vector)]
                    out.append(self.arrows[name].pack((*stamp, contact_point + end)))
        return out

    # --- occasional -----------------------------------------------------------------------------
    def static_transforms(self, stamp_ns: int) -> bytes:
        """/tf_static: the mount (TCP → sensor → nozzle root), stamped ``stamp_ns``."""
        p, f = self._proto, self.frames
        sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
        links = zip(((f["tcp"], f["ft_sensor"]), (f["ft_sensor"], f["nozzle_root"])), mount_transforms(self.mount))
        transforms = []
        for (parent, child), (translation, rotation) in links:
            transform = p.transform(parent, child, translation, rotation)
            transform.header.stamp.sec, transform.header.stamp.nanosec = sec, nanosec
            transforms.append(transform)
        return bytes(p.store.serialize_cdr(p.t[types.TF_MESSAGE](transforms=transforms), types.TF_MESSAGE))

    def diagnostics(self, status: Status, name: str) -> bytes:
        """/diagnostics from one status: the level and message of :func:`diagnostic_level`, every status
        field (its ``flags`` among them) as a key/value pair."""
        p = self._proto
        level, message = diagnostic_level(status)
        values = [p.t["diagnostic_msgs/msg/KeyValue"](key=spec.name, value=_text(getattr(status, spec.name)))
                  for spec in Status.SPECS if spec.name != "robot_id"]
        sec, nanosec = divmod(int(status.stamp_ns), _NS_PER_S)
        header = p.header("")
        header.stamp.sec, header.stamp.nanosec = sec, nanosec
        entry = p.t["diagnostic_msgs/msg/DiagnosticStatus"](level=level, name=name, message=message,
                                                             hardware_id=status.robot_id, values=values)
        return bytes(p.store.serialize_cdr(p.t[types.DIAGNOSTIC_ARRAY](header=header, status=[entry]), types.DIAGNOSTIC_ARRAY))


#: diagnostic_msgs/DiagnosticStatus level of each Status health
_LEVELS = {"ok": 0, "degraded": 1, "fault": 2}


def diagnostic_level(status: Status) -> tuple[int, str]:
    """(diagnostic_msgs/DiagnosticStatus level, message) of a status: its health (ok → OK, degraded → WARN,
    fault → ERROR) and health_reason; a status without a health (older daemons) goes by its stale flags."""
    if status.health in _LEVELS:
        return _LEVELS[status.health], status.health_reason
    if status.ft_stale:
        return 2, "no F/T data"
    return (1, "robot state stale") if status.robot_stale else (0, "estimating")


def _text(value: object) -> str:
    if isinstance(value, tuple):
        return "; ".join(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)
