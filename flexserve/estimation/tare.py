"""Sensor bias removal ("taring") from a window in which the tool touches nothing.

The F/T sensor's offset (and the holder's static weight in the current pose) is the mean reading
over a force-free window; it must be removed before the sensor-to-root mapping (docs/model.md §4).
The spread over the same window is a free measurement of the sensor's white noise, which is what the
estimators' weights should be (see :class:`flexserve.estimation.quasistatic.WrenchNoise`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tare:
    """Per-channel bias (m,) and sample standard deviation (m,) of a force-free window."""

    bias: np.ndarray
    noise_std: np.ndarray

    def remove(self, samples: np.ndarray) -> np.ndarray:
        """Readings (n, m) minus the bias."""
        samples = np.asarray(samples, dtype=float)
        if samples.shape[-1:] != self.bias.shape:
            raise ValueError(f"Tare.remove: samples have {samples.shape[-1:]} channels, the tare has {self.bias.shape}")
        return samples - self.bias


def tare(force_free_samples: np.ndarray) -> Tare:
    """Bias and noise of readings (n, m) taken with nothing touching the tool (n >= 2, all finite)."""
    samples = np.asarray(force_free_samples, dtype=float)
    if samples.ndim != 2 or samples.shape[0] < 2:
        raise ValueError(f"tare: force_free_samples has shape {samples.shape}, expected (n >= 2, m)")
    if not np.all(np.isfinite(samples)):
        raise ValueError("tare: force_free_samples contain non-finite readings")
    return Tare(bias=samples.mean(axis=0), noise_std=samples.std(axis=0, ddof=1))
