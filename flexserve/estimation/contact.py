"""Contact point, contact velocity and contact force in the robot base ("world") frame (eq. 21-25).

Inputs are what a UR5e reports over RTDE, in its base frame: ``actual_TCP_pose`` (x, y, z [m], then
a rotation vector [rad]) and ``actual_TCP_speed`` (v [m/s], then the *angular velocity* omega
[rad/s], not the rate of the rotation vector). The tip of the deflected nozzle sits at
e_r = (L - u(L), w_y(L), w_z(L)) in the nozzle frame (:meth:`BeamModel.tip_position`), and the
nozzle frame sits in the TCP frame at r_tcp_nozzle with axes R_tcp_nozzle (:class:`ToolMount`), so

    p_c = p_e + R_e (r_tcp_nozzle + R_tcp_nozzle e_r)                                     (eq. 21)
    pdot_c = pdot_e + omega x (p_c - p_e) + R_e R_tcp_nozzle edot_r                        (eq. 23-25)
    f_c,world = R_e R_tcp_nozzle (-p, f_y, f_z)                                      (docs/model.md E7)

with R_e = ^W R_TCP mapping TCP coordinates into world (erratum E6). Every function works on a block
of n samples: arrays (n, 6) for poses and twists, (n, 3) for vectors. The pipeline's default
contact velocity is instead the filtered rate of p_c (:mod:`flexserve.estimation.rate`), which holds
the deflection rate a quasi-static estimate lacks; the term-by-term eq. 23-25 here is its
``"reported"`` option.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel, ToolMount

__all__ = [
    "ContactKinematics",
    "contact_force_world",
    "contact_kinematics",
    "contact_point",
    "contact_velocity",
    "cross",
    "nozzle_axis_world",
]


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0
_LEVI_CIVITA.flags.writeable = False


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b along the last axis, for (3,) or (n, 3) arrays.

    Same result as ``np.cross``, which costs ~16 us per call on small arrays (numpy 2.x); this
    einsum costs ~2 us, and these stages run once per 500 Hz step or per sample.
    """
    return np.einsum("ijk,...j,...k->...i", _LEVI_CIVITA, a, b)


def _block(name: str, array: np.ndarray, width: int) -> np.ndarray:
    array = np.asarray(array, dtype=float)
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} must have shape (n, {width}), got {array.shape}")
    return array


def _same_count(n: int, **arrays: np.ndarray) -> None:
    counts = {name: array.shape[0] for name, array in arrays.items()}
    if any(count != n for count in counts.values()):
        listed = ", ".join(f"{name} {count}" for name, count in counts.items())
        raise ValueError(f"sample counts differ: tcp_pose {n}, {listed}")


@dataclass(frozen=True)
class _NozzleFrame:
    """Nozzle frame in world for n poses: R_e R_tcp_nozzle (n, 3, 3) and the root offset R_e r_tcp_nozzle (n, 3)."""

    rotation: np.ndarray
    root_offset_m: np.ndarray

    @classmethod
    def of(cls, tcp_pose: np.ndarray, mount: ToolMount, rotation_world_tcp: np.ndarray | None = None) -> _NozzleFrame:
        """From the poses, or from their rotation matrices R_e (n, 3, 3) when the caller has them."""
        r_e = Rotation.from_rotvec(tcp_pose[:, 3:]).as_matrix() if rotation_world_tcp is None else rotation_world_tcp
        return cls(rotation=r_e @ mount.R_tcp_nozzle, root_offset_m=r_e @ mount.r_tcp_nozzle_m)

    def to_world(self, vectors_nozzle: np.ndarray) -> np.ndarray:
        """Rotate nozzle-frame vectors (n, 3) into world."""
        return np.einsum("nij,nj->ni", self.rotation, vectors_nozzle)

    def lever_m(self, tip_nozzle_m: np.ndarray) -> np.ndarray:
        """R_e e_r: from the TCP to the tip in world (eq. 21)."""
        return self.root_offset_m + self.to_world(tip_nozzle_m)


def nozzle_axis_world(tcp_pose: np.ndarray, mount: ToolMount) -> np.ndarray:
    """Undeformed tool axis (root -> tip) in world, (n, 3) unit vectors.

    Its negative is the initial surface-normal estimate of :class:`NormalEstimator` (the normal
    points out of the surface, back towards the tool).
    """
    return _NozzleFrame.of(_block("tcp_pose", tcp_pose, 6), mount).rotation[:, :, 0].copy()


def contact_point(tcp_pose: np.ndarray, tip_nozzle_m: np.ndarray, mount: ToolMount) -> np.ndarray:
    """p_c = p_e + R_e (r_tcp_nozzle + R_tcp_nozzle e_r) in world [m], (n, 3) (eq. 21).

    tcp_pose: (n, 6) UR pose (position [m], rotation vector [rad]) in the base frame.
    tip_nozzle_m: e_r (n, 3) in the nozzle frame, from :meth:`BeamModel.tip_position`.
    """
    tcp_pose = _block("tcp_pose", tcp_pose, 6)
    tip = _block("tip_nozzle_m", tip_nozzle_m, 3)
    _same_count(tcp_pose.shape[0], tip_nozzle_m=tip)
    return tcp_pose[:, :3] + _NozzleFrame.of(tcp_pose, mount).lever_m(tip)


def contact_velocity(
    tcp_pose: np.ndarray,
    tcp_speed: np.ndarray,
    tip_nozzle_m: np.ndarray,
    tip_velocity_nozzle_mps: np.ndarray,
    mount: ToolMount,
) -> np.ndarray:
    """pdot_c = pdot_e + omega x R_e e_r + R_e R_tcp_nozzle edot_r in world [m/s] (eq. 23-25).

    tcp_speed: (n, 6) UR ``actual_TCP_speed``: linear velocity [m/s], angular velocity [rad/s],
    both in the base frame. tip_velocity_nozzle_mps: edot_r (n, 3) from :meth:`BeamModel.tip_velocity`.
    """
    tcp_pose = _block("tcp_pose", tcp_pose, 6)
    tcp_speed = _block("tcp_speed", tcp_speed, 6)
    tip = _block("tip_nozzle_m", tip_nozzle_m, 3)
    tip_rate = _block("tip_velocity_nozzle_mps", tip_velocity_nozzle_mps, 3)
    _same_count(tcp_pose.shape[0], tcp_speed=tcp_speed, tip_nozzle_m=tip, tip_velocity_nozzle_mps=tip_rate)
    frame = _NozzleFrame.of(tcp_pose, mount)
    return _velocity(tcp_speed, frame.lever_m(tip), frame.to_world(tip_rate))


def _velocity(tcp_speed: np.ndarray, lever_m: np.ndarray, tip_rate_world_mps: np.ndarray) -> np.ndarray:
    """pdot_e + omega x R_e e_r + R_e R_tcp_nozzle edot_r from the lever R_e e_r and the rotated edot_r (eq. 23)."""
    return tcp_speed[:, :3] + cross(tcp_speed[:, 3:], lever_m) + tip_rate_world_mps


def contact_force_world(tcp_pose: np.ndarray, contact_force_nozzle_N: np.ndarray, mount: ToolMount) -> np.ndarray:
    """f_c in world [N], (n, 3), from the contact force on the tip in the nozzle frame (-p, f_y, f_z)."""
    tcp_pose = _block("tcp_pose", tcp_pose, 6)
    force = _block("contact_force_nozzle_N", contact_force_nozzle_N, 3)
    _same_count(tcp_pose.shape[0], contact_force_nozzle_N=force)
    return _NozzleFrame.of(tcp_pose, mount).to_world(force)


@dataclass(frozen=True)
class ContactKinematics:
    """A block of n contact estimates in world, the input of :class:`NormalEstimator`.

    point_m (n, 3): p_c.  velocity_mps (n, 3): pdot_c.  force_N (n, 3): f_c on the tip.
    nozzle_axis (n, 3): undeformed tool axis (root -> tip), unit.  tip_nozzle_m (n, 3): e_r, the
    tip in the nozzle frame (eq. 22) that p_c was made from.
    """

    point_m: np.ndarray
    velocity_mps: np.ndarray
    force_N: np.ndarray
    nozzle_axis: np.ndarray
    tip_nozzle_m: np.ndarray


def contact_kinematics(
    model: BeamModel,
    mount: ToolMount,
    tcp_pose: np.ndarray,
    tcp_speed: np.ndarray,
    estimate: DeflectionEstimate,
    rotation_world_tcp: np.ndarray | None = None,
) -> ContactKinematics:
    """p_c, pdot_c, f_c and the tool axis for a block of deflection estimates (n samples).

    e_r and edot_r come from the beam model (eq. 25, with foreshortening); the contact force on the
    tip in the nozzle frame is (-p, f_y, f_z). ``rotation_world_tcp`` (n, 3, 3): R_e of the poses if
    the caller already has it (one rotation conversion per block, shared), else it is computed.
    """
    tcp_pose = _block("tcp_pose", tcp_pose, 6)
    tcp_speed = _block("tcp_speed", tcp_speed, 6)
    _same_count(tcp_pose.shape[0], tcp_speed=tcp_speed, estimate=estimate.axial_force_N)
    q, qdot = estimate.q, estimate.qdot
    tip = model.tip_position(q[:, 0], q[:, 1])
    tip_rate = model.tip_velocity(q[:, 0], q[:, 1], qdot[:, 0], qdot[:, 1])
    force_nozzle = np.column_stack([-estimate.axial_force_N, estimate.tip_force_N])
    frame = _NozzleFrame.of(tcp_pose, mount, rotation_world_tcp)
    # e_r, edot_r and the contact force into world at once
    tip_world, tip_rate_world, force_world = np.einsum("nij,mnj->mni", frame.rotation, np.stack([tip, tip_rate, force_nozzle]))
    lever = frame.root_offset_m + tip_world  # R_e e_r: from the TCP to the tip in world (eq. 21)
    return ContactKinematics(
        point_m=tcp_pose[:, :3] + lever,  # eq. 21
        velocity_mps=_velocity(tcp_speed, lever, tip_rate_world),  # eq. 23-25
        force_N=force_world,
        nozzle_axis=frame.rotation[:, :, 0].copy(),
        tip_nozzle_m=tip,
    )
