"""Quasi-static weighted least-squares inversion of the root reaction: the default estimator.

Below about a tenth of the first natural frequency the nozzle is in static equilibrium with its tip
force, K(p) q = e F (eq. 14 with q̈ = q̇ = 0), and the clamp reaction (eq. 17) is

    Q_m = K_m(p) q = G(p) F,    G(p) = K_m(p) K(p)⁻¹ e = -(1, L + p c(p)),    c(p) = eᵀ K(p)⁻¹ e,

i.e. the shear -F and the root moment -(F L + p w(L)) including the P-delta term. Each plane gives
two measurements of one unknown; with the sensor noise propagated through the mount (the root
torque picks up the force noise times the sensor-to-root lever arm, correlated with the force), the
minimum-variance estimate of (f_y, f_z) is the weighted least squares

    F̂ = (Hᵀ W H)⁻¹ Hᵀ W y,   H = diag(G(p), G(p)),   W = Σ_Q⁻¹,   cov F̂ = (Hᵀ W H)⁻¹,

then q̂ = K(p)⁻¹ e F̂ and ŵ(L) = c(p) F̂. p is the measured axial force (compression positive): at
p = 5 N the tip compliance is 27 % above its p = 0 value, so ignoring p biases the deflection.

K(p)⁻¹ is evaluated for a whole block of different p at once from the generalised eigenvectors of
(K_geo, K_ben): with K_geo V = K_ben V diag(mu) and Vᵀ K_ben V = I,
K(p)⁻¹ = V diag(1 / (1 - p mu)) Vᵀ (the largest mu is 1/P_cr).

q̇ is returned as zeros: the estimator assumes equilibrium. A finite difference of its 500 Hz
estimates would carry a white rate noise of sqrt(2)·500 Hz·c·std F̂: 0.7 mm/s RMS at Axia80 noise
through the default mount, 8 mm/s at the datasheet noise, against 2.4 mm/s RMS tip rate for a 1 N,
1 Hz load and ~0 while sliding at constant force. Where the tip rate matters, use the Kalman filter
(:mod:`flexserve.estimation.kalman`), whose velocity state tracks it to ~12 % RMS at Axia80 noise.

Measured (tests/estimation/test_quasistatic.py: N = 10 plant, N = 1 estimator, 1 N 1 Hz, tare,
7812 → 500 Hz; RMS error in % of the truth's RMS, tip deflection / tip force, per plane):
Axia80 noise 0.26 / 0.33 (default mount, 50 mm lever arm), 0.6 / 0.64 (sensor at the nozzle root);
at p = 5 N the same, and 17.9 / 4.6 if p is ignored; datasheet noise 3.0 / 3.0. Noise-free 0.08 /
0.21: the ignored inertia and motion-based damping load.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel, ToolMount

if TYPE_CHECKING:
    from flexserve.estimation.estimator import RootReactionBlock


@dataclass(frozen=True)
class WrenchNoise:
    """White noise of one raw F/T sample, 1 sigma, sensor frame (before any averaging).

    Defaults are the assumed Axia80 figures of docs/model.md §5; a third-party datasheet for the
    Axia80-M20 gives a coarser resolution of 0.125 N and 0.0075 N·m. A tare window measures it per
    axis (:meth:`measured`, from :func:`flexserve.estimation.tare.tare`); ``axis_std`` then holds
    the six figures (Fx Fy Fz [N], Tx Ty Tz [N·m]) and the two scalars their RMS.
    """

    force_std_N: float = 0.02
    torque_std_Nm: float = 0.0005
    axis_std: tuple[float, float, float, float, float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("force_std_N", "torque_std_Nm"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"WrenchNoise.{name} = {value!r}: must be a finite number > 0")
        if self.axis_std is not None and (len(self.axis_std) != 6 or not all(np.isfinite(v) and v > 0 for v in self.axis_std)):
            raise ValueError(f"WrenchNoise.axis_std = {self.axis_std!r}: six finite numbers > 0 (Fx Fy Fz Tx Ty Tz)")

    @classmethod
    def measured(cls, std: np.ndarray) -> WrenchNoise:
        """From the six sample standard deviations of a force-free window [N, N·m]."""
        std = np.asarray(std, dtype=float)
        if std.shape != (6,):
            raise ValueError(f"WrenchNoise.measured: std has shape {std.shape}, expected (6,)")
        return cls(float(np.sqrt(np.mean(std[:3] ** 2))), float(np.sqrt(np.mean(std[3:] ** 2))), tuple(float(v) for v in std))

    @property
    def std_per_axis(self) -> np.ndarray:
        """(6,) 1 sigma of Fx Fy Fz [N], Tx Ty Tz [N·m]."""
        if self.axis_std is not None:
            return np.asarray(self.axis_std, dtype=float)
        return np.array([self.force_std_N] * 3 + [self.torque_std_Nm] * 3)


def root_reaction_covariance(mount: ToolMount, noise: WrenchNoise, samples_averaged: float = 1.0) -> np.ndarray:
    """Covariance (4, 4) of Q_m flattened as (R_w^y, R_theta^y, R_w^z, R_theta^z) from white sensor noise.

    The mount map is linear, so Σ_Q = J Σ_s Jᵀ / n with J its Jacobian (the image of the six unit
    wrenches) and n the number of raw samples averaged into one estimate (the decimation ratio).
    """
    if not samples_averaged >= 1:
        raise ValueError(f"root_reaction_covariance: samples_averaged = {samples_averaged!r}: must be >= 1")
    unit = np.eye(6)
    q_m, _ = mount.wrench_to_root(unit[:, :3], unit[:, 3:])
    jacobian = q_m.reshape(6, 4).T
    return (jacobian * noise.std_per_axis**2) @ jacobian.T / samples_averaged


def clip_compression(axial_force_N: np.ndarray, limit_N: float) -> tuple[np.ndarray, int]:
    """p (n,) with compressions above ``limit_N`` clipped to it (K(p) is singular at P_cr), and how many were."""
    p = np.asarray(axial_force_N, dtype=float)
    if p.ndim != 1:
        raise ValueError(f"axial_force_N has shape {p.shape}, expected (n,)")
    over = p > limit_N
    return np.where(over, limit_N, p), int(np.count_nonzero(over))


@dataclass(frozen=True)
class EstimateNoise:
    """Predicted 1-sigma noise of the estimates from the WLS weights, per sample and plane [y, z]."""

    tip_force_std_N: np.ndarray  # (n, 2)
    tip_deflection_std_m: np.ndarray  # (n, 2)


class QuasiStaticEstimator:
    """Per-sample WLS tip force and static deflection in both planes, scheduled on the measured p.

    ``samples_per_estimate`` is the number of raw sensor samples averaged into each input (the
    decimation ratio, e.g. 7812/500); it scales only the predicted noise, not the estimate.
    Compressions beyond ``max_compression_fraction`` of the buckling load are clipped to it (the
    static model has no solution at P_cr). No per-tick state (``state`` is None), no lag.
    """

    lag_steps = 0
    state = None

    def __init__(
        self,
        model: BeamModel,
        mount: ToolMount,
        noise: WrenchNoise | None = None,
        samples_per_estimate: float = 1.0,
        max_compression_fraction: float = 0.9,
    ) -> None:
        if not 0 < max_compression_fraction < 1:
            raise ValueError(
                f"QuasiStaticEstimator.max_compression_fraction = {max_compression_fraction!r}: must be in (0, 1)"
            )
        self.model = model
        self.noise = noise if noise is not None else WrenchNoise()
        self.max_compression_N = max_compression_fraction * model.buckling_load_N()
        self._weight = np.linalg.inv(root_reaction_covariance(mount, self.noise, samples_per_estimate)).reshape(2, 2, 2, 2)
        mu, v = scipy.linalg.eigh(model.K_geo, model.K_ben)  # K_geo V = K_ben V diag(mu), Vᵀ K_ben V = I
        self._mu = mu
        self._v = v
        self._v_e = v.T @ model.tip_input
        self._root_bending_v = model.root_bending @ v
        self._root_geometric_v = model.root_geometric @ v

    def _modal_influence(self, p_N: np.ndarray) -> np.ndarray:
        """Vᵀ K(p)⁻¹ e for each p (n,) → (n, 2N)."""
        return self._v_e / (1.0 - p_N[:, None] * self._mu)

    def static_influence(self, p_N: np.ndarray) -> np.ndarray:
        """K(p)⁻¹ e: static q per newton of tip force, (n, 2N) [m/N, rad/N]."""
        return self._modal_influence(np.asarray(p_N, dtype=float)) @ self._v.T

    def tip_compliance(self, p_N: np.ndarray) -> np.ndarray:
        """c(p) = eᵀ K(p)⁻¹ e, (n,) [m/N]."""
        return self._modal_influence(np.asarray(p_N, dtype=float)) @ self._v_e

    def root_gain(self, p_N: np.ndarray) -> np.ndarray:
        """G(p) = K_m(p) K(p)⁻¹ e = -(1, L + p c(p)) per sample, (n, 2) [N/N, N·m/N]."""
        p = np.asarray(p_N, dtype=float)
        modal = self._modal_influence(p)
        return modal @ self._root_bending_v.T - p[:, None] * (modal @ self._root_geometric_v.T)

    def _information(self, gain: np.ndarray) -> np.ndarray:
        """Hᵀ W H per sample, (n, 2, 2), for H = diag(g, g)."""
        return np.einsum("ni,aibj,nj->nab", gain, self._weight, gain)

    def fit(self, root_reaction: np.ndarray, p_N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WLS F̂ (k, 2) and its normalised residual rᵀ W r (k,) with r = y - H F̂ (2 degrees of freedom).

        root_reaction (k, 2, 2), p (k,) already clipped. The residual is χ²-distributed with 2
        degrees of freedom when the tool is the configured one and the weights are the sensor's
        noise: its mean is 2; a wrong length or E·I shows as a larger one (:mod:`flexserve.estimation.consistency`).
        """
        gain = self.root_gain(p_N)
        rhs = np.einsum("ni,aibj,nbj->na", gain, self._weight, root_reaction)  # Hᵀ W y
        force = np.linalg.solve(self._information(gain), rhs[..., None])[..., 0]
        residual = root_reaction - force[:, :, None] * gain[:, None, :]
        return force, np.einsum("nai,aibj,nbj->n", residual, self._weight, residual)

    def estimate(self, block: RootReactionBlock) -> DeflectionEstimate:
        """Per-sample WLS tip force and static deflection of a block (eq. 14, 17 with q̈ = q̇ = 0)."""
        p, _ = clip_compression(block.axial_force_N, self.max_compression_N)
        force, _ = self.fit(np.asarray(block.root_reaction, dtype=float), p)
        influence = self.static_influence(p)
        q = force[:, :, None] * influence[:, None, :]
        return DeflectionEstimate(
            q=q,
            qdot=np.zeros_like(q),
            tip_deflection_m=q[:, :, -2].copy(),
            tip_force_N=force,
            axial_force_N=p,
        )

    def predicted_noise(self, axial_force_N: np.ndarray) -> EstimateNoise:
        """1-sigma noise of F̂ and ŵ(L) implied by the weights at each p (n,): sqrt(diag (Hᵀ W H)⁻¹)."""
        p = np.minimum(np.asarray(axial_force_N, dtype=float), self.max_compression_N)
        force_std = np.sqrt(np.diagonal(np.linalg.inv(self._information(self.root_gain(p))), axis1=1, axis2=2))
        return EstimateNoise(
            tip_force_std_N=force_std,
            tip_deflection_std_m=force_std * np.abs(self.tip_compliance(p))[:, None],
        )
