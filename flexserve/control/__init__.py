"""Adaptive parallel force/position control on the estimates (the paper's Fig. 3) and its command path.

* :mod:`~flexserve.control.reference`: :class:`PathReference`, the path for the contact point and the
  normal force set point;
* :mod:`~flexserve.control.controller`: :class:`ParallelForcePositionController` (pure, one step per
  estimate) with :class:`ControllerConfig`, :class:`ControlInput`, :class:`ControlCommand`;
* :mod:`~flexserve.control.registers`: the RTDE input-register protocol (:class:`RegisterLayout`,
  :class:`RegisterWriter`); the robot's speedl loop over it is the simulated robot's
  (:class:`flexserve.sim.register_executor.RegisterExecutor`);
The loop offline with the simulated plant, and the figures of ``flexserve reproduce``'s closed-loop row,
are in :mod:`flexserve.experiments` (they import the simulator and the pipeline; this package imports
neither).
"""

from flexserve.control.controller import (
    ControlCommand,
    ControlInput,
    ControllerConfig,
    ControllerState,
    ParallelForcePositionController,
    control_inputs,
)
from flexserve.control.reference import DEFAULT_PATH_SPEED_M_S, PathPoint, PathReference
from flexserve.control.registers import (
    RegisterCommand,
    RegisterLayout,
    RegisterWriter,
    decode_registers,
    encode_registers,
    next_counter,
)

__all__ = [
    "DEFAULT_PATH_SPEED_M_S",
    "ControlCommand",
    "ControlInput",
    "ControllerConfig",
    "ControllerState",
    "ParallelForcePositionController",
    "PathPoint",
    "PathReference",
    "RegisterCommand",
    "RegisterLayout",
    "RegisterWriter",
    "control_inputs",
    "decode_registers",
    "encode_registers",
    "next_counter",
]
