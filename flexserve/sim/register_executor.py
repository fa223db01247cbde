"""The robot's side of the twist command path: the UR ``speedl`` loop over the RTDE input registers.

:class:`RegisterExecutor` does what ``deploy/urscript/flexserve_speedl.script`` does on a real UR:
one :meth:`RegisterExecutor.tick` per control cycle (500 Hz on an e-Series; the simulated rig ticks
once per plant block) reads the registers (:mod:`flexserve.control.registers` names and decodes them)
and returns the twist the TCP executes in that cycle. It starts only on a *rising edge* of enable
that it has seen itself (enable read as 0, then 1) together with a counter that changes; it ramps
towards the commanded twist with UR-like acceleration limits (``speedl(xd, a, t)``) after clipping
it to UR-like speed limits; and it decelerates to zero (``stopl(a)``) when enable drops, or —
latched until enable is cleared and set again — when the counter has not changed for more than
``watchdog_cycles`` cycles or a twist is not finite.

It lives with the simulated robot (the rig and the offline closed loop use it); the daemon's side
never imports it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from flexserve.config_loader import require_positive_fields
from flexserve.control.registers import RegisterLayout, decode_registers

__all__ = ["ExecutorConfig", "ExecutorOutput", "ExecutorState", "RegisterExecutor"]


@dataclass(frozen=True)
class ExecutorConfig:
    """UR-like limits of the executing side (conservative for contact work). SI units.

    max_speed_m_s / max_angular_speed_rad_s: the commanded twist is clipped to these norms.
    acceleration_m_s2 / angular_acceleration_rad_s2: ``speedl``'s a and aRot while running.
    stop_deceleration_m_s2 / stop_angular_deceleration_rad_s2: ``stopl``'s a and aRot.
    watchdog_cycles: the counter may stay unchanged this many cycles; one more stops (latched).
    rate_hz: control cycles per second (500 on an e-Series).
    """

    max_speed_m_s: float = 0.05
    max_angular_speed_rad_s: float = 0.3
    acceleration_m_s2: float = 0.5
    angular_acceleration_rad_s2: float = 1.0
    stop_deceleration_m_s2: float = 1.0
    stop_angular_deceleration_rad_s2: float = 2.0
    watchdog_cycles: int = 50
    rate_hz: float = 500.0

    def __post_init__(self) -> None:
        require_positive_fields(self)
        if not isinstance(self.watchdog_cycles, int):
            raise TypeError(f"ExecutorConfig.watchdog_cycles = {self.watchdog_cycles!r}: must be an integer")


ExecutorState = Literal["idle", "running", "tripped"]


@dataclass(frozen=True)
class ExecutorOutput:
    """One cycle: the twist the TCP executes (6,), whether a command is being followed, and why not."""

    twist: np.ndarray
    running: bool
    reason: str


def _toward(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    change = target - current
    norm = float(np.sqrt(change @ change))
    return target.copy() if norm <= max_step else current + change * (max_step / norm)


def _clip(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.sqrt(vector @ vector))
    return vector * (limit / norm) if norm > limit else vector


class RegisterExecutor:
    """The robot's speedl loop over the registers, one :meth:`tick` per control cycle (module docstring)."""

    def __init__(self, config: ExecutorConfig = ExecutorConfig(), layout: RegisterLayout = RegisterLayout()) -> None:
        self.config = config
        self.layout = layout
        self.state: ExecutorState = "idle"
        self.reason = "not enabled"
        self.twist = np.zeros(6)
        self._last_counter: int | None = None  # unknown: the first cycle is never "fresh"
        self._unchanged_cycles = 0
        self._enable_was = True  # unknown: a start needs enable seen at 0 first
        self.trips = 0

    def tick(self, registers: Mapping[str, Any]) -> ExecutorOutput:
        """Read the registers once, return the twist executed during this cycle."""
        cfg = self.config
        command = decode_registers(registers, self.layout)
        fresh = self._last_counter is not None and command.counter != self._last_counter
        self._unchanged_cycles = 0 if fresh else self._unchanged_cycles + 1
        self._last_counter = command.counter
        rising = command.enable and not self._enable_was
        self._enable_was = command.enable

        if self.state == "running":
            if not command.enable:
                self.state, self.reason = "idle", "disabled"
            elif self._unchanged_cycles > cfg.watchdog_cycles:
                self._trip(f"watchdog: counter unchanged for {self._unchanged_cycles} cycles")
            elif not np.all(np.isfinite(command.twist)) or command.counter < 0:
                self._trip("non-finite register value")
        elif self.state == "tripped" and not command.enable:
            self.state = "idle"  # the reason stays until the next start
        if self.state == "idle" and rising and fresh and np.all(np.isfinite(command.twist)):
            self.state, self.reason = "running", ""

        dt = 1.0 / cfg.rate_hz
        if self.state == "running":
            target = np.concatenate([_clip(command.twist[:3], cfg.max_speed_m_s), _clip(command.twist[3:], cfg.max_angular_speed_rad_s)])
            linear_step, angular_step = cfg.acceleration_m_s2 * dt, cfg.angular_acceleration_rad_s2 * dt
        else:
            target = np.zeros(6)
            linear_step, angular_step = cfg.stop_deceleration_m_s2 * dt, cfg.stop_angular_deceleration_rad_s2 * dt
        self.twist = np.concatenate([_toward(self.twist[:3], target[:3], linear_step), _toward(self.twist[3:], target[3:], angular_step)])
        return ExecutorOutput(twist=self.twist.copy(), running=self.state == "running", reason=self.reason)

    def _trip(self, reason: str) -> None:
        self.state, self.reason = "tripped", reason
        self.trips += 1
