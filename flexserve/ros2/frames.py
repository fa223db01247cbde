"""REP 103/105 frames of the tool and the geometry the node draws (SI units, right-handed, z up).

Tree (parent → child)::

    <base_frame> → <prefix>tcp → <prefix>ft_sensor → <prefix>nozzle_root → <prefix>nozzle_tip
       /tf (moving)     /tf_static (the mount)          /tf (the deflection)

* ``base_frame`` → ``tcp``: the robot's TCP pose as RTDE reports it (position, rotation vector).
* ``tcp`` → ``ft_sensor`` → ``nozzle_root``: :class:`flexserve.model.ToolMount`; the nozzle frame
  has x along the undeflected tool axis and y, z the two bending planes (docs/model.md §4).
* ``nozzle_root`` → ``nozzle_tip``: the estimated deflected tip e_r (eq. 22/25), axes kept
  parallel to the nozzle frame, so a force "in the nozzle frame" (the Estimate's ``tip_force_nozzle``
  = (-p, f_y, f_z)) has the same components in it and RViz draws it at the tip.
"""

from __future__ import annotations

import math

import numpy as np

from flexserve.model import BeamModel, ToolMount


def quaternion_xyzw(rotvec: list[float]) -> list[float]:
    """A rotation vector [rad] as the unit quaternion ROS orders (x, y, z, w): (sin(θ/2) r/θ, cos(θ/2)), θ = |r|.

    Plain floats: the node converts one pose per estimate, where numpy's per-call overhead dominates.
    """
    angle = math.sqrt(rotvec[0] ** 2 + rotvec[1] ** 2 + rotvec[2] ** 2)
    scale = 0.5 if angle < 1e-12 else math.sin(0.5 * angle) / angle  # sin(θ/2)/θ → 1/2 as θ → 0
    return [scale * rotvec[0], scale * rotvec[1], scale * rotvec[2], math.cos(0.5 * angle)]


def mount_transforms(mount: ToolMount) -> list[tuple[np.ndarray, np.ndarray]]:
    """(translation [m], quaternion xyzw) of TCP → sensor and sensor → nozzle root."""
    return [
        (np.asarray(mount.tcp_to_sensor_offset_m, float), np.array(quaternion_xyzw(list(mount.tcp_to_sensor_rotvec)))),
        (np.asarray(mount.sensor_to_nozzle_offset_m, float), np.array(quaternion_xyzw(list(mount.sensor_to_nozzle_rotvec)))),
    ]


def nozzle_points(model: BeamModel, q: np.ndarray, tip_nozzle_m: np.ndarray, n_points: int) -> np.ndarray:
    """The deflected centre line (k, n_points, 3) in the nozzle frame [m], root first, tip = e_r last.

    Transverse: w_y(x), w_z(x) of the shape functions at evenly spaced stations. Axial: the stations
    scaled by (L - u(L)) / L, so the last point is the tip's e_r exactly (a drawing: the true
    shortening grows along x as ∫ w'² / 2, a second-order difference RViz cannot show).
    """
    x = np.linspace(0.0, model.length_m, n_points)
    scale = np.asarray(tip_nozzle_m, float)[:, 0] / model.length_m
    return np.stack([scale[:, None] * x, model.deflection(q[:, 0], x), model.deflection(q[:, 1], x)], axis=-1)
