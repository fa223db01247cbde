"""Surface-normal estimator: the integral adaptive law of the paper (eq. 30-32), on the sphere.

While the nozzle tip slides on a surface, the contact velocity and eta = f_c x pdot_c are both
tangent to it (eq. 27, 29), so the normal n minimises n^T (gamma1 L1 + gamma2 L2) n, where L1 and
L2 are forgetting averages of the regressor outer products (eq. 31, 32). The gradient flow

    ndot = -P(n) g,   g = (gamma1 L1 + gamma2 L2) n,   P(n) = I - n n^T          (eq. 30)

is a rotation of n with angular velocity omega = g x n, because (g x n) x n = n (n.g) - g = -P(n) g.
It is integrated by the exponential map of the sphere over each step (a rotation by |omega| dt
about omega), so |n| = 1 holds to round-off forever, unlike explicit Euler (model-notes E8).

Discretisation per sample (step dt, regressors held over the step):
    L <- exp(-beta dt) L + (1 - exp(-beta dt)) / beta * w(x) x x^T          (eq. 31/32, exact)
    n <- cos(|d| dt) n + sin(|d| dt) d / |d|,  d = -P(n) g(L, n)             (eq. 30, exp map)

Regressor weight w(x): ``"normalised"`` 1 / (eps^2 + |x|^2) (default, model-notes §8: the rate is
then about gamma / beta whatever the speed) or the paper's ``"paper"`` 1 / (1 + |x|^2) in SI units
(then gamma must be ~1e5 at 10-20 mm/s, E8).

Hemisphere: the law converges to +n* or -n*, whichever hemisphere n(0) lies in (E8). The surface
normal points out of the surface towards the tool, so start from minus the nozzle axis in world,
``-R_tcp R_tcp_nozzle e_x`` (:func:`flexserve.estimation.contact.nozzle_axis_world`).

Adaptation (L1, L2 and n) is frozen on samples out of contact, not sliding (the part of pdot_c
across the current estimate below ``min_sliding_speed_mps``: pressing along n is not sliding) or
with a non-finite input (those are counted); the estimate is held.
The caller resets the estimator when the tool meets a new surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from flexserve.estimation.contact import cross

__all__ = ["NormalEstimator", "NormalEstimatorConfig", "NormalEstimatorState"]


@dataclass(frozen=True)
class NormalEstimatorConfig:
    """Gains of the adaptive law (30)-(32); defaults per model-notes §8 (rate ~ gamma/beta = 5 1/s).

    gamma1: gain on the contact-velocity regressor pdot_c (eq. 31) [1/s with "normalised"].
    gamma2: gain on the force regressor eta = f_c x pdot_c (eq. 32); 0 disables it (then n is
        unobservable for straight sliding: only its component along pdot_c is corrected).
    beta_per_s: forgetting rate of L1, L2 [1/s]; 0 = no forgetting.
    weighting: "normalised" 1/(eps^2 + |x|^2) or "paper" 1/(1 + |x|^2) (SI units).
    eps_velocity_mps: eps of the pdot_c weight [m/s] ("normalised" only).
    eps_eta_Nmps: eps of the eta weight [N m/s] ("normalised" only).
    min_sliding_speed_mps: below this |pdot_c| the tool is not sliding and adaptation freezes.
    """

    gamma1: float = 25.0
    gamma2: float = 25.0
    beta_per_s: float = 5.0
    weighting: Literal["normalised", "paper"] = "normalised"
    eps_velocity_mps: float = 1e-3
    eps_eta_Nmps: float = 2e-3
    min_sliding_speed_mps: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("gamma1", "gamma2", "beta_per_s", "min_sliding_speed_mps"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0.0:
                raise ValueError(f"NormalEstimatorConfig.{name} must be finite and >= 0, got {value!r}")
        if self.gamma1 + self.gamma2 <= 0.0:
            raise ValueError("NormalEstimatorConfig.gamma1 + gamma2 must be > 0 (no adaptation otherwise)")
        for name in ("eps_velocity_mps", "eps_eta_Nmps"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"NormalEstimatorConfig.{name} must be finite and > 0, got {value!r}")
        if self.weighting not in ("normalised", "paper"):
            raise ValueError(
                f"NormalEstimatorConfig.weighting must be 'normalised' or 'paper', got {self.weighting!r}"
            )


@dataclass
class NormalEstimatorState:
    """Everything the estimator remembers between samples.

    normal: current unit estimate n_c (world frame).
    L1, L2: the integrated regressor matrices of eq. 31 / 32 (3 x 3, symmetric).
    adapted_samples: samples that updated the estimate since the last reset.
    rejected_samples: samples skipped because an input was not finite.
    """

    normal: np.ndarray
    L1: np.ndarray
    L2: np.ndarray
    adapted_samples: int = 0
    rejected_samples: int = 0


def _initial_state(initial_normal: np.ndarray) -> NormalEstimatorState:
    normal = np.asarray(initial_normal, dtype=float)
    norm = np.linalg.norm(normal) if normal.shape == (3,) else np.nan
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"initial_normal must be a finite non-zero 3-vector, got {initial_normal!r}")
    return NormalEstimatorState(normal=normal / norm, L1=np.zeros((3, 3)), L2=np.zeros((3, 3)))


def _rotate(vector: np.ndarray, unit_axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' rotation of one 3-vector: the exponential map of the step, norm-preserving.

    Written out rather than through ``scipy.spatial.transform.Rotation`` because it runs once per
    sample (Rotation.from_rotvec(...).apply costs ~16 us). A rotation keeps |n| whatever its
    current rounding error, whereas the equivalent geodesic formula cos(a) n + sin(a) d/|d|
    assumes |n| = 1 and amplifies its rounding error near an equilibrium (it drifted to O(1) over
    1e5 random steps).
    """
    cos_a, sin_a = np.cos(angle_rad), np.sin(angle_rad)
    return cos_a * vector + sin_a * cross(unit_axis, vector) + ((1.0 - cos_a) * (unit_axis @ vector)) * unit_axis


class NormalEstimator:
    """Surface-normal estimator of eq. 30-32 over blocks of samples (see module docstring)."""

    def __init__(self, config: NormalEstimatorConfig = NormalEstimatorConfig(), initial_normal=(0.0, 0.0, 1.0)):
        self.config = config
        self._state = _initial_state(initial_normal)

    @property
    def state(self) -> NormalEstimatorState:
        """A copy of the current state."""
        s = self._state
        return NormalEstimatorState(s.normal.copy(), s.L1.copy(), s.L2.copy(), s.adapted_samples, s.rejected_samples)

    @property
    def normal(self) -> np.ndarray:
        """Current unit normal estimate (copy)."""
        return self._state.normal.copy()

    def reset(self, initial_normal: np.ndarray) -> None:
        """Forget L1, L2 and the counters; restart from ``initial_normal`` (fixes the hemisphere)."""
        self._state = _initial_state(initial_normal)

    def _weights(self, squared_norm: np.ndarray, eps: float) -> np.ndarray:
        if self.config.weighting == "normalised":
            return 1.0 / (eps * eps + squared_norm)
        return 1.0 / (1.0 + squared_norm)

    def update(
        self, contact_velocity_mps: np.ndarray, contact_force_N: np.ndarray, in_contact: np.ndarray, dt_s: float
    ) -> np.ndarray:
        """Advance over a block of n samples spaced ``dt_s``; returns the estimate after each (n, 3).

        contact_velocity_mps: pdot_c (n, 3), world frame (eq. 24).
        contact_force_N: f_c (n, 3), the contact force on the tip in world (model-notes E7).
        in_contact: (n,) bool; False freezes adaptation on that sample.
        """
        velocity = np.asarray(contact_velocity_mps, dtype=float)
        force = np.asarray(contact_force_N, dtype=float)
        contact = np.asarray(in_contact, dtype=bool)
        if velocity.ndim != 2 or velocity.shape[1] != 3:
            raise ValueError(f"contact_velocity_mps must have shape (n, 3), got {velocity.shape}")
        if force.shape != velocity.shape:
            raise ValueError(f"contact_force_N must have shape {velocity.shape}, got {force.shape}")
        if contact.shape != velocity.shape[:1]:
            raise ValueError(f"in_contact must have shape ({velocity.shape[0]},), got {contact.shape}")
        if not np.isfinite(dt_s) or dt_s <= 0.0:
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")

        cfg = self.config
        finite = np.all(np.isfinite(velocity), axis=1) & np.all(np.isfinite(force), axis=1)
        velocity = np.where(finite[:, None], velocity, 0.0)
        force = np.where(finite[:, None], force, 0.0)
        speed_sq = np.einsum("ij,ij->i", velocity, velocity)
        adapt = contact & finite & (speed_sq >= cfg.min_sliding_speed_mps**2)
        eta = cross(force, velocity)  # eq. 29
        # Exact integral of eq. 31/32 over one step with the regressor held: decay and input gain.
        decay = np.exp(-cfg.beta_per_s * dt_s)
        gain = -np.expm1(-cfg.beta_per_s * dt_s) / cfg.beta_per_s if cfg.beta_per_s > 0.0 else dt_s
        w1 = gain * self._weights(speed_sq, cfg.eps_velocity_mps)
        w2 = gain * self._weights(np.einsum("ij,ij->i", eta, eta), cfg.eps_eta_Nmps)
        # Input increments of L1 and L2, one (3, 3) per sample, built for the whole block.
        d_L1 = w1[:, None, None] * velocity[:, :, None] * velocity[:, None, :]
        d_L2 = w2[:, None, None] * eta[:, :, None] * eta[:, None, :]

        state = self._state
        L1, L2, normal = state.L1, state.L2, state.normal
        normals = np.empty_like(velocity)
        for k in range(velocity.shape[0]):
            # sliding means moving along the surface: the speed across the current estimate counts,
            # not the pressing speed along it (which would tilt n towards the tangent plane)
            along = velocity[k] @ normal
            if adapt[k] and speed_sq[k] - along * along < cfg.min_sliding_speed_mps**2:
                adapt[k] = False
            if adapt[k]:
                L1 = decay * L1 + d_L1[k]
                L2 = decay * L2 + d_L2[k]
                g = cfg.gamma1 * (L1 @ normal) + cfg.gamma2 * (L2 @ normal)
                omega = cross(g, normal)  # ndot = omega x n = -P(n) g (eq. 30)
                rate = np.sqrt(omega @ omega)
                if rate > 0.0:
                    normal = _rotate(normal, omega / rate, rate * dt_s)
            normals[k] = normal
        state.L1, state.L2, state.normal = L1, L2, normal
        state.adapted_samples += int(np.count_nonzero(adapt))
        state.rejected_samples += int(np.count_nonzero(~finite))
        return normals
