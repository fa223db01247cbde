"""The paper's Fig. 6 experiment: a known sinusoidal force on the tip, read at the root by a noisy sensor.

The plant is the fine :class:`~flexserve.sim.beam_plant.BeamPlant` (not an estimator's model); the
reading is what the Axia80 would report through the holder (:class:`~flexserve.model.ToolMount`) with
bias and white noise (:class:`~flexserve.sim.sensor.SensorNoise`). The tool rests untouched for
``rest_s`` first, so a tare can remove the bias as it would be done on the robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from flexserve.model import BeamParameters, ToolMount
from flexserve.sim.beam_plant import BeamPlant
from flexserve.sim.sensor import ForceTorqueSensor, SensorNoise


@dataclass(frozen=True)
class TipForceTest:
    """Settings of one run; defaults = 1 N, 1 Hz in plane y, no axial force, 7812 Hz, Axia80-class noise.

    The axial force ``axial_force_N`` (compression positive) acts from ``rest_s`` on, with the tip force.

    ``waveform``: "sine" A sin(2 pi f (t - rest_s)) or "step" A from ``rest_s + step_delay_s`` on
    (the frequency is then unused).
    """

    sample_rate_hz: float = 7812.0
    duration_s: float = 3.0
    rest_s: float = 0.5
    amplitude_N: float = 1.0
    frequency_hz: float = 1.0
    waveform: Literal["sine", "step"] = "sine"
    step_delay_s: float = 0.5
    plane: int = 0  # 0 = plane y, 1 = plane z
    axial_force_N: float = 0.0
    noise: SensorNoise = field(default_factory=SensorNoise)
    plant_params: BeamParameters = field(default_factory=lambda: BeamParameters(n_elements=10))
    mount: ToolMount = field(default_factory=ToolMount)


@dataclass(frozen=True)
class TipForceRun:
    """Sensor readings and the plant's truth, one row per sensor sample."""

    time_s: np.ndarray  # (n,)
    wrench_sensor: np.ndarray  # (n, 6) reading: force [N], torque [N m], sensor frame
    tip_deflection_m: np.ndarray  # (n, 2) true w_y(L), w_z(L)
    tip_force_N: np.ndarray  # (n, 2) true transverse tip force
    axial_force_N: np.ndarray  # (n,)
    force_start_s: float
    step_s: float | None = None  # when the step rises (step runs only)

    @property
    def rest(self) -> np.ndarray:
        """Mask of the force-free samples (for taring)."""
        return self.time_s < self.force_start_s


def run_tip_force_test(test: TipForceTest = TipForceTest()) -> TipForceRun:
    """Simulate the plant from rest; the force is 0 before ``rest_s``, then the waveform."""
    if test.waveform not in ("sine", "step"):
        raise ValueError(f"TipForceTest.waveform = {test.waveform!r}: 'sine' or 'step'")
    n = int(round(test.duration_s * test.sample_rate_hz))
    t = np.arange(1, n + 1) / test.sample_rate_hz
    force = np.zeros((n, 2))
    step_s = test.rest_s + test.step_delay_s if test.waveform == "step" else None
    if step_s is not None:
        force[:, test.plane] = np.where(t >= step_s, test.amplitude_N, 0.0)
    else:
        phase = 2 * np.pi * test.frequency_hz * (t - test.rest_s)
        force[:, test.plane] = np.where(t >= test.rest_s, test.amplitude_N * np.sin(phase), 0.0)
    p = np.where(t >= test.rest_s, test.axial_force_N, 0.0)  # untouched during the rest, as a tare needs
    out = BeamPlant(test.plant_params, test.sample_rate_hz).step_block(force, p)
    f_s, tau_s = test.mount.root_to_wrench(out.root_reaction, p)
    reading = ForceTorqueSensor(test.noise).read(np.hstack([f_s, tau_s]), t)
    return TipForceRun(t, reading, out.tip_deflection_m, force, p, test.rest_s, step_s)


def relative_rms_error_pct(estimate: np.ndarray, truth: np.ndarray) -> float:
    """RMS of (estimate - truth) in percent of the truth's RMS."""
    estimate, truth = np.asarray(estimate, float), np.asarray(truth, float)
    return float(100.0 * np.sqrt(np.mean((estimate - truth) ** 2)) / np.sqrt(np.mean(truth**2)))
