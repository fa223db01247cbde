"""The estimation pipeline over blocks of samples: pure wiring of the estimators, no sockets, no clocks.

One block of F/T samples (with the robot state already interpolated to each sample's time) goes

    tare / holder gravity → [sensor-to-root mapping → full-rate estimators, e.g. the UIO]
    → decimation to the estimation rate → sensor-to-root mapping → [decimated estimators, e.g. quasi-static WLS]
    → alignment to the slowest estimator's lag → contact point (eq. 21) and its filtered rate (eq. 23)
    → surface normal (eq. 30–32) → validity

and comes out as one :class:`PipelineOutput` at the estimation rate. The daemon feeds it from the
devices, ``flexserve reproduce`` and replay feed it from simulations or recordings: the same code.
The first estimator named in the configuration is the *primary*: it drives the contact point and
the normal; the others are computed beside it for comparison.

Columnar throughout: the TCP orientation arrives as quaternions (interpolated per sample by
:class:`~flexserve.core.timesync.PoseInterpolator`), is averaged per window as quaternions and turned
into a matrix and a rotation vector once per window, shared by every estimator and the contact
kinematics. The sensor-to-root mapping is linear, so it is applied to the window means (and to
every sample only for a full-rate estimator).
Estimators are held through :class:`~flexserve.estimation.estimator.Estimator`: typed blocks in
and out. A smoother's estimates trail its inputs (``lag_steps``); everything in one output is
aligned to the largest lag, so each estimate is stamped with the time it describes.

A tare measures the sensor noise besides the bias; with ``noise_from_tare`` the estimators are
rebuilt for it (their per-tick state carried over). :meth:`EstimationPipeline.health` reports it,
the weights in use and whether the tool matches its configuration
(:mod:`flexserve.estimation.consistency`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.core.timesync import PoseSamples
from flexserve.estimation.consistency import ToolConsistency, ToolConsistencyConfig
from flexserve.estimation.contact import ContactKinematics, contact_kinematics, cross
from flexserve.estimation.decimation import FieldDecimator
from flexserve.estimation.estimator import Estimator, RootReactionBlock
from flexserve.estimation.kalman import KalmanConfig, KalmanEstimator
from flexserve.estimation.normal import NormalEstimator, NormalEstimatorConfig
from flexserve.estimation.quasistatic import FORCE_RATE_TIME_S, QuasiStaticEstimator, WrenchNoise
from flexserve.estimation.rate import FilteredRate
from flexserve.estimation.result import DeflectionEstimate
from flexserve.estimation.tare import tare
from flexserve.estimation.uio import DesignMaker, UIOConfig, UnknownInputObserver
from flexserve.model import BeamModel, BeamParameters, ToolMount
from flexserve.model.rotations import continuous_quaternions, quat_from_rotvec, quat_to_matrix

EstimatorName = Literal["quasistatic", "kalman", "uio"]
ESTIMATOR_NAMES = ("quasistatic", "kalman", "uio")
ContactVelocitySource = Literal["differentiated", "reported"]
CONTACT_VELOCITY_SOURCES = ("differentiated", "reported")
GRAVITY_WORLD_MPS2 = np.array([0.0, 0.0, -9.80665])
_IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])  # quaternion (x, y, z, w)
#: A tare whose spread on an axis is below this is a frozen or clipped signal, not noise [N, N·m].
MIN_MEASURED_NOISE = 1e-7


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the pipeline needs; defaults = the paper's nozzle on the default mount.

    ``quasistatic_elements`` / ``kalman_elements``: each estimator's own beam discretisation (the
    UIO's is in ``uio``, N = 1 as in the paper). ``quasistatic_force_rate_time_s``: the time constant
    of the quasi-static estimator's damping correction (None: the static inversion alone,
    :mod:`flexserve.estimation.quasistatic`). ``noise_from_tare``: a tare's measured noise
    replaces ``noise`` in the weights. ``normal_restart_after_s``: a contact after this long without
    one restarts the normal estimate from minus the tool axis.

    ``contact_velocity``: how ṗ_c (eq. 23) is formed. ``"differentiated"`` (default): the filtered
    time derivative of the estimated contact point p_c (eq. 21), over ``contact_velocity_time_s``
    (:mod:`flexserve.estimation.rate`); it contains the deflection rate ė_r, which the
    quasi-static estimate lacks, and does not use the reported TCP speed. ``"reported"``: eq. 24
    term by term with the reported TCP speed and the estimator's own ė_r (zero for the
    quasi-static estimator), as the paper writes it.
    """

    beam: BeamParameters = field(default_factory=BeamParameters)
    mount: ToolMount = field(default_factory=ToolMount)
    sensor_rate_hz: float = 7812.0
    estimation_rate_hz: float = 500.0
    estimators: tuple[EstimatorName, ...] = ("quasistatic",)
    noise: WrenchNoise = field(default_factory=WrenchNoise)
    noise_from_tare: bool = True
    uio: UIOConfig = field(default_factory=UIOConfig)  # its own beam discretisation (N = 1); runs at sensor_rate_hz
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    kalman_elements: int = 2
    quasistatic_elements: int = 2
    quasistatic_force_rate_time_s: float | None = FORCE_RATE_TIME_S
    normal: NormalEstimatorConfig = field(default_factory=NormalEstimatorConfig)
    consistency: ToolConsistencyConfig = field(default_factory=ToolConsistencyConfig)
    contact_force_threshold_N: float = 0.3
    holder_mass_kg: float = 0.0
    holder_com_sensor_m: tuple[float, float, float] = (0.0, 0.0, 0.02)
    max_compression_fraction: float = 0.9
    normal_restart_after_s: float = 0.2
    contact_velocity: ContactVelocitySource = "differentiated"
    contact_velocity_time_s: float = 0.005

    def __post_init__(self) -> None:
        if not self.estimators or not set(self.estimators) <= set(ESTIMATOR_NAMES) or len(set(self.estimators)) != len(self.estimators):
            raise ValueError(f"estimators = {self.estimators!r}: a non-empty list of distinct {', '.join(ESTIMATOR_NAMES)}")
        for name in ("kalman_elements", "quasistatic_elements"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and 1 <= value <= 20):
                raise ValueError(f"{name} = {value!r}: must be an integer in [1, 20]")
        if self.contact_velocity not in CONTACT_VELOCITY_SOURCES:
            raise ValueError(f"contact_velocity = {self.contact_velocity!r}: one of {', '.join(CONTACT_VELOCITY_SOURCES)}")
        for name in ("sensor_rate_hz", "estimation_rate_hz", "contact_force_threshold_N", "contact_velocity_time_s"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} = {getattr(self, name)!r}: must be a finite number > 0")
        if self.estimation_rate_hz > self.sensor_rate_hz:
            raise ValueError(f"estimation_rate_hz = {self.estimation_rate_hz!r}: must not exceed sensor_rate_hz")
        if not (np.isfinite(self.holder_mass_kg) and self.holder_mass_kg >= 0):
            raise ValueError(f"holder_mass_kg = {self.holder_mass_kg!r}: must be >= 0")
        if not 0 < self.max_compression_fraction < 1:
            raise ValueError(f"max_compression_fraction = {self.max_compression_fraction!r}: must be in (0, 1)")


@dataclass(frozen=True)
class SensorBlock:
    """n raw F/T samples: times [s] (any monotonic epoch), wrench (n, 6) sensor frame, the sensor's status
    words (n,) and whether each sample is saturated (n,) bool (the device layer knows which bits say so)."""

    time_s: np.ndarray
    wrench_sensor: np.ndarray
    status: np.ndarray
    saturated: np.ndarray


@dataclass(frozen=True)
class RobotBlock:
    """The TCP at each F/T sample time, base frame: position (n, 3) [m], orientation as unit
    quaternions (n, 4) (x, y, z, w), twist (n, 6) as UR reports it (linear [m/s], angular [rad/s])
    and stale (n,) flags. Quaternions, because the pose interpolation and the window means work on
    them; :meth:`from_pose` takes UR's (position, rotation vector) poses."""

    position_m: np.ndarray
    quaternion: np.ndarray
    tcp_speed: np.ndarray
    stale: np.ndarray

    @classmethod
    def from_pose(cls, tcp_pose: np.ndarray, tcp_speed: np.ndarray, stale: np.ndarray) -> RobotBlock:
        """From UR poses (n, 6) (position, rotation vector), twists (n, 6) and stale flags (n,)."""
        pose = np.asarray(tcp_pose, float)
        return cls(pose[:, :3], quat_from_rotvec(pose[:, 3:]), np.asarray(tcp_speed, float), np.asarray(stale, bool))

    @property
    def finite(self) -> np.ndarray:
        """(n,) bool: the row's position and orientation are finite (a sum of finite numbers is finite)."""
        return np.isfinite(np.sum(self.position_m, axis=1) + np.sum(self.quaternion, axis=1))

    @classmethod
    def from_samples(cls, poses: PoseSamples) -> RobotBlock:
        """From interpolated robot states; rows the interpolation could not make (not valid) are stale."""
        return cls(poses.position_base, poses.quaternion_base,
                   np.hstack([poses.linear_velocity_base, poses.angular_velocity_base]), ~poses.valid)


@dataclass(frozen=True)
class PipelineOutput:
    """k estimates at the estimation rate (k may be 0), all describing the times ``time_s``."""

    time_s: np.ndarray  # (k,)
    tcp_pose: np.ndarray  # (k, 6)
    estimates: dict[str, DeflectionEstimate]  # by estimator name
    primary: str
    tip_nozzle_m: np.ndarray  # (k, 3) e_r of the primary estimate (eq. 22)
    contact: ContactKinematics  # of the primary estimate
    normal_world: np.ndarray  # (k, 3)
    in_contact: np.ndarray  # (k,) bool
    valid: np.ndarray  # (k,) bool
    invalid_reason: tuple[str, ...]  # (k,) "" where valid
    status: np.ndarray  # (k,) OR of the sensor status bits over each window

    @property
    def n_samples(self) -> int:
        return int(self.time_s.shape[0])


@dataclass(frozen=True)
class EstimatorHealth:
    """What the estimators currently assume and whether the data agree (for the daemon's status key).

    measured_noise_std: (6,) 1 sigma per axis of the last tare (Fx Fy Fz [N], Tx Ty Tz [N·m]); NaN
    before any. weights_noise: the noise the estimators' weights are made for (the tare's, or the
    configured one). predicted_force_std_N: the primary's 1-sigma tip-force noise per plane at p = 0.
    tool_residual_ratio: the WLS residual over the sensor noise (~1 when the tool matches; NaN
    without loaded data). measured_lever_arm_m / configured_lever_arm_m: the root moment per newton
    of tip force, measured and from the configured tool. tool_mismatch: the evidence says the tool
    does not match its configuration. note: one sentence with the numbers when
    something is wrong (tool mismatch, a frozen tare window), else "".
    """

    measured_noise_std: tuple[float, float, float, float, float, float]
    weights_noise: WrenchNoise
    predicted_force_std_N: float
    tool_residual_ratio: float
    measured_lever_arm_m: float
    configured_lever_arm_m: float
    tool_mismatch: bool
    note: str


class _Align:
    """Delays a stream of row blocks so that it lines up with a slower one: drops the first ``drop``
    rows (they describe times before the stream began) and holds back the newest ``hold``."""

    def __init__(self, drop: int, hold: int) -> None:
        self._drop, self._hold = drop, hold
        self._pending: dict[str, np.ndarray] | None = None

    @property
    def passthrough(self) -> bool:
        """True once rows go through unchanged (nothing left to drop, nothing held)."""
        return not (self._drop or self._hold)

    def push(self, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self._drop:
            dropped = min(self._drop, len(next(iter(rows.values()))))
            rows = {name: value[dropped:] for name, value in rows.items()}
            self._drop -= dropped
        if not self._hold:
            return rows
        joined = rows if self._pending is None else {n: np.concatenate([self._pending[n], v]) for n, v in rows.items()}
        ready = max(0, len(next(iter(joined.values()))) - self._hold)
        self._pending = {name: value[ready:] for name, value in joined.items()}
        return {name: value[:ready] for name, value in joined.items()}


class EstimationPipeline:
    """Stateful wiring of the pure estimators; feed consecutive blocks with :meth:`process`."""

    def __init__(self, config: PipelineConfig = PipelineConfig(), uio_design: DesignMaker | None = None) -> None:
        """``uio_design`` makes the UIO's design at one axial force (None: :func:`design_uio` itself; or a store of its results)."""
        self.config = config
        self._uio_design = uio_design
        self.model = BeamModel(replace(config.beam, n_elements=config.quasistatic_elements))
        self._window = FieldDecimator(config.sensor_rate_hz, config.estimation_rate_hz)
        self.noise = config.noise
        self.measured_noise_std = np.full(6, np.nan)
        self._tare_note = ""
        self._estimators: dict[str, Estimator] = {name: self._build(name, config.noise) for name in config.estimators}
        self._force_noise_memo: tuple[Estimator, float, float] | None = None  # see predicted_force_noise_N
        self._full_rate = {name: FieldDecimator(config.sensor_rate_hz, config.estimation_rate_hz)
                           for name in config.estimators if name == "uio"}
        self.models = {name: e.model for name, e in self._estimators.items()}
        self._wls = self._estimators.get("quasistatic") or self._build("quasistatic", config.noise)
        self._consistency = ToolConsistency(self._wls, config.beam.length_m, 1.0 / config.estimation_rate_hz, config.consistency)
        lag = max(e.lag_steps for e in self._estimators.values())
        self._aligners = {name: _Align(e.lag_steps, lag - e.lag_steps) for name, e in self._estimators.items()}
        self._window_align = _Align(0, lag)
        self._compression_limit_N = config.max_compression_fraction * self.model.buckling_load_N()
        self.normal_estimator = NormalEstimator(config.normal)
        self._contact_rate = FilteredRate(config.contact_velocity_time_s, 1.0 / config.estimation_rate_hz)
        self.bias = np.zeros(6)
        # (3, 6): a force in the TCP frame (row) -> the wrench it applies at the sensor through the
        # holder's centre of mass: f_s = R_tcp_sensor^T f, tau_s = c x f_s (rows: f_s^T [c]x^T, and
        # [c]x^T = the rows c x e_j)
        r_tcp_sensor = config.mount.R_tcp_sensor
        self._holder_wrench_map = np.hstack([r_tcp_sensor, r_tcp_sensor @ cross(np.asarray(config.holder_com_sensor_m, float), np.eye(3))])
        self._samples_out_of_contact = np.inf
        self._last_quat: np.ndarray | None = None

    def _build(self, name: str, noise: WrenchNoise) -> Estimator:
        c = self.config
        per_estimate = self._window.samples_per_output
        if name == "quasistatic":
            return QuasiStaticEstimator(self.model, c.mount, noise, per_estimate, c.max_compression_fraction,
                                        c.quasistatic_force_rate_time_s, c.estimation_rate_hz)
        if name == "kalman":
            model = BeamModel(replace(c.beam, n_elements=c.kalman_elements))
            return KalmanEstimator(model, c.mount, noise, c.estimation_rate_hz, per_estimate, c.kalman)
        return UnknownInputObserver(replace(c.uio, sample_rate_hz=c.sensor_rate_hz), c.beam, self._uio_design)  # noise-independent

    # --- commands -------------------------------------------------------------------------------
    def tare(self, sensor: SensorBlock, robot: RobotBlock) -> None:
        """Take the bias from a force-free block (mean reading minus the holder's weight in that pose)
        and its noise (the spread about it); with ``noise_from_tare`` the estimators' weights follow.

        It applies from the next sample on (the estimation window open at that moment mixes both).
        The readings step by the change of bias, so the quasi-static estimator's force rate restarts.
        """
        measured = tare(np.asarray(sensor.wrench_sensor) - self._holder_wrench(np.asarray(robot.quaternion)))
        self.bias = measured.bias
        self.measured_noise_std = measured.noise_std
        frozen = measured.noise_std < MIN_MEASURED_NOISE
        if frozen.any():
            axes = ", ".join(np.array(["Fx", "Fy", "Fz", "Tx", "Ty", "Tz"])[frozen])
            self._tare_note = (f"the tare window did not vary on {axes} (a frozen or clipped signal): "
                               "the configured noise stays in the weights")
        else:
            self._tare_note = ""
            if self.config.noise_from_tare:
                self.set_noise(WrenchNoise.measured(measured.noise_std))
        quasi_static = self._estimators.get("quasistatic")
        if isinstance(quasi_static, QuasiStaticEstimator):
            quasi_static.restart_rate()

    def set_noise(self, noise: WrenchNoise) -> None:
        """Rebuild the noise-weighted estimators for ``noise``, keeping their per-tick state."""
        self.noise = noise
        for name, old in self._estimators.items():
            if name == "uio":
                continue
            new = self._build(name, noise)
            new.state = old.state
            self._estimators[name] = new
        self._wls = self._estimators.get("quasistatic") or self._build("quasistatic", noise)
        self._consistency.wls = self._wls

    def prepare_uio(self, p_N: float) -> None:
        """Make the UIO's design for axial force ``p_N`` now (each takes ~0.1 s; do it before streaming)."""
        uio = self._estimators.get("uio")
        if uio is not None:
            uio.design(p_N)

    def predicted_force_noise_N(self, p_N: float = 0.0) -> float:
        """1-sigma noise of the primary tip-force estimate per plane (NaN for the UIO, which has no model of it).

        A constant of the estimator (its weights are fixed until :meth:`set_noise` builds a new one),
        so the last answer is kept: the status asks for it every period."""
        primary = self._estimators[self.config.estimators[0]]
        if not hasattr(primary, "predicted_noise"):
            return float("nan")
        memo = self._force_noise_memo
        if memo is None or memo[0] is not primary or memo[1] != p_N:
            memo = self._force_noise_memo = (primary, p_N, float(primary.predicted_noise(np.array([p_N])).tip_force_std_N.max()))
        return memo[2]

    def health(self) -> EstimatorHealth:
        """The noise measured and in use, and the tool-consistency evidence (see :class:`EstimatorHealth`)."""
        evidence = self._consistency.evidence()
        return EstimatorHealth(
            measured_noise_std=tuple(float(v) for v in self.measured_noise_std),
            weights_noise=self.noise,
            predicted_force_std_N=self.predicted_force_noise_N(),
            tool_residual_ratio=evidence.residual_ratio,
            measured_lever_arm_m=evidence.measured_lever_arm_m,
            configured_lever_arm_m=evidence.configured_lever_arm_m,
            tool_mismatch=bool(evidence.note),  # the evidence speaks only when the tool does not match
            note=" ".join(n for n in (evidence.note, self._tare_note) if n),
        )

    def samples_until_next_estimate(self) -> int:
        """F/T samples still needed to close the open estimation window (the daemon waits for them)."""
        return self._window.decimator.samples_to_close()

    def reset_normal(self) -> None:
        """Forget the normal estimate; it restarts from minus the tool axis at the next sample."""
        self._samples_out_of_contact = np.inf

    def set_normal_gains(self, config: NormalEstimatorConfig) -> None:
        """Replace γ1, γ2, β (and the other law settings) at run time, keeping the current estimate."""
        self.normal_estimator.config = config

    # --- the path of one block ------------------------------------------------------------------
    def _holder_wrench(self, quaternion_world_tcp: np.ndarray) -> np.ndarray | float:
        """Wrench (n, 6) the holder's weight applies to the sensor, in the sensor frame (0.0 without a holder mass)."""
        if self.config.holder_mass_kg == 0.0:
            return 0.0
        # the weight m g in the TCP frame, as rows: (R_world_tcp^T m g)^T = m g^T R_world_tcp
        weight_tcp = (self.config.holder_mass_kg * GRAVITY_WORLD_MPS2) @ quat_to_matrix(quaternion_world_tcp)
        return weight_tcp @ self._holder_wrench_map

    def process(self, sensor: SensorBlock, robot: RobotBlock) -> PipelineOutput:
        config = self.config
        position = np.asarray(robot.position_m, dtype=float)
        finite_pose = robot.finite
        quat = continuous_quaternions(np.where(finite_pose[:, None], robot.quaternion, _IDENTITY), self._last_quat)
        if len(quat):
            self._last_quat = quat[-1]
        wrench = sensor.wrench_sensor - self.bias - self._holder_wrench(quat)
        finite = np.isfinite(wrench).all(axis=1) & finite_pose
        wrench = np.where(finite[:, None], wrench, 0.0)
        saturated = np.asarray(sensor.saturated, bool)
        fields = {"wrench": wrench, "position_m": np.where(finite_pose[:, None], position, 0.0), "quaternion": quat,
                  "tcp_speed": np.asarray(robot.tcp_speed, float), "stale": np.asarray(robot.stale, bool),
                  "non_finite": ~finite, "saturated": saturated}
        window = self._window.process(fields, flags=np.asarray(sensor.status).astype(np.int64), times=sensor.time_s)
        w = window.means
        non_finite, saturated_w = w["non_finite"] > 0, w["saturated"] > 0
        usable = ~(non_finite | saturated_w)
        # the mapping to the root is linear: of the window mean, it is the mean of the samples' (eq. 14 inputs)
        root_reaction_w, axial_force_w = config.mount.wrench_to_root(w["wrench"][:, :3], w["wrench"][:, 3:])
        inputs = RootReactionBlock(np.where(non_finite[:, None, None], 0.0, root_reaction_w),
                                   np.where(non_finite, 0.0, axial_force_w), usable)
        self._consistency.update(inputs)

        estimates: dict[str, DeflectionEstimate] = {}
        for name, estimator in self._estimators.items():
            if name in self._full_rate:
                root_reaction, axial_force = config.mount.wrench_to_root(wrench[:, :3], wrench[:, 3:])
                full = estimator.estimate(RootReactionBlock(root_reaction, axial_force, finite & ~saturated))
                means = self._full_rate[name].process(full.fields()).means
                estimate = DeflectionEstimate(**means)
            else:
                estimate = estimator.estimate(inputs)
            aligner = self._aligners[name]
            estimates[name] = estimate if aligner.passthrough else DeflectionEstimate(**aligner.push(estimate.fields()))
        status, times = window.block.flags, window.block.times  # both given to the decimator
        aligned = self._window_align.push({"time_s": times, "position_m": w["position_m"], "quaternion": w["quaternion"],
                                           "tcp_speed": w["tcp_speed"], "stale": w["stale"] > 0, "non_finite": non_finite,
                                           "saturated": saturated_w, "axial_force_N": inputs.axial_force_N, "status": status})
        k = aligned["time_s"].shape[0]
        if k:
            window_rotation = Rotation.from_quat(aligned["quaternion"])  # normalised by scipy: the chordal mean
            rotation_k, rotvec_k = window_rotation.as_matrix(), window_rotation.as_rotvec()
        else:
            rotation_k, rotvec_k = np.zeros((0, 3, 3)), np.zeros((0, 3))
        tcp_pose = np.hstack([aligned["position_m"], rotvec_k])
        primary_name = config.estimators[0]
        primary, primary_model = estimates[primary_name], self.models[primary_name]
        contact = contact_kinematics(primary_model, config.mount, tcp_pose, aligned["tcp_speed"], primary, rotation_k)
        force_magnitude = np.sqrt(primary.axial_force_N ** 2 + np.vecdot(primary.tip_force_N, primary.tip_force_N))
        in_contact = force_magnitude > config.contact_force_threshold_N
        conditions = [aligned["saturated"], aligned["non_finite"], aligned["stale"], aligned["axial_force_N"] > self._compression_limit_N]
        valid = ~np.logical_or.reduce(conditions)
        reasons = np.full(k, "") if valid.all() else np.select(
            conditions, ["sensor saturated", "non-finite input", "robot stream stale", "axial force near buckling"], "")
        adapt = in_contact & valid
        if config.contact_velocity == "differentiated":
            contact, ready = self._differentiated(contact, aligned["time_s"], ~valid)
            adapt &= ready
        normals = self._normals(contact, adapt)
        return PipelineOutput(
            time_s=aligned["time_s"], tcp_pose=tcp_pose, estimates=estimates, primary=primary_name,
            tip_nozzle_m=contact.tip_nozzle_m,
            contact=contact, normal_world=normals, in_contact=in_contact, valid=valid,
            invalid_reason=tuple(reasons.tolist()), status=aligned["status"],
        )

    def _differentiated(self, contact: ContactKinematics, time_s: np.ndarray, restart: np.ndarray
                        ) -> tuple[ContactKinematics, np.ndarray]:
        """ṗ_c as the filtered rate of p_c (eq. 23 = d/dt of eq. 21), and where it is ready (n,).

        Where the tip sticks (that rate below the normal law's sliding bar) while the tool is dragged
        (eq. 24 with the reported TCP speed and no deflection rate above it), the dragged direction
        is kept: the static friction opposes it, so f × ṗ_c stays tangent (eq. 29) and the law
        keeps adapting. Without it a tip caught in a concave crease under a wrong estimate froze the
        estimate, and the force controller pressed along it into the crease.
        """
        velocity, ready = self._contact_rate.update(time_s, contact.point_m, restart)
        bar_sq = self.config.normal.min_sliding_speed_mps ** 2
        dragged = contact.velocity_mps
        stuck = (np.vecdot(velocity, velocity) < bar_sq) & (np.vecdot(dragged, dragged) >= bar_sq)
        return replace(contact, velocity_mps=np.where(stuck[:, None], dragged, velocity)), ready

    def _normals(self, contact: ContactKinematics, adapt: np.ndarray) -> np.ndarray:
        """Run the normal law; restart it from minus the tool axis when a new contact begins (E8).

        A contact is new after ``normal_restart_after_s`` without contact (or after a reset), so a
        flicker of the contact flag does not throw the estimate away.
        """
        k = adapt.shape[0]
        restart_samples = self.config.normal_restart_after_s * self.config.estimation_rate_hz
        dt = 1.0 / self.config.estimation_rate_hz
        out = np.empty((k, 3))

        def run(start: int, stop: int) -> None:
            out[start:stop] = self.normal_estimator.update(
                contact.velocity_mps[start:stop], contact.force_N[start:stop], adapt[start:stop], dt
            )

        gap, start = self._samples_out_of_contact, 0  # samples out of contact before the current one
        for index, adapting in enumerate(adapt.tolist()):
            if adapting and gap >= restart_samples:  # a new contact
                if index > start:
                    run(start, index)
                self.normal_estimator.reset(-contact.nozzle_axis[index])
                start = index
            gap = 0 if adapting else gap + 1
        if k > start:
            run(start, k)
        self._samples_out_of_contact = gap
        return out
