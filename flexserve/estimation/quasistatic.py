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

**First-order (damping) correction.** The beam's damping makes the root reaction trail the tip
force: expanding eq. 16 at low frequency, q = K⁻¹ e F − K⁻¹ C K⁻¹ e Ḟ + O(s²), so eq. 17 gives

    Q_m = K_m q + C_m q̇ + M_m q̈ = G(p) F + G₁(p) Ḟ + O(s²),   G₁ = C_m K⁻¹ e − K_m K⁻¹ C K⁻¹ e,

and the WLS of the static model returns F_s = F + B(p) Ḟ with B = (Hᵀ W H)⁻¹ Hᵀ W H₁ (a lag of
B ≈ 2ζ₁/ω₁ per plane). Near buckling ω₁ drops (ω₁² ∝ 1 − p/P_cr) and with mass-proportional
damping ζ₁ ∝ 1/ω₁, so that lag grows as 1/(1 − p/P_cr): it is what biased the force at 0.8 of the
buckling load (more elements do not remove it: it is dynamics, not discretisation). The estimator
therefore subtracts B Ḟ, with Ḟ the filtered rate of F_s (:class:`~flexserve.estimation.rate.FilteredRate`,
``force_rate_time_s``), and adds the same first-order term to q: q̂ = K⁻¹ e F̂ − K⁻¹ C K⁻¹ e Ḟ.
The rate filter lags by its time constant, so the correction helps up to a few hertz and
the Kalman smoother stays the estimator for fast forces. ``force_rate_time_s`` None: the static
inversion alone.

q̇ is returned as zeros: the estimator assumes equilibrium. A finite difference of its 500 Hz
estimates would carry a white rate noise of sqrt(2)·500 Hz·c·std F̂: 0.7 mm/s RMS at Axia80 noise
through the default mount, 8 mm/s at the datasheet noise, against 2.4 mm/s RMS tip rate for a 1 N,
1 Hz load and ~0 while sliding at constant force. Where the tip rate matters, use the Kalman filter
(:mod:`flexserve.estimation.kalman`), whose velocity state tracks it to ~12 % RMS at Axia80 noise.

tests/estimation/test_quasistatic.py checks it on a 10-element plant (1 N, 1 Hz, a tare, 7812 → 500
Hz) with Axia80-class and datasheet noise, with and without an axial force, and against ignoring p.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from flexserve.estimation.rate import FilteredRate
from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel, ToolMount

if TYPE_CHECKING:
    from flexserve.estimation.estimator import RootReactionBlock


#: Time constant of the tip-force rate in the damping correction [s] (module docstring).
FORCE_RATE_TIME_S = 0.01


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
    static model has no solution at P_cr). ``force_rate_time_s``: the time constant of the tip-force
    rate of the damping correction [s] (module docstring), None = none. Its per-tick ``state`` is
    that rate filter; no lag.
    """

    lag_steps = 0

    def __init__(
        self,
        model: BeamModel,
        mount: ToolMount,
        noise: WrenchNoise | None = None,
        samples_per_estimate: float = 1.0,
        max_compression_fraction: float = 0.9,
        force_rate_time_s: float | None = FORCE_RATE_TIME_S,
        estimation_rate_hz: float = 500.0,
    ) -> None:
        if not 0 < max_compression_fraction < 1:
            raise ValueError(
                f"QuasiStaticEstimator.max_compression_fraction = {max_compression_fraction!r}: must be in (0, 1)"
            )
        if force_rate_time_s is not None and not (np.isfinite(force_rate_time_s) and force_rate_time_s > 0):
            raise ValueError(f"QuasiStaticEstimator.force_rate_time_s = {force_rate_time_s!r}: must be a finite number > 0 [s] or None")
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
        self._root_damping_v = model.root_damping @ v
        self._damping_modal = v.T @ model.C @ v  # Vᵀ C V
        self.state = None if force_rate_time_s is None else FilteredRate(force_rate_time_s, 1.0 / estimation_rate_hz)
        self._rate_restart_inputs = 0

    def restart_rate(self, after_inputs: int = 1) -> None:
        """Restart the force rate of the damping correction ``after_inputs`` inputs from now (the inputs
        stepped, e.g. at a tare, whose open estimation window mixes the old and the new bias)."""
        self._rate_restart_inputs = after_inputs + 1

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
        return self._root_of(p, self._modal_influence(p))

    def _root_of(self, p_N: np.ndarray, modal: np.ndarray) -> np.ndarray:
        """K_m(p) V y for modal coordinates y (n, 2N) → (n, 2): the clamp's elastic reaction."""
        return modal @ self._root_bending_v.T - p_N[:, None] * (modal @ self._root_geometric_v.T)

    def _rate_modal(self, p_N: np.ndarray, modal: np.ndarray) -> np.ndarray:
        """Modal coordinates y of K(p)⁻¹ C K(p)⁻¹ e = V y per p (n,), from those of K(p)⁻¹ e (``modal``) → (n, 2N)."""
        return (modal @ self._damping_modal.T) / (1.0 - p_N[:, None] * self._mu)

    def rate_gain(self, p_N: np.ndarray) -> np.ndarray:
        """G₁(p) = C_m K⁻¹ e − K_m(p) K⁻¹ C K⁻¹ e: the root reaction per N/s of tip-force rate, (n, 2) [N·s/N, N·m·s/N]."""
        p = np.asarray(p_N, dtype=float)
        modal = self._modal_influence(p)
        return self._rate_gain_of(p, modal, self._rate_modal(p, modal))

    def _rate_gain_of(self, p_N: np.ndarray, modal: np.ndarray, lagged: np.ndarray) -> np.ndarray:
        """G₁ from the modal coordinates of K⁻¹ e (``modal``) and of K⁻¹ C K⁻¹ e (``lagged``)."""
        return modal @ self._root_damping_v.T - self._root_of(p_N, lagged)

    def _information(self, gain: np.ndarray, other: np.ndarray | None = None) -> np.ndarray:
        """Hᵀ W H per sample, (n, 2, 2), for H = diag(g, g); with ``other`` g₁: Hᵀ W H₁."""
        return np.einsum("ni,aibj,nj->nab", gain, self._weight, gain if other is None else other)

    def _projected(self, gain: np.ndarray, root_reaction: np.ndarray) -> np.ndarray:
        """Hᵀ W y per sample, (n, 2), for the root reactions y (n, 2, 2)."""
        return np.einsum("ni,aibj,nbj->na", gain, self._weight, root_reaction)

    def fit(self, root_reaction: np.ndarray, p_N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WLS F̂ (k, 2) and its normalised residual rᵀ W r (k,) with r = y - H F̂ (2 degrees of freedom).

        root_reaction (k, 2, 2), p (k,) already clipped. The residual is χ²-distributed with 2
        degrees of freedom when the tool is the configured one and the weights are the sensor's
        noise: its mean is 2; a wrong length or E·I shows as a larger one (:mod:`flexserve.estimation.consistency`).
        """
        gain = self.root_gain(p_N)
        rhs = self._projected(gain, root_reaction)
        force = np.linalg.solve(self._information(gain), rhs[..., None])[..., 0]
        residual = root_reaction - force[:, :, None] * gain[:, None, :]
        return force, np.einsum("nai,aibj,nbj->n", residual, self._weight, residual)

    def estimate(self, block: RootReactionBlock) -> DeflectionEstimate:
        """Per-sample WLS tip force and static deflection of a block (eq. 14, 17 with q̈ = q̇ = 0)."""
        p, _ = clip_compression(block.axial_force_N, self.max_compression_N)
        modal = self._modal_influence(p)
        gain = self._root_of(p, modal)
        information = self._information(gain)
        rhs = self._projected(gain, np.asarray(block.root_reaction, dtype=float))
        q_per_force = (modal @ self._v.T)[:, None, :]  # K⁻¹ e
        if self.state is None:
            force = np.linalg.solve(information, rhs[..., None])[..., 0]
            q = force[:, :, None] * q_per_force
        else:  # first-order damping correction (module docstring), one solve for F_s and B
            lagged = self._rate_modal(p, modal)
            cross = self._information(gain, self._rate_gain_of(p, modal, lagged))  # Hᵀ W H₁
            solved = np.linalg.solve(information, np.concatenate([rhs[..., None], cross], axis=2))
            force = solved[..., 0]  # F_s
            restart = ~np.asarray(block.usable, dtype=bool)
            restart[:self._rate_restart_inputs] = True
            self._rate_restart_inputs = max(0, self._rate_restart_inputs - restart.shape[0])
            rate, _ = self.state.update(None, force, restart)
            force = force - np.einsum("nab,nb->na", solved[..., 1:], rate)  # F = F_s - B Ḟ
            q = force[:, :, None] * q_per_force - rate[:, :, None] * (lagged @ self._v.T)[:, None, :]
        return DeflectionEstimate(
            q=q,
            qdot=np.zeros_like(q),
            tip_deflection_m=q[:, :, -2].copy(),
            tip_force_N=force,
            axial_force_N=p,
        )

    def _lag(self, p_N: np.ndarray, gain: np.ndarray) -> np.ndarray:
        """B(p) = (Hᵀ W H)⁻¹ Hᵀ W H₁ per p (n, 2, 2) [s]: the static WLS returns F + B Ḟ (module docstring)."""
        return np.linalg.solve(self._information(gain), self._information(gain, self.rate_gain(p_N)))

    def predicted_noise(self, axial_force_N: np.ndarray) -> EstimateNoise:
        """1-sigma noise of F̂ and ŵ(L) implied by the weights at each p (n,), with the damping correction.

        The static WLS has cov F_s = Σ = (Hᵀ W H)⁻¹ per sample. An output X = P F_s,k − M r_k, with the
        filtered rate r_k = Σ_j h_j F_s,k−j (:meth:`FilteredRate.impulse_weights`), has
        cov X = (P − h₀ M) Σ (P − h₀ M)ᵀ + (Σ_{j≥1} h_j²) M Σ Mᵀ for white F_s. F̂: P = I, M = B;
        ŵ(L) = c(p) F̂ − c₁(p) r with c₁ = eᵀ K⁻¹ C K⁻¹ e: P = c(p) I, M = c(p) B + c₁ I.
        """
        p = np.minimum(np.asarray(axial_force_N, dtype=float), self.max_compression_N)
        gain = self.root_gain(p)
        sigma = np.linalg.inv(self._information(gain))
        compliance = self.tip_compliance(p)[:, None, None] * np.eye(2)
        if self.state is None:
            force_cov, deflection_cov = sigma, compliance @ sigma @ compliance
        else:
            now, tail = self.state.impulse_weights()
            lag = self._lag(p, gain)
            lagged_compliance = (self._rate_modal(p, self._modal_influence(p)) @ self._v_e)[:, None, None] * np.eye(2)

            def covariance(direct: np.ndarray, rate: np.ndarray) -> np.ndarray:
                lead = direct - now * rate
                return lead @ sigma @ lead.transpose(0, 2, 1) + tail * rate @ sigma @ rate.transpose(0, 2, 1)

            force_cov = covariance(np.broadcast_to(np.eye(2), lag.shape), lag)
            deflection_cov = covariance(compliance, compliance @ lag + lagged_compliance)
        return EstimateNoise(
            tip_force_std_N=np.sqrt(np.diagonal(force_cov, axis1=1, axis2=2)),
            tip_deflection_std_m=np.sqrt(np.diagonal(deflection_cov, axis1=1, axis2=2)),
        )
