"""The closed-loop experiment for ``flexserve reproduce``: press 2 N and follow a path on the plane or the membrane.

The robot starts out of contact 1 mm above the path's start, approaches, presses, follows a straight
path at 8 mm/s with the force along the estimated normal, and the figures compare with the
plant's truth:

* normal force tracking: the true force along the true normal minus the set point (RMS, max; and
  the same in the membrane's interior, 5 mm away from its edges);
* path error: the distance of the true tip's shadow from the path (cross-track, RMS, max);
* normal error: angle between the estimated and the true normal while controlled (on the
  membrane only on it, away from the re-entrant corner, as in the open-loop Fig. 9 rerun);
* time in contact: true contact time and its fraction from the first contact to the path's end.

All are judged from ``settle_s`` after the first contact to the end of the path. The membrane's
path crosses the creases where it meets the flat base (slope jumps of ~20 and ~40 deg); the force
maxima come from there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from flexserve.experiments.closed_loop import (
    LIVE_DELAY_CYCLES,
    ClosedLoop,
    LoopConfig,
    LoopTrace,
    commanded_twist_above,
)
from flexserve.control.reference import DEFAULT_PATH_SPEED_M_S, PathReference
from flexserve.estimation.surfaces import (
    MembraneConfig,
    MembraneSurface,
    angle_between_deg,
)
from flexserve.sim.plant import PlantConfig
from flexserve.sim.scenarios import (
    MEMBRANE_CENTRE_M,
    PLANE_POINT_M,
    CommandedTwist,
    tabulated_membrane,
    tilted_plane,
)
from flexserve.sim.sensor import SensorNoise

__all__ = ["ClosedLoopResult", "closed_loop_experiment"]

Surface = Literal["membrane", "plane"]
CORNER_MARGIN_M = 0.005
EDGE_MARGIN_M = 0.005  # "interior": this far from the membrane's edges and its re-entrant corner


@dataclass(frozen=True)
class ClosedLoopResult:
    """The trace, the reference it followed, the judged cycles and the figures (see module docstring)."""

    trace: LoopTrace
    reference: PathReference
    judged: np.ndarray  # (m,) bool: cycles the force and path figures are taken over
    figures: dict[str, float | bool | str]


def _setup(surface: Surface, start_offset_m: float, path_length_m: float | None, speed_m_s: float, force_N: float,
           config: LoopConfig) -> tuple[CommandedTwist, PathReference]:
    """Scenario and reference: the membrane's Fig. 9 line at y = 25 mm (110 mm, from the flat base
    5 mm before the membrane's edge), or 60 mm down the 20 deg plane; the part from ``start_offset_m``
    on, ``path_length_m`` long (None: to the end). The tip starts 1 mm above the surface."""
    if surface == "membrane":
        x0, y0, _ = MEMBRANE_CENTRE_M
        origin, full, height_field = (x0 - 0.055, y0 - 0.025), 0.110, tabulated_membrane()
    elif surface == "plane":
        x0, y0, _ = PLANE_POINT_M
        origin, full, height_field = (x0 - 0.03, y0), 0.060, tilted_plane()
    else:
        raise ValueError(f"surface = {surface!r}: 'membrane' or 'plane'")
    if not 0 <= start_offset_m < full:
        raise ValueError(f"start_offset_m = {start_offset_m!r}: must be in [0, {full})")
    length = full - start_offset_m if path_length_m is None else path_length_m
    if not 0 < length <= full - start_offset_m:
        raise ValueError(f"path_length_m = {path_length_m!r}: must be in (0, {full - start_offset_m:g}]")
    start = (origin[0] + start_offset_m, origin[1])
    scenario = commanded_twist_above(height_field, start, 0.001, config.plant)
    reference = PathReference.line((*start, 0.0), (start[0] + length, start[1], 0.0), speed_m_s=speed_m_s, normal_force_N=force_N)
    return scenario, reference


def closed_loop_experiment(
    surface: Surface = "membrane",
    seed: int = 0,
    start_offset_m: float = 0.0,
    path_length_m: float | None = None,
    speed_m_s: float = DEFAULT_PATH_SPEED_M_S,
    force_N: float = 2.0,
    settle_s: float = 0.5,
    config: LoopConfig | None = None,
) -> ClosedLoopResult:
    """Run the closed loop offline until the path is done (or a stop) and compute the figures.

    start_offset_m / path_length_m: the part of the path to follow (default: all of it, 110 mm on the
    membrane, ~14 s simulated at 8 mm/s; 60 mm on the plane).
    ``config`` None: the defaults with Axia80-class noise seeded by ``seed`` and the live loop's
    transport delay (:data:`~flexserve.experiments.closed_loop.LIVE_DELAY_CYCLES`).
    """
    config = config if config is not None else LoopConfig(plant=PlantConfig(noise=SensorNoise(seed=seed)), delay_cycles=LIVE_DELAY_CYCLES)
    scenario, reference = _setup(surface, start_offset_m, path_length_m, speed_m_s, force_N, config)
    loop = ClosedLoop(scenario, reference, config)
    max_cycles = round((3.0 + 1.5 * reference.length_m / speed_m_s) * config.controller.rate_hz)
    done_at = None
    while loop.cycles < max_cycles:
        command = loop.tick()
        if command is None:
            continue
        if not command.active:
            break
        if done_at is None and command.path_done:
            done_at = loop.cycles
        if done_at is not None and loop.cycles >= done_at + round(0.1 * config.controller.rate_hz):
            break
    trace = loop.trace()
    result = _figures(trace, reference, surface, settle_s, config.controller.rate_hz, done_at is not None)
    result.figures.update(speed_mm_s=1e3 * speed_m_s, transport_delay_ms=1e3 * config.delay_cycles / config.controller.rate_hz)
    return result


def _figures(trace: LoopTrace, reference: PathReference, surface: Surface, settle_s: float, rate_hz: float,
             completed: bool) -> ClosedLoopResult:
    contact_cycles = np.flatnonzero(trace.true_in_contact)
    if contact_cycles.size == 0:
        raise RuntimeError("closed-loop experiment: the tool never touched the surface")
    first = trace.time_s[contact_cycles[0]]
    controlled = trace.time_s >= first
    modes = np.array(trace.mode)
    judged = (trace.time_s >= first + settle_s) & (modes == "contact")
    if not judged.any():
        raise RuntimeError("closed-loop experiment: nothing left to judge after settling")
    force_error = trace.true_normal_force_N[judged] - reference.normal_force_N
    path_error = reference.cross_track_m(trace.tip_m[judged])
    normal_judged = judged & trace.true_in_contact
    interior = judged.copy()
    if surface == "membrane":
        membrane = MembraneSurface(MembraneConfig(origin_m=MEMBRANE_CENTRE_M))
        x, y = trace.tip_m[:, 0], trace.tip_m[:, 1]
        normal_judged &= membrane.contains(x, y) & membrane.away_from_corner(x, y, CORNER_MARGIN_M)
        m = EDGE_MARGIN_M
        interior &= membrane.away_from_corner(x, y, m) & np.logical_and.reduce(
            [membrane.contains(x + dx, y + dy) for dx, dy in ((m, 0), (-m, 0), (0, m), (0, -m))])
    interior_error = trace.true_normal_force_N[interior] - reference.normal_force_N
    normal_error = angle_between_deg(trace.normal_estimate[normal_judged], trace.true_normal[normal_judged])
    period = 1.0 / rate_hz
    stops = [r for r in trace.stop_reason if r]
    figures: dict[str, float | bool | str] = {
        "force_setpoint_N": reference.normal_force_N,
        "force_rms_error_N": float(np.sqrt(np.mean(force_error**2))),
        "force_max_error_N": float(np.max(np.abs(force_error))),
        "force_rms_error_interior_N": float(np.sqrt(np.mean(interior_error**2))) if interior_error.size else float("nan"),
        "force_max_error_interior_N": float(np.max(np.abs(interior_error))) if interior_error.size else float("nan"),
        "path_rms_error_mm": float(1e3 * np.sqrt(np.mean(path_error**2))),
        "path_max_error_mm": float(1e3 * np.max(path_error)),
        "normal_mean_error_deg": float(normal_error.mean()) if normal_error.size else float("nan"),
        "normal_max_error_deg": float(normal_error.max()) if normal_error.size else float("nan"),
        "time_in_contact_s": float(np.count_nonzero(trace.true_in_contact & controlled) * period),
        "contact_fraction": float(np.count_nonzero(trace.true_in_contact & controlled) / np.count_nonzero(controlled)),
        "judged_s": float(np.count_nonzero(judged) * period),
        "path_length_mm": 1e3 * reference.length_m,
        "path_completed": completed,
        "stop_reason": stops[0] if stops else "",
    }
    return ClosedLoopResult(trace=trace, reference=reference, judged=judged, figures=figures)
