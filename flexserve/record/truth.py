"""The simulated plant's truth, recorded beside the sensor data so that replay can score the estimators.

Proposed bus key: ``flexserve/<robot>/sim/truth`` (:data:`TRUTH_KEY`), one :class:`PlantTruth` per
plant block, published by the simulated rig (``flexserve sim``) next to its devices. The rig does not
publish it yet; recordings made offline from the plant (:mod:`flexserve.record.simulate`) hold it.
The message is defined with the bus's own schema machinery (binary codec like WrenchBatch, versioning) and belongs in
:mod:`flexserve.bus.schema` once the rig publishes it; its type id is far from the bus's 1-8.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np

from flexserve.bus.schema import BOOL, F64, I64, Array, Message, message

TRUTH_KEY = "sim/truth"


@message(type_id=64, binary=True)
class PlantTruth(Message):
    """What the plant really did at n F/T samples (world = robot base frame; NaN where undefined).

    sample_stamp_ns        (n,)    host time of each sample, the same stamps as the WrenchBatch [ns]
    tip_force_nozzle_N     (n, 3)  external force on the tip, nozzle frame (-p, f_y, f_z) [N]
    tip_force_world_N      (n, 3)  the same in the world frame [N]
    tip_world_m            (n, 3)  tip position [m]
    contact_point_world_m  (n, 3)  contact point (NaN out of contact) [m]
    normal_world           (n, 3)  true surface normal under the tip (NaN without a surface)
    in_contact             (n,)    the surface pushes on the tip
    """

    sample_stamp_ns: Annotated[np.ndarray, Array(I64, ("n",))]
    tip_force_nozzle_N: Annotated[np.ndarray, Array(F64, ("n", 3))]
    tip_force_world_N: Annotated[np.ndarray, Array(F64, ("n", 3))]
    tip_world_m: Annotated[np.ndarray, Array(F64, ("n", 3))]
    contact_point_world_m: Annotated[np.ndarray, Array(F64, ("n", 3))]
    normal_world: Annotated[np.ndarray, Array(F64, ("n", 3))]
    in_contact: Annotated[np.ndarray, Array(BOOL, ("n",))]

