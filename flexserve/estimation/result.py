"""The per-sample output shared by every deflection estimator (quasi-static, Kalman, UIO).

One :class:`DeflectionEstimate` holds a block of ``n`` estimates at the estimation rate. Planes are
ordered [y, z] as in :meth:`flexserve.model.ToolMount.wrench_to_root`: plane y is the deflection w_y
along the nozzle's y axis, plane z the deflection w_z along its z axis. ``q`` and ``qdot`` are the
2N free DOFs (w_i, theta_i) of :class:`flexserve.model.BeamModel`, so
``model.tip_position(q[:, 0], q[:, 1])`` and ``model.tip_velocity(q[:, 0], q[:, 1], qdot[:, 0],
qdot[:, 1])`` give e_r and ė_r of eq. (25) directly.

``qdot`` convention: a dynamic estimator (Kalman, UIO) returns its own velocity state. The quasi-static
estimator returns zeros: it assumes the tool is in static equilibrium (contact-force content well
below the first natural frequency), and a finite difference of its 500 Hz estimates would add a rate
noise comparable to the true tip rate (see :mod:`flexserve.estimation.quasistatic`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DeflectionEstimate:
    """A block of n deflection/force estimates, all arrays of float64.

    q                 (n, 2, 2N)  generalized coordinates per plane [y, z] [m, rad]
    qdot              (n, 2, 2N)  their rates [m/s, rad/s] (zeros from the quasi-static estimator)
    tip_deflection_m  (n, 2)      (w_y(L), w_z(L)) [m]
    tip_force_N       (n, 2)      transverse tip force (f_y, f_z) on the tool, nozzle frame [N]
    axial_force_N     (n,)        p, compression positive (the contact force is (-p, f_y, f_z)) [N]
    """

    q: np.ndarray
    qdot: np.ndarray
    tip_deflection_m: np.ndarray
    tip_force_N: np.ndarray
    axial_force_N: np.ndarray

    def __post_init__(self) -> None:
        shapes = {name: getattr(value, "shape", None) for name, value in self.fields().items()}  # arrays by contract
        if shapes["axial_force_N"] is None or len(shapes["axial_force_N"]) != 1:
            raise ValueError(f"DeflectionEstimate.axial_force_N: shape {np.shape(self.axial_force_N)}, expected (n,)")
        n = shapes["axial_force_N"][0]
        q_shape = shapes["q"]
        if q_shape is None or len(q_shape) != 3 or q_shape[:2] != (n, 2) or q_shape[2] < 2 or q_shape[2] % 2:
            raise ValueError(f"DeflectionEstimate.q: shape {np.shape(self.q)}, expected ({n}, 2, 2N)")
        expected = {"qdot": q_shape, "tip_deflection_m": (n, 2), "tip_force_N": (n, 2)}
        for name, shape in expected.items():
            if shapes[name] != shape:
                raise ValueError(f"DeflectionEstimate.{name}: shape {np.shape(getattr(self, name))}, expected {shape}")

    @property
    def n_samples(self) -> int:
        return int(self.axial_force_N.shape[0])

    @property
    def n_dof(self) -> int:
        """2N, the free DOFs per plane of the estimator's beam model."""
        return int(self.q.shape[2])

    def fields(self) -> dict[str, np.ndarray]:
        """The arrays by name (for decimation or delay lines, which treat them alike)."""
        return {"q": self.q, "qdot": self.qdot, "tip_deflection_m": self.tip_deflection_m,
                "tip_force_N": self.tip_force_N, "axial_force_N": self.axial_force_N}

    def rows(self, index: slice | np.ndarray) -> DeflectionEstimate:
        """The estimates at ``index`` along the sample axis."""
        return DeflectionEstimate(**{name: value[index] for name, value in self.fields().items()})

    @classmethod
    def concatenate(cls, estimates: list[DeflectionEstimate]) -> DeflectionEstimate:
        """Join consecutive blocks (all from the same estimator) along the sample axis."""
        if not estimates:
            raise ValueError("DeflectionEstimate.concatenate: needs at least one block")
        return cls(
            q=np.concatenate([e.q for e in estimates]),
            qdot=np.concatenate([e.qdot for e in estimates]),
            tip_deflection_m=np.concatenate([e.tip_deflection_m for e in estimates]),
            tip_force_N=np.concatenate([e.tip_force_N for e in estimates]),
            axial_force_N=np.concatenate([e.axial_force_N for e in estimates]),
        )
