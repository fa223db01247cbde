"""The paper's unknown input observer (Prop. 1, Thm. 1; Chen, Patton & Zhang 1996), one per bending plane.

Observer model (Sec. IV-A, docs/model.md §5 "plant" variant): one bending plane of the FE beam with N
elements (N = 1 as in the paper), the state extended with the low-pass filtered tip force Q̃,

    ẋ = A x + E d,   x = (q, q̇, Q̃),   A = [[A_b, B_b], [0, -w_f]],   E = (0, …, 0, w_f),
    y = C x = C_b x_b + D Q̃,

where (A_b, B_b, C_b, D) is eq. (16)/(17) and d the unknown tip force. The beam is driven by Q̃, so Q̃
*is* the force estimate; the filter only moves the unknown input one integrator away from the
output, which gives CE = D w_f ≠ 0 (D = M_m M⁻¹ e, the consistent-mass feed-through of eq. 17).

Design (eqs. 18–20):  H = E (CE)⁺,  T = I - HC,  A1 = TA,  K1 placed on (A1, C) (SciPy's Tits–Yang
``place_poles`` on the transposes, which python-control's ``place`` calls),  F = A1 - K1 C
(Schur/Hurwitz),  K2 = F H,  K = K1 + K2;  then
z⁺ = F z + K y,  x̂ = z + H y  (no known input: the robot's motion is not modelled). With (I - HC)E = 0
the error e = x - x̂ obeys e⁺ = F e whatever d is.

Existence (Thm. 1): rank(CE) = rank(E), and (C, A1) detectable. The unobservable modes of (C, A1) are
the invariant zeros of (A, E, C); they are found by the PBH test on the eigenvalues of A1 (the
observability matrix of this stiff model is numerically useless). Root force only
or root torque only: each channel's real non-minimum-phase zeros are unobservable modes of (C, A1),
so no UIO exists; with both, none is exactly common and the UIO exists — barely (docs/model.md §5).

Discretisation (``UIOConfig.discretisation``):
* ``"discrete"`` (default): the extended model is sampled with a zero-order hold of d and the
  Chen–Patton design is done on (A_d, E_d, C) at the sensor rate, with the discrete criteria
  (|z| < 1). The decoupling (I - HC)E_d = 0 is then exact for the sampled model, so the only errors
  are model mismatch (N, hold, p); this is the usual recommendation. Here w_f matters a little; 2π·100
  rad/s gave the lowest noise gain of 2π·(10 … 3000).
* ``"continuous"``: the design on (A, E, C) with Re s < 0, then the exact ZOH of the observer ODE
  with y held. w_f drops out exactly (docs/model.md §5); the sampled observer leaks d.

Measured (N = 1 observer, N = 10 plant with a first-order hold, 1 N 1 Hz from rest, t >= 0.2 s, RMS
error in % of the truth's RMS, tip deflection / tip force):

    variant, rate         noise-free        Axia80 noise [1]    M20 datasheet noise [2]
    discrete, 7 kHz       0.0022 / 0.090    72 / 3600           610 / 30000
    continuous, 7 kHz     0.020 / 1.3       50 / 2300           420 / 19000
    discrete, 500 Hz      0.36 / 0.63       107 / 230           870 / 1900
    continuous, 500 Hz    1.2 / 97

[1] 0.02 N, 0.0005 N·m per sample, white, seeded, added to the sensor wrench and mapped through the
default :class:`~flexserve.model.ToolMount` (its 50 mm lever arm adds force noise to the root torque).
[2] 0.125 N, 0.0075 N·m. The discrete design is the more accurate noise-free (it decouples the
sampled model exactly) and is chosen as default; the continuous one is ~1.4× less noisy, and both are
useless under a real sensor's noise: the near-common non-minimum-phase zeros of the two root channels
force gains of ~3e5 (discrete) to ~1e9 (continuous) on the torque.

Pole choice (``UIOConfig.poles``):
* ``"mirror"`` (default): keep the stable eigenvalues of A1, reflect the unstable ones
  (z → 1/z̄, s → -s̄) and put marginal ones (the s = 0 mode of the continuous A1) at ``pole_hz``.
  This is the least effort that stabilises F, and with it the discrete design meets the noise-free
  targets with a 20–50× margin.
* ``"uniform"``: all poles at -2π·pole_hz·(1 … 1.4) (mapped by z = e^{sT} in discrete time). Kept for
  comparison: at 7 kHz the continuous design gives 0.04 % / 0.6 % (the paper's Fig. 6 figure), the
  discrete one 1.0 % / 52 %; the multi-output placement is erratic under model mismatch.

Scheduling on the axial force p: A and C depend on p through K(p) and K_m(p). Designs are made on a
grid p = k·``p_grid_step_N`` in [-p_max, p_max] (lazily, each cached; nearly all of a design's cost
is the placement). The design is chosen once per lifted chunk (``lifted_block_samples``, ~4 ms at 7.8 kHz)
from the chunk mean of the measured p: a per-sample choice on a noisy p (0.02 N/sample) would flip
between grid points, and the chunk mean is √n quieter. On a design change the estimate x̂ carries
over (z is recomputed from the last x̂ and y with the new design). Be aware that the UIO is
hypersensitive to p: a 0.01 N mismatch between the plant's and the design's p costs 0.3 % of tip
deflection and 12 % of tip force (discrete design, N = 10 plant; 0.7 % / 28 % continuous), so a
p half-way between grid points (0.025 N off at the default step) costs ~0.7 % / 30 %. No practical
grid makes the UIO accurate under a varying, noisy p; the step is a dead band that keeps a constant
p on one design. With the design matched, the N = 1 model still degrades under load: at p = 5 N
0.03 % / 2.9 %, at 10 N 0.5 % / 41 %. Call :meth:`UnknownInputObserver.design` for the expected p
values at start-up to warm the cache.

Placement sweeps. Tits–Yang iterates over the closed-loop eigenvectors to make them as orthogonal as
it can (a well-conditioned eigenbasis is what keeps F's transient and noise gain moderate). On
these 5-state designs the eigenvector condition number settles to four digits within a few sweeps,
and SciPy's stopping test (the change of det X) is never met, so its default of 30 sweeps spends
two thirds of the design time on nothing: :data:`PLACEMENT_SWEEPS` caps it (a test checks the gains
against python-control's ``place``).

The block recursion is lifted: for a chunk of m samples the estimates and the final observer state
are one matrix product of precomputed (F^k, F^(k-1-j) K, H) blocks with (z0, y_0 … y_{m-1}); both
bending planes run as two columns of that product (one observer per plane, one shared design).
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
from scipy.signal import place_poles

from flexserve.estimation.estimator import RootReactionBlock
from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel, BeamParameters

_OUTPUT_ROWS = {"force": 0, "torque": 1}  # rows of Q_m = (R_w [N], R_theta [N m])
# PBH: a mode is unobservable when sigma_min([lambda I - A1; C]) / ||[A1; C]|| is below this (scaled
# coordinates). Exactly unobservable modes give ~1e-17, the N = 1 two-output design ~1e-6.
_UNOBSERVABLE_TOL = 1e-10
_RANK_TOL = 1e-10  # relative singular-value threshold for rank(CE) and rank(E)
PLACEMENT_SWEEPS = 10  # Tits–Yang eigenvector sweeps per design (module docstring)


RANK_CONDITION = "rank(CE) = rank(E)"  # Thm. 1, condition 1
DETECTABILITY_CONDITION = "(C, A1) detectable"  # Thm. 1, condition 2
STABILITY_CONDITION = "F stable"  # eq. (20f): Schur in discrete time, Hurwitz in continuous time


class UIOExistenceError(ValueError):
    """No unknown input observer: ``condition`` is the failed one (one of the constants above).

    ``modes`` holds the offending eigenvalues (unobservable modes of (C, A1), or eigenvalues of F),
    in the design's time domain (z for discrete designs, s [rad/s] for continuous ones).
    """

    def __init__(self, condition: str, detail: str, modes: np.ndarray | None = None) -> None:
        super().__init__(f"UIO existence condition failed: {condition}: {detail}")
        self.condition = condition
        self.modes = np.array([] if modes is None else modes, dtype=complex)


@dataclass(frozen=True)
class UIOConfig:
    """Observer design parameters; every field is validated and errors name it.

    n_elements              FE elements of the observer's beam (the paper: 1)
    sample_rate_hz          rate of the Q_m samples the observer runs at [Hz]
    outputs                 measured root quantities used, a non-empty subset of ("force", "torque")
    filter_bandwidth_rad_s  w_f of the tip-force low-pass state Q̃ [rad/s]
    poles                   "mirror" or "uniform" (module docstring)
    pole_hz                 "uniform": the slowest pole; "mirror": where marginal eigenvalues go [Hz]
    discretisation          "discrete" (design on the ZOH model) or "continuous" (ZOH of the observer)
    p_grid_step_N           spacing of the axial-force design grid [N]
    p_max_N                 the grid covers [-p_max_N, p_max_N]; measured p beyond is clipped (counted)
    lifted_block_samples    chunk length of the lifted block recursion (and of the p schedule)
    max_cached_designs      designs kept (least recently used dropped)
    """

    n_elements: int = 1
    sample_rate_hz: float = 7812.0
    outputs: tuple[str, ...] = ("force", "torque")
    filter_bandwidth_rad_s: float = 2.0 * math.pi * 100.0
    poles: str = "mirror"
    pole_hz: float = 40.0
    discretisation: str = "discrete"
    p_grid_step_N: float = 0.05
    p_max_N: float = 10.0
    lifted_block_samples: int = 32
    max_cached_designs: int = 64

    def __post_init__(self) -> None:
        for name in ("n_elements", "lifted_block_samples", "max_cached_designs"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"UIOConfig.{name} = {value!r}: must be an integer >= 1")
        for name in ("sample_rate_hz", "filter_bandwidth_rad_s", "pole_hz", "p_grid_step_N"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"UIOConfig.{name} = {value!r}: must be a finite number > 0")
        if not (isinstance(self.p_max_N, (int, float)) and math.isfinite(self.p_max_N) and self.p_max_N >= 0):
            raise ValueError(f"UIOConfig.p_max_N = {self.p_max_N!r}: must be a finite number >= 0")
        if (
            not isinstance(self.outputs, tuple)
            or not self.outputs
            or len(set(self.outputs)) != len(self.outputs)
            or not set(self.outputs) <= set(_OUTPUT_ROWS)
        ):
            raise ValueError(
                f"UIOConfig.outputs = {self.outputs!r}: must be a non-empty tuple of distinct 'force', 'torque'"
            )
        if self.poles not in ("mirror", "uniform"):
            raise ValueError(f"UIOConfig.poles = {self.poles!r}: must be 'mirror' or 'uniform'")
        if self.discretisation not in ("discrete", "continuous"):
            raise ValueError(f"UIOConfig.discretisation = {self.discretisation!r}: must be 'discrete' or 'continuous'")

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz


def extended_model(model: BeamModel, p_N: float, config: UIOConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous (A, E, C) of one plane with the filtered tip force Q̃ as the last state (module docstring)."""
    a_b, b_b, c_b, d = model.state_space(p_N)
    n = a_b.shape[0]
    w_f = config.filter_bandwidth_rad_s
    a = np.zeros((n + 1, n + 1))
    a[:n, :n] = a_b
    a[:n, n] = b_b[:, 0]
    a[n, n] = -w_f
    e = np.zeros((n + 1, 1))
    e[n, 0] = w_f
    rows = [_OUTPUT_ROWS[name] for name in config.outputs]
    c = np.hstack([c_b, d])[rows]
    return a, e, c


def zero_order_hold(a: np.ndarray, b: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact sampling of ẋ = a x + b u with u held over each period: (e^{aT}, ∫₀ᵀ e^{at} dt b)."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a * period_s
    block[:n, n:] = b * period_s
    exp = scipy.linalg.expm(block)
    return exp[:n, :n], exp[:n, n:]


def state_scale(model: BeamModel) -> np.ndarray:
    """Typical magnitude of each extended state for a 1 N tip force: q_static, ω1·q_static, 1 N.

    Used to make the PBH test unit-free (the raw state mixes m, rad, m/s and N over ten decades).
    """
    q = np.abs(model.static_deflection(1.0))
    omega_1 = 2.0 * math.pi * float(model.eigenfrequencies_hz()[0])
    return np.concatenate([q, omega_1 * q, [1.0]])


def _is_stable(eigenvalue: complex, discrete: bool) -> bool:
    return abs(eigenvalue) < 1.0 if discrete else eigenvalue.real < 0.0


def check_existence(
    a: np.ndarray, e: np.ndarray, c: np.ndarray, *, discrete: bool, scale: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Theorem 1 for (A, E, C); returns (H, A1) or raises :class:`UIOExistenceError`.

    1) rank(CE) = rank(E); 2) (C, A1) detectable, A1 = (I - H C) A with H = E (CE)⁺: every
    unobservable mode of (C, A1) — an invariant zero of (A, E, C) — must be stable (|z| < 1 when
    ``discrete``, Re s < 0 otherwise). ``scale`` (state magnitudes) makes the PBH test unit-free.
    """
    s = np.ones(a.shape[0]) if scale is None else np.asarray(scale, float)
    ce = c @ e
    c_unit = c / np.linalg.norm(c, axis=1, keepdims=True)  # the ranks do not depend on output units
    rank_ce = np.linalg.matrix_rank(
        c_unit @ e, tol=_RANK_TOL * np.linalg.norm(c_unit * s, 2) * np.linalg.norm(e / s[:, None], 2)
    )
    rank_e = np.linalg.matrix_rank(e)
    if rank_ce != rank_e:
        raise UIOExistenceError(
            RANK_CONDITION, f"rank(CE) = {rank_ce} but rank(E) = {rank_e}: the unknown input does not reach the outputs"
        )
    h = e @ np.linalg.pinv(ce)  # eq. 20a-b: H = E (CE)⁺
    a1 = (np.eye(a.shape[0]) - h @ c) @ a  # Thm. 1: A1 = A - E((CE)ᵀCE)⁻¹(CE)ᵀCA
    # PBH test in scaled coordinates x = diag(s) x_s, outputs normalised per row
    a1_s = a1 * s[None, :] / s[:, None]
    c_s = c * s[None, :]
    c_s = c_s / np.linalg.norm(c_s, axis=1, keepdims=True)
    pencil_norm = np.linalg.norm(np.vstack([a1_s, c_s]), 2)
    bad = []
    for eigenvalue in np.linalg.eigvals(a1_s):
        pbh = np.vstack([eigenvalue * np.eye(a.shape[0]) - a1_s, c_s])
        unobservable = np.linalg.svd(pbh, compute_uv=False)[-1] < _UNOBSERVABLE_TOL * pencil_norm
        if unobservable and not _is_stable(eigenvalue, discrete):
            bad.append(eigenvalue)
    if bad:
        where = "|z| >= 1" if discrete else "Re s >= 0"
        listed = ", ".join(f"{z:.6g}" for z in bad)
        raise UIOExistenceError(
            DETECTABILITY_CONDITION,
            f"unobservable modes of (C, A1) = invariant zeros of (A, E, C) with {where}: {listed}",
            np.array(bad),
        )
    return h, a1


def _target_poles(a1: np.ndarray, config: UIOConfig, discrete: bool) -> np.ndarray:
    """Closed-loop eigenvalues of F for ``config.poles`` (module docstring)."""
    period = config.sample_period_s
    slow = -2.0 * math.pi * config.pole_hz
    if config.poles == "uniform":
        s = slow * np.linspace(1.0, 1.4, a1.shape[0])
        return np.exp(s * period) if discrete else s
    eigenvalues = np.linalg.eigvals(a1)
    marginal_tol = 1e-9 if discrete else 1e-9 * max(1.0, float(np.abs(eigenvalues).max()))
    targets = []
    for lam in eigenvalues:
        if (discrete and abs(abs(lam) - 1.0) < marginal_tol) or (not discrete and abs(lam.real) < marginal_tol):
            targets.append(math.exp(slow * period) if discrete else slow)
        elif _is_stable(lam, discrete):
            targets.append(lam)
        else:
            targets.append(1.0 / np.conj(lam) if discrete else -np.conj(lam))
    return np.array(targets)


@dataclass(frozen=True, eq=False)
class UIODesign:
    """One observer design at axial force ``p_N``: the matrices of eqs. (18)–(20) and the sampled recursion.

    ``a``, ``e``, ``c``, ``h``, ``t``, ``a1``, ``k1``, ``f``, ``k2``, ``k`` are in the design's own
    time domain (``discrete``); ``transition`` and ``input_matrix`` give the sampled recursion
    z[k+1] = transition z[k] + input_matrix y[k], x̂[k] = z[k] + h y[k] (identical to f, k when discrete).
    """

    p_N: float
    discrete: bool
    a: np.ndarray
    e: np.ndarray
    c: np.ndarray
    h: np.ndarray
    t: np.ndarray
    a1: np.ndarray
    k1: np.ndarray
    f: np.ndarray
    k2: np.ndarray
    k: np.ndarray
    transition: np.ndarray
    input_matrix: np.ndarray
    lifted_state: np.ndarray = field(repr=False)  # (nx (m+1), nx + ny m): z_0 … z_m from (z_0, y_0 … y_{m-1})
    lifted_estimate: np.ndarray = field(repr=False)  # (nx m, nx + ny m): x̂_0 … x̂_{m-1}

    @property
    def decoupling_residual(self) -> float:
        """max |(I - HC) E| (eq. 20a), relative to max |E|."""
        return float(np.abs(self.t @ self.e).max() / np.abs(self.e).max())

    @property
    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of the sampled transition (< 1: the error decays)."""
        return float(np.abs(np.linalg.eigvals(self.transition)).max())


def _lift(transition: np.ndarray, input_matrix: np.ndarray, h: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Stack m steps of z⁺ = Φ z + Γ y, x̂ = z + H y into two matrices acting on (z_0, y_0 … y_{m-1})."""
    nx, ny = input_matrix.shape
    state = np.zeros((m + 1, nx, nx + ny * m))
    state[0, :, :nx] = np.eye(nx)
    for k in range(m):
        state[k + 1] = transition @ state[k]
        state[k + 1, :, nx + ny * k : nx + ny * (k + 1)] += input_matrix
    estimate = state[:m].copy()
    for k in range(m):
        estimate[k, :, nx + ny * k : nx + ny * (k + 1)] += h
    return state.reshape((m + 1) * nx, -1), estimate.reshape(m * nx, -1)


def design_uio(model: BeamModel, config: UIOConfig, p_N: float = 0.0) -> UIODesign:
    """Check Theorem 1 and design the UIO of Prop. 1 for one plane at axial force ``p_N`` [N, compression > 0]."""
    a, e, c = extended_model(model, p_N, config)
    discrete = config.discretisation == "discrete"
    if discrete:
        a, e = zero_order_hold(a, e, config.sample_period_s)
    h, a1 = check_existence(a, e, c, discrete=discrete, scale=state_scale(model))
    t = np.eye(a.shape[0]) - h @ c  # eq. 20b
    with warnings.catch_warnings():  # place_poles warns when it stops at maxiter, as it does by design here
        warnings.simplefilter("ignore")
        placed = place_poles(a1.T, c.T, _target_poles(a1, config, discrete), method="YT", maxiter=PLACEMENT_SWEEPS)
    k1 = placed.gain_matrix.T
    f = a1 - k1 @ c  # eq. 20c
    unstable = np.array([lam for lam in np.linalg.eigvals(f) if not _is_stable(lam, discrete)])
    if unstable.size:  # place_poles missed its targets: the gains needed are beyond double precision
        listed = ", ".join(f"{lam:.6g}" for lam in unstable)
        raise UIOExistenceError(
            STABILITY_CONDITION, f"pole placement left unstable eigenvalues of F: {listed}", unstable
        )
    k2 = f @ h  # eq. 20d
    k = k1 + k2  # eq. 20e
    transition, input_matrix = (f, k) if discrete else zero_order_hold(f, k, config.sample_period_s)
    lifted_state, lifted_estimate = _lift(transition, input_matrix, h, config.lifted_block_samples)
    return UIODesign(
        p_N=float(p_N),
        discrete=discrete,
        a=a,
        e=e,
        c=c,
        h=h,
        t=t,
        a1=a1,
        k1=k1,
        f=f,
        k2=k2,
        k=k,
        transition=transition,
        input_matrix=input_matrix,
        lifted_state=lifted_state,
        lifted_estimate=lifted_estimate,
    )


@dataclass(frozen=True, eq=False)
class PlaneEstimate:
    """A block of n single-plane UIO estimates (Q_m of shape (n, 2) in).

    q (n, 2N) [m, rad], qdot (n, 2N), tip_deflection_m (n,), tip_force_N (n,), axial_force_N (n,).
    """

    q: np.ndarray
    qdot: np.ndarray
    tip_deflection_m: np.ndarray
    tip_force_N: np.ndarray
    axial_force_N: np.ndarray


#: makes the design at one axial force: :func:`design_uio`, or something that keeps its results
DesignMaker = Callable[[BeamModel, UIOConfig, float], UIODesign]


class UnknownInputObserver:
    """The paper's UIO for one bending plane (Q_m (n, 2)) or both (Q_m (n, 2, 2), planes [y, z]).

    Each plane has its own observer state; both share the p-scheduled design. The plane count is
    fixed by the first :meth:`update` after construction or :meth:`reset`. ``p_clipped_samples``
    counts measured axial forces beyond ``config.p_max_N`` (clipped to the grid).
    """

    lag_steps = 0
    state = None  # the design ignores the sensor noise, so the pipeline never rebuilds it: its state stays inside

    def __init__(self, config: UIOConfig | None = None, params: BeamParameters | None = None,
                 design_maker: DesignMaker | None = None) -> None:
        self.config = config if config is not None else UIOConfig()
        # design_uio, or a store of its results (the daemon keeps one on disk)
        self._design_maker = design_maker if design_maker is not None else design_uio
        base = params if params is not None else BeamParameters()
        self.model = BeamModel(replace(base, n_elements=self.config.n_elements))
        buckling = self.model.buckling_load_N()
        if self.config.p_max_N >= buckling:
            raise ValueError(
                f"UIOConfig.p_max_N = {self.config.p_max_N!r}: must stay below the observer model's "
                f"buckling load {buckling:.4g} N"
            )
        self._designs: OrderedDict[int, UIODesign] = OrderedDict()
        self.p_clipped_samples = 0
        self.reset()

    @property
    def n_states(self) -> int:
        """Extended state size 4N + 1: (q, q̇, Q̃)."""
        return 2 * self.model.n_dof + 1

    def reset(self) -> None:
        """Forget the observer state: the next sample starts from z = 0, i.e. x̂ = H y."""
        self._z: np.ndarray | None = None  # (nx, planes) observer state for the next sample
        self._key: int | None = None  # grid index of the design that produced _z
        self._last_estimate: np.ndarray | None = None  # x̂ of the last sample (nx, planes)
        self._last_output: np.ndarray | None = None  # y of the last sample (ny, planes)
        self._planes: int | None = None

    @property
    def cached_designs_p_N(self) -> tuple[float, ...]:
        """Axial forces of the designs currently cached, least recently used first [N]."""
        return tuple(design.p_N for design in self._designs.values())

    def design(self, p_N: float) -> UIODesign:
        """The cached design at the grid point nearest to ``p_N`` (clipped to ±p_max_N)."""
        return self._design_at(self._grid_key(p_N))

    def _grid_key(self, p_N: float) -> int:
        limit = math.floor(self.config.p_max_N / self.config.p_grid_step_N + 1e-9)
        return int(min(max(round(p_N / self.config.p_grid_step_N), -limit), limit))

    def _design_at(self, key: int) -> UIODesign:
        if key in self._designs:
            self._designs.move_to_end(key)
            return self._designs[key]
        design = self._design_maker(self.model, self.config, key * self.config.p_grid_step_N)
        self._designs[key] = design
        if len(self._designs) > self.config.max_cached_designs:
            self._designs.popitem(last=False)
        return design

    def update(self, root_reaction: np.ndarray, axial_force_N: np.ndarray) -> DeflectionEstimate | PlaneEstimate:
        """Run the observer over a block of samples.

        ``root_reaction``: Q_m = (R_w [N], R_theta [N m]) per sample, clamp on beam (docs/model.md §4),
        shape (n, 2) for one plane or (n, 2, 2) for planes [y, z]. ``axial_force_N``: measured p (n,)
        [N, compression positive]. Returns a :class:`DeflectionEstimate` for two planes, a
        :class:`PlaneEstimate` for one.
        """
        q_m = np.asarray(root_reaction, dtype=float)
        p = np.asarray(axial_force_N, dtype=float)
        if q_m.ndim not in (2, 3) or q_m.shape[1] != 2 or (q_m.ndim == 3 and q_m.shape[2] != 2):
            raise ValueError(
                f"UnknownInputObserver.update: root_reaction shape {q_m.shape}, expected (n, 2) or (n, 2, 2)"
            )
        if p.shape != q_m.shape[:1]:
            raise ValueError(f"UnknownInputObserver.update: axial_force_N shape {p.shape}, expected ({q_m.shape[0]},)")
        if not (np.isfinite(q_m).all() and np.isfinite(p).all()):
            raise ValueError("UnknownInputObserver.update: root_reaction and axial_force_N must be finite")
        planes = 1 if q_m.ndim == 2 else 2
        if self._planes is None:
            self._planes = planes
        elif planes != self._planes:
            raise ValueError(
                f"UnknownInputObserver.update: {planes} plane(s) given, observer runs {self._planes}; reset() first"
            )
        rows = [_OUTPUT_ROWS[name] for name in self.config.outputs]
        y = (q_m[:, :, None] if planes == 1 else np.swapaxes(q_m, 1, 2))[:, rows, :]  # (n, ny, planes)
        self.p_clipped_samples += int(np.count_nonzero(np.abs(p) > self.config.p_max_N))

        n, nx, ny = y.shape[0], self.n_states, len(rows)
        x_hat = np.empty((n, nx, planes))
        m = self.config.lifted_block_samples
        for start in range(0, n, m):
            stop = min(start + m, n)
            chunk = stop - start
            key = self._grid_key(float(p[start:stop].sum()) / chunk)
            design = self._design_at(key)
            z0 = self._initial_state(design, key, planes)
            stacked = np.concatenate([z0, y[start:stop].reshape(chunk * ny, planes)])
            cols = nx + ny * chunk
            x_hat[start:stop] = (design.lifted_estimate[: chunk * nx, :cols] @ stacked).reshape(chunk, nx, planes)
            self._z = design.lifted_state[chunk * nx : (chunk + 1) * nx, :cols] @ stacked
            self._key = key
            self._last_estimate = x_hat[stop - 1]
            self._last_output = y[stop - 1]
        return self._estimate(x_hat, p, planes)

    def estimate(self, block: RootReactionBlock) -> DeflectionEstimate:
        """Both planes of a block at the sensor rate (:class:`~flexserve.estimation.estimator.Estimator`);
        unusable samples enter as zeros (the observer has no way to skip one)."""
        usable = np.asarray(block.usable, bool)
        estimate = self.update(np.where(usable[:, None, None], block.root_reaction, 0.0), np.where(usable, block.axial_force_N, 0.0))
        assert isinstance(estimate, DeflectionEstimate)
        return estimate

    def _initial_state(self, design: UIODesign, key: int, planes: int) -> np.ndarray:
        """z for the next sample under ``design``; on a design change, recomputed so that x̂ carries over."""
        if self._z is None:
            return np.zeros((self.n_states, planes))
        if key == self._key:
            return self._z
        # z[k+1] = Φ (x̂[k] - H y[k]) + Γ y[k]: the new design's step from the last estimate (eq. 18)
        return (
            design.transition @ (self._last_estimate - design.h @ self._last_output)
            + design.input_matrix @ self._last_output
        )

    def _estimate(self, x_hat: np.ndarray, p: np.ndarray, planes: int) -> DeflectionEstimate | PlaneEstimate:
        n_dof = self.model.n_dof
        states = x_hat.transpose(0, 2, 1)  # (n, planes, nx)
        q, qdot, force = states[..., :n_dof], states[..., n_dof : 2 * n_dof], states[..., -1]
        if planes == 2:
            return DeflectionEstimate(q=q, qdot=qdot, tip_deflection_m=q[..., -2], tip_force_N=force, axial_force_N=p)
        return PlaneEstimate(
            q=q[:, 0], qdot=qdot[:, 0], tip_deflection_m=q[:, 0, -2], tip_force_N=force[:, 0], axial_force_N=p
        )
