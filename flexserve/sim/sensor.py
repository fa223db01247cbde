"""What an Axia80-class F/T sensor adds to the true wrench: bias, drift and white noise."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorNoise:
    """White noise per sample (1 sigma) plus a constant bias and a linear drift, sensor frame.

    Two reference levels: the assumed Axia80 figures of docs/model.md §5 (0.02 N, 0.0005 N·m, the
    default) and the coarser resolution a third-party datasheet gives for the Axia80-M20 (0.125 N,
    0.0075 N·m, :meth:`datasheet_m20`).
    """

    force_sigma_N: float = 0.02
    torque_sigma_Nm: float = 0.0005
    bias: tuple[float, float, float, float, float, float] = (0.3, -0.2, 0.5, 0.004, -0.003, 0.001)
    drift_per_s: tuple[float, float, float, float, float, float] = (0.0,) * 6
    seed: int = 0

    @classmethod
    def noise_free(cls) -> "SensorNoise":
        return cls(force_sigma_N=0.0, torque_sigma_Nm=0.0, bias=(0.0,) * 6)

    @classmethod
    def datasheet_m20(cls, seed: int = 0) -> "SensorNoise":
        return cls(force_sigma_N=0.125, torque_sigma_Nm=0.0075, seed=seed)

    def __post_init__(self) -> None:
        if not (self.force_sigma_N >= 0 and self.torque_sigma_Nm >= 0):
            raise ValueError("SensorNoise: force_sigma_N and torque_sigma_Nm must be >= 0")
        if len(self.bias) != 6 or len(self.drift_per_s) != 6:
            raise ValueError("SensorNoise: bias and drift_per_s must have 6 components (Fx Fy Fz Tx Ty Tz)")


class ForceTorqueSensor:
    """Turns true wrenches (n, 6) at times t (n,) into readings: + bias + drift·t + seeded white noise."""

    def __init__(self, noise: SensorNoise | None = None) -> None:
        self.noise = noise if noise is not None else SensorNoise()
        self._rng = np.random.default_rng(self.noise.seed)
        self._sigma = np.array([self.noise.force_sigma_N] * 3 + [self.noise.torque_sigma_Nm] * 3)
        self._bias = np.asarray(self.noise.bias, dtype=float)
        self._drift = np.asarray(self.noise.drift_per_s, dtype=float) if any(self.noise.drift_per_s) else None

    def read(self, wrench: np.ndarray, time_s: np.ndarray) -> np.ndarray:
        wrench = np.atleast_2d(np.asarray(wrench, dtype=float))
        white = self._rng.standard_normal(wrench.shape)
        white *= self._sigma
        reading = wrench + self._bias
        if self._drift is not None:
            reading += self._drift * np.asarray(time_s, dtype=float).reshape(-1, 1)
        reading += white
        return reading
