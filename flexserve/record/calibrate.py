"""``flexserve calibrate IN.mcap``: identify the nozzle's E·I, first natural frequency, mass per length
and damping from a recording, and print the ``[beam]`` lines for ``web_config/flexserve.toml``.

What the recording must hold (both, in this order or any other):

* **a slow press sideways against a rigid surface** with the tool's orientation fixed: the TCP moves
  towards the surface transversally to the tool, the tip is held by the surface, so the tip
  deflection equals the TCP displacement past first contact and the transverse force grows as
  f = k w with the tip stiffness k = 1 / c(p) (= 3 EI / L^3 at p = 0, ``BeamModel.tip_compliance``).
  The slope of force against TCP displacement along the force's direction gives k, hence EI.
  A press *along* the tool axis identifies nothing about EI (the model's nozzle is axially rigid:
  the slope would be the surface's stiffness) and is refused. A compliant surface adds its own
  compliance in series (``--surface-stiffness``).
* **a tap or a release** (the load vanishing within a few ms, e.g. the tip slipping off an edge):
  the free vibration that follows shows in the F/T spectrum as a peak at the first damped
  frequency f_d; its half-power bandwidth Δf gives zeta1 = Δf / (2 f_1), f_1 = f_d / sqrt(1 - zeta1²).
  With EI known, rho·A follows from f_1 (frequencies scale as sqrt(EI / rhoA) at a given L).

The nozzle length L is not identifiable from these two (it enters both); it comes from the
recording's configuration (``--length-m`` to override). The mount (sensor → nozzle) too.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import scipy.optimize
from scipy.spatial.transform import Rotation

from flexserve.bus.schema import RobotState, WrenchBatch
from flexserve.config_loader import ConfigError
from flexserve.daemon.config import DaemonConfig, load_config
from flexserve.model import BeamModel, BeamParameters
from flexserve.record.configs import config_from_snapshot
from flexserve.record.mcap_io import Recording, RecordingError

BASELINE_S = 0.2  # force-free rest at the start of the recording, averaged as the zero
SMOOTH_S = 0.004  # moving mean for event detection (not for the fits)
PRESS_BAND = (0.2, 0.9)  # part of the loading ramp fitted, as fractions of the press's peak force
MIN_R2 = 0.99
RELEASE_WINDOW_S = 0.005  # a release drops the force by half its peak within this
RING_SKIP_S = 0.002  # after the release, before the free vibration is analysed
RING_S = 1.0  # free vibration analysed (at most)
MIN_PEAK_RATIO = 30.0  # peak power over the spectrum's median
FINE_ELEMENTS = 10  # discretisation the identified parameters are computed with (≈ the continuum)


class CalibrationError(ValueError):
    """The recording holds no usable press or tap; the text says what was looked for and found."""


@dataclass(frozen=True)
class Calibration:
    """Identified parameters and the figures they came from (SI units)."""

    length_m: float
    tip_stiffness_N_m: float
    press_r2: float
    press_force_span_N: float
    press_displacement_span_m: float
    press_axial_force_N: float
    bending_stiffness_Nm2: float
    damped_frequency_hz: float
    first_frequency_hz: float
    damping_zeta1: float
    mass_per_length_kg_m: float
    press_lever_arm_m: float = float("nan")
    sensor_noise_std: tuple[float, float, float, float, float, float] | None = None

    def toml(self, beam: BeamParameters, source: str) -> str:
        """The ``[beam]`` table to paste into web_config/flexserve.toml (density kept, area set), and the
        ``[estimation]`` noise lines measured over the force-free start."""
        area = self.mass_per_length_kg_m / beam.density_kg_m3
        noise = [] if self.sensor_noise_std is None else [
            "",
            f"[estimation]                      # sensor noise over the force-free start of {source} (per raw sample)",
            f"force_noise_std_N = {np.sqrt(np.mean(np.square(self.sensor_noise_std[:3]))):.4g}",
            f"torque_noise_std_Nm = {np.sqrt(np.mean(np.square(self.sensor_noise_std[3:]))):.4g}",
        ]
        return "\n".join([
            f"[beam]                            # identified by flexserve calibrate from {source}",
            (f"length_m = {self.length_m:.6g}                  # measured; the press's root moment per newton says "
             f"{self.press_lever_arm_m * 1e3:.4g} mm (L + p c(p)): a different length or mount offset shows there"),
            (f"bending_stiffness_Nm2 = {self.bending_stiffness_Nm2:.5g}   # tip stiffness {self.tip_stiffness_N_m:.5g} N/m "
             f"(press of {self.press_force_span_N:.3g} N over {self.press_displacement_span_m * 1e3:.3g} mm, R^2 {self.press_r2:.5f})"),
            f"density_kg_m3 = {beam.density_kg_m3:.6g}",
            (f"area_m2 = {area:.5g}                # effective: rho*A = {self.mass_per_length_kg_m:.5g} kg/m "
             f"from f1 = {self.first_frequency_hz:.5g} Hz"),
            f"damping_zeta1 = {self.damping_zeta1:.4g}              # half-power bandwidth of the {self.damped_frequency_hz:.5g} Hz peak",
            f"n_elements = {beam.n_elements}",
            *noise,
        ])


@dataclass(frozen=True)
class _Signals:
    time_s: np.ndarray  # (n,) F/T sample times, from the first sample
    rate_hz: float
    force_tip_N: np.ndarray  # (n, 2) transverse tip force, nozzle (y, z), baseline removed
    axial_N: np.ndarray  # (n,) p, compression positive
    tcp_m: np.ndarray  # (n, 3) TCP position at the F/T times, base frame
    R_world_nozzle: np.ndarray  # (3, 3) at the start
    noise_N: float  # 1 sigma of the transverse force in the baseline
    root_reaction: np.ndarray  # (n, 2, 2) Q_m per plane, baseline removed
    sensor_noise_std: np.ndarray  # (6,) 1 sigma of the raw wrench in the baseline [N, N m]


def _load(recording: Recording, config: DaemonConfig) -> _Signals:
    stamps, wrenches, robot_ns, poses = [], [], [], []
    for item in recording.messages({WrenchBatch, RobotState}):
        msg = item.decode()
        if isinstance(msg, WrenchBatch):
            stamps.append(msg.sample_stamp_ns)
            wrenches.append(msg.wrench_sensor)
        else:
            robot_ns.append(msg.sample_stamp_ns)
            poses.append(msg.tcp_pose_base)
    if not stamps or not robot_ns:
        raise CalibrationError(f"{recording.path}: needs raw F/T batches and robot states; it holds "
                               f"{len(stamps)} WrenchBatch and {len(robot_ns)} RobotState messages")
    sample_ns = np.concatenate(stamps)
    order = np.argsort(sample_ns, kind="stable")
    sample_ns, wrench = sample_ns[order], np.concatenate(wrenches)[order]
    all_robot_ns = np.concatenate(robot_ns)
    robot_order = np.argsort(all_robot_ns, kind="stable")
    robot_ns_a, pose = all_robot_ns[robot_order], np.concatenate(poses)[robot_order]
    t0 = int(sample_ns[0])
    t = (sample_ns - t0) * 1e-9
    tr = (robot_ns_a - t0) * 1e-9
    tcp = np.column_stack([np.interp(t, tr, pose[:, i]) for i in range(3)])
    duration = t[-1] - t[0]
    rate = (len(t) - 1) / duration if duration > 0 else float("nan")
    baseline = t < BASELINE_S
    if baseline.sum() < 50 or np.ptp(tcp[baseline], axis=0).max() > 2e-5:
        raise CalibrationError(f"{recording.path}: the first {BASELINE_S} s must be a force-free rest (the zero of the press)")
    sensor_noise = np.std(wrench[baseline], axis=0, ddof=1)
    wrench = wrench - wrench[baseline].mean(axis=0)
    q_m, p = config.mount.wrench_to_root(wrench[:, :3], wrench[:, 3:])
    force = -q_m[:, :, 0]  # transverse tip force = minus the clamp's reaction (statics; docs/model.md §4)
    R_world_tcp = Rotation.from_rotvec(pose[0, 3:]).as_matrix()
    return _Signals(t, rate, force, p, tcp, R_world_tcp @ config.mount.R_tcp_nozzle,
                    float(np.std(force[baseline], axis=0).max()), q_m, sensor_noise)


def _smooth(x: np.ndarray, samples: int) -> np.ndarray:
    kernel = np.ones(max(1, samples)) / max(1, samples)
    return np.convolve(x, kernel, mode="same")


def _release_index(s: _Signals) -> int:
    """First sample after the largest sudden drop of the transverse force (CalibrationError if none).

    The force is projected on its direction at its peak (signed): after a release it swings about
    zero at the first mode, so its magnitude would not drop but the signed value does.
    """
    smooth = np.column_stack([_smooth(s.force_tip_N[:, j], int(SMOOTH_S * s.rate_hz / 4)) for j in range(2)])
    magnitude = np.linalg.norm(smooth, axis=1)
    peak_index = int(np.argmax(magnitude))
    direction = smooth[peak_index] / max(float(magnitude[peak_index]), 1e-12)
    signed = smooth @ direction
    lag = max(1, int(RELEASE_WINDOW_S * s.rate_hz))
    drop = signed[:-lag] - signed[lag:]
    i = int(np.argmax(drop)) if len(drop) else 0
    peak = float(signed[: i + 1].max()) if len(drop) else 0.0
    if len(drop) == 0 or drop[i] < 0.5 * peak or drop[i] < 20 * s.noise_N:
        raise CalibrationError(
            f"no usable tap or release: the transverse tip force never drops by half its peak within {RELEASE_WINDOW_S * 1e3:g} ms "
            f"(largest drop {drop[i] if len(drop) else 0:.3g} N, peak {peak:.3g} N, noise {s.noise_N:.2g} N); "
            "release a sideways load suddenly (slip off an edge) or tap the tip")
    # the release starts where the signed force leaves its level before the drop
    before = signed[max(0, i - lag) : i + 1]
    return max(0, i - lag) + int(np.argmax(before))


def identify_press(s: _Signals, end: int, beam: BeamParameters, surface_stiffness_N_m: float,
                   ) -> tuple[float, float, float, float, float, float, float]:
    """(k [N/m], EI [N m^2], R^2, force span [N], displacement span [m], mean p [N], lever arm [m]) of the
    loading ramp; the lever arm is the root moment per newton of shear, Σ R_theta R_w / Σ R_w² (eq. 17 static)."""
    magnitude = _smooth(np.linalg.norm(s.force_tip_N[:end], axis=1), int(SMOOTH_S * s.rate_hz))
    peak = float(magnitude.max()) if end else 0.0
    if peak < 20 * s.noise_N:
        raise CalibrationError(f"no usable press: the transverse tip force before the release peaks at {peak:.3g} N, "
                               f"under 20 x the noise ({s.noise_N:.2g} N); press the tip sideways against a rigid surface")
    above_low = np.flatnonzero(magnitude >= PRESS_BAND[0] * peak)
    start = int(above_low[0])
    above_high = np.flatnonzero(magnitude[start:] >= PRESS_BAND[1] * peak)
    stop = start + int(above_high[0])
    window = slice(start, stop)
    axial = float(np.mean(s.axial_N[window]))
    force = s.force_tip_N[window]
    direction = force.mean(axis=0)
    if abs(axial) > np.linalg.norm(direction):
        raise CalibrationError(f"no usable press: the load is mostly along the tool axis (p = {axial:.3g} N against "
                               f"{np.linalg.norm(direction):.3g} N sideways); an axial press measures the surface, not EI: "
                               "press sideways (transverse to the tool)")
    direction /= np.linalg.norm(direction)
    along_world = s.R_world_nozzle[:, 1:] @ direction  # where the surface pushes the tip
    f = force @ direction
    d = -(s.tcp_m[window] - s.tcp_m[start]) @ along_world  # TCP travel towards the surface
    if stop - start < 100 or np.ptp(d) < 2e-5:
        raise CalibrationError(f"no usable press: the loading ramp spans {stop - start} samples and "
                               f"{np.ptp(d) * 1e6:.3g} µm of TCP travel (need >= 100 samples and 20 µm); press slowly")
    slope, intercept = np.polyfit(d, f, 1)
    residual = f - (slope * d + intercept)
    r2 = 1.0 - float(np.sum(residual**2) / np.sum((f - f.mean()) ** 2))
    if r2 < MIN_R2 or slope <= 0:
        raise CalibrationError(f"no usable press: force against TCP travel is not a line (slope {slope:.4g} N/m, R^2 {r2:.4f} "
                               f"< {MIN_R2}); keep the orientation fixed and the surface rigid")
    k = slope if not np.isfinite(surface_stiffness_N_m) else 1.0 / (1.0 / slope - 1.0 / surface_stiffness_N_m)

    def stiffness_error(ei: float) -> float:
        return 1.0 / BeamModel(replace(beam, bending_stiffness_Nm2=ei)).tip_compliance(axial) - k

    guess = k * beam.length_m**3 / 3.0
    ei = scipy.optimize.brentq(stiffness_error, guess / 3.0, guess * 3.0, xtol=guess * 1e-9)
    shear, moment = s.root_reaction[window, :, 0], s.root_reaction[window, :, 1]
    lever = float(np.sum(shear * moment) / np.sum(shear**2))
    return float(k), float(ei), r2, float(np.ptp(f)), float(np.ptp(d)), axial, lever


def identify_ringing(s: _Signals, release: int) -> tuple[float, float]:
    """(damped frequency f_d [Hz], zeta1) from the spectrum of the free vibration after ``release``."""
    start = release + int(RING_SKIP_S * s.rate_hz)
    stop = min(len(s.time_s), start + int(RING_S * s.rate_hz))
    if stop - start < 0.05 * s.rate_hz:
        raise CalibrationError(f"no usable tap or release: only {(stop - start) / s.rate_hz:.3g} s of data after it (need 0.05 s)")
    x = s.force_tip_N[start:stop]
    x = x - x[-len(x) // 4 :].mean(axis=0)  # the settled end is the new zero
    direction = x[: len(x) // 10].std(axis=0)
    signal = x @ (direction / np.linalg.norm(direction))
    n_fft = 1 << int(np.ceil(np.log2(len(signal) * 32)))
    power = np.abs(np.fft.rfft(signal, n_fft)) ** 2
    freq = np.fft.rfftfreq(n_fft, 1.0 / s.rate_hz)
    band = (freq > 2.0) & (freq < 0.45 * s.rate_hz)
    i = int(np.flatnonzero(band)[np.argmax(power[band])])
    ratio = power[i] / np.median(power[band])
    half = power[i] / 2.0
    below = np.flatnonzero(power[:i] < half)
    above = np.flatnonzero(power[i:] < half)
    if ratio < MIN_PEAK_RATIO or not len(below) or not len(above):
        raise CalibrationError(f"no usable tap or release: no clear resonance after it (peak {freq[i]:.4g} Hz at {ratio:.3g} x "
                               f"the median power, need {MIN_PEAK_RATIO:g} x with both half-power points)")
    lo, hi = int(below[-1]), i + int(above[0])
    f_lo = np.interp(half, [power[lo], power[lo + 1]], [freq[lo], freq[lo + 1]])
    f_hi = np.interp(half, [power[hi], power[hi - 1]], [freq[hi], freq[hi - 1]])
    # parabolic refinement of the peak on the (fine, zero-padded) grid
    a, b, c = power[i - 1], power[i], power[i + 1]
    f_d = freq[i] + 0.5 * (a - c) / (a - 2 * b + c) * (freq[1] - freq[0])
    zeta = (f_hi - f_lo) / (2.0 * f_d)
    return float(f_d), float(zeta)


def calibrate(recording: Recording, config: DaemonConfig, length_m: float | None = None,
              surface_stiffness_N_m: float = float("inf")) -> Calibration:
    """Identify the nozzle from one recording (module docstring); CalibrationError if it cannot."""
    beam = config.beam if length_m is None else replace(config.beam, length_m=length_m)
    signals = _load(recording, replace(config, beam=beam))
    release = _release_index(signals)
    k, ei, r2, force_span, travel, axial, lever = identify_press(signals, release, beam, surface_stiffness_N_m)
    f_d, zeta = identify_ringing(signals, release)
    f_1 = f_d / np.sqrt(1.0 - zeta**2)
    trial = replace(beam, bending_stiffness_Nm2=ei, n_elements=FINE_ELEMENTS, damping_zeta1=0.0, damping_alpha_m_Ns_m2=None)
    f_model = BeamModel(trial).eigenfrequencies_hz(0.0)[0]
    rho_a = trial.mass_per_length_kg_m * (f_model / f_1) ** 2
    return Calibration(beam.length_m, k, r2, force_span, travel, axial, ei, f_d, float(f_1), zeta, float(rho_a), lever,
                       tuple(float(v) for v in signals.sensor_noise_std))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="MCAP file with a sideways press and a tap/release")
    parser.add_argument("--config", type=Path, help="daemon configuration for the mount and L (default: the one in the recording)")
    parser.add_argument("--length-m", type=float, help="nozzle length L [m] (default: [beam] length_m of the configuration)")
    parser.add_argument("--surface-stiffness", type=float, default=float("inf"), metavar="N_PER_M",
                        help="stiffness of the pressed surface, removed in series (default: rigid)")


def run(args: argparse.Namespace) -> int:
    try:
        recording = Recording(args.recording)
        snapshot = recording.config_json()
        if args.config is not None:
            config = load_config(args.config)
        elif snapshot is not None:
            config = config_from_snapshot(snapshot, f"{args.recording} (config metadata)")
        else:
            config = load_config()
            print(f"flexserve calibrate: {args.recording} holds no daemon configuration; using {config.source}", file=sys.stderr)
        result = calibrate(recording, config, args.length_m, args.surface_stiffness)
    except (RecordingError, ConfigError, CalibrationError) as error:
        print(f"flexserve calibrate: {error}", file=sys.stderr)
        return 2
    if recording.truncated:
        print(f"flexserve calibrate: note: {recording.describe()}", file=sys.stderr)
    print(result.toml(config.beam if args.length_m is None else replace(config.beam, length_m=args.length_m), args.recording.name))
    return 0
