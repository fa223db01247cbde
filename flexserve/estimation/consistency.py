"""Does the tool match its configuration? Evidence from the quasi-static fit's two measurements per plane.

Per bending plane the root reaction holds two measurements of one unknown tip force (eq. 17 with
q̈ = q̇ = 0): the shear R_w = -F and the root moment R_theta = -F ℓ(p), with the lever arm
ℓ(p) = L + p c(p) (the P-delta term; c(p) the tip compliance). The ratio R_theta / R_w is therefore a
measured lever arm, independent of the force:

    ℓ̂ = Σ R_theta R_w / Σ R_w²      (least squares over loaded samples, both planes pooled)

to compare with the configured tool's ℓ(p) averaged with the same weights. A nozzle longer or
shorter than ``[beam] length_m`` (or a wrong ``[mount] sensor_to_nozzle_offset_m``) moves ℓ̂ by the
difference; a wrong E·I moves it only through p c(p), i.e. only under an axial load (at p = 0 the
root wrench does not depend on E·I at all, and only a press identifies it: ``flexserve calibrate``).

The WLS residual says how far the readings are from *any* force the configured tool could feel:
rᵀ W r is χ² with 2 degrees of freedom when the tool and the weights are right, so
sqrt(mean(rᵀ W r) / 2) (the residual ratio) is about 1 for a matching tool at the measured noise
and grows with the mismatch times the force over the noise. Both are exponentially forgotten
averages (memory ``memory_s``) over samples whose tip force is at least ``min_tip_force_N``.
The inputs of ``batch_s`` are fitted together (one WLS solve per batch instead of per estimation
step; a seconds-long average does not need more), equally weighted within a batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexserve.estimation.estimator import RootReactionBlock
from flexserve.estimation.quasistatic import QuasiStaticEstimator, clip_compression

__all__ = ["ToolConsistency", "ToolConsistencyConfig", "ToolEvidence"]


@dataclass(frozen=True)
class ToolConsistencyConfig:
    """When the evidence says the tool does not match.

    memory_s: time constant of the averages [s]. min_tip_force_N: samples with a smaller estimated
    transverse tip force are not evidence [N]. min_loaded_s: loaded time before any verdict [s].
    max_lever_arm_error: relative |ℓ̂ / ℓ - 1| tolerated. max_residual_ratio: residual ratio tolerated.
    batch_s: inputs collected before they are fitted together [s].
    """

    memory_s: float = 2.0
    min_tip_force_N: float = 0.3
    min_loaded_s: float = 0.2
    max_lever_arm_error: float = 0.1
    max_residual_ratio: float = 3.0
    batch_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("memory_s", "min_tip_force_N", "min_loaded_s", "max_lever_arm_error", "max_residual_ratio", "batch_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"ToolConsistencyConfig.{name} = {value!r}: must be a finite number > 0")


@dataclass(frozen=True)
class ToolEvidence:
    """The current verdict. NaN figures while there is not enough loaded data.

    measured_lever_arm_m: ℓ̂. configured_lever_arm_m: ℓ(p) of the configured tool, same weights.
    residual_ratio: sqrt(mean χ² / 2), ~1 when consistent. loaded_s: loaded time in the memory [s].
    note: one sentence with the numbers when the tool does not match, else "".
    """

    measured_lever_arm_m: float
    configured_lever_arm_m: float
    residual_ratio: float
    loaded_s: float
    note: str


class ToolConsistency:
    """Accumulates the lever-arm and residual evidence block by block (columnar, no per-sample loop)."""

    def __init__(self, wls: QuasiStaticEstimator, length_m: float, sample_period_s: float,
                 config: ToolConsistencyConfig = ToolConsistencyConfig()) -> None:
        self.wls, self.length_m, self.config = wls, float(length_m), config
        self.sample_period_s = float(sample_period_s)
        self.reset()

    def reset(self) -> None:
        self._sums = np.zeros(5)  # Σ R_w², Σ R_θ R_w, Σ ℓ(p) R_w², Σ χ², loaded samples
        self._pending: list[RootReactionBlock] = []
        self._pending_samples = 0

    def update(self, block: RootReactionBlock) -> None:
        """Add one block of estimator inputs (at the estimation rate); fitted once ``batch_s`` of them are in."""
        self._pending.append(block)
        self._pending_samples += block.n_samples
        if self._pending_samples * self.sample_period_s >= self.config.batch_s:
            self._flush()

    def _flush(self) -> None:
        blocks, self._pending, self._pending_samples = self._pending, [], 0
        if not blocks:
            return
        columns = ("root_reaction", "axial_force_N", "usable")
        self._add(blocks[0] if len(blocks) == 1 else
                  RootReactionBlock(*(np.concatenate([getattr(b, name) for b in blocks]) for name in columns)))

    def _add(self, block: RootReactionBlock) -> None:
        decay = np.exp(-block.n_samples * self.sample_period_s / self.config.memory_s)
        y = np.where(block.usable[:, None, None], block.root_reaction, 0.0)
        if not np.any(np.abs(y[:, :, 0]) >= self.config.min_tip_force_N):  # R_w = -F: nothing loaded, no fit needed
            self._sums *= decay
            return
        p, _ = clip_compression(block.axial_force_N, self.wls.max_compression_N)
        force, chi2 = self.wls.fit(y, p)
        loaded = block.usable & (np.abs(force).max(axis=1) >= self.config.min_tip_force_N)
        gain = self.wls.root_gain(p)
        lever = gain[:, 1] / gain[:, 0]  # ℓ(p) = L + p c(p)
        shear_sq = np.sum(y[:, :, 0] ** 2, axis=1) * loaded
        self._sums = decay * self._sums + np.array([
            shear_sq.sum(), (np.sum(y[:, :, 0] * y[:, :, 1], axis=1) * loaded).sum(), (lever * shear_sq).sum(),
            (chi2 * loaded).sum(), loaded.sum()])

    def evidence(self) -> ToolEvidence:
        self._flush()
        shear_sq, cross_sum, lever_sum, chi2_sum, count = self._sums
        loaded_s = float(count * self.sample_period_s)
        if loaded_s < self.config.min_loaded_s or shear_sq <= 0:
            return ToolEvidence(np.nan, np.nan, np.nan, loaded_s, "")
        measured, configured = cross_sum / shear_sq, lever_sum / shear_sq
        ratio = float(np.sqrt(chi2_sum / count / 2.0))
        c = self.config
        note = ""
        if abs(measured / configured - 1.0) > c.max_lever_arm_error and ratio > c.max_residual_ratio:
            note = (f"the tool does not match its configuration: the root moment per newton of tip force is "
                    f"{1e3 * measured:.1f} mm, the configured tool gives {1e3 * configured:.1f} mm "
                    f"([beam] length_m = {1e3 * self.length_m:.1f} mm), residual {ratio:.0f} x the sensor noise; "
                    "check length_m and [mount] sensor_to_nozzle_offset_m, then run flexserve calibrate")
        return ToolEvidence(float(measured), float(configured), ratio, loaded_s, note)
