"""The simulated plant's truth, recorded beside the sensor data so that replay can score the estimators.

Bus key ``flexserve/<robot>/sim/truth`` (:data:`TRUTH_KEY`), one :class:`~flexserve.bus.schema.PlantTruth`
per plant block. The rig does not publish it yet; recordings made offline from the plant
(:mod:`flexserve.record.simulate`) hold it.
"""

from __future__ import annotations

from flexserve.bus.keys import SIM_TRUTH as TRUTH_KEY
from flexserve.bus.schema import PlantTruth

__all__ = ["TRUTH_KEY", "PlantTruth"]
