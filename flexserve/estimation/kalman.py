"""Steady-state Kalman filter on the FE beam with the tip force as a (integrated) random-walk state.

The dynamic alternative to :mod:`flexserve.estimation.quasistatic` (model-notes §8): per bending plane
the state is x = (q, q̇, F[, Ḟ]) with the beam of eq. (16) driven by F; the measurement is the clamp
reaction of eq. (17), y = C (q, q̇) + D F. Both planes run as one filter so that the measurement
covariance may couple them (a tilted mount does).

Two force models (:class:`KalmanConfig`):
* random walk, Ḟ = white noise of intensity qd [N²/s] (model-notes §5). At the 500 Hz estimation
  rate it lags: a change of F within one period reaches the measured reaction only through the
  beam's response, so F̂ trails by about one period (1.1 % force error at 1 Hz even noise-free) and a
  qd high enough to shorten the lag makes the filter fit sensor noise as beam vibration. It misses the
  2 % force target at Axia80 noise; kept for comparison.
* integrated random walk (the default), F̈ = white noise of intensity qdd [N²/s³]: the filter
  extrapolates F with its rate over each period, which removes that lag (a type-2 tracker).

Discretised exactly at the estimation rate (Van Loan: Φ = e^{A Ts}, Qd = ∫ e^{A t} G q Gᵀ e^{Aᵀt} dt)
for the decimated (window-mean) measurements, whose noise covariance is the sensor noise propagated
through the mount and divided by the window length. The steady-state gain comes from the discrete
Riccati equation and is scheduled on the measured axial force p: discretisations and gains are
designed on first use and cached per p rounded to ``axial_resolution_N`` (~10 ms to design each).
The estimate is the filtered (current-sample) one, x̂_k = Φ x̂_{k-1} + K (y_k - H Φ x̂_{k-1});
q̇ is the filter's own velocity state.

Measured (tests/estimation/test_kalman.py: N = 10 plant, N = 5 filter, 1 N 1 Hz, tare, 7812 → 500 Hz;
RMS error in % of the truth's RMS, tip deflection / tip force): default tuning 0.21 / 0.23 at Axia80
noise (tip rate 12 %), 1.3 / 1.35 at the datasheet noise, 0.003 / 0.06 noise-free; the plain random
walk (qd = 1 N²/s) 2.6 / 3.2 at Axia80 noise and 0.12 / 1.07 noise-free. The predicted noise (from the
posterior covariance) includes the assumed force variability and overstates the error of a smooth
load by up to ~1.7×.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flexserve.estimation.quasistatic import EstimateNoise, WrenchNoise, clip_compression, root_reaction_covariance
from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel, ToolMount


@dataclass(frozen=True)
class KalmanConfig:
    """Tuning of :class:`KalmanEstimator`; give exactly one force model intensity.

    ``force_rate_random_walk_N2_s3``: qdd of the integrated random walk F̈ = w (the default, 100 N²/s³:
    about 55 Hz bandwidth at Axia80 noise, 15 Hz at the datasheet's coarser noise).
    ``force_random_walk_N2_s``: qd of the plain random walk Ḟ = w (model-notes: 1 N²/s); lags, see module.
    Larger intensities track faster and pass more noise.
    ``axial_resolution_N``: step of the gain schedule on p.
    ``max_compression_fraction``: compressions above this fraction of P_cr are clipped (and counted).
    ``max_cached_designs``: schedule points kept (least recently used dropped).
    """

    force_rate_random_walk_N2_s3: float | None = 100.0
    force_random_walk_N2_s: float | None = None
    axial_resolution_N: float = 0.1
    max_compression_fraction: float = 0.9
    max_cached_designs: int = 128

    def __post_init__(self) -> None:
        if (self.force_rate_random_walk_N2_s3 is None) == (self.force_random_walk_N2_s is None):
            raise ValueError(
                "KalmanConfig: give exactly one of force_rate_random_walk_N2_s3 and force_random_walk_N2_s "
                f"(got {self.force_rate_random_walk_N2_s3!r} and {self.force_random_walk_N2_s!r})"
            )
        for name in ("force_rate_random_walk_N2_s3", "force_random_walk_N2_s"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ValueError(f"KalmanConfig.{name} = {value!r}: must be a finite number > 0")
        if not (np.isfinite(self.axial_resolution_N) and self.axial_resolution_N > 0):
            raise ValueError(f"KalmanConfig.axial_resolution_N = {self.axial_resolution_N!r}: must be > 0")
        if not isinstance(self.max_cached_designs, int) or self.max_cached_designs < 1:
            raise ValueError(f"KalmanConfig.max_cached_designs = {self.max_cached_designs!r}: must be an integer >= 1")
        if not 0 < self.max_compression_fraction < 1:
            raise ValueError(f"KalmanConfig.max_compression_fraction = {self.max_compression_fraction!r}: must be in (0, 1)")


@dataclass(frozen=True)
class _Schedule:
    """Discrete filter of both planes at one axial force."""

    transition: np.ndarray  # Φ (2m, 2m), m = 2·2N + 1 (or + 2 with Ḟ) states per plane
    output: np.ndarray  # H (4, 2m)
    gain: np.ndarray  # K (2m, 4)
    posterior_covariance: np.ndarray  # P_{k|k} (2m, 2m)


class KalmanEstimator:
    """Tip force and beam state of both planes from decimated root reactions, scheduled on p."""

    def __init__(
        self,
        model: BeamModel,
        mount: ToolMount,
        noise: WrenchNoise | None = None,
        estimation_rate_hz: float = 500.0,
        samples_per_estimate: float = 1.0,
        config: KalmanConfig | None = None,
    ) -> None:
        if not (np.isfinite(estimation_rate_hz) and estimation_rate_hz > 0):
            raise ValueError(f"KalmanEstimator.estimation_rate_hz = {estimation_rate_hz!r}: must be > 0")
        self.model = model
        self.config = config if config is not None else KalmanConfig()
        self.noise = noise if noise is not None else WrenchNoise()
        self.sample_time_s = 1.0 / estimation_rate_hz
        self.max_compression_N = self.config.max_compression_fraction * model.buckling_load_N()
        self.clipped_samples = 0
        self._measurement_covariance = root_reaction_covariance(mount, self.noise, samples_per_estimate)
        self._schedules: OrderedDict[int, _Schedule] = OrderedDict()
        self._force_states = 1 if self.config.force_rate_random_walk_N2_s3 is None else 2
        self._states_per_plane = 2 * model.n_dof + self._force_states
        self.reset()

    def reset(self) -> None:
        """Back to the force-free, undeflected state (e.g. after re-taring)."""
        self._x = np.zeros(2 * self._states_per_plane)

    def _schedule(self, p_N: float) -> _Schedule:
        key = round(p_N / self.config.axial_resolution_N)
        if key in self._schedules:
            self._schedules.move_to_end(key)
            return self._schedules[key]
        schedule = self._schedules[key] = self._design(key * self.config.axial_resolution_N)
        if len(self._schedules) > self.config.max_cached_designs:
            self._schedules.popitem(last=False)
        return schedule

    def _design(self, p_N: float) -> _Schedule:
        a, b, c, d = self.model.state_space(p_N)
        m, beam = self._states_per_plane, 2 * self.model.n_dof
        plane_a = np.zeros((m, m))  # (q, q̇, F[, Ḟ]): beam driven by F; the last state is driven by w
        plane_a[:beam, :beam] = a
        plane_a[:beam, beam] = b[:, 0]
        if self._force_states == 2:
            plane_a[beam, beam + 1] = 1.0
        plane_h = np.hstack([c, d, np.zeros((2, self._force_states - 1))])
        plane_g = np.zeros((m, 1))
        plane_g[-1, 0] = 1.0
        intensity = (
            self.config.force_random_walk_N2_s if self._force_states == 1 else self.config.force_rate_random_walk_N2_s3
        )
        a_both = scipy.linalg.block_diag(plane_a, plane_a)
        g_both = scipy.linalg.block_diag(plane_g, plane_g)
        h_both = scipy.linalg.block_diag(plane_h, plane_h)
        # Van Loan: expm([[-A, G qd Gᵀ], [0, Aᵀ]] Ts) = [[·, Φ⁻¹ Qd], [0, Φᵀ]].
        n = 2 * m
        van_loan = np.zeros((2 * n, 2 * n))
        van_loan[:n, :n] = -a_both
        van_loan[:n, n:] = intensity * g_both @ g_both.T
        van_loan[n:, n:] = a_both.T
        blocks = scipy.linalg.expm(van_loan * self.sample_time_s)
        transition = blocks[n:, n:].T
        process_covariance = transition @ blocks[:n, n:]
        process_covariance = 0.5 * (process_covariance + process_covariance.T)
        r = self._measurement_covariance
        prior = scipy.linalg.solve_discrete_are(transition.T, h_both.T, process_covariance, r)
        innovation = h_both @ prior @ h_both.T + r
        gain = np.linalg.solve(innovation, h_both @ prior).T  # P Hᵀ S⁻¹ (S symmetric)
        posterior = (np.eye(n) - gain @ h_both) @ prior
        return _Schedule(transition, h_both, gain, posterior)

    def estimate(self, root_reaction: np.ndarray, axial_force_N: np.ndarray) -> DeflectionEstimate:
        """Q_m (n, 2, 2) [plane y, z] × (R_w [N], R_theta [N·m]) and p (n,) [N], one per estimation period."""
        y = np.asarray(root_reaction, dtype=float)
        p, clipped = clip_compression(axial_force_N, self.max_compression_N)
        self.clipped_samples += clipped
        if y.shape != (p.shape[0], 2, 2):
            raise ValueError(f"KalmanEstimator: root_reaction has shape {y.shape}, expected ({p.shape[0]}, 2, 2)")
        measurements = y.reshape(-1, 4)
        states = np.empty((p.shape[0], 2 * self._states_per_plane))
        x = self._x
        for i, (p_i, y_i) in enumerate(zip(p, measurements)):
            schedule = self._schedule(float(p_i))
            x = schedule.transition @ x
            x = x + schedule.gain @ (y_i - schedule.output @ x)
            states[i] = x
        self._x = x
        per_plane = states.reshape(-1, 2, self._states_per_plane)
        n_dof = self.model.n_dof
        q = per_plane[:, :, :n_dof]
        return DeflectionEstimate(
            q=q,
            qdot=per_plane[:, :, n_dof : 2 * n_dof],
            tip_deflection_m=q[:, :, -2].copy(),
            tip_force_N=per_plane[:, :, 2 * n_dof].copy(),
            axial_force_N=p,
        )

    def predicted_noise(self, axial_force_N: np.ndarray) -> EstimateNoise:
        """Steady-state 1-sigma of F̂ and ŵ(L) from the filter's posterior covariance at each p (n,)."""
        p, _ = clip_compression(axial_force_N, self.max_compression_N)
        m, tip, force = self._states_per_plane, self.model.n_dof - 2, 2 * self.model.n_dof
        force_std, deflection_std = np.empty((p.shape[0], 2)), np.empty((p.shape[0], 2))
        for i, p_i in enumerate(p):
            variance = np.diagonal(self._schedule(float(p_i)).posterior_covariance)
            force_std[i] = np.sqrt(variance[[force, m + force]])
            deflection_std[i] = np.sqrt(variance[[tip, m + tip]])
        return EstimateNoise(tip_force_std_N=force_std, tip_deflection_std_m=deflection_std)
