"""The daemon's per-block work after the device clocks, as one object without I/O: replay runs exactly this.

:class:`flexserve.daemon.service.Daemon` reads the devices and maps their counters to host time
(:mod:`flexserve.core.timesync`); then, for every F/T block, this step interpolates the robot pose
at the sample times, tares or runs the pipeline, and evaluates the known surface's reference normal
under the contact point. :mod:`flexserve.bus.messages` turns its output into bus messages. Replay
(:mod:`flexserve.record.replay`) feeds it recorded blocks, so a recording replayed gives the
estimates the live daemon published (tests/record). It holds no sockets and reads no clock:
stamps come in as arguments.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from flexserve.core.pipeline import (
    EstimationPipeline,
    PipelineConfig,
    PipelineOutput,
    RobotBlock,
    SensorBlock,
)
from flexserve.core.timesync import PoseInterpolator
from flexserve.estimation.surfaces import MembraneSurface, PlaneSurface
from flexserve.estimation.uio import DesignMaker

TARE_WINDOW_S = 0.2  # force-free data averaged by cmd/tare (as the daemon)


@dataclass(frozen=True)
class StepConfig:
    """What the step needs besides the pipeline's own configuration.

    ``surface`` is the known part under the tool (None on an unknown one), ``surface_name`` its name
    in messages; ``robot_stale_after_s`` bounds both a missing and a late robot state [s];
    ``tare_at_start_s`` of force-free data is averaged into the bias first (0 = no tare at start).
    """

    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    surface: MembraneSurface | PlaneSurface | None = None
    surface_name: str = "none"
    robot_stale_after_s: float = 0.05
    tare_at_start_s: float = 0.3
    uio_p_grid_step_N: float = 0.25
    uio_p_max_N: float = 5.0


@dataclass
class _Tare:
    remaining_s: float
    wrench: list[np.ndarray] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    quaternions: list[np.ndarray] = field(default_factory=list)


@dataclass(frozen=True)
class TareOutcome:
    """A tare that finished (ok) or found no usable samples and starts over (not ok); ``note`` says which."""

    ok: bool
    note: str


@dataclass(frozen=True)
class StepOutput:
    """What one F/T block gave: the pipeline output (None while taring), the window stamps and
    their nearest ft_sequence, whether the robot pose was stale, and a tare outcome if any."""

    pipeline: PipelineOutput | None
    window_ns: np.ndarray
    window_ft_sequence: np.ndarray
    robot_stale: bool
    tare: TareOutcome | None = None
    reference_normal_world: np.ndarray | None = None  # (3,) under the newest contact point, on a known surface


class EstimationStep:
    """Robot states and F/T blocks (host-time stamped) in, pipeline outputs and messages out."""

    def __init__(self, config: StepConfig, uio_design: DesignMaker | None = None) -> None:
        """``uio_design``: see :class:`EstimationPipeline` (the daemon and replay pass their design store)."""
        self.config = config
        self.pipeline = EstimationPipeline(config.pipeline, uio_design)
        self.surface = config.surface
        stale_s = config.robot_stale_after_s  # one bound for a missing and a late robot state
        self.poses = PoseInterpolator(max_gap_s=stale_s, max_extrapolation_s=stale_s)
        start = config.tare_at_start_s
        self._tare: _Tare | None = _Tare(start) if start > 0 else None

    def prepare(self, stop: threading.Event | None = None) -> None:
        """The UIO's designs over the configured axial-force range (slow; before streaming). Returns
        early once ``stop`` is set; designs not made now are made when first needed."""
        c = self.config
        if "uio" in c.pipeline.estimators:
            for p in np.arange(-1.0, c.uio_p_max_N + 1e-9, c.uio_p_grid_step_N):
                if stop is not None and stop.is_set():
                    return
                self.pipeline.prepare_uio(float(p))

    @property
    def taring(self) -> bool:
        return self._tare is not None

    @property
    def tare_remaining_s(self) -> float:
        """Sensor time still to collect before the tare in progress completes (0 when none) [s]."""
        return 0.0 if self._tare is None else max(self._tare.remaining_s, 0.0)

    def start_tare(self, duration_s: float = TARE_WINDOW_S) -> None:
        """Average the next ``duration_s`` of F/T samples into the bias (the tool must touch nothing)."""
        self._tare = _Tare(duration_s)

    def add_robot_states(self, sample_ns: np.ndarray, tcp_pose: np.ndarray, tcp_speed: np.ndarray) -> None:
        """RTDE states at host times [epoch ns] (ControllerClock), in arrival order."""
        self.poses.add(sample_ns, tcp_pose, tcp_speed)

    def process(self, sample_ns: np.ndarray, wrench_sensor: np.ndarray, status: np.ndarray, saturated: np.ndarray,
                ft_sequence: np.ndarray) -> StepOutput:
        """One F/T block at host times ``sample_ns`` [epoch ns] (RdtClock): tare or estimate.

        ``status`` are the sensor's status words, ``saturated`` (n,) bool which of them report saturation.
        """
        poses = self.poses.interpolate(sample_ns)
        robot_stale = not bool(poses.valid.all())
        robot = RobotBlock.from_samples(poses)
        sensor = SensorBlock(sample_ns * 1e-9, np.asarray(wrench_sensor), np.asarray(status), np.asarray(saturated, bool))
        none = np.zeros(0, np.int64)
        if self._tare is not None:
            return StepOutput(None, none, none.astype(np.uint32), robot_stale, self._collect_tare(sensor, robot))
        out = self.pipeline.process(sensor, robot)
        window_ns = np.rint(out.time_s * 1e9).astype(np.int64)
        nearest = np.minimum(np.searchsorted(sample_ns, window_ns), len(sample_ns) - 1)  # np.clip's wrapper costs more
        reference = None
        if self.surface is not None and out.n_samples and out.in_contact[-1]:
            x, y = out.contact.point_m[-1, :2]
            reference = np.asarray(self.surface.normal(np.array([x]), np.array([y])), float).reshape(3)
        return StepOutput(out, window_ns, np.asarray(ft_sequence)[nearest], robot_stale, reference_normal_world=reference)

    def _collect_tare(self, sensor: SensorBlock, robot: RobotBlock) -> TareOutcome | None:
        tare = self._tare
        assert tare is not None
        clean = ~sensor.saturated & robot.finite  # a row without a usable pose cannot tell the holder's weight
        tare.wrench.append(sensor.wrench_sensor[clean])
        tare.positions.append(robot.position_m[clean])
        tare.quaternions.append(robot.quaternion[clean])
        tare.remaining_s -= len(sensor.time_s) / self.config.pipeline.sensor_rate_hz
        if tare.remaining_s > 0:
            return None
        wrench, position, quaternion = (np.concatenate(rows) for rows in (tare.wrench, tare.positions, tare.quaternions))
        if len(wrench) < 2:
            self._tare = _Tare(TARE_WINDOW_S)
            return TareOutcome(False, "tare: no usable samples (sensor saturated or robot pose unknown); trying again")
        self._tare = None
        n = len(wrench)
        self.pipeline.tare(SensorBlock(np.zeros(n), wrench, np.zeros(n, np.uint32), np.zeros(n, bool)), RobotBlock(position, quaternion, np.zeros((n, 6)), np.zeros(n, bool)))
        return TareOutcome(True, f"tared over {n} samples: bias F = {np.round(self.pipeline.bias[:3], 4).tolist()} N")
