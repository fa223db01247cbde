"""The physics plant behind both simulated devices: scripted TCP + flexible nozzle + contact + F/T sensor.

Per sensor sample (7812 Hz default) the plant

1. takes the TCP pose and twist from the scenario (vectorised per block, robot base frame);
2. places the tip: r_tip = p_tcp + R_tcp (r_tcp_nozzle + R_tcp_nozzle e_r), e_r from the fine
   :class:`~flexserve.sim.beam_plant.BeamPlant`'s q (``model.tip_position``, eq. 22/25);
3. solves the contact force at the *new* sample implicitly: the beam step is affine in the new tip
   force, x_{k+1} = x_free + Gamma1 u_{k+1} (first-order hold), so a Newton iteration on the transverse
   force u = (f_y, f_z) with the contact Jacobians keeps the stiff friction (mu f_n / v_s) and the
   penalty stable at the sensor rate without substeps;
4. maps the world contact force into the nozzle frame: f_c = (-p, f_y, f_z); p (compression positive)
   is clipped below ``max_axial_fraction`` of the buckling load, flagged per sample;
5. steps the beam (axial force held over the interval) and forms the sensor wrench
   ``mount.root_to_wrench(Q_m, p)`` (the wrench the tool applies to the sensor) + the holder's weight
   (mass at its centre of mass in the sensor frame, gravity turned by the TCP orientation);
6. sets the Axia80 status bits (F/T out of range by the 105 % rule on the calibrated ranges, gage
   out of range) from the physical load, and adds bias, drift and seeded white noise
   (:class:`~flexserve.sim.sensor.ForceTorqueSensor`). Quantisation to counts is the NetFT server's.

The beam is not loaded by the TCP's acceleration (clamped, non-moving root as in the paper's model).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.devices.rdt import RdtStatus
from flexserve.model import BeamParameters, ToolMount
from flexserve.sim.beam_plant import BeamPlant
from flexserve.sim.contact import ContactParameters, ContactState, HeightField, contact_force
from flexserve.sim.scenarios import Scenario, make_scenario
from flexserve.sim.sensor import ForceTorqueSensor, SensorNoise

#: Axia80-M20 calibration SI-500-20 (protocols.md §1.5): Fx, Fy, Fz [N], Tx, Ty, Tz [N m].
AXIA80_M20_RANGE = (500.0, 500.0, 900.0, 20.0, 20.0, 20.0)

FT_OUT_OF_RANGE_STATUS = int(RdtStatus.FT_OUT_OF_RANGE | RdtStatus.ANY_ERROR)  # 0xC0000000
GAGE_OUT_OF_RANGE_STATUS = int(RdtStatus.GAGE_OUT_OF_RANGE | RdtStatus.ANY_ERROR)  # 0x88000000
_EYE2 = np.eye(2)


@dataclass(frozen=True)
class PlantConfig:
    """Everything the plant needs besides the scenario.

    holder_mass_kg / holder_com_sensor_m: the rigid tool below the sensor (holder + nozzle) and its
    centre of mass in the sensor frame. max_axial_fraction: p is clipped at this fraction of the
    beam's buckling load. ft_range: calibrated ranges for the 105 % rule; gage_limit_fraction: a
    single axis beyond this multiple of its range saturates the gages. newton_iterations: contact
    solves per sample (1 = linearly implicit; 2 polishes the friction nonlinearity).
    axial_resolution_N: the beam's discretisation is cached per p rounded to this (0.05 N changes
    K(p) by 0.2 % of the buckling margin; each new bin costs one matrix exponential).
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
    newton_iterations: int = 2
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
        if self.newton_iterations not in (1, 2, 3):
            raise ValueError(f"PlantConfig.newton_iterations = {self.newton_iterations!r}: must be 1, 2 or 3")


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
    torque = np.cross(np.asarray(config.holder_com_sensor_m, dtype=float), force)
    return np.concatenate([force, torque], axis=-1)


def status_bits(wrench_sensor: np.ndarray, config: PlantConfig) -> np.ndarray:
    """Axia80 status words (n,) for physical loads (n, 6).

    F/T out of range (bits 30 | 31) when the combined use of the calibrated range by (Fxy, Tz) or by
    (Fz, Txy) exceeds ``out_of_range_fraction`` (105 %, protocols.md §1.6); gage out of range
    (bits 27 | 31) when any single axis exceeds ``gage_limit_fraction`` of its range.
    """
    w = np.atleast_2d(wrench_sensor)
    r = np.asarray(config.ft_range, dtype=float)
    use_xy = np.hypot(w[:, 0], w[:, 1]) / r[0] + np.abs(w[:, 5]) / r[5]
    use_z = np.abs(w[:, 2]) / r[2] + np.hypot(w[:, 3], w[:, 4]) / r[3]
    status = np.zeros(w.shape[0], dtype=np.uint32)
    status[np.maximum(use_xy, use_z) > config.out_of_range_fraction] |= np.uint32(FT_OUT_OF_RANGE_STATUS)
    status[np.any(np.abs(w) > config.gage_limit_fraction * r, axis=1)] |= np.uint32(GAGE_OUT_OF_RANGE_STATUS)
    return status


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
        self._p = 0.0  # axial force at the last sample
        self._R_tcp_nozzle = cfg.mount.R_tcp_nozzle
        self._r_tcp_nozzle = cfg.mount.r_tcp_nozzle_m
        self._R_tcp_sensor = cfg.mount.R_tcp_sensor
        self._steps: dict[int, tuple[np.ndarray, ...]] = {}
        self._newton_tolerance_N = 1e-3  # Newton converges quadratically: the next correction is ~1e-6 N

    @property
    def time_s(self) -> float:
        """Plant time of the last sample produced [s]."""
        return self.samples / self.config.sample_rate_hz

    def step(self, n: int) -> PlantBlock:
        """Produce the next ``n`` samples."""
        if n < 1:
            raise ValueError(f"Plant.step: n = {n!r}, must be >= 1")
        cfg, model = self.config, self.model
        t = (self.samples + 1 + np.arange(n)) / cfg.sample_rate_hz
        motion = self.scenario.motion(t)
        R_tcp = Rotation.from_rotvec(motion.rotvec).as_matrix()
        R_wn = R_tcp @ self._R_tcp_nozzle
        lever_root = R_tcp @ self._r_tcp_nozzle  # TCP -> nozzle root, world
        prescribed = self.scenario.tip_force_nozzle_N(t)
        surface = self.scenario.surface
        n_dof = model.n_dof
        # base velocity of the nozzle root, world: v_tcp + omega x (R_tcp r_tcp_nozzle)
        root_velocity = motion.velocity_m_s + np.cross(motion.angular_velocity_rad_s, lever_root)
        root = motion.position_m + lever_root
        wx, wy, wz = motion.angular_velocity_rad_s.T
        zero = np.zeros(n)
        omega_skew = np.stack([np.stack([zero, -wz, wy], -1), np.stack([wz, zero, -wx], -1), np.stack([-wy, wx, zero], -1)], 1)

        penetration = np.full(n, np.nan)
        normal = np.full((n, 3), np.nan)
        point = np.full((n, 3), np.nan)
        in_contact = np.zeros(n, dtype=bool)
        external = np.zeros((n, 3)) if prescribed is None else np.asarray(prescribed, dtype=float)
        if surface is None:
            # no contact: the forces are known for the whole block, the BeamPlant steps it directly
            p = -external[:, 0]
            clipped = p > self.max_axial_force_N
            p = np.minimum(p, self.max_axial_force_N)
            held_p = np.concatenate([[self._p], p[:-1]])  # p held over each interval, as in contact
            tip_force_nozzle = np.column_stack([-p, external[:, 1:]])
            out = self.beam.step_block(tip_force_nozzle[:, 1:], held_p)
            q, qdot, reaction = out.q, out.qdot, out.root_reaction
            self._p = float(p[-1])
        else:
            tip_force_nozzle = np.zeros((n, 3))
            clipped = np.zeros(n, dtype=bool)
            q = np.empty((n, 2, n_dof))
            qdot = np.empty((n, 2, n_dof))
            reaction = np.empty((n, 2, 2))
            # The BeamPlant's exact FOH step, x_{k+1} = Phi x_k + (Gamma0 - Gamma1) u_k + Gamma1 u_{k+1},
            # split into the free response and the new force's part so that the contact can be solved
            # for u_{k+1} in between; the discretisation (and its cache) is the BeamPlant's.
            x, u_prev = self.beam.x, self.beam.u
            for i in range(n):
                phi_t, free_input, gamma1, c_t, d = self._discretisation(self._p)
                x_free = x @ phi_t + u_prev[:, None] * free_input
                force_nozzle, state = self._solve_contact(
                    x_free, gamma1, u_prev, R_wn[i], root[i], root_velocity[i], omega_skew[i], external[i], surface
                )
                penetration[i], normal[i], in_contact[i] = state.penetration_m, state.normal_world, state.in_contact
                if state.in_contact:
                    point[i] = state.point_world_m
                p_i = -force_nozzle[0]
                if p_i > self.max_axial_force_N:
                    p_i, clipped[i] = self.max_axial_force_N, True
                tip_force_nozzle[i] = (-p_i, force_nozzle[1], force_nozzle[2])
                u_prev = force_nozzle[1:].copy()
                x = x_free + u_prev[:, None] * gamma1
                q[i], qdot[i] = x[:, :n_dof], x[:, n_dof:]
                reaction[i] = x @ c_t + u_prev[:, None] * d  # Q_m, eq. 17
                self._p = p_i
            self.beam.x, self.beam.u = x, u_prev
        self.samples += n
        self.axial_clip_count += int(clipped.sum())

        e_r = model.tip_position(q[:, 0], q[:, 1])
        tip_world = motion.position_m + lever_root + np.einsum("nij,nj->ni", R_wn, e_r)
        force_sensor, torque_sensor = cfg.mount.root_to_wrench(reaction, -tip_force_nozzle[:, 0])
        wrench_true = np.concatenate([force_sensor, torque_sensor], axis=1) + holder_weight_wrench(R_tcp @ self._R_tcp_sensor, cfg)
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
            tip_force_world_N=np.einsum("nij,nj->ni", R_wn, tip_force_nozzle),
            tip_force_nozzle_N=tip_force_nozzle,
            axial_clipped=clipped,
            root_reaction=reaction,
            wrench_true_sensor=wrench_true,
            wrench_sensor=self.sensor.read(wrench_true, t),
            status=status_bits(wrench_true, cfg),
        )

    def _discretisation(self, p_N: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Phi^T, Gamma0 - Gamma1, Gamma1, C^T, D) of the BeamPlant's FOH step for the bin of p."""
        key = int(round(p_N / self.config.axial_resolution_N))
        cached = self._steps.get(key)
        if cached is None:
            phi, gamma0, gamma1, c, d = self.beam._discretisation(p_N)
            cached = self._steps[key] = (phi.T.copy(), gamma0 - gamma1, gamma1, c.T.copy(), d)
        return cached

    def _solve_contact(
        self,
        x_free: np.ndarray,
        gamma1: np.ndarray,
        u_guess: np.ndarray,
        R_wn: np.ndarray,
        root: np.ndarray,
        root_velocity: np.ndarray,
        omega_skew: np.ndarray,
        external: np.ndarray,
        surface: HeightField,
    ) -> tuple[np.ndarray, ContactState]:
        """Nozzle-frame tip force (-p, f_y, f_z) at the new sample and the contact state it was solved at.

        Newton on u = (f_y, f_z): the new tip offset is e_free + (0, g_w u) and its rate
        ė_free + (0, g_v u), with g_w, g_v the tip rows of the FOH input matrix Gamma1. The tip
        kinematics of eqs. (25)-(26) are written out here (model.tip_position is their vectorised
        form, used for the block's truth) because numpy's per-call cost dominates per sample.
        """
        n_dof = self.model.n_dof
        q, qd = x_free[:, :n_dof], x_free[:, n_dof:]
        gamma_q, gamma_qd = gamma1[:n_dof], gamma1[n_dof:]
        qU = q @ self.model.K_geo  # U_L = K_geo (eq. 26), both planes at once
        e_free = np.array([self.model.length_m - 0.5 * np.sum(qU * q), q[0, -2], q[1, -2]])
        ed_free = np.array([-np.sum(qU * qd), qd[0, -2], qd[1, -2]])
        # per plane j, q_j = q_free_j + Gamma1_q u_j and qdot_j = qdot_free_j + Gamma1_qd u_j, so the
        # nozzle-frame tip offset and rate (eq. 25) are affine in u to first order:
        # d e_x / d u_j = -q_j^T U Gamma1_q, d ė_x / d u_j = -(q_j^T U Gamma1_qd + qdot_j^T U Gamma1_q)
        de_du = np.zeros((3, 2))
        de_du[0] = -(qU @ gamma_q)
        de_du[1, 0] = de_du[2, 1] = gamma_q[-2]
        ded_du = np.zeros((3, 2))
        ded_du[0] = -(qU @ gamma_qd + qd @ (self.model.K_geo @ gamma_q))
        ded_du[1, 0] = ded_du[2, 1] = gamma_qd[-2]
        # world tip offset and velocity: o = o0 + T_w u, v = v0 + T_v u
        offset0 = R_wn @ e_free
        velocity0 = root_velocity + omega_skew @ offset0 + R_wn @ ed_free
        transverse = R_wn[:, 1:]
        t_w = R_wn @ de_du
        t_v = R_wn @ ded_du + omega_skew @ t_w
        tip0 = root + offset0
        u = u_guess.copy()
        for _ in range(self.config.newton_iterations):
            state = contact_force(tip0 + t_w @ u, velocity0 + t_v @ u, surface, self.config.contact)
            force_nozzle = state.force_world_N @ R_wn + external
            if not state.in_contact:
                return force_nozzle, state
            d_force_du = state.d_force_d_position @ t_w + state.d_force_d_velocity @ t_v
            (a, b), (c, d) = (transverse.T @ d_force_du - _EYE2).tolist()
            r0, r1 = force_nozzle[1] - u[0], force_nozzle[2] - u[1]
            det = a * d - b * c
            du = np.array([-(d * r0 - b * r1) / det, -(a * r1 - c * r0) / det])  # J du = -residual
            axial = force_nozzle[0] + R_wn[:, 0] @ d_force_du @ du
            u = u + du
            if abs(du[0]) + abs(du[1]) < self._newton_tolerance_N:
                break
        return np.array([axial, u[0], u[1]]), state
