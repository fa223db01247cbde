"""PNG figures for `flexserve reproduce --plots DIR`, laid out like the paper's Fig. 6 and Fig. 9."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from flexserve.reproduce import TipForceResult


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig6(path: Path, clean: "TipForceResult", noisy: "TipForceResult") -> Path:
    """Tip deflection and force: truth vs the UIO (noise-free) and the default with noise; the noisy UIO apart."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 8))
    run = clean.run
    for ax, truth, scale, label in ((axes[0], run.tip_deflection_m[:, 0], 1e3, "tip deflection w(L) [mm]"),
                                    (axes[1], run.tip_force_N[:, 0], 1.0, "tip force [N]")):
        ax.plot(run.time_s, scale * truth, "k", lw=2.5, label="plant truth (N = 10)")
        index = 0 if ax is axes[0] else 1
        for result, name, text, colour in ((clean, "uio", "UIO, noise-free", "C0"), (noisy, "quasistatic", "quasi-static WLS, Axia80 noise", "C2")):
            e = result.estimates[name]
            value = e.tip_deflection_m[:, 0] if index == 0 else e.tip_force_N[:, 0]
            ax.plot(result.time_s, scale * value, colour, lw=1, label=text)
        ax.set_ylabel(label)
    e = noisy.estimates["uio"]
    axes[2].plot(noisy.time_s, e.tip_force_N[:, 0], "C3", lw=0.6, label="UIO, Axia80 noise")
    axes[2].plot(run.time_s, run.tip_force_N[:, 0], "k", lw=2.5, label="applied")
    axes[2].set_ylabel("tip force [N]")
    axes[2].set_xlabel("time [s]")
    axes[0].set_title("Fig. 6 rerun: 1 N, 1 Hz tip force at 7812 Hz, estimates at 500 Hz")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig9(path: Path, membrane) -> Path:
    """Angular error of the normal estimate along the membrane path."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(membrane.time_s, membrane.angular_error_deg, "C3")
    f = membrane.figures
    ax.set_title(f"Fig. 9 rerun: normal angular error on the L-shaped membrane\n"
                 f"mean {f['mean_deg']:.2f}°, std {f['std_deg']:.2f}°, max {f['max_deg']:.2f}° (paper: 8.02°, 3.22°, < 15°)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("angular error [deg]")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(directory: Path, clean: "TipForceResult", noisy: "TipForceResult", membrane=None) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = [fig6(directory / "fig6_tip_force.png", clean, noisy)]
    if membrane is not None:
        paths.append(fig9(directory / "fig9_membrane_normal.png", membrane))
    return paths
