"""The one interface every deflection estimator offers: a typed input block in, a typed output block out.

An estimator splits, as pinocchio's Model/Data do, into a constant side (its beam model, the sensor
noise and everything designed from them: weights, gains) and a small per-tick ``state`` (a filter's
state vector; the quasi-static estimator's force-rate filter). A new sensor noise (measured by a tare) means a
new constant side: the pipeline builds the estimator again and hands it the old one's ``state``.
The pipeline holds estimators only through this protocol, so it never indexes their columns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel

__all__ = ["Estimator", "RootReactionBlock"]


@dataclass(frozen=True)
class RootReactionBlock:
    """k consecutive estimator inputs at one rate.

    root_reaction  (k, 2, 2)  Q_m per plane [y, z] × (R_w [N], R_theta [N·m]), clamp on beam (eq. 17)
    axial_force_N  (k,)       p, compression positive [N]
    usable         (k,)       bool; False where the reading was not finite or saturated (its values
                              are zeros then): a filter predicts over it without an update
    """

    root_reaction: np.ndarray
    axial_force_N: np.ndarray
    usable: np.ndarray

    def __post_init__(self) -> None:
        k = np.shape(self.axial_force_N)
        if len(k) != 1:
            raise ValueError(f"RootReactionBlock.axial_force_N: shape {k}, expected (k,)")
        if np.shape(self.root_reaction) != (k[0], 2, 2):
            raise ValueError(f"RootReactionBlock.root_reaction: shape {np.shape(self.root_reaction)}, expected ({k[0]}, 2, 2)")
        if np.shape(self.usable) != k:
            raise ValueError(f"RootReactionBlock.usable: shape {np.shape(self.usable)}, expected {k}")

    @property
    def n_samples(self) -> int:
        return int(self.axial_force_N.shape[0])


class Estimator(Protocol):
    """What the pipeline needs of a deflection estimator.

    ``model``: its own beam discretisation (for the tip kinematics of its estimates).
    ``lag_steps``: its estimates trail its inputs by this many samples (a smoother's fixed lag; 0
    for a filter or the quasi-static inversion); estimate i of a block belongs to input i - lag_steps.
    ``state``: the per-tick data (None when there is none); assignable.
    """

    model: BeamModel
    lag_steps: int
    state: object

    def estimate(self, block: RootReactionBlock) -> DeflectionEstimate:
        """The block's k estimates (consecutive calls continue the same stream)."""
        ...
