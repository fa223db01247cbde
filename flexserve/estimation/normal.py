"""Surface-normal estimator: the integral adaptive law of the paper (eq. 30-32), on the sphere.

While the nozzle tip slides on a surface, the contact velocity and eta = f_c x pdot_c are both
tangent to it (eq. 27, 29), so the normal n minimises n^T (gamma1 L1 + gamma2 L2) n, where L1 and
L2 are forgetting averages of the regressor outer products (eq. 31, 32). The gradient flow

    ndot = -P(n) A n,   A = gamma1 L1 + gamma2 L2,   P(n) = I - n n^T          (eq. 30)

is the normalised flow of the linear system xdot = -A x: for A held over a step, n(t) =
e^{-A t} n(0) / |e^{-A t} n(0)| solves it exactly (differentiate x/|x|). Each sample is integrated
that way (A is symmetric positive semi-definite 3 x 3: e^{-A dt} n from its Taylor series, summed to
round-off), so |n| = 1 holds to round-off forever, unlike explicit Euler (docs/model.md E8).

Discretisation per sample (step dt, regressors held over the step):
    L <- exp(-beta dt) L + (1 - exp(-beta dt)) / beta0 * w(x) x x^T          (eq. 31/32, exact)
    n <- e^{-A dt} n / |e^{-A dt} n|                                           (eq. 30, exact)

with beta0 = ``beta_per_s``. With constant forgetting (``max_beta_per_s`` = ``beta_per_s``) this is
the paper's law exactly (beta = beta0). **Adaptive forgetting** (the default): at a crease the true
normal jumps and the old regressors in L1, L2 pull the estimate towards the old tangent plane, so
the memory is shortened while the current estimate contradicts the sliding condition:

    e = mean over ``prediction_error_time_s`` of n . x2,   x2 = eta scaled to unit size,
    beta = beta0 + (max_beta - beta0) min(1, e^2 / e_ref^2)

(eq. 29 violated on average: the signed mean, so that zero-mean noise on the regressor does not
shorten the memory, while the persistent violation after a crease does). Only the force regressor
counts: a motion of the tip along the true normal (a force controller pressing, the nozzle's
compliance) violates eq. 27 without anything wrong with n, whereas eta = f x pdot stays tangent
for it (f and the friction lie in the plane of n and pdot); with eq. 27 in e the adaptive memory
destabilised the closed loop of :mod:`flexserve.experiments.control_experiment`.

and the input is scaled by beta/beta0 with it, so that L stays a forgetting *average* and the rate
gamma/beta0 does not drop while the memory is short. On a plane or a smooth patch e ~ 0 and the
law is the paper's with beta0.

**Scheduled gamma1** (the default). Some errors are visible only to eq. 27: a normal tilted in the
sliding direction (down a fall line, over a crease met head-on) leaves eta = f x pdot_c
perpendicular to n (f lies in the plane of n* and pdot_c), so only the velocity regressor corrects
it. That regressor is also the one a force controller corrupts: it moves the tool along the
estimate to hold the force, the contact (surface and nozzle) gives way, and the measured pdot_c
gets a component along n that is no sliding at all. With a fast gamma1 this closes a loop
(estimate -> pressing direction -> pdot_c -> estimate) that oscillated at ~2 Hz in
:mod:`flexserve.experiments.control_experiment`, the measured pdot_c . n* following d|f|/dt.
So gamma1 is raised only while the evidence says the normal is wrong and the force says nobody is
pressing:

    e1 = mean over ``prediction_error_time_s`` of n . x1,   x1 = pdot_c scaled to unit size,
    r  = d|f_c|/dt, low-passed over ``force_rate_time_s``,
    s  = min(1, v / v_min - 1)^2,   v = |pdot_c| across n, v_min = ``min_sliding_speed_mps``,
    gamma1 = gamma1_0 + (max_gamma1 - gamma1_0) min(1, e1^2 / e_ref^2) s / (1 + r^2 / r_ref^2)

A wrong normal under a sliding tip gives a persistent e1 at a steady force; pressing changes the
force, sliding on a rigid surface does not. The ramp s keeps the schedule off below twice the
sliding bar: while the robot slows down the deflection relaxes, and pdot_c is mostly that relaxation
(or, formed from the reported TCP speed without a deflection rate, stops being the tip's). Settled (e1 ~ 0), pressed
(r large) or slow, the law is the paper's with gamma1_0.

Stability: with V = 1 - (n* . n)^2 and the regressors tangent to the surface (eq. 27, 29, x . n* =
0), dV/dt = -2 (n* . n)^2 n^T A n <= 0 along eq. 30 for *any* symmetric positive semi-definite A(t):
the Lyapunov argument of the paper needs A >= 0, not a constant gain. gamma1(t) lies in [gamma1_0,
max_gamma1] and beta(t) in [beta0, max_beta], both bounded and positive, so A(t) stays positive
semi-definite and bounded and the convergence argument (V decreasing, strictly while A is
persistently exciting in the tangent plane) is unchanged; e^{-A dt} keeps |n| = 1 exactly for any
gain. What scheduling can change is the loop *through the plant* (the pressing above), which the
force-rate factor cuts.

Regressor weight w(x): ``"normalised"`` 1 / (eps^2 + |x|^2) (default, docs/model.md §8: the rate is
then about gamma / beta whatever the speed) or the paper's ``"paper"`` 1 / (1 + |x|^2) in SI units
(then gamma must be ~1e5 at 10-20 mm/s, E8). The law exactly as printed is ``weighting = "paper"``,
``max_beta_per_s = beta_per_s``.

Hemisphere: the law converges to +n* or -n*, whichever hemisphere n(0) lies in (E8). The surface
normal points out of the surface towards the tool, so start from minus the nozzle axis in world,
``-R_tcp R_tcp_nozzle e_x`` (:func:`flexserve.estimation.contact.nozzle_axis_world`).

Adaptation (L1, L2 and n) is frozen on samples out of contact, not sliding (the part of pdot_c
across the current estimate below ``min_sliding_speed_mps``: pressing along n is not sliding) or
with a non-finite input (those are counted); the estimate is held.
The caller resets the estimator when the tool meets a new surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

__all__ = ["NormalEstimator", "NormalEstimatorConfig", "NormalEstimatorState"]

_SERIES_STEP = 0.5  # h tr A per part of a step in :func:`_flow`
_SERIES_TERMS = 40  # a bound the series never reaches at h tr A <= 1/2 (it needs ~16 terms)


@dataclass(frozen=True)
class NormalEstimatorConfig:
    """Gains of the adaptive law (30)-(32).

    Defaults: normalised regressors; gamma2 = 500 and beta0 = 20 1/s (the eta regressor tracks at
    ~gamma2/beta0 = 25 1/s with a 50 ms memory; a force controller pressing along the estimate does
    not disturb it); gamma1 = 100 when settled, scheduled up to 2500 (~125 1/s) while eq. 27 is
    violated on average at a steady force (module docstring); adaptive forgetting up to 400 1/s
    (memory 2.5 ms) when eq. 29 is violated by e_ref = 0.05 (~3 deg) over 20 ms. A *constant* gamma1
    of 500 tracks about as fast in open loop but makes the force controller oscillate on the
    membrane (:mod:`flexserve.experiments.control_experiment`); the schedule keeps the closed loop's
    figures. On a curved surface the error is mostly lag, about (turn rate) x (1/beta + beta/gamma),
    so these are much faster than docs/model.md §8's 25 / 5 1/s. The paper's law as printed:
    ``weighting = "paper"``, ``max_beta_per_s = beta_per_s``, ``max_gamma1 = gamma1`` and gammas
    ~1e5 (docs/model.md E8).

    gamma1: gain on the contact-velocity regressor pdot_c (eq. 31) [1/s with "normalised"].
    gamma2: gain on the force regressor eta = f_c x pdot_c (eq. 32); 0 disables it (then n is
        unobservable for straight sliding: only its component along pdot_c is corrected).
    beta_per_s: forgetting rate beta0 of L1, L2 [1/s]; 0 = no forgetting (then no adaptive forgetting).
    max_beta_per_s: the largest forgetting rate of the adaptive memory [1/s]; equal to beta_per_s
        (or below it) = constant forgetting, the paper's law.
    max_gamma1: the largest scheduled gamma1 [1/s]; equal to gamma1 (or below it) = constant gamma1.
    force_rate_ref_N_s: d|f_c|/dt at which the gamma1 schedule is halved [N/s] (the tool is pressing).
    force_rate_time_s: low-pass time of d|f_c|/dt [s].
    prediction_error_ref: e (e1) at which the forgetting (the gamma1 schedule) is complete (unit regressors).
    prediction_error_time_s: averaging time of the signed prediction errors e1, e [s].
    weighting: "normalised" 1/(eps^2 + |x|^2) or "paper" 1/(1 + |x|^2) (SI units).
    eps_velocity_mps: eps of the pdot_c weight [m/s] ("normalised" only).
    eps_eta_Nmps: eps of the eta weight [N m/s] ("normalised" only).
    min_sliding_speed_mps: below this |pdot_c| (across the estimate) the tool is not sliding and
        adaptation freezes. While the robot slows down the tip's own motion relative to the TCP (the
        deflection relaxing) becomes a large part of pdot_c and the estimate would follow it, so the
        bar is 3 mm/s.
    """

    gamma1: float = 100.0
    gamma2: float = 500.0
    beta_per_s: float = 20.0
    max_beta_per_s: float = 400.0
    max_gamma1: float = 2500.0
    force_rate_ref_N_s: float = 0.4
    force_rate_time_s: float = 0.05
    prediction_error_ref: float = 0.05
    prediction_error_time_s: float = 0.02
    weighting: Literal["normalised", "paper"] = "normalised"
    eps_velocity_mps: float = 1e-3
    eps_eta_Nmps: float = 2e-3
    min_sliding_speed_mps: float = 3e-3

    def __post_init__(self) -> None:
        for name in ("gamma1", "gamma2", "beta_per_s", "max_beta_per_s", "max_gamma1", "min_sliding_speed_mps"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0.0:
                raise ValueError(f"NormalEstimatorConfig.{name} must be finite and >= 0, got {value!r}")
        if self.gamma1 + self.gamma2 <= 0.0:
            raise ValueError("NormalEstimatorConfig.gamma1 + gamma2 must be > 0 (no adaptation otherwise)")
        for name in ("eps_velocity_mps", "eps_eta_Nmps", "prediction_error_ref", "prediction_error_time_s",
                     "force_rate_ref_N_s", "force_rate_time_s"):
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
    prediction_error: the averaged signed error e of the adaptive forgetting (eq. 29).
    velocity_error: the averaged signed error e1 of the gamma1 schedule (eq. 27).
    force_magnitude_N, force_rate_N_s: the last |f_c| in contact (NaN out of contact) and the
        low-passed d|f_c|/dt.
    adapted_samples: samples that updated the estimate since the last reset.
    rejected_samples: samples skipped because an input was not finite.
    """

    normal: np.ndarray
    L1: np.ndarray
    L2: np.ndarray
    prediction_error: float = 0.0
    velocity_error: float = 0.0
    force_magnitude_N: float = float("nan")
    force_rate_N_s: float = 0.0
    adapted_samples: int = 0
    rejected_samples: int = 0


def _initial_state(initial_normal: np.ndarray) -> NormalEstimatorState:
    normal = np.asarray(initial_normal, dtype=float)
    norm = np.linalg.norm(normal) if normal.shape == (3,) else np.nan
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"initial_normal must be a finite non-zero 3-vector, got {initial_normal!r}")
    return NormalEstimatorState(normal=normal / norm, L1=np.zeros((3, 3)), L2=np.zeros((3, 3)))


class NormalEstimator:
    """Surface-normal estimator of eq. 30-32 over blocks of samples (see module docstring)."""

    def __init__(self, config: NormalEstimatorConfig = NormalEstimatorConfig(), initial_normal=(0.0, 0.0, 1.0)):
        self.config = config
        self._state = _initial_state(initial_normal)

    @property
    def state(self) -> NormalEstimatorState:
        """A copy of the current state."""
        s = self._state
        return replace(s, normal=s.normal.copy(), L1=s.L1.copy(), L2=s.L2.copy())

    @property
    def normal(self) -> np.ndarray:
        """Current unit normal estimate (copy)."""
        return self._state.normal.copy()

    def reset(self, initial_normal: np.ndarray) -> None:
        """Forget L1, L2 and the counters; restart from ``initial_normal`` (fixes the hemisphere)."""
        self._state = _initial_state(initial_normal)

    def update(
        self, contact_velocity_mps: np.ndarray, contact_force_N: np.ndarray, in_contact: np.ndarray, dt_s: float
    ) -> np.ndarray:
        """Advance over a block of n samples spaced ``dt_s``; returns the estimate after each (n, 3).

        contact_velocity_mps: pdot_c (n, 3), world frame (eq. 24).
        contact_force_N: f_c (n, 3), the contact force on the tip in world (docs/model.md E7).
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
        state = self._state
        beta0 = cfg.beta_per_s
        # input gain of the exact step at beta0 (per unit of beta/beta0 when the memory is shortened)
        gain0 = -math.expm1(-beta0 * dt_s) / beta0 if beta0 > 0.0 else dt_s
        adaptive = beta0 > 0.0 and cfg.max_beta_per_s > beta0
        gamma1_boost = max(0.0, cfg.max_gamma1 - cfg.gamma1)
        smoothing = -math.expm1(-dt_s / cfg.prediction_error_time_s)
        rate_smoothing = -math.expm1(-dt_s / cfg.force_rate_time_s)
        eps1_sq, eps2_sq = cfg.eps_velocity_mps ** 2, cfg.eps_eta_Nmps ** 2  # the regressors' unit scaling
        # regressor weights w(x) = 1 / (offset + |x|^2): eps^2 normalised, 1 as the paper prints it
        offset1, offset2 = (eps1_sq, eps2_sq) if cfg.weighting == "normalised" else (1.0, 1.0)
        bar_sq = cfg.min_sliding_speed_mps ** 2
        # one sample at a time in Python floats: a block is a few estimation steps, and numpy's call
        # overhead on 3-vectors would cost more than the arithmetic
        l1, l2 = _upper(state.L1), _upper(state.L2)
        n_x, n_y, n_z = state.normal.tolist()
        error, error1 = state.prediction_error, state.velocity_error
        magnitude_prev, force_rate = state.force_magnitude_N, state.force_rate_N_s
        adapted = rejected = 0
        normals = np.empty_like(velocity)
        for k, (v_x, v_y, v_z, f_x, f_y, f_z) in enumerate(np.hstack([velocity, force]).tolist()):
            finite = math.isfinite(v_x + v_y + v_z + f_x + f_y + f_z)
            rejected += not finite
            if not (finite and contact[k]):  # held; d|f_c|/dt restarts at the next sample in contact
                magnitude_prev, force_rate = math.nan, 0.0
                normals[k] = (n_x, n_y, n_z)
                continue
            # d|f_c|/dt low-passed (first order) over each run of samples in contact
            magnitude = math.sqrt(f_x * f_x + f_y * f_y + f_z * f_z)
            force_rate = force_rate + rate_smoothing * ((magnitude - magnitude_prev) / dt_s - force_rate) \
                if math.isfinite(magnitude_prev) else 0.0
            magnitude_prev = magnitude
            speed_sq = v_x * v_x + v_y * v_y + v_z * v_z
            # sliding means moving along the surface: the speed across the current estimate counts,
            # not the pressing speed along it (which would tilt n towards the tangent plane)
            along = v_x * n_x + v_y * n_y + v_z * n_z
            sliding_sq = speed_sq - along * along
            if speed_sq >= bar_sq and sliding_sq >= bar_sq:
                adapted += 1
                e_x, e_y, e_z = f_y * v_z - f_z * v_y, f_z * v_x - f_x * v_z, f_x * v_y - f_y * v_x  # eta, eq. 29
                eta_sq = e_x * e_x + e_y * e_y + e_z * e_z
                beta, gain = beta0, gain0
                if adaptive:
                    error += smoothing * ((n_x * e_x + n_y * e_y + n_z * e_z) / math.sqrt(eps2_sq + eta_sq) - error)
                    beta = beta0 + (cfg.max_beta_per_s - beta0) * min(1.0, (error / cfg.prediction_error_ref) ** 2)
                    gain = -math.expm1(-beta * dt_s) / beta0
                # scheduled gamma1: eq. 27 violated on average while the force is steady (module docstring)
                error1 += smoothing * (along / math.sqrt(eps1_sq + speed_sq) - error1)
                evidence = min(1.0, (error1 / cfg.prediction_error_ref) ** 2)
                # and only at twice the sliding bar: slowing down, the deflection relaxes
                evidence *= min(1.0, math.sqrt(sliding_sq) / cfg.min_sliding_speed_mps - 1.0) ** 2
                gamma1 = cfg.gamma1 + gamma1_boost * evidence / (1.0 + (force_rate / cfg.force_rate_ref_N_s) ** 2)
                decay = math.exp(-beta * dt_s)
                l1 = _forget(l1, decay, gain / (offset1 + speed_sq), v_x, v_y, v_z)  # eq. 31
                l2 = _forget(l2, decay, gain / (offset2 + eta_sq), e_x, e_y, e_z)  # eq. 32
                n_x, n_y, n_z = _flow([gamma1 * u + cfg.gamma2 * w for u, w in zip(l1, l2)], n_x, n_y, n_z, dt_s)
            normals[k] = (n_x, n_y, n_z)
        state.L1, state.L2, state.normal = _matrix(l1), _matrix(l2), np.array([n_x, n_y, n_z])
        state.prediction_error, state.velocity_error = float(error), float(error1)
        state.force_magnitude_N, state.force_rate_N_s = magnitude_prev, force_rate
        state.adapted_samples += adapted
        state.rejected_samples += rejected
        return normals


def _flow(a: list[float], x: float, y: float, z: float, dt_s: float) -> tuple[float, float, float]:
    """e^{-A dt} n / |e^{-A dt} n| for A symmetric positive semi-definite, given by its upper
    triangle ``a`` (:func:`_upper`): eq. 30 over one step with A held, exact to round-off.

    The Taylor series of e^{-A h} n: A >= 0, so |A h| <= h tr A, and the step is cut into 2^s
    parts with h tr A <= ``_SERIES_STEP`` each; the terms then fall below round-off of the sum
    within ~16 terms and never cancel it (their sum of norms is at most e^{1/2} |n|, the result at
    least e^{-1/2} |n|). In Python floats this costs less than numpy's 3 x 3 eigen-decomposition.
    """
    a0, a1, a2, a3, a4, a5 = a
    trace_step = dt_s * (a0 + a3 + a5)
    parts = 1 if trace_step <= _SERIES_STEP else 2 ** math.ceil(math.log2(trace_step / _SERIES_STEP))
    h = -dt_s / parts
    b0, b1, b2, b3, b4, b5 = h * a0, h * a1, h * a2, h * a3, h * a4, h * a5
    for _ in range(parts):
        t_x, t_y, t_z = x, y, z
        for k in range(1, _SERIES_TERMS):
            t_x, t_y, t_z = ((b0 * t_x + b1 * t_y + b2 * t_z) / k, (b1 * t_x + b3 * t_y + b4 * t_z) / k,
                             (b2 * t_x + b4 * t_y + b5 * t_z) / k)
            x, y, z = x + t_x, y + t_y, z + t_z
            if abs(t_x) + abs(t_y) + abs(t_z) <= 1e-17 * (abs(x) + abs(y) + abs(z)):
                break
        norm = math.sqrt(x * x + y * y + z * z)  # the direction is what eq. 30 keeps
        x, y, z = x / norm, y / norm, z / norm
    return x, y, z


def _upper(matrix: np.ndarray) -> list[float]:
    """The six distinct entries of a symmetric 3 x 3 matrix (row-major upper triangle)."""
    m = matrix.tolist()
    return [m[0][0], m[0][1], m[0][2], m[1][1], m[1][2], m[2][2]]


def _matrix(upper: list[float]) -> np.ndarray:
    """The symmetric 3 x 3 matrix of an upper triangle from :func:`_upper`."""
    a = upper
    return np.array([[a[0], a[1], a[2]], [a[1], a[3], a[4]], [a[2], a[4], a[5]]])


def _forget(upper: list[float], decay: float, gain: float, x: float, y: float, z: float) -> list[float]:
    """decay L + gain x x^T on the upper triangle (eq. 31/32 with the weight folded into ``gain``)."""
    return [decay * upper[0] + gain * x * x, decay * upper[1] + gain * x * y, decay * upper[2] + gain * x * z,
            decay * upper[3] + gain * y * y, decay * upper[4] + gain * y * z, decay * upper[5] + gain * z * z]
