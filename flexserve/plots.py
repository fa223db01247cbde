"""PNG figures for `flexserve reproduce --plots DIR`: the paper's Fig. 6 and 9 and every added row.

Estimator names as in the README: "quasi-static WLS" (the default), "Kalman smoother" (the dynamic
estimator), "UIO" (the paper's observer). Where an estimate lies on the truth, a panel of its error
beside it keeps the curves apart.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the results of flexserve.reproduce (MembraneResult, TipForceResult) are named as strings:
    # reproduce imports this module, not the other way round
    from flexserve.experiments.control_experiment import ClosedLoopResult
    from flexserve.experiments.normal_paths import NormalRun

NAMES = {"quasistatic": "quasi-static WLS", "kalman": "Kalman smoother", "uio": "UIO"}
STYLES = {"quasistatic": ("C2", "-"), "kalman": ("C0", "--"), "uio": ("C3", ":")}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    for ax in fig.axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def _truth_at(result: "TipForceResult", column: np.ndarray) -> np.ndarray:
    return np.interp(result.time_s, result.run.time_s, column)


def fig6(path: Path, clean: "TipForceResult", noisy: "TipForceResult") -> Path:
    """Tip deflection and force against the truth, their errors apart, and the noisy UIO on its own scale."""
    plt = _pyplot()
    fig, axes = plt.subplots(5, 1, sharex=True, figsize=(8, 11))
    run = clean.run
    cases = ((clean, "uio", "UIO, noise-free"), (noisy, "quasistatic", "quasi-static WLS, Axia80 noise"))
    for row, (truth, scale, unit, label) in enumerate(((run.tip_deflection_m[:, 0], 1e3, "mm", "tip deflection w(L)"),
                                                       (run.tip_force_N[:, 0], 1.0, "N", "tip force"))):
        value_ax, error_ax = axes[2 * row], axes[2 * row + 1]
        value_ax.plot(run.time_s, scale * truth, "k", lw=3, alpha=0.35, label="plant truth (N = 10)")
        for result, name, text in cases:
            e = result.estimates[name]
            value = (e.tip_deflection_m if row == 0 else e.tip_force_N)[:, 0]
            colour, style = STYLES[name]
            value_ax.plot(result.time_s, scale * value, color=colour, ls=style, lw=1, label=text)
            error_ax.plot(result.time_s, 1e3 * scale * (value - _truth_at(result, truth)), color=colour, ls=style, lw=0.8, label=text)
        value_ax.set_ylabel(f"{label} [{unit}]")
        error_ax.set_ylabel(f"error [{'µm' if row == 0 else 'mN'}]")
    e = noisy.estimates["uio"]
    axes[4].plot(noisy.time_s, e.tip_force_N[:, 0], color="C3", lw=0.6, label="UIO, Axia80 noise")
    axes[4].plot(run.time_s, run.tip_force_N[:, 0], "k", lw=2.5, label="applied")
    axes[4].set_ylabel("tip force [N]")
    axes[4].set_xlabel("time [s]")
    axes[0].set_title("Fig. 6 rerun: 1 N, 1 Hz tip force at 7812 Hz, estimates at 500 Hz")
    return _save(fig, path)


def _crease_lines(ax, times_s: np.ndarray, label: bool = True) -> None:
    for i, t in enumerate(times_s):
        ax.axvline(t, color="0.4", ls="--", lw=0.8, label="crease (membrane edge)" if label and i == 0 else None)


def fig9(path: Path, membrane: "MembraneResult") -> Path:
    """Angular error of the normal estimate along the membrane path, creases marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(membrane.time_s, membrane.angular_error_deg, ".", color="C3", ms=2, label="flexserve (judged samples)")
    _crease_lines(ax, membrane.crease_times_s)
    ax.axhline(8.02, color="C1", lw=1, label="paper's experiment: mean 8.02°")
    f = membrane.figures
    ax.set_title(f"Fig. 9 rerun: normal angular error on the L-shaped membrane\n"
                 f"mean {f['mean_deg']:.2f}°, std {f['std_deg']:.2f}°, max {f['max_deg']:.2f}° "
                 f"(≥ 5 mm from a crease {f['max_deg_interior']:.2f}°); paper: 8.02°, 3.22°, < 15°")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("angular error [deg]")
    return _save(fig, path)


def normal_paths(path: Path, paths: dict[str, "MembraneResult"]) -> Path:
    """The normal error along every membrane path, one panel each, creases marked."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(paths), 1, figsize=(8, 2.6 * len(paths)), squeeze=False)
    for ax, (name, result) in zip(axes[:, 0], paths.items()):
        ax.plot(result.time_s, result.angular_error_deg, ".", color="C3", ms=2, label=f"membrane, {name.replace('_', ' ')}")
        _crease_lines(ax, result.crease_times_s)
        ax.axhline(5.0, color="C1", lw=0.8, label="5° (target ≥ 5 mm from a crease)")
        ax.set_ylabel("error [deg]")
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title("Normal angular error on the membrane along several paths")
    return _save(fig, path)


def normal_planes(path: Path, planes: dict[str, "NormalRun"]) -> Path:
    """The normal error on tilted planes from the start of the slide."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    styles = {"fall_line": "-", "level_line": "--", "circle": ":", "zigzag": "-."}  # one colour per tilt
    tilts = list(dict.fromkeys(label.split("_deg_")[0] for label in planes))
    for label, run in planes.items():
        tilt, shape = label.split("_deg_")
        ax.semilogy(run.time_s - run.slide_start_s, np.maximum(run.error_deg, 1e-3), color=f"C{tilts.index(tilt)}",
                    ls=styles.get(shape, "-"), lw=1.2, label=label.replace("_", " "))
    ax.axhline(2.0, color="k", lw=0.8, label="2°")
    ax.axvline(0.3, color="0.5", ls=":", lw=1, label="0.3 s target")
    ax.set_xlim(0, 1.0)
    ax.set_xlabel("time since the slide started [s]")
    ax.set_ylabel("angular error [deg]")
    ax.set_title("Normal on tilted planes (vertical tool, 12 mm/s): lines, a circle, a zig-zag")
    return _save(fig, path)


def dynamic_force(path: Path, dynamic: dict[str, "TipForceResult"]) -> Path:
    """Tip-force errors at 5 and 20 Hz and the 2 N step: the Kalman smoother beside the quasi-static WLS."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 9))
    for ax, key in zip(axes[:2], ("5_hz", "20_hz")):
        result = dynamic[key]
        truth = _truth_at(result, result.run.tip_force_N[:, 0])
        for name, e in result.estimates.items():
            colour, style = STYLES[name]
            ax.plot(result.time_s, 1e3 * (e.tip_force_N[:, 0] - truth), color=colour, ls=style, lw=0.8, label=NAMES[name])
        ax.set_ylabel("force error [mN]")
        ax.set_title(f"1 N tip force at {key.split('_')[0]} Hz, Axia80-class noise")
        ax.set_xlim(result.run.force_start_s, result.time_s[-1])
    step = dynamic["step_2N"]
    axes[2].plot(step.run.time_s, step.run.tip_force_N[:, 0], "k", lw=3, alpha=0.35, label="applied")
    for name, e in step.estimates.items():
        colour, style = STYLES[name]
        axes[2].plot(step.time_s, e.tip_force_N[:, 0], color=colour, ls=style, lw=1, label=NAMES[name])
    axes[2].axhspan(2.0 * 0.98, 2.0 * 1.02, color="C1", alpha=0.2, label="± 2 %")
    axes[2].set_xlim(step.run.step_s - 0.02, step.run.step_s + 0.25)
    axes[2].set_ylabel("tip force [N]")
    axes[2].set_xlabel("time [s]")
    axes[2].set_title("2 N step")
    return _save(fig, path)


def closed_loop_figure(path: Path, result: "ClosedLoopResult") -> Path:
    """Closed loop on the membrane: the true normal force against the set point, and the normal error."""
    from flexserve.estimation.surfaces import angle_between_deg

    plt = _pyplot()
    trace = result.trace
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    axes[0].plot(trace.time_s, trace.true_normal_force_N, color="C0", lw=1, label="true normal force")
    axes[0].plot(trace.time_s, trace.normal_force_estimate_N, color="C2", ls="--", lw=0.8, label="estimated (controller's)")
    axes[0].axhline(result.reference.normal_force_N, color="k", lw=0.8, label="set point")
    axes[0].set_ylabel("normal force [N]")
    error = angle_between_deg(trace.normal_estimate, trace.true_normal)
    axes[1].plot(trace.time_s, error, color="C3", lw=0.8, label="normal angular error")
    axes[1].set_ylabel("error [deg]")
    axes[1].set_xlabel("time [s]")
    f = result.figures
    axes[0].set_title(f"Closed loop on the membrane line: force RMS error {f['force_rms_error_N']:.3f} N, "
                      f"path RMS {f['path_rms_error_mm']:.3f} mm")
    return _save(fig, path)


def write_figures(directory: Path, clean: "TipForceResult", noisy: "TipForceResult", membrane=None, dynamic=None,
                  paths=None, planes=None, closed_loop=None) -> list[Path]:
    """Every figure there are results for; returns the files written."""
    directory.mkdir(parents=True, exist_ok=True)
    written = [fig6(directory / "fig6_tip_force.png", clean, noisy)]
    if membrane is not None:
        written.append(fig9(directory / "fig9_membrane_normal.png", membrane))
    if paths:
        written.append(normal_paths(directory / "normal_membrane_paths.png", paths))
    if planes:
        written.append(normal_planes(directory / "normal_planes.png", planes))
    if dynamic:
        written.append(dynamic_force(directory / "dynamic_tip_force.png", dynamic))
    if closed_loop is not None:
        written.append(closed_loop_figure(directory / "closed_loop_membrane.png", closed_loop))
    return written
