"""The twist command path over RTDE input registers: which registers, their encoding, the daemon's writer.

Register protocol (names in :class:`RegisterLayout`, defaults below; the URScript program
``deploy/urscript/flexserve_speedl.script`` reads the same numbers):

=============================  =======  =====================================================
``input_double_register_24..29``  DOUBLE   twist (vx, vy, vz [m/s], wx, wy, wz [rad/s]), base frame
``input_int_register_24``         INT32    watchdog counter: +1 (mod 2^31) with every command
``input_int_register_25``         INT32    enable: 1 = execute the twist, anything else = stop
=============================  =======  =====================================================

Enable rather than a stop flag, so that registers at their power-on value (0) mean "stand still".

Both sides use this module: the daemon writes the registers (:class:`RegisterWriter`), the robot
reads them (``flexserve_speedl.script`` on a UR; :class:`flexserve.sim.register_executor.RegisterExecutor`
on the simulated one).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "RegisterCommand",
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
