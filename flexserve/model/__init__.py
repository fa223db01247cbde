"""The flexible nozzle: constant FE beam matrices, parameters, and the sensor mount."""

from flexserve.model.beam import BeamModel, hermite_shape
from flexserve.model.mount import ToolMount
from flexserve.model.params import BeamParameters

__all__ = ["BeamModel", "BeamParameters", "ToolMount", "hermite_shape"]
