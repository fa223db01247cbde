"""Steady-state Kalman filter and fixed-lag smoother on the FE beam, the tip force an integrated random walk.

The dynamic estimator (docs/model.md §8): per bending plane the state is x = (q, q̇, F[, Ḟ]) with the
beam of eq. (16) driven by F; the measurement is the clamp reaction of eq. (17), y = C (q, q̇) + D F.
Both planes run as one filter so that the measurement covariance may couple them (a tilted mount
does).

Why a smoother: a change of F within one 2 ms estimation period reaches the root only through the
beam's response (its first mode is 73 Hz for the paper's nozzle, and the force-to-root transfer has
right-half-plane zeros, docs/model.md §5), so a causal filter must either lag or amplify noise. The
estimate of F at t_{k-d} from the measurements up to t_k (a fixed lag of d periods) sees that
response and needs neither: the state is augmented with d delayed copies of x,

    x̄_k = (x_k, x_{k-1}, ..., x_{k-d}),   x̄_k = Φ̄ x̄_{k-1} + w,   y_k = [H 0 ... 0] x̄_k + v,

and the steady-state gain of x̄ gives x̂_{k-d|k} in its last block (Anderson & Moore, *Optimal
Filtering*, ch. 7). The estimates are stamped with their own time t_{k-d} (:attr:`lag_steps`): the
pipeline aligns everything else to it, so the estimate of the tip force at a time is compared with
the truth at that time and published d periods later.

Two force models (:class:`KalmanConfig`):
* integrated random walk (the default), F̈ = white noise of intensity qdd [N²/s³] (a type-2 tracker);
* random walk, Ḟ = white noise of intensity qd [N²/s] (docs/model.md §5); it lags, kept for comparison.

Discretised exactly at the estimation rate (Van Loan: Φ = e^{A Ts}, Qd = ∫ e^{A t} G q Gᵀ e^{Aᵀt} dt)
for the decimated (window-mean) measurements, whose noise covariance is the sensor noise propagated
through the mount and divided by the window length. The steady-state gain comes from the discrete
Riccati equation and is scheduled on the measured axial force p: designs are made on first use and
cached per p rounded to ``axial_resolution_N``.

The constant side (beam model, noise, designs) is apart from the per-tick state
(:class:`KalmanState`, the ``state`` attribute of :class:`~flexserve.estimation.estimator.Estimator`).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flexserve.estimation.quasistatic import EstimateNoise, WrenchNoise, clip_compression, root_reaction_covariance
from flexserve.estimation.estimator import RootReactionBlock
from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel, ToolMount


@dataclass(frozen=True)
class KalmanConfig:
    """Tuning of :class:`KalmanEstimator`; give exactly one force model intensity.

    ``force_rate_random_walk_N2_s3``: qdd of the integrated random walk F̈ = w (the default).
    ``force_random_walk_N2_s``: qd of the plain random walk Ḟ = w (docs/model.md: 1 N²/s); lags.
    Larger intensities track faster and pass more noise.
    ``smoothing_lag_steps``: d, the fixed lag of the smoother in estimation periods (0 = the causal
    filter). Each period of lag delays the published estimate by one period (2 ms at 500 Hz).
    ``axial_resolution_N``: step of the gain schedule on p.
    ``max_compression_fraction``: compressions above this fraction of P_cr are clipped (and counted).
    ``max_cached_designs``: schedule points kept (least recently used dropped).
    """

    force_rate_random_walk_N2_s3: float | None = 1.0e4
    force_random_walk_N2_s: float | None = None
    smoothing_lag_steps: int = 2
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
        lag = self.smoothing_lag_steps
        if isinstance(lag, bool) or not isinstance(lag, int) or not 0 <= lag <= 10:
            raise ValueError(f"KalmanConfig.smoothing_lag_steps = {lag!r}: must be an integer in [0, 10]")
        if not (np.isfinite(self.axial_resolution_N) and self.axial_resolution_N > 0):
            raise ValueError(f"KalmanConfig.axial_resolution_N = {self.axial_resolution_N!r}: must be > 0")
        if not isinstance(self.max_cached_designs, int) or self.max_cached_designs < 1:
            raise ValueError(f"KalmanConfig.max_cached_designs = {self.max_cached_designs!r}: must be an integer >= 1")
        if not 0 < self.max_compression_fraction < 1:
            raise ValueError(f"KalmanConfig.max_compression_fraction = {self.max_compression_fraction!r}: must be in (0, 1)")


@dataclass(frozen=True)
class _Schedule:
    """Discrete smoother of both planes at one axial force."""

    transition: np.ndarray  # Φ̄ ((d+1)·2m, (d+1)·2m), m states per plane
    output: np.ndarray  # H̄ (4, (d+1)·2m)
    gain: np.ndarray  # K̄ ((d+1)·2m, 4)
    posterior_covariance: np.ndarray  # P_{k|k} of the delayed block (2m, 2m)


@dataclass
class KalmanState:
    """The per-tick state: the augmented estimate x̄ (current and d delayed copies of both planes) and
    the axial forces p of the last d periods (the p that belongs to the delayed estimate)."""

    x: np.ndarray
    axial_history_N: np.ndarray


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
        self.lag_steps = self.config.smoothing_lag_steps
        self.max_compression_N = self.config.max_compression_fraction * model.buckling_load_N()
        self._measurement_covariance = root_reaction_covariance(mount, self.noise, samples_per_estimate)
        self._schedules: OrderedDict[int, _Schedule] = OrderedDict()
        self._force_states = 1 if self.config.force_rate_random_walk_N2_s3 is None else 2
        self._states_per_plane = 2 * model.n_dof + self._force_states
        self.reset()

    def reset(self) -> None:
        """Back to the force-free, undeflected state (e.g. after re-taring)."""
        self.state = KalmanState(np.zeros((self.lag_steps + 1) * 2 * self._states_per_plane), np.zeros(self.lag_steps))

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
        plane_a = np.zeros((m, m))  # (q, q̇, F[, Ḟ]): beam driven by F (eq. 16); the last state by w
        plane_a[:beam, :beam] = a
        plane_a[:beam, beam] = b[:, 0]
        if self._force_states == 2:
            plane_a[beam, beam + 1] = 1.0
        plane_h = np.hstack([c, d, np.zeros((2, self._force_states - 1))])  # eq. 17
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
        # fixed-lag augmentation: block i+1 of x̄_k is block i of x̄_{k-1}
        lag = self.lag_steps
        size = (lag + 1) * n
        transition_aug = np.zeros((size, size))
        transition_aug[:n, :n] = transition
        transition_aug[n:, :-n] = np.eye(lag * n)
        process_aug = np.zeros((size, size))
        process_aug[:n, :n] = process_covariance
        output_aug = np.zeros((4, size))
        output_aug[:, :n] = h_both
        r = self._measurement_covariance
        prior = scipy.linalg.solve_discrete_are(transition_aug.T, output_aug.T, process_aug, r)
        innovation = output_aug @ prior @ output_aug.T + r
        gain = np.linalg.solve(innovation, output_aug @ prior).T  # P Hᵀ S⁻¹ (S symmetric)
        posterior = (np.eye(size) - gain @ output_aug) @ prior
        return _Schedule(transition_aug, output_aug, gain, posterior[-n:, -n:])

    def estimate(self, block: RootReactionBlock) -> DeflectionEstimate:
        """x̂_{k-d|k} for each period k of the block; ``block.usable`` False: predict only (no update)."""
        p, _ = clip_compression(block.axial_force_N, self.max_compression_N)
        measurements = block.root_reaction.reshape(-1, 4)
        m2 = 2 * self._states_per_plane
        delayed = np.empty((p.shape[0], m2))
        x = self.state.x
        for i, (p_i, y_i, use) in enumerate(zip(p, measurements, block.usable)):
            schedule = self._schedule(float(p_i))
            x = schedule.transition @ x
            if use:
                x = x + schedule.gain @ (y_i - schedule.output @ x)
            delayed[i] = x[-m2:]
        self.state.x = x
        history = np.concatenate([self.state.axial_history_N, p])  # p of the delayed estimates
        self.state.axial_history_N = history[len(history) - self.lag_steps :]
        p_delayed = history[: len(p)]
        per_plane = delayed.reshape(-1, 2, self._states_per_plane)
        n_dof = self.model.n_dof
        q = per_plane[:, :, :n_dof]
        return DeflectionEstimate(
            q=q,
            qdot=per_plane[:, :, n_dof : 2 * n_dof],
            tip_deflection_m=q[:, :, -2].copy(),
            tip_force_N=per_plane[:, :, 2 * n_dof].copy(),
            axial_force_N=p_delayed,
        )

    def predicted_noise(self, axial_force_N: np.ndarray) -> EstimateNoise:
        """Steady-state 1-sigma of F̂ and ŵ(L) from the smoother's posterior covariance at each p (n,)."""
        p, _ = clip_compression(axial_force_N, self.max_compression_N)
        m, tip, force = self._states_per_plane, self.model.n_dof - 2, 2 * self.model.n_dof
        force_std, deflection_std = np.empty((p.shape[0], 2)), np.empty((p.shape[0], 2))
        for i, p_i in enumerate(p):
            variance = np.diagonal(self._schedule(float(p_i)).posterior_covariance)
            force_std[i] = np.sqrt(variance[[force, m + force]])
            deflection_std[i] = np.sqrt(variance[[tip, m + tip]])
        return EstimateNoise(tip_force_std_N=force_std, tip_deflection_std_m=deflection_std)
