"""The estimation pipeline over blocks of samples: pure wiring of the estimators, no sockets, no clocks.

One block of F/T samples (with the robot state already interpolated to each sample's time) goes

    tare / holder gravity → sensor-to-root mapping → [full-rate estimators, e.g. the UIO]
    → decimation to the estimation rate → [decimated estimators, e.g. quasi-static WLS]
    → contact point and velocity (eq. 21–25) → surface normal (eq. 30–32) → validity

and comes out as one :class:`PipelineOutput` at the estimation rate. The daemon feeds it from the
devices, ``flexserve reproduce`` and replay feed it from simulations or recordings: the same code.
The first estimator named in the configuration is the *primary*: it drives the contact point and
the normal; the others are computed beside it for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.estimation.contact import ContactKinematics, contact_kinematics
from flexserve.estimation.decimation import Decimator
from flexserve.estimation.kalman import KalmanConfig, KalmanEstimator
from flexserve.estimation.normal import NormalEstimator, NormalEstimatorConfig
from flexserve.estimation.quasistatic import QuasiStaticEstimator, WrenchNoise
from flexserve.estimation.result import DeflectionEstimate
from flexserve.estimation.tare import tare
from flexserve.estimation.uio import UIOConfig, UnknownInputObserver
from flexserve.model import BeamModel, BeamParameters, ToolMount

EstimatorName = Literal["quasistatic", "kalman", "uio"]
ESTIMATOR_NAMES = ("quasistatic", "kalman", "uio")
GRAVITY_WORLD_MPS2 = np.array([0.0, 0.0, -9.80665])


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the pipeline needs; defaults = the paper's nozzle on the default mount."""

    beam: BeamParameters = field(default_factory=BeamParameters)
    mount: ToolMount = field(default_factory=ToolMount)
    sensor_rate_hz: float = 7812.0
    estimation_rate_hz: float = 500.0
    estimators: tuple[EstimatorName, ...] = ("quasistatic",)
    noise: WrenchNoise = field(default_factory=WrenchNoise)
    uio: UIOConfig = field(default_factory=UIOConfig)  # its own beam discretisation (N = 1); runs at sensor_rate_hz
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    kalman_elements: int = 5  # the Kalman filter's own beam discretisation
    normal: NormalEstimatorConfig = field(default_factory=NormalEstimatorConfig)
    contact_force_threshold_N: float = 0.3
    holder_mass_kg: float = 0.0
    holder_com_sensor_m: tuple[float, float, float] = (0.0, 0.0, 0.02)
    max_compression_fraction: float = 0.9
    normal_restart_after_s: float = 0.2

    def __post_init__(self) -> None:
        if not self.estimators or not set(self.estimators) <= set(ESTIMATOR_NAMES) or len(set(self.estimators)) != len(self.estimators):
            raise ValueError(f"estimators = {self.estimators!r}: a non-empty list of distinct {', '.join(ESTIMATOR_NAMES)}")
        if not (isinstance(self.kalman_elements, int) and 1 <= self.kalman_elements <= 20):
            raise ValueError(f"kalman_elements = {self.kalman_elements!r}: must be an integer in [1, 20]")
        for name in ("sensor_rate_hz", "estimation_rate_hz", "contact_force_threshold_N"):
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
    """The TCP at each F/T sample time: pose (n, 6) and speed (n, 6) as UR reports them, stale (n,) flags."""

    tcp_pose: np.ndarray
    tcp_speed: np.ndarray
    stale: np.ndarray


@dataclass(frozen=True)
class PipelineOutput:
    """k estimates at the estimation rate (k may be 0)."""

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


class EstimationPipeline:
    """Stateful wiring of the pure estimators; feed consecutive blocks with :meth:`process`."""

    def __init__(self, config: PipelineConfig = PipelineConfig()) -> None:
        self.config = config
        self.model = BeamModel(config.beam)
        self._decimator = Decimator(config.sensor_rate_hz, config.estimation_rate_hz)
        per_estimate = self._decimator.samples_per_output
        # estimators at the estimation rate: name -> (their beam model, estimate(Q_m, p))
        self._decimated: dict[str, tuple[BeamModel, object]] = {}
        self._wls = None
        if "quasistatic" in config.estimators:
            self._wls = QuasiStaticEstimator(self.model, config.mount, config.noise, per_estimate, config.max_compression_fraction)
            self._decimated["quasistatic"] = (self.model, self._wls.estimate)
        if "kalman" in config.estimators:
            model = BeamModel(replace(config.beam, n_elements=config.kalman_elements))
            kalman = KalmanEstimator(model, config.mount, config.noise, config.estimation_rate_hz, per_estimate, config.kalman)
            self._decimated["kalman"] = (model, kalman.estimate)
        self._uio = (
            UnknownInputObserver(replace(config.uio, sample_rate_hz=config.sensor_rate_hz), config.beam)
            if "uio" in config.estimators
            else None
        )
        self._compression_limit_N = config.max_compression_fraction * self.model.buckling_load_N()
        self.models = {name: model for name, (model, _) in self._decimated.items()}
        if self._uio is not None:
            self.models["uio"] = self._uio.model
        self.normal_estimator = NormalEstimator(config.normal)
        self.bias = np.zeros(6)
        self._tare_gravity = np.zeros(6)
        self._samples_out_of_contact = np.inf

    # --- commands -------------------------------------------------------------------------------
    def tare(self, sensor: SensorBlock, robot: RobotBlock) -> None:
        """Take the bias from a force-free block: mean reading minus the holder's weight in that pose.

        It applies from the next sample on (the estimation window open at that moment mixes both).
        """
        self.bias = tare(sensor.wrench_sensor).bias - self._holder_wrench(robot.tcp_pose).mean(axis=0)

    def prepare_uio(self, p_N: float) -> None:
        """Make the UIO's design for axial force ``p_N`` now (each takes ~0.1 s; do it before streaming)."""
        if self._uio is not None:
            self._uio.design(p_N)

    def predicted_force_noise_N(self, p_N: float = 0.0) -> float:
        """1-sigma noise of the primary (quasi-static) tip-force estimate per plane, from its weights."""
        if self._wls is None:
            return float("nan")
        return float(self._wls.predicted_noise(np.array([p_N])).tip_force_std_N.max())

    def reset_normal(self) -> None:
        """Forget the normal estimate; it restarts from minus the tool axis at the next sample."""
        self._samples_out_of_contact = np.inf

    def set_normal_gains(self, config: NormalEstimatorConfig) -> None:
        """Replace γ1, γ2, β (and the other law settings) at run time, keeping the current estimate."""
        self.normal_estimator.config = config

    # --- the path of one block ------------------------------------------------------------------
    def _holder_wrench(self, tcp_pose: np.ndarray) -> np.ndarray:
        """Wrench (n, 6) the holder's weight applies to the sensor, in the sensor frame."""
        if self.config.holder_mass_kg == 0.0:
            return np.zeros((np.shape(tcp_pose)[0], 6))
        r_world_sensor = Rotation.from_rotvec(tcp_pose[:, 3:]).as_matrix() @ self.config.mount.R_tcp_sensor
        force = self.config.holder_mass_kg * np.einsum("nji,j->ni", r_world_sensor, GRAVITY_WORLD_MPS2)
        return np.hstack([force, np.cross(np.asarray(self.config.holder_com_sensor_m), force)])

    def process(self, sensor: SensorBlock, robot: RobotBlock) -> PipelineOutput:
        config = self.config
        n = sensor.time_s.shape[0]
        wrench = sensor.wrench_sensor - self.bias - self._holder_wrench(robot.tcp_pose)
        root_reaction, axial_force = config.mount.wrench_to_root(wrench[:, :3], wrench[:, 3:])
        finite = np.isfinite(wrench).all(axis=1) & np.isfinite(robot.tcp_pose).all(axis=1)
        columns = [root_reaction.reshape(n, 4), axial_force[:, None], robot.tcp_pose[:, :3],
                   Rotation.from_rotvec(robot.tcp_pose[:, 3:]).as_matrix().reshape(n, 9), robot.tcp_speed,
                   robot.stale[:, None].astype(float), (~finite)[:, None].astype(float),
                   np.asarray(sensor.saturated, bool)[:, None].astype(float)]
        full_rate: dict[str, DeflectionEstimate] = {}
        if self._uio is not None:
            full_rate["uio"] = self._uio.update(np.where(finite[:, None, None], root_reaction, 0.0), np.where(finite, axial_force, 0.0))
            e = full_rate["uio"]
            columns += [e.q.reshape(n, -1), e.qdot.reshape(n, -1), e.tip_force_N]
        block = self._decimator.process(np.hstack(columns), flags=sensor.status.astype(np.int64), times=sensor.time_s)
        k = block.n_windows
        v = block.values
        q_m, p = v[:, :4].reshape(k, 2, 2), v[:, 4]
        tcp_pose = np.hstack([v[:, 5:8], Rotation.from_matrix(v[:, 8:17].reshape(k, 3, 3)).as_rotvec()]) if k else np.zeros((0, 6))
        tcp_speed, stale, non_finite, saturated = v[:, 17:23], v[:, 23] > 0, v[:, 24] > 0, v[:, 25] > 0
        estimates: dict[str, DeflectionEstimate] = {}
        q_m, p_clean = np.where(non_finite[:, None, None], 0.0, q_m), np.where(non_finite, 0.0, p)
        for name in config.estimators:
            if name == "uio":
                estimates[name] = self._decimated_uio(v[:, 26:], p)
            else:
                estimates[name] = self._decimated[name][1](q_m, p_clean)
        primary = estimates[config.estimators[0]]
        primary_model = self.models[config.estimators[0]]
        contact = contact_kinematics(primary_model, config.mount, tcp_pose, tcp_speed, primary)
        force_magnitude = np.linalg.norm(np.column_stack([primary.axial_force_N, primary.tip_force_N]), axis=1)
        in_contact = force_magnitude > config.contact_force_threshold_N
        status = block.flags if block.flags is not None else np.zeros(k, np.int64)
        reasons = self._invalid_reasons(saturated, stale, non_finite, p)
        valid = np.array([r == "" for r in reasons], dtype=bool)
        normals = self._normals(contact, in_contact & valid)
        return PipelineOutput(
            time_s=block.times if block.times is not None else np.zeros(k),
            tcp_pose=tcp_pose, estimates=estimates, primary=config.estimators[0],
            tip_nozzle_m=primary_model.tip_position(primary.q[:, 0], primary.q[:, 1]),
            contact=contact, normal_world=normals, in_contact=in_contact, valid=valid,
            invalid_reason=reasons, status=status,
        )

    def _decimated_uio(self, columns: np.ndarray, p: np.ndarray) -> DeflectionEstimate:
        k, n_dof = columns.shape[0], self._uio.model.n_dof
        q = columns[:, : 2 * n_dof].reshape(k, 2, n_dof)
        qdot = columns[:, 2 * n_dof : 4 * n_dof].reshape(k, 2, n_dof)
        return DeflectionEstimate(q=q, qdot=qdot, tip_deflection_m=q[:, :, -2], tip_force_N=columns[:, 4 * n_dof :], axial_force_N=p)

    def _invalid_reasons(self, saturated: np.ndarray, stale: np.ndarray, non_finite: np.ndarray, p: np.ndarray) -> tuple[str, ...]:
        limit = self._compression_limit_N
        reasons = []
        for saturated, is_stale, bad, axial in zip(saturated, stale, non_finite, p):
            reasons.append(
                "sensor saturated" if saturated
                else "non-finite input" if bad
                else "robot stream stale" if is_stale
                else "axial force near buckling" if axial > limit
                else ""
            )
        return tuple(reasons)

    def _normals(self, contact: ContactKinematics, adapt: np.ndarray) -> np.ndarray:
        """Run the normal law; restart it from minus the tool axis when a new contact begins (E8).

        A contact is new after ``normal_restart_after_s`` without contact (or after a reset), so a
        flicker of the contact flag does not throw the estimate away.
        """
        k = adapt.shape[0]
        restart_samples = self.config.normal_restart_after_s * self.config.estimation_rate_hz
        onsets = []
        for i in range(k):
            if adapt[i]:
                if self._samples_out_of_contact >= restart_samples:
                    onsets.append(i)
                self._samples_out_of_contact = 0
            else:
                self._samples_out_of_contact += 1
        out = np.empty((k, 3))
        dt = 1.0 / self.config.estimation_rate_hz
        for start, stop in zip([0] + onsets, onsets + [k]):
            if start in onsets:
                self.normal_estimator.reset(-contact.nozzle_axis[start])
            if stop > start:
                out[start:stop] = self.normal_estimator.update(
                    contact.velocity_mps[start:stop], contact.force_N[start:stop], adapt[start:stop], dt
                )
        return out
