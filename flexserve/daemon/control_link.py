"""The daemon's side of the command path (issue 7): controller per estimate → RTDE input registers.

Disabled unless ``[control] enabled = true``. The robot side (URScript ``deploy/urscript/
flexserve_speedl.script``, or the simulated controller's :class:`~flexserve.sim.register_executor.RegisterExecutor`)
executes the twist like ``speedl`` and stops by itself when the watchdog counter stops changing, so
a daemon that dies or hangs stops the robot. A latched stop (force limit, stale or invalid
estimate) holds until ``cmd/control`` re-arms it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from flexserve.control import (
    ControlCommand,
    DEFAULT_PATH_SPEED_M_S,
    ControllerConfig,
    ParallelForcePositionController,
    PathReference,
    RegisterLayout,
    RegisterWriter,
    control_inputs,
)
from flexserve.core.pipeline import PipelineOutput

# The straight line across the simulated membrane at y = 25 mm from its edge (the paper's Fig. 8 path).
MEMBRANE_LINE_M = ((0.395, -0.025, 0.0), (0.505, -0.025, 0.0))


WORKSPACE_HALF_WIDTH_M = 1.5  # waypoints beyond this from the base are out of any UR's reach (UR5e: 0.85 m)


@dataclass(frozen=True)
class ControlSection:
    """``[control]``: off by default; when on, the daemon writes a TCP twist into RTDE input registers."""

    enabled: bool = False
    path_m: tuple[tuple[float, float, float], ...] = MEMBRANE_LINE_M  # waypoints of the contact point, base frame
    speed_m_s: float = DEFAULT_PATH_SPEED_M_S
    normal_force_N: float = 2.0
    register_offset: int = 24  # input_double_register_{offset..+5}, input_int_register_{offset, offset+1}
    # estimates reach the controller 5-50 ms after their sample time in a Python daemon on a busy
    # 2-core PC; 0.15 s still stops within the robot-side watchdog's 0.1 s plus one block
    controller: ControllerConfig = field(default_factory=lambda: ControllerConfig(max_estimate_age_s=0.15))

    def __post_init__(self) -> None:
        for point in self.path_m:
            if not all(abs(c) <= WORKSPACE_HALF_WIDTH_M for c in point):
                raise ValueError(f"path_m: waypoint {list(point)} lies outside the robot's workspace: every coordinate "
                                 f"must be within [-{WORKSPACE_HALF_WIDTH_M:g}, {WORKSPACE_HALF_WIDTH_M:g}] m of the base")
        self.reference()  # validates path, speed and force (errors name PathReference's fields)
        RegisterLayout(self.register_offset, self.register_offset)

    def reference(self) -> PathReference:
        return PathReference(waypoints_m=self.path_m, speed_m_s=self.speed_m_s, normal_force_N=self.normal_force_N)

    @property
    def layout(self) -> RegisterLayout:
        return RegisterLayout(self.register_offset, self.register_offset)


class ControlLink:
    """Runs the controller on each pipeline output; a sender thread streams its newest command.

    The robot's watchdog must see a live daemon, not the jitter of the estimation loop: the
    sender writes the newest command at ``SEND_RATE_HZ`` (advancing the watchdog counter each time)
    and replaces it by a stop when the loop has not renewed it for ``max_estimate_age_s``. A dead
    or hung daemon process stops the counter, and the robot stops by itself.
    """

    SEND_RATE_HZ = 250.0

    def __init__(self, section: ControlSection, buckling_load_N: float) -> None:
        self.section = section
        self.controller = ParallelForcePositionController(section.controller, section.reference(), buckling_load_N)
        self.writer = RegisterWriter(section.layout)
        self.last: ControlCommand | None = None
        self.commands_sent = 0
        self.send_failures = 0
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, bool, float] | None = None  # twist, active, monotonic time
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def input_variables(self) -> tuple[str, ...]:
        return self.section.layout.input_variables

    def start(self, send: Callable[[dict[str, float | int]], bool]) -> None:
        """Start streaming commands through ``send`` (e.g. ``RTDEClient.send_inputs``)."""
        self._thread = threading.Thread(target=self._stream, args=(send,), name="control-sender", daemon=True)
        self._thread.start()

    def close(self, send: Callable[[dict[str, float | int]], bool]) -> None:
        """Latch a stop, end the sender, and send one last zero-twist, disabled command."""
        self.controller.stop("daemon stopping")
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        with self._lock:
            send(self.writer.registers(np.zeros(6), False))

    def step(self, out: PipelineOutput, now_s: float) -> None:
        """Run the controller over this block's estimates; the sender picks up the newest command.

        Until the first fresh estimate arrives (the backlog of the start-up, a tare) nothing is
        commanded and nothing latches; from then on a stale estimate is a stop like any other.
        """
        max_age = self.section.controller.max_estimate_age_s
        for row in control_inputs(out):
            if self.last is None and now_s - row.time_s > max_age:
                continue
            self.last = self.controller.step(row, now_s=now_s)
        if self.last is not None:
            with self._lock:
                self._latest = (self.last.twist.copy(), self.last.active, time.monotonic())

    def rearm(self) -> None:
        """Clear a latched stop; the new writer's first command has enable = 0, as the executor needs."""
        self.controller.reset()
        with self._lock:
            self.writer = RegisterWriter(self.section.layout, first_counter=self.writer.counter)

    def _stream(self, send: Callable[[dict[str, float | int]], bool]) -> None:
        period = 1.0 / self.SEND_RATE_HZ
        hold_s = self.section.controller.max_estimate_age_s
        next_send = time.monotonic()
        while not self._stop.wait(max(0.0, next_send - time.monotonic())):
            next_send += period
            with self._lock:
                if self._latest is None:
                    continue
                twist, active, at = self._latest
                if time.monotonic() - at > hold_s:
                    twist, active = np.zeros(6), False
                registers = self.writer.registers(twist, active)
            ok = send(registers)
            self.commands_sent += int(ok)
            self.send_failures += int(not ok)

    @property
    def active(self) -> bool:
        return self.last is not None and self.last.active

    def state(self) -> tuple[str, str]:
        """(state, stop reason): "armed" before the first estimate, then "pressing" (approaching the
        surface), "following" (in contact, on the path) or "stopped" with its latched reason."""
        if self.last is None:
            return "armed", ""
        c = self.last
        return {"approach": "pressing", "contact": "following"}.get(c.mode, "stopped"), c.stop_reason

    def note(self) -> str:
        if self.last is None:
            return "control enabled: waiting for estimates"
        c = self.last
        state = f"control {c.mode}" + (f" (stopped: {c.stop_reason})" if c.stop_reason else "")
        return f"{state}; |f_n| {c.normal_force_N:.2f} N, path {1e3 * c.path_arc_m:.1f} mm, sent {self.commands_sent}, failed {self.send_failures}"
