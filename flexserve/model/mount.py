"""Rigid tool chain TCP → force/torque sensor → nozzle root, and the sensor-to-beam mapping.

The sensor reports the wrench the tool applies to it (ATI convention) at its own origin, in its own
frame. The beam model wants, per bending plane, the reaction the clamp exerts on the beam,
Q_m = (R_w, R_theta), and the axial force p (compression positive). With a = nozzle axis (root → tip),
b = direction of positive w and k = a × b (theta = w' is a rotation about k), docs/model.md §4 gives

    tau_root = tau_s - r × f_s,    Q_m = (-b·f_s, -k·tau_root),    p = -a·f_s

where r is the nozzle root in the sensor frame. Plane y uses b = y_nozzle (k = z_nozzle); plane z
uses b = z_nozzle (k = -y_nozzle). A +1 N push at the tip along b maps to Q_m = (-1 N, -L·1 N).
Gravity of the holder and the sensor bias must be removed before this mapping.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

# Nozzle axes (x = tool axis along sensor z, y = sensor x, z = sensor y): a 120° turn about (1, 1, 1).
_AXIS_ALONG_Z_ROTVEC = tuple(float(v) for v in Rotation.from_matrix([[0, 1, 0], [0, 0, 1], [1, 0, 0]]).as_rotvec())


def _vector3(name: str, value: tuple[float, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f"ToolMount.{name} = {value!r}: must be three finite numbers")
    return array


@dataclass(frozen=True)
class ToolMount:
    """Where the sensor and the nozzle sit. Rotations are UR-style rotation vectors [rad].

    ``tcp_to_sensor_*``: the sensor frame expressed in the TCP frame as the robot reports it (with the
    robot's TCP set to the flange, the Axia80 sits on the flange with its z along the flange z).
    ``sensor_to_nozzle_*``: the nozzle frame (x along the tool) expressed in the sensor frame; the
    offset is the nozzle root (the clamp) in the sensor frame [m].
    """

    tcp_to_sensor_rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_to_sensor_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0254)
    sensor_to_nozzle_rotvec: tuple[float, float, float] = _AXIS_ALONG_Z_ROTVEC
    sensor_to_nozzle_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.05)
    R_tcp_sensor: np.ndarray = field(init=False, repr=False, compare=False)
    R_sensor_nozzle: np.ndarray = field(init=False, repr=False, compare=False)
    #: nozzle root in the sensor frame [m]
    r_sensor_root_m: np.ndarray = field(init=False, repr=False, compare=False)
    #: nozzle axes in the TCP frame (columns: tool axis, plane-y and plane-z deflection directions)
    R_tcp_nozzle: np.ndarray = field(init=False, repr=False, compare=False)
    #: nozzle root in the TCP frame [m]
    r_tcp_nozzle_m: np.ndarray = field(init=False, repr=False, compare=False)
    #: the sensor-to-root mapping as a matrix (6, 5): wrench (f, tau) -> (Q_m flattened, p)
    root_map: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("tcp_to_sensor_rotvec", "tcp_to_sensor_offset_m", "sensor_to_nozzle_rotvec", "sensor_to_nozzle_offset_m"):
            _vector3(name, getattr(self, name))
        r_tcp_sensor = Rotation.from_rotvec(self.tcp_to_sensor_rotvec).as_matrix()
        r_sensor_root = np.asarray(self.sensor_to_nozzle_offset_m, dtype=float)
        derived = {"R_tcp_sensor": r_tcp_sensor, "R_sensor_nozzle": Rotation.from_rotvec(self.sensor_to_nozzle_rotvec).as_matrix(),
                   "r_sensor_root_m": r_sensor_root,
                   "r_tcp_nozzle_m": np.asarray(self.tcp_to_sensor_offset_m, dtype=float) + r_tcp_sensor @ r_sensor_root}
        derived["R_tcp_nozzle"] = r_tcp_sensor @ derived["R_sensor_nozzle"]
        for name, value in derived.items():
            object.__setattr__(self, name, value)
        # the mapping is linear: its matrix, from the images of the six unit wrenches
        unit = np.eye(6)
        q_m, p = self._root_of(unit[:, :3], unit[:, 3:])
        object.__setattr__(self, "root_map", np.column_stack([q_m.reshape(6, 4), p]))

    def wrench_to_root(self, force_sensor_N: np.ndarray, torque_sensor_Nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sensor wrenches (n, 3) + (n, 3) → (Q_m (n, 2, 2) as [plane y, plane z] × (R_w, R_theta), p (n,)).

        Also accepts single wrenches of shape (3,), returning (2, 2) and a scalar array. One matrix
        product with :attr:`root_map` (the module docstring's equations, made once per mount).
        """
        out = np.asarray(force_sensor_N, dtype=float) @ self.root_map[:3] + np.asarray(torque_sensor_Nm, dtype=float) @ self.root_map[3:]
        return out[..., :4].reshape(*out.shape[:-1], 2, 2), out[..., 4]

    def _root_of(self, force_sensor_N: np.ndarray, torque_sensor_Nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The module docstring's equations, term by term (they define :attr:`root_map`)."""
        f = np.asarray(force_sensor_N, dtype=float)
        tau_root = np.asarray(torque_sensor_Nm, dtype=float) - np.cross(self.r_sensor_root_m, f)
        f_n = f @ self.R_sensor_nozzle  # components along the nozzle axes (a, y, z)
        t_n = tau_root @ self.R_sensor_nozzle
        q_y = np.stack([-f_n[..., 1], -t_n[..., 2]], axis=-1)  # b = y, k = z
        q_z = np.stack([-f_n[..., 2], t_n[..., 1]], axis=-1)  # b = z, k = -y
        return np.stack([q_y, q_z], axis=-2), -f_n[..., 0]

    def root_to_wrench(self, q_m: np.ndarray, p_N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`wrench_to_root` (no torque about the tool axis): for plants and tests."""
        q_m = np.asarray(q_m, dtype=float)
        p = np.asarray(p_N, dtype=float)
        f_n = np.stack([-p, -q_m[..., 0, 0], -q_m[..., 1, 0]], axis=-1)
        t_n = np.stack([np.zeros_like(p), q_m[..., 1, 1], -q_m[..., 0, 1]], axis=-1)
        f = f_n @ self.R_sensor_nozzle.T
        tau_root = t_n @ self.R_sensor_nozzle.T
        return f, tau_root + np.cross(self.r_sensor_root_m, f)
