"""The closed loop offline, without sockets: plant → estimation pipeline → controller → registers → executor → plant.

Per 500 Hz control cycle (:meth:`ClosedLoop.tick`):

1. the plant (:class:`~flexserve.sim.scenarios.CommandedTwist` scenario) produces the F/T samples of
   one estimation window (15 or 16 at 7812 Hz, aligned with the pipeline's decimator);
2. the :class:`~flexserve.core.pipeline.EstimationPipeline` turns them into one estimate;
3. the controller steps on it and the command is encoded into the input registers with the
   watchdog counter (:class:`~flexserve.control.registers.RegisterWriter`), as the daemon would send
   them over RTDE;
4. the :class:`~flexserve.sim.register_executor.RegisterExecutor` (the UR's ``speedl`` loop) reads the
   registers once and the plant's TCP follows the twist it executes during the next cycle.

Faults are injected per cycle: the robot stream marked stale, estimates withheld (a stalled
pipeline), commands not sent (a dead daemon: the watchdog counter stops). The truth comes from the
plant. The same code serves the tests and ``flexserve reproduce``'s closed-loop row.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.control.controller import (
    ControlCommand,
    ControllerConfig,
    ParallelForcePositionController,
    control_inputs,
)
from flexserve.control.reference import PathReference
from flexserve.control.registers import RegisterWriter
from flexserve.devices.rdt import is_saturated
from flexserve.core.pipeline import (
    EstimationPipeline,
    PipelineConfig,
    RobotBlock,
    SensorBlock,
)
from flexserve.model import BeamModel
from flexserve.sim.contact import HeightField
from flexserve.sim.plant import Plant, PlantBlock, PlantConfig
from flexserve.sim.register_executor import ExecutorConfig, ExecutorOutput, RegisterExecutor
from flexserve.sim.scenarios import (
    TOOL_DOWN_ROTVEC,
    CommandedTwist,
    rigid_tip_offset_tcp_m,
)

__all__ = ["LIVE_DELAY_CYCLES", "ClosedLoop", "LoopConfig", "LoopTrace", "commanded_twist_above"]

#: The live loop's transport delay in 500 Hz cycles, ~14 ms, as its parts add up on this 2-core
#: machine: F/T arrival to published estimate ~3 ms (the status key's latency), the estimation
#: block's centre 1 ms before its end, the command sender's 4 ms period 2 ms, the robot's register
#: read (the simulated rig's 4 ms plant block) 2 ms and the block it drives 2 ms, on average.
LIVE_DELAY_CYCLES = 7


@dataclass(frozen=True)
class LoopConfig:
    """Plant, pipeline, controller and executor settings of one closed loop.

    pipeline None: the default pipeline with the plant's holder mass (the daemon's configuration).
    tare_s: the robot stands still out of contact this long first; the pipeline tares on it.
    delay_cycles: control cycles between the registers written and the robot reading them (the
        transport of the live loop: estimate publication, RTDE and the ``speedl`` program's cycle);
        0 = the robot reads them in the same cycle.
    """

    controller: ControllerConfig = field(default_factory=ControllerConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    pipeline: PipelineConfig | None = None
    tare_s: float = 0.05
    delay_cycles: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.delay_cycles, bool) or not isinstance(self.delay_cycles, int) or self.delay_cycles < 0:
            raise ValueError(f"LoopConfig.delay_cycles = {self.delay_cycles!r}: must be an integer >= 0")

    def pipeline_config(self) -> PipelineConfig:
        if self.pipeline is not None:
            return self.pipeline
        return PipelineConfig(sensor_rate_hz=self.plant.sample_rate_hz, holder_mass_kg=self.plant.holder_mass_kg,
                              holder_com_sensor_m=self.plant.holder_com_sensor_m)


def commanded_twist_above(surface: HeightField, tip_xy_m: tuple[float, float], clearance_m: float,
                          config: PlantConfig | None = None, rotvec=TOOL_DOWN_ROTVEC) -> CommandedTwist:
    """A commanded-twist scenario whose undeflected tip starts ``clearance_m`` above ``surface`` at ``tip_xy_m``
    (tool geometry from ``config``, default :class:`PlantConfig`)."""
    config = config if config is not None else PlantConfig()
    x, y = tip_xy_m
    tip = np.array([x, y, float(surface.height(np.array([x]), np.array([y]))[0]) + clearance_m])
    offset = Rotation.from_rotvec(rotvec).apply(rigid_tip_offset_tcp_m(config.mount, config.beam))
    return CommandedTwist(surface, position_m=tuple(tip - offset), rotvec=tuple(rotvec))


@dataclass(frozen=True)
class LoopTrace:
    """Per control cycle (m cycles), the last value in the cycle. World frame, SI units; NaN where undefined.

    Commanded (controller) and executed (robot) twists; the controller's mode and stop reason; the
    executor's running flag and reason; estimates (normal, contact point, normal force); truth
    (tip contact flag, normal force n* . f, surface normal, tip position, TCP position).
    """

    time_s: np.ndarray
    command_twist: np.ndarray
    executed_twist: np.ndarray
    active: np.ndarray
    mode: tuple[str, ...]
    stop_reason: tuple[str, ...]
    executor_running: np.ndarray
    executor_reason: tuple[str, ...]
    normal_estimate: np.ndarray
    contact_point_estimate_m: np.ndarray
    normal_force_estimate_N: np.ndarray
    true_in_contact: np.ndarray
    true_normal_force_N: np.ndarray
    true_normal: np.ndarray
    tip_m: np.ndarray
    tcp_m: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])


class ClosedLoop:
    """Plant + pipeline + controller + registers + executor, stepped one control cycle at a time."""

    def __init__(self, scenario: CommandedTwist, reference: PathReference, config: LoopConfig = LoopConfig()) -> None:
        self.config = config
        self.scenario = scenario
        self.plant = Plant(scenario, config.plant)
        self.pipeline = EstimationPipeline(config.pipeline_config())
        rate_ratio = self.pipeline.config.sensor_rate_hz / self.pipeline.config.estimation_rate_hz
        if not np.isclose(self.pipeline.config.sensor_rate_hz, config.plant.sample_rate_hz):
            raise ValueError("LoopConfig: pipeline sensor_rate_hz must equal the plant's sample_rate_hz")
        if not np.isclose(self.pipeline.config.estimation_rate_hz, config.controller.rate_hz):
            raise ValueError("LoopConfig: controller rate_hz must equal the pipeline's estimation_rate_hz")
        self._ratio = rate_ratio
        self.controller = ParallelForcePositionController(
            config.controller, reference, BeamModel(self.pipeline.config.beam).buckling_load_N()
        )
        self.executor = RegisterExecutor(config.executor)
        self.writer = RegisterWriter()
        self.registers: dict[str, float | int] = {}
        self._in_transit: collections.deque[dict[str, float | int]] = collections.deque()
        self.cycles = 0
        self._records: list[tuple] = []
        self._tare()

    def _tare(self) -> None:
        """Stand still out of contact for ``tare_s`` and tare the pipeline on it."""
        block = self.plant.step(max(1, round(self.config.tare_s * self.config.plant.sample_rate_hz)))
        sensor, robot = self._blocks(block, stale=False)
        self.pipeline.tare(sensor, robot)

    @staticmethod
    def _blocks(b: PlantBlock, stale: bool) -> tuple[SensorBlock, RobotBlock]:
        robot = RobotBlock.from_pose(np.hstack([b.tcp_position_m, b.tcp_rotvec]),
                                     np.hstack([b.tcp_velocity_m_s, b.tcp_angular_velocity_rad_s]), np.full(len(b), stale))
        return SensorBlock(b.time_s, b.wrench_sensor, b.status, is_saturated(b.status)), robot

    def tick(self, robot_stale: bool = False, estimates: bool = True, send: bool = True) -> ControlCommand | None:
        """One control cycle; the flags inject faults (see the module docstring). Returns the
        controller's last command in the cycle (None without an estimate)."""
        k = self.cycles
        n = int(np.floor((k + 1) * self._ratio + 1e-9) - np.floor(k * self._ratio + 1e-9))
        block = self.plant.step(n)
        command: ControlCommand | None = None
        output = None
        if estimates:
            output = self.pipeline.process(*self._blocks(block, robot_stale))
            for row in control_inputs(output):
                command = self.controller.step(row, now_s=float(block.time_s[-1]))
        if command is not None and send:
            self.registers.update(self.writer.registers(command.twist, command.active))
        self._in_transit.append(dict(self.registers))
        delivered = self._in_transit.popleft() if len(self._in_transit) > self.config.delay_cycles else {}
        executed = self.executor.tick(delivered)
        self.scenario.command(executed.twist[:3], executed.twist[3:])
        self.cycles += 1
        self._record(block, output, command, executed)
        return command

    def run(self, duration_s: float, **faults: bool) -> None:
        """Tick for ``duration_s`` of control cycles with the same fault flags."""
        for _ in range(round(duration_s * self.config.controller.rate_hz)):
            self.tick(**faults)

    def _record(self, b: PlantBlock, output, command: ControlCommand | None, executed: ExecutorOutput) -> None:
        nan3 = np.full(3, np.nan)
        has = output is not None and output.n_samples > 0
        true_normal = b.normal_world[-1]
        true_force = float(b.tip_force_world_N[-1] @ true_normal) if b.in_contact[-1] else 0.0
        self._records.append((
            float(b.time_s[-1]),
            np.zeros(6) if command is None else command.twist,
            executed.twist,
            False if command is None else command.active,
            "none" if command is None else command.mode,
            "" if command is None else command.stop_reason,
            executed.running,
            executed.reason,
            output.normal_world[-1] if has else nan3,
            output.contact.point_m[-1] if has else nan3,
            np.nan if command is None else command.normal_force_N,
            bool(b.in_contact[-1]),
            true_force,
            true_normal,
            b.tip_world_m[-1],
            b.tcp_position_m[-1],
        ))

    def trace(self) -> LoopTrace:
        """Everything recorded since the start."""
        names = [f for f in LoopTrace.__dataclass_fields__]
        columns = list(zip(*self._records, strict=True)) if self._records else [()] * len(names)
        values = {}
        for name, column in zip(names, columns, strict=True):
            if name in ("mode", "stop_reason", "executor_reason"):
                values[name] = tuple(column)
            else:
                values[name] = np.array(column)
        return LoopTrace(**values)

