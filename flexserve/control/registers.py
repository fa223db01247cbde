"""The twist command path over RTDE input registers, and what the robot does with them.

Register protocol (names in :class:`RegisterLayout`, defaults below; the URScript program
``deploy/urscript/flexserve_speedl.script`` reads the same numbers):

=============================  =======  =====================================================
``input_double_register_24..29``  DOUBLE   twist (vx, vy, vz [m/s], wx, wy, wz [rad/s]), base frame
``input_int_register_24``         INT32    watchdog counter: +1 (mod 2^31) with every command
``input_int_register_25``         INT32    enable: 1 = execute the twist, anything else = stop
=============================  =======  =====================================================

Enable rather than a stop flag, so that registers at their power-on value (0) mean "stand still".

:class:`RegisterExecutor` is the robot's side, as the URScript program does it in its ``speedl``
loop: one :meth:`RegisterExecutor.tick` per 500 Hz control cycle reads the registers and returns
the twist the TCP executes in that cycle. It starts only on a *rising edge* of enable that it has
seen itself (enable read as 0, then 1) together with a counter that changes; it ramps towards the commanded twist with UR-like acceleration limits
(``speedl(xd, a, t)``) after clipping it to UR-like speed limits; and it decelerates to zero
(``stopl(a)``) when enable drops, or — latched until enable is cleared and set again — when the
counter has not changed for more than ``watchdog_cycles`` cycles or a twist is not finite.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal

import numpy as np

__all__ = [
    "ExecutorConfig",
    "ExecutorOutput",
    "RegisterCommand",
    "RegisterExecutor",
    "RegisterLayout",
    "RegisterWriter",
    "decode_registers",
    "encode_registers",
    "next_counter",
]

COUNTER_MODULUS = 2**31  # the counter stays a non-negative INT32


@dataclass(frozen=True)
class RegisterLayout:
    """Which RTDE input registers carry the command (the only place their numbers are chosen)."""

    double_offset: int = 24  # twist in input_double_register_{offset..offset+5}
    int_offset: int = 24  # counter in input_int_register_{offset}, enable in {offset+1}

    def __post_init__(self) -> None:
        if not (isinstance(self.double_offset, int) and 0 <= self.double_offset <= 42):
            raise ValueError(f"RegisterLayout.double_offset = {self.double_offset!r}: must be an integer 0..42")
        if not (isinstance(self.int_offset, int) and 0 <= self.int_offset <= 46):
            raise ValueError(f"RegisterLayout.int_offset = {self.int_offset!r}: must be an integer 0..46")

    @property
    def twist(self) -> tuple[str, ...]:
        return tuple(f"input_double_register_{self.double_offset + i}" for i in range(6))

    @property
    def counter(self) -> str:
        return f"input_int_register_{self.int_offset}"

    @property
    def enable(self) -> str:
        return f"input_int_register_{self.int_offset + 1}"

    @property
    def input_variables(self) -> tuple[str, ...]:
        """The RTDE input recipe, in this order (``RTDEClientConfig.input_variables``)."""
        return (*self.twist, self.counter, self.enable)


@dataclass(frozen=True)
class RegisterCommand:
    """The decoded registers: twist (6,), counter, enable."""

    twist: np.ndarray
    counter: int
    enable: bool


def next_counter(counter: int) -> int:
    """The watchdog counter after ``counter`` (wraps within INT32)."""
    return (int(counter) + 1) % COUNTER_MODULUS


def encode_registers(twist: np.ndarray, counter: int, enable: bool, layout: RegisterLayout = RegisterLayout()) -> dict[str, float | int]:
    """Register values by RTDE name for one command (what ``RTDEClient.send_inputs`` takes)."""
    values = np.asarray(twist, dtype=float)
    if values.shape != (6,) or not np.all(np.isfinite(values)):
        raise ValueError(f"encode_registers: twist must be 6 finite numbers, got {twist!r}")
    if not isinstance(counter, (int, np.integer)):
        raise TypeError(f"encode_registers: counter = {counter!r}: must be an integer")
    if not 0 <= counter < COUNTER_MODULUS:
        raise ValueError(f"encode_registers: counter = {counter!r}: must be in [0, 2^31)")
    registers: dict[str, float | int] = {name: float(v) for name, v in zip(layout.twist, values, strict=True)}
    registers[layout.counter] = int(counter)
    registers[layout.enable] = 1 if enable else 0
    return registers


def decode_registers(registers: Mapping[str, Any], layout: RegisterLayout = RegisterLayout()) -> RegisterCommand:
    """The command in a register map; registers never written read 0, as on a freshly booted UR.

    A value that is not a number decodes as NaN (twist) or -1 (counter), so the executor trips.
    """

    def number(name: str, default: float) -> float:
        try:
            return float(registers.get(name, default))
        except (TypeError, ValueError):
            return float("nan")

    twist = np.array([number(name, 0.0) for name in layout.twist])
    counter = number(layout.counter, 0)
    enable = number(layout.enable, 0)
    return RegisterCommand(twist=twist, counter=int(counter) if np.isfinite(counter) else -1, enable=enable == 1)


class RegisterWriter:
    """The daemon's side: register values for each command, with the watchdog counter advanced.

    The first command a writer encodes has enable = 0 whatever is asked, so that the executor sees
    the rising edge it needs to start (a stale enable = 1 left by an earlier client never starts it).
    """

    def __init__(self, layout: RegisterLayout = RegisterLayout(), first_counter: int = 0) -> None:
        self.layout = layout
        self.counter = int(first_counter) % COUNTER_MODULUS
        self._first = True

    def registers(self, twist: np.ndarray, enable: bool) -> dict[str, float | int]:
        """Advance the counter and encode; call once per command sent."""
        self.counter = next_counter(self.counter)
        enable, self._first = enable and not self._first, False
        return encode_registers(twist, self.counter, enable, self.layout)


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
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"ExecutorConfig.{f.name} = {value!r}: must be a finite number > 0")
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
