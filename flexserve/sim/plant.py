"""The physics plant behind both simulated devices: scripted TCP + flexible nozzle + contact + F/T sensor.

Block by block of sensor samples (7812 Hz default) the plant

1. takes the TCP pose and twist from the scenario (vectorised per block, robot base frame);
2. places the tip: r_tip = p_tcp + R_tcp (r_tcp_nozzle + R_tcp_nozzle e_r), e_r from the fine
   :class:`~flexserve.sim.beam_plant.BeamPlant`'s q (eqs. 22/25/26, for the whole block at once);
3. solves the contact forces of a whole block implicitly: with the axial force held over the block
   the first-order-hold beam is linear, X = X_free + H U, so a damped Newton iteration on all
   transverse tip forces U = (f_y, f_z) of the block at once, with the contact Jacobians, keeps the
   stiff friction (mu f_n / v_s, hundreds of N s/m) and the penalty stable at the sensor rate
   without substeps. It costs one or two vectorised evaluations per block while sliding or
   pressing, more at a stick-slip transition, never more than ``max_contact_evaluations`` per
   (half) block;
4. maps the world contact force into the nozzle frame: f_c = (-p, f_y, f_z); p (compression positive)
   is clipped below ``max_axial_fraction`` of the buckling load, flagged per sample;
5. steps the beam (the BeamPlant's exact FOH discretisation, axial force held over the block at
   the value of the sample before it) and forms the sensor wrench ``mount.root_to_wrench(Q_m, p)`` (the wrench the tool applies to the sensor) + the holder's weight
   (mass at its centre of mass in the sensor frame, gravity turned by the TCP orientation);
6. sets the Axia80 status bits (F/T out of range by the 105 % rule on the calibrated ranges, gage
   out of range) from the physical load, and adds bias, drift and seeded white noise
   (:class:`~flexserve.sim.sensor.ForceTorqueSensor`). Quantisation to counts is the NetFT server's.

The beam is not loaded by the TCP's acceleration (clamped, non-moving root as in the paper's model).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
from scipy.spatial.transform import Rotation

from flexserve.devices.rdt import RdtStatus
from flexserve.model import BeamModel, BeamParameters, ToolMount
from flexserve.sim.beam_plant import BeamPlant
from flexserve.sim.contact import (
    ContactParameters,
    ContactState,
    contact_force,
)
from flexserve.sim.scenarios import Scenario, TcpMotion, make_scenario
from flexserve.sim.sensor import ForceTorqueSensor, SensorNoise

#: Axia80-M20 calibration SI-500-20 (docs/protocols.md §1.5): Fx, Fy, Fz [N], Tx, Ty, Tz [N m].
AXIA80_M20_RANGE = (500.0, 500.0, 900.0, 20.0, 20.0, 20.0)

FT_OUT_OF_RANGE_STATUS = int(RdtStatus.FT_OUT_OF_RANGE | RdtStatus.ANY_ERROR)  # 0xC0000000
GAGE_OUT_OF_RANGE_STATUS = int(RdtStatus.GAGE_OUT_OF_RANGE | RdtStatus.ANY_ERROR)  # 0x88000000
MAX_LIFTED_BINS = 128  # axial-force bins of lifted beams kept (each ~1 MB at 32-sample blocks)
#: Longest change of a sample's transverse tip speed in one Newton step, in slip speeds v_s.
SLIP_STEP_SPEEDS = 5.0


@dataclass(frozen=True)
class PlantConfig:
    """Everything the plant needs besides the scenario.

    holder_mass_kg / holder_com_sensor_m: the rigid tool below the sensor (holder + nozzle) and its
    centre of mass in the sensor frame. max_axial_fraction: p is clipped at this fraction of the
    beam's buckling load. ft_range: calibrated ranges for the 105 % rule; gage_limit_fraction: a
    single axis beyond this multiple of its range saturates the gages. max_contact_evaluations:
    budget of residual evaluations of one block's contact solve (a block that exhausts it is solved
    again as two halves with a budget each, down to single samples);
    contact_tolerance_N: the solve has converged when its Newton correction is below this at every
    sample; max_block_samples: longest block solved at once (its axial force is held; longer steps
    are split). axial_resolution_N: the beam's discretisation is cached per p rounded to this
    (0.05 N changes K(p) by 0.2 % of the buckling margin; each new bin costs one matrix exponential).
    """

    sample_rate_hz: float = 7812.0
    beam: BeamParameters = field(default_factory=lambda: BeamParameters(n_elements=10))
    mount: ToolMount = field(default_factory=ToolMount)
    contact: ContactParameters = field(default_factory=ContactParameters)
    noise: SensorNoise = field(default_factory=SensorNoise)
    holder_mass_kg: float = 0.2
    holder_com_sensor_m: tuple[float, float, float] = (0.0, 0.0, 0.04)
    gravity_world_m_s2: tuple[float, float, float] = (0.0, 0.0, -9.80665)
    max_axial_fraction: float = 0.8
    ft_range: tuple[float, float, float, float, float, float] = AXIA80_M20_RANGE
    out_of_range_fraction: float = 1.05
    gage_limit_fraction: float = 1.5
    max_contact_evaluations: int = 40
    contact_tolerance_N: float = 1e-3
    max_block_samples: int = 32
    axial_resolution_N: float = 0.05

    def __post_init__(self) -> None:
        if not self.sample_rate_hz > 0:
            raise ValueError(f"PlantConfig.sample_rate_hz = {self.sample_rate_hz!r}: must be > 0")
        if not self.holder_mass_kg >= 0:
            raise ValueError(f"PlantConfig.holder_mass_kg = {self.holder_mass_kg!r}: must be >= 0")
        if not 0 < self.max_axial_fraction < 1:
            raise ValueError(f"PlantConfig.max_axial_fraction = {self.max_axial_fraction!r}: must be in (0, 1)")
        if len(self.ft_range) != 6 or not all(r > 0 for r in self.ft_range):
            raise ValueError(f"PlantConfig.ft_range = {self.ft_range!r}: six ranges > 0 (Fx Fy Fz Tx Ty Tz)")
        if not 0 < self.out_of_range_fraction <= self.gage_limit_fraction:
            raise ValueError("PlantConfig: need 0 < out_of_range_fraction <= gage_limit_fraction")
        if not self.axial_resolution_N > 0:
            raise ValueError(f"PlantConfig.axial_resolution_N = {self.axial_resolution_N!r}: must be > 0")
        if not 2 <= self.max_contact_evaluations <= 200:
            raise ValueError(f"PlantConfig.max_contact_evaluations = {self.max_contact_evaluations!r}: must be in 2..200")
        if not 0 < self.contact_tolerance_N <= 0.1:
            raise ValueError(f"PlantConfig.contact_tolerance_N = {self.contact_tolerance_N!r}: must be in (0, 0.1]")
        if not 1 <= self.max_block_samples <= 256:
            raise ValueError(f"PlantConfig.max_block_samples = {self.max_block_samples!r}: must be in 1..256")


@dataclass(frozen=True)
class PlantBlock:
    """n consecutive samples: the truth (for tests and the viewer's reference) and the sensor output.

    Frames: world = robot base; nozzle = root at the clamp, x along the undeformed tool; sensor =
    Axia80 frame. Arrays of float64 unless noted; NaN where undefined (no surface / no contact).
    """

    time_s: np.ndarray  # (n,) plant time of each sample
    tcp_position_m: np.ndarray  # (n, 3)
    tcp_rotvec: np.ndarray  # (n, 3)
    tcp_velocity_m_s: np.ndarray  # (n, 3)
    tcp_angular_velocity_rad_s: np.ndarray  # (n, 3)
    q: np.ndarray  # (n, 2, 2N) beam coordinates, planes [y, z]
    qdot: np.ndarray  # (n, 2, 2N)
    tip_world_m: np.ndarray  # (n, 3)
    contact_point_world_m: np.ndarray  # (n, 3) NaN out of contact
    normal_world: np.ndarray  # (n, 3) true surface normal under the tip, NaN without a surface
    penetration_m: np.ndarray  # (n,) NaN without a surface
    in_contact: np.ndarray  # (n,) bool
    tip_force_world_N: np.ndarray  # (n, 3) total external force on the tip
    tip_force_nozzle_N: np.ndarray  # (n, 3) the same in the nozzle frame, (-p, f_y, f_z)
    axial_clipped: np.ndarray  # (n,) bool: p was clipped below buckling
    root_reaction: np.ndarray  # (n, 2, 2) Q_m per plane (clamp on beam)
    wrench_true_sensor: np.ndarray  # (n, 6) tool on sensor incl. the holder's weight, no bias/noise
    wrench_sensor: np.ndarray  # (n, 6) the reading: + bias + drift + white noise
    status: np.ndarray  # (n,) uint32 Axia80 status bits

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @classmethod
    def concatenate(cls, blocks: list[PlantBlock]) -> PlantBlock:
        if not blocks:
            raise ValueError("PlantBlock.concatenate: needs at least one block")
        return cls(**{name: np.concatenate([getattr(b, name) for b in blocks]) for name in cls.__dataclass_fields__})


def holder_weight_wrench(rotation_world_sensor: np.ndarray, config: PlantConfig) -> np.ndarray:
    """Wrench (n, 6) the holder's weight applies to the sensor, in the sensor frame [N, N m]."""
    gravity = np.asarray(config.gravity_world_m_s2, dtype=float) * config.holder_mass_kg
    force = np.einsum("nji,j->ni", rotation_world_sensor, gravity)  # R_ws^T m g
    torque = _cross(np.broadcast_to(np.asarray(config.holder_com_sensor_m, dtype=float), force.shape), force)
    return np.concatenate([force, torque], axis=-1)


def status_bits(wrench_sensor: np.ndarray, config: PlantConfig) -> np.ndarray:
    """Axia80 status words (n,) for physical loads (n, 6).

    F/T out of range (bits 30 | 31) when the combined use of the calibrated range by (Fxy, Tz) or by
    (Fz, Txy) exceeds ``out_of_range_fraction`` (105 %, docs/protocols.md §1.6); gage out of range
    (bits 27 | 31) when any single axis exceeds ``gage_limit_fraction`` of its range.
    """
    w = np.atleast_2d(wrench_sensor)
    r = np.asarray(config.ft_range, dtype=float)
    use = np.abs(w) / r  # each axis's share of its range
    use_xy = np.hypot(w[:, 0], w[:, 1]) / r[0] + use[:, 5]
    use_z = use[:, 2] + np.hypot(w[:, 3], w[:, 4]) / r[3]
    over = np.maximum(use_xy, use_z) > config.out_of_range_fraction
    saturated = use.max(axis=1) > config.gage_limit_fraction
    return (over * np.uint32(FT_OUT_OF_RANGE_STATUS)) | (saturated * np.uint32(GAGE_OUT_OF_RANGE_STATUS))


class _BlockResponse:
    """What a block of n samples needs of one lifted beam: H laid out as rows for X = X_free + U @
    rows, the response steps S[m], and the contact Jacobian's constant parts.

    ``derivatives`` (n, 6, 2n) are the derivatives of the tip offset e and its rate (nozzle frame)
    with respect to U[p, j], rows [e_x, de_x/dt, e_y, e_z, de_y/dt, de_z/dt]: the transverse rows
    are the tip's deflection and rate responses (constant); the two axial rows depend on the state
    and are gathered into place on each evaluation from ``axial_product``, the product of the
    response steps S[m] with the state's U_L terms (one matrix product per evaluation, using that
    H[b, j] = S[b - j] is Toeplitz), through ``axial_gather``.
    """

    def __init__(self, H: np.ndarray, responses: np.ndarray, n_dof: int) -> None:
        n, _, ns = H.shape
        self.rows = np.ascontiguousarray(H.transpose(1, 0, 2)).reshape(n, -1)  # for X = X_free + U @ rows
        self.responses = np.ascontiguousarray(responses[:n])  # S[m] (n, ns)
        tip, tip_rate = H[:, :, n_dof - 2], H[:, :, 2 * n_dof - 2]
        self.tip_speed_response = np.ascontiguousarray(tip_rate.T)  # transverse tip speeds change by dU @ this
        derivatives = np.zeros((n, 6, 2, n))
        derivatives[:, 2, 0] = derivatives[:, 3, 1] = tip
        derivatives[:, 4, 0] = derivatives[:, 5, 1] = tip_rate
        self.derivatives = derivatives.reshape(n, 6, 2 * n)  # its rows [:2] are rewritten per evaluation
        # scratch, its non-zero parts written on each evaluation (no views of it are kept: a deep
        # copy or a pickle of the plant would part a view from its base)
        self.axial_weights = np.zeros((ns, n, 4))  # -U_L q and -U_L qdot terms per sample
        self.axial_product = np.zeros(n * 4 * n + 1)  # S @ weights, and a zero for j > b
        b, kind, p, j = np.ix_(np.arange(n), np.arange(2), np.arange(2), np.arange(n))
        self.axial_gather = np.where(j <= b, (b - j) * 4 * n + b * 4 + kind * 2 + p, n * 4 * n).reshape(n, 2, 2 * n)


class _LiftedBeam:
    """The BeamPlant's exact first-order-hold step for one axial-force bin, lifted over blocks.

    Per plane, x_k = Phi x_{k-1} + (Gamma0 - Gamma1) u_{k-1} + Gamma1 u_k. Over a block of B new
    samples with the axial force held, X = X_free + H U: X_free is the response to the state and the
    last force, H (B, B, 2N) the lower-triangular Toeplitz matrix of S[m], the response of x_k to
    u_{k-m}: S[0] = Gamma1, S[m] = Phi^(m-1) (Phi Gamma1 + Gamma0 - Gamma1). Both are one matrix
    product per block: X_free[k] = (Phi x + (Gamma0 - Gamma1) u) Phi^k from the stacked powers of
    Phi, and H U from H laid out as (B, B 2N); the top-left n x n corner of H is the H of n samples.
    """

    def __init__(self, beam: BeamPlant, p_N: float, max_block: int) -> None:
        phi, gamma0, gamma1, c, d = beam.discretisation(p_N)
        ns = phi.shape[0]
        self._n_dof = beam.model.n_dof
        self.phi_t, self.gamma_a, self.c_t, self.d = phi.T.copy(), gamma0 - gamma1, c.T.copy(), d
        responses = np.empty((max_block, ns))
        responses[0] = response = gamma1
        powers = np.empty((max_block, ns, ns))  # (Phi^T)^k
        powers[0] = np.eye(ns)
        for m in range(1, max_block):
            response = phi @ response + (self.gamma_a if m == 1 else 0.0)
            responses[m] = response
            powers[m] = powers[m - 1] @ self.phi_t
        self._powers = powers.transpose(1, 0, 2).reshape(ns, max_block * ns)
        self._responses = responses
        lag = np.subtract.outer(np.arange(max_block), np.arange(max_block))
        self._toeplitz_full = np.where((lag >= 0)[:, :, None], responses[np.clip(lag, 0, None)], 0.0)
        self._blocks: dict[int, _BlockResponse] = {}

    def block(self, n: int) -> _BlockResponse:
        """H and the Jacobian's constant parts for a block of n samples (kept per n)."""
        if n not in self._blocks:
            self._blocks[n] = _BlockResponse(self._toeplitz_full[:n, :n], self._responses, self._n_dof)
        return self._blocks[n]

    def free_response(self, x: np.ndarray, u: np.ndarray, n: int) -> np.ndarray:
        """X_free (2, n, 2N): the next n states if the new forces were zero."""
        ns = self.phi_t.shape[0]
        y = x @ self.phi_t + u[:, None] * self.gamma_a
        return (y @ self._powers[:, : n * ns]).reshape(2, n, ns)

    def reaction(self, states: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Q_m = C x + D u (eq. 17) as (n, 2, 2) from X (2, n, 2N) and U (2, n)."""
        return (states @ self.c_t + forces[:, :, None] * self.d).transpose(1, 0, 2)


class _TipKinematics:
    """The nozzle-frame tip offset and its rate from block states X (2, n, 2N) (eqs. 22, 25, 26):
    e = (L - u(L), w_y(L), w_z(L)) with u(L) = 1/2 sum_planes q^T U_L q, and its rate
    (-sum q^T U_L qdot, wdot_y(L), wdot_z(L)), U_L = K_geo. :meth:`offsets` also returns
    [U_L q | U_L qdot] (2, n, 2N), which the contact Jacobian reuses."""

    def __init__(self, model: BeamModel) -> None:
        n_dof = model.n_dof
        self.n_dof = n_dof
        self._tip_dofs = np.array([n_dof - 2, 2 * n_dof - 2])  # w(L) and its rate in the state
        self._geometric = scipy.linalg.block_diag(model.K_geo, model.K_geo)  # (2N, 2N) on [q | qdot]
        self._axial_origin = np.array([model.length_m, 0.0])
        self._axial_gain = np.array([0.5, 1.0])

    def offsets(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """([e; edot] (n, 2, 3) [m, m/s], [U_L q | U_L qdot] (2, n, 2N))."""
        n_dof, n = self.n_dof, X.shape[1]
        geometric = X @ self._geometric
        quadratic = np.matmul(X.reshape(2, n, 2, n_dof), geometric[:, :, :n_dof, None])[..., 0].sum(axis=0)  # q^T U_L [q, qdot]
        tip = np.empty((n, 2, 3))
        tip[:, :, 0] = self._axial_origin - self._axial_gain * quadratic
        tip[:, :, 1:] = X[:, :, self._tip_dofs].transpose(1, 2, 0)
        return tip, geometric


class Plant:
    """Steps the scenario, nozzle, contact and sensor by blocks of samples. Deterministic under the noise seed."""

    def __init__(self, scenario: Scenario | str, config: PlantConfig | None = None) -> None:
        self.config = config if config is not None else PlantConfig()
        cfg = self.config
        if isinstance(scenario, str):
            scenario = make_scenario(scenario, mount=cfg.mount, beam=cfg.beam, contact=cfg.contact)
        self.scenario = scenario
        self.beam = BeamPlant(cfg.beam, cfg.sample_rate_hz, p_resolution_N=cfg.axial_resolution_N)
        self.model = self.beam.model
        self.sensor = ForceTorqueSensor(cfg.noise)
        self.max_axial_force_N = cfg.max_axial_fraction * self.model.buckling_load_N()
        self.samples = 0  # samples produced so far; sample k is at time k / rate
        self.axial_clip_count = 0
        self.unconverged_blocks = 0  # single samples whose contact solve exhausted its budget
        self.contact_evaluations = 0  # residual evaluations of the contact solve, all blocks
        self._p = 0.0  # axial force at the last sample
        self._force_rate = np.zeros(2)  # transverse tip force change per sample at the end of the last block
        self._R_tcp_nozzle = cfg.mount.R_tcp_nozzle
        self._r_tcp_nozzle = cfg.mount.r_tcp_nozzle_m
        self._R_tcp_sensor = cfg.mount.R_tcp_sensor
        # the sensor wrench is linear in (p, Q_m): rows = mount.root_to_wrench of each unit input (eq. 17)
        unit = np.eye(5)
        self._root_to_wrench = np.concatenate(cfg.mount.root_to_wrench(unit[:, 1:].reshape(5, 2, 2), unit[:, 0]), axis=1)
        self._lifted_cache: collections.OrderedDict[int, _LiftedBeam] = collections.OrderedDict()
        self._tip = _TipKinematics(self.model)
        self._sample_numbers = np.arange(1.0, cfg.max_block_samples + 1.0)  # k - samples for the next block
        self._orientation_key: bytes | None = None  # rotation vector of the cached constant orientation
        self._orientation_one: tuple[np.ndarray, np.ndarray, np.ndarray] = ()  # type: ignore[assignment]
        self._frame_key: bytes | None = None  # orientation of the kept contact frame
        self._frame_one = np.eye(6)

    @property
    def time_s(self) -> float:
        """Plant time of the last sample produced [s]."""
        return self.samples / self.config.sample_rate_hz

    def _lifted(self) -> _LiftedBeam:
        """The lifted beam for the axial force of the last sample (held over the next block)."""
        key = round(self._p / self.config.axial_resolution_N)
        cache = self._lifted_cache
        if key in cache:
            cache.move_to_end(key)
        else:
            if len(cache) >= MAX_LIFTED_BINS:
                cache.popitem(last=False)  # least recently used
            cache[key] = _LiftedBeam(self.beam, self._p, self.config.max_block_samples)
        return cache[key]

    def _orientation(self, rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R_world_nozzle, the TCP -> nozzle-root lever [m] and the holder's weight on the sensor
        [N, N m] for the TCP orientations of a block: (n, 3, 3), (n, 3), (n, 6), or (3, 3), (3,),
        (6,) for a block whose TCP orientation does not change (the slides, the held sinusoid),
        kept for the next such block; the products below take either form."""
        if (rotvec == rotvec[0]).all():
            key = rotvec[0].tobytes()
            if self._orientation_key != key:
                self._orientation_key = key
                R_wn, lever, weight = self._frames(Rotation.from_rotvec(rotvec[0]).as_matrix()[None])
                self._orientation_one = (R_wn[0], lever[0], weight[0])
            return self._orientation_one
        return self._frames(Rotation.from_rotvec(rotvec).as_matrix())

    def _frames(self, R_tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        weight = holder_weight_wrench(R_tcp @ self._R_tcp_sensor, self.config)
        return R_tcp @ self._R_tcp_nozzle, R_tcp @ self._r_tcp_nozzle, weight

    def step(self, n: int) -> PlantBlock:
        """Produce the next ``n`` samples (solved in chunks of at most ``max_block_samples``)."""
        if n < 1:
            raise ValueError(f"Plant.step: n = {n!r}, must be >= 1")
        chunk = self.config.max_block_samples
        if n > chunk:
            return PlantBlock.concatenate([self.step(min(chunk, n - start)) for start in range(0, n, chunk)])
        t = (self.samples + self._sample_numbers[:n]) / self.config.sample_rate_hz
        motion = self.scenario.motion(t)
        prescribed = self.scenario.tip_force_nozzle_N(t)
        return self._solve_block(t, motion, None if prescribed is None else np.asarray(prescribed, dtype=float))

    def _solve_block(self, t: np.ndarray, motion: TcpMotion, external: np.ndarray | None) -> PlantBlock:
        """The samples at times ``t`` for this TCP motion and prescribed tip force (None: none);
        commits the state.

        A contact solve that exhausts its budget (a stick-slip transition, a crease) is done again
        as two half blocks, each with its own budget, down to single samples (less coupling: the
        halves converge in fewer steps); a single sample that still does not converge keeps its
        last iterate and is counted. A block of B samples thus costs at most 2B - 1 budgets.
        """
        cfg, model, beam, n = self.config, self.model, self.beam, len(t)
        R_wn, lever_root, weight = self._orientation(motion.rotvec)
        R_nw = np.swapaxes(R_wn, -1, -2)
        root = motion.position_m + lever_root
        surface = self.scenario.surface
        lifted = self._lifted()
        free = lifted.free_response(beam.x, beam.u, n)
        response = lifted.block(n)
        contact: ContactState | None = None
        if surface is None:
            force_nozzle = np.zeros((n, 3)) if external is None else external  # prescribed forces only
            U = force_nozzle[:, 1:].T.copy()
        else:
            omega = motion.angular_velocity_rad_s
            rotating = bool(omega.any())
            root_velocity = motion.velocity_m_s
            if rotating:  # the root turns about the TCP: v_root = v_tcp + omega x lever
                root_velocity = root_velocity + _cross(omega, np.broadcast_to(lever_root, omega.shape))
            if R_wn.ndim == 2 and not rotating:  # the orientation's own frame, kept with it
                if self._frame_key != self._orientation_key:
                    self._frame_key, self._frame_one = self._orientation_key, _contact_frame(R_wn, None)
                frame = self._frame_one
            else:
                frame = _contact_frame(R_wn, omega if rotating else None)
            block = _ContactBlock(self._tip, cfg.contact, surface, free, response, R_wn, R_nw, frame, root, root_velocity,
                                  omega if rotating else None, external)
            force_nozzle, U, contact, converged = self._solve_contact(block)
            if not converged:
                if n > 1:
                    halves = (slice(None, n // 2), slice(n // 2, None))
                    return PlantBlock.concatenate(
                        [self._solve_block(t[h], _rows(motion, h), None if external is None else external[h]) for h in halves]
                    )
                self.unconverged_blocks += 1
        X = free + (U @ response.rows).reshape(free.shape)
        self._force_rate = U[:, -1] - (U[:, -2] if n > 1 else beam.u)
        beam.x, beam.u = X[:, -1].copy(), U[:, -1].copy()
        q, qdot = X[:, :, : model.n_dof].transpose(1, 0, 2), X[:, :, model.n_dof :].transpose(1, 0, 2)
        reaction = lifted.reaction(X, U)

        p = -force_nozzle[:, 0]
        clipped = p > self.max_axial_force_N
        p = np.minimum(p, self.max_axial_force_N)
        tip_force_nozzle = np.column_stack([-p, U.T])
        self._p = float(p[-1])
        self.samples += n
        self.axial_clip_count += int(clipped.sum())

        tip, _ = self._tip.offsets(X)
        tip_world = root + _rotate(tip[:, :1], R_nw)[:, 0]  # r_tip = p_tcp + R (r_tcp_nozzle + R_tcp_nozzle e_r)
        wrench_true = np.column_stack([p, reaction.reshape(n, 4)]) @ self._root_to_wrench + weight
        if contact is None:
            in_contact, penetration = np.zeros(n, dtype=bool), np.full(n, np.nan)
            normal, point = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
        else:
            in_contact, penetration, normal = contact.in_contact, contact.penetration_m, contact.normal_world
            point = np.where(in_contact[:, None], contact.point_world_m, np.nan)
        return PlantBlock(
            time_s=t,
            tcp_position_m=motion.position_m,
            tcp_rotvec=motion.rotvec,
            tcp_velocity_m_s=motion.velocity_m_s,
            tcp_angular_velocity_rad_s=motion.angular_velocity_rad_s,
            q=q,
            qdot=qdot,
            tip_world_m=tip_world,
            contact_point_world_m=point,
            normal_world=normal,
            penetration_m=penetration,
            in_contact=in_contact,
            tip_force_world_N=_rotate(tip_force_nozzle[:, None], R_nw)[:, 0],
            tip_force_nozzle_N=tip_force_nozzle,
            axial_clipped=clipped,
            root_reaction=reaction,
            wrench_true_sensor=wrench_true,
            wrench_sensor=self.sensor.read(wrench_true, t),
            status=status_bits(wrench_true, cfg),
        )

    def _solve_contact(self, block: _ContactBlock) -> tuple[np.ndarray, np.ndarray, ContactState, bool]:
        """Damped Newton on the block's transverse tip forces U (2, B), within an evaluation budget.

        The guess extrapolates the last force linearly. Each Newton step is first shortened so that
        it changes no sample's transverse tip speed by more than ``SLIP_STEP_SPEEDS`` slip speeds
        (the regularised friction is a tanh of the slip speed: a longer step jumps across its knee
        at a stick-slip transition and cycles), then halved until the squared residual decreases
        (Armijo). A correction below ``contact_tolerance_N`` at every sample is taken without
        another evaluation (the next one would be ~its square). Returns the nozzle-frame forces
        (B, 3) = (-p, f_y, f_z), U, the contact state and whether the solve converged.
        """
        cfg = self.config
        n = block.free.shape[1]
        budget = cfg.max_contact_evaluations
        speed_step = SLIP_STEP_SPEEDS * cfg.contact.slip_speed_m_s
        U = self.beam.u[:, None] + np.outer(self._force_rate, self._sample_numbers[:n])
        residual, jacobian, force, state = block.evaluate(U)
        merit, used = float(np.vdot(residual, residual)), 1
        while True:
            if jacobian is None:  # out of contact everywhere: no stiffness, the step is exact
                self.contact_evaluations += used
                return force, U + residual, state, True
            dU = _solve(jacobian, -residual.reshape(-1)).reshape(U.shape)
            if np.abs(dU).max() < cfg.contact_tolerance_N:
                force[:, 0] += block.d_axial @ dU.reshape(-1)  # axial force, to first order
                self.contact_evaluations += used
                return force, U + dU, state, True
            if used >= budget:
                self.contact_evaluations += used
                return force, U, state, False
            speed_change = float(np.abs(dU @ block.response.tip_speed_response).max())
            step = min(1.0, speed_step / speed_change) if speed_change > 0 else 1.0
            while True:
                trial = block.evaluate(U + step * dU)
                used += 1
                trial_merit = float(np.vdot(trial[0], trial[0]))
                if trial_merit <= (1.0 - 1e-4 * step) * merit or used >= budget or step < 1e-3:
                    break
                step *= 0.5
            U = U + step * dU
            residual, jacobian, force, state = trial
            merit = trial_merit


def _solve(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """matrix^-1 rhs by LAPACK's dgesv (``np.linalg.solve``'s checks cost a good part of the solve
    at this size); overwrites both. LinAlgError if the matrix is singular."""
    _, _, solution, info = scipy.linalg.lapack.dgesv(matrix, rhs, overwrite_a=True, overwrite_b=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"contact Jacobian singular (dgesv info {info})")
    return solution


def _rows(motion: TcpMotion, rows: slice) -> TcpMotion:
    return TcpMotion(motion.position_m[rows], motion.rotvec[rows], motion.velocity_m_s[rows], motion.angular_velocity_rad_s[rows])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b for (n, 3) arrays (np.cross costs ~20 µs a call in axis bookkeeping)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _rotate(rows: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """rows (n, k, m) @ matrix for one (m, l) matrix shared by the block (one product of the
    stacked rows) or one (n, m, l) per sample."""
    if matrix.ndim == 2:
        return (rows.reshape(-1, rows.shape[-1]) @ matrix).reshape(rows.shape[:-1] + matrix.shape[-1:])
    return rows @ matrix


#: Columns of the contact Jacobian's frame map in the order of ``_BlockResponse.derivatives``' rows:
#: [e_x, de_x/dt, e_y, e_z, de_y/dt, de_z/dt] from [e (3), de/dt (3)].
_DERIVATIVE_ORDER = [0, 3, 1, 2, 4, 5]


def _contact_frame(R_wn: np.ndarray, omega: np.ndarray | None) -> np.ndarray:
    """G = [[R, 0], [[omega]x R, R]] ((3, 3) R: (6, 6); (n, 3, 3): (n, 6, 6)), its columns in the
    order of the tip derivatives: what a nozzle-frame change [de; d(edot)] does to [dr; dv]."""
    frame = np.zeros(R_wn.shape[:-2] + (6, 6))
    frame[..., :3, :3] = frame[..., 3:, 3:] = R_wn
    if omega is not None:
        wx, wy, wz = omega.T
        zero = np.zeros(len(omega))
        skew = np.stack([np.stack([zero, -wz, wy], 1), np.stack([wz, zero, -wx], 1), np.stack([-wy, wx, zero], 1)], 1)
        frame[..., 3:, :3] = skew @ R_wn
    return np.ascontiguousarray(frame[..., _DERIVATIVE_ORDER])


class _ContactBlock:
    """The contact residual of one block as a function of its transverse tip forces U (2, B).

    The tip offset e = (L - u(L), w_y, w_z) and its rate (eqs. 25-26) follow from X = X_free + H U;
    the contact force at every tip is evaluated at once; residual = T^T F(U) + f_ext - U (nozzle
    frame), with its Jacobian from the contact Jacobians and the exact dX/dU. A world offset
    R de moves the tip by R de and its velocity by R d(edot) + omega x R de, so the nozzle-frame
    force changes by R^T [dF/dr | dF/dv] G [de; d(edot)] with G = [[R, 0], [[omega]x R, R]].
    """

    def __init__(self, tip, contact, surface, free, response, R_wn, R_nw, frame, root, root_velocity, omega, external) -> None:  # type: ignore[no-untyped-def]
        self.tip, self.contact, self.surface, self.free, self.response = tip, contact, surface, free, response
        self.R_wn, self.R_nw, self.root, self.root_velocity, self.external = R_wn, R_nw, root, root_velocity, external
        self.omega = omega  # None when the tool does not turn
        self.frame = frame
        n = free.shape[1]
        self.d_axial = np.zeros((n, 2 * n))

    def evaluate(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, ContactState]:
        """(residual (2, B), Jacobian (2B, 2B) or None out of contact, nozzle forces (B, 3), contact state)."""
        response, n_dof = self.response, self.tip.n_dof
        X = self.free + (U @ response.rows).reshape(self.free.shape)
        tip, geometric = self.tip.offsets(X)
        world = _rotate(tip, self.R_nw)  # (B, 2, 3): R e, R edot
        offset = world[:, 0]
        velocity = self.root_velocity + world[:, 1]
        if self.omega is not None:
            velocity += _cross(self.omega, offset)
        state = contact_force(self.root + offset, velocity, self.surface, self.contact)
        force = _rotate(state.force_world_N[:, None], self.R_wn)[:, 0]  # nozzle frame: R^T F
        if self.external is not None:
            force += self.external
        residual = force[:, 1:].T - U
        if not state.in_contact.any():
            self.d_axial[:] = 0.0
            return residual, None, force, state
        B = U.shape[1]
        # d(axial offset)/dU = -q^T U_L dq/dU; its rate -(q^T U_L dqd/dU + qd^T U_L dq/dU): the
        # weights of S[b - j] in each, then one product with the stacked S and a gather into place
        weights, q_terms = response.axial_weights, geometric[:, :, :n_dof].transpose(2, 1, 0)
        np.negative(q_terms, out=weights[:n_dof, :, :2])
        np.negative(geometric[:, :, n_dof:].transpose(2, 1, 0), out=weights[:n_dof, :, 2:])
        np.negative(q_terms, out=weights[n_dof:, :, 2:])
        np.matmul(response.responses, weights.reshape(weights.shape[0], -1), out=response.axial_product[:-1].reshape(B, -1))
        response.derivatives[:, :2] = response.axial_product[response.axial_gather]
        # nozzle-frame Jacobians of the force: R^T [dF/dr | dF/dv] G, then through the tip derivatives
        if self.R_wn.ndim == 2:  # one R for the block: two plain matrix products
            moved = (state.jacobian.reshape(-1, 6) @ self.frame).reshape(B, 3, 6).transpose(1, 0, 2)  # (3, B, 6)
            to_nozzle = (self.R_nw @ moved.reshape(3, -1)).reshape(3, B, 6).transpose(1, 0, 2)
        else:
            to_nozzle = self.R_nw @ state.jacobian @ self.frame
        d_force = to_nozzle @ response.derivatives  # (B, 3, 2B)
        self.d_axial = d_force[:, 0]
        jacobian = d_force[:, 1:].transpose(1, 0, 2).reshape(2 * B, 2 * B)
        jacobian.flat[:: 2 * B + 1] -= 1.0
        return residual, jacobian, force, state
