"""Surface-normal estimation on the full plant along several paths: the membrane (Fig. 9) and tilted planes.

Each run slides the tool (vertical, ~2 N, 12 mm/s) along a path (a polyline: lines, an arc, a circle, a
zig-zag) with
:class:`~flexserve.sim.scenarios.SurfaceSlide`, feeds the plant's F/T readings and TCP states
through the same :class:`~flexserve.core.pipeline.EstimationPipeline` as the daemon (tared on the
approach, which starts out of contact) and compares the estimated normal with the plant's true
normal under the tip. Optional disturbances: the F/T noise level, white noise on the reported TCP
velocity (drawn per 500 Hz robot tick).

Figures (degrees, seconds):

* membrane: mean / std / max of the error while the tip slides on the membrane (not its flat
  base), from ``transient_s`` after the slide starts, 5 mm away from the re-entrant corner, as the
  paper's Fig. 9; ``*_interior`` only ≥ 5 mm from a crease (the membrane's edge, where its slope
  meets the flat base); and the worst time to re-converge below 5° after crossing a crease, until
  the path reaches the next crease band (``reconverge_s``);
* plane: the time from the start of the slide until the error stays below 2° and until it first
  gets there; the largest error after that (at a zig-zag's corners the tip sticks while the TCP
  turns, and the contact velocity, which ignores the deflection rate, briefly is not the tip's) and
  the final error.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from flexserve.core.pipeline import EstimationPipeline, PipelineConfig, RobotBlock, SensorBlock
from flexserve.devices.rdt import is_saturated
from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, angle_between_deg
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.scenarios import MEMBRANE_CENTRE_M, PLANE_POINT_M, SurfaceSlide, tabulated_membrane, tilted_plane
from flexserve.sim.sensor import SensorNoise

__all__ = ["MEMBRANE_PATHS", "PLANE_PATHS", "MembraneJudgement", "NormalRun", "membrane_figures", "membrane_path", "normal_run",
           "plane_figures", "plane_path"]

BLOCK_SAMPLES = 64  # ~8 ms of sensor samples per pipeline call, as the daemon does
TARE_S = 0.5  # the approach starts out of contact: the pipeline tares over its first 0.5 s
CREASE_BAND_M = 0.005
CORNER_MARGIN_M = 0.005
RECONVERGED_DEG = 5.0
PLANE_CONVERGED_DEG = 2.0
ROBOT_RATE_HZ = 500.0



def _arc(centre: tuple[float, float], radius: float, from_deg: float, to_deg: float, corners: int) -> tuple[tuple[float, float], ...]:
    """``corners`` + 1 points on a circle, from one angle to the other (a polygon the slide follows)."""
    angles = np.deg2rad(np.linspace(from_deg, to_deg, corners + 1))
    return tuple((centre[0] + radius * float(np.cos(a)), centre[1] + radius * float(np.sin(a))) for a in angles)


#: Membrane paths in its unit coordinates (half-width 1 = 50 mm), as polylines: the paper's line at
#: y = -0.5 both ways, a diagonal that passes the re-entrant corner 18 mm away, and an arc that sags
#: from the line's ends to y = -0.8 (radius 2.17, so the sliding direction turns by 61 deg). All
#: start and end on the flat base.
MEMBRANE_PATHS = {
    "line": ((-1.1, -0.5), (1.1, -0.5)),
    "line_reversed": ((1.1, -0.5), (-1.1, -0.5)),
    "diagonal": ((-0.6, -1.1), (1.1, 0.6)),
    "arc": _arc((0.0, 1.367), 2.167, 239.5, 300.5, 48),
}

#: Slides on a tilted plane in metres from :data:`PLANE_POINT_M` (the plane rises towards -x): down the
#: fall line, along the level line, a circle of 6 mm radius (the sliding direction turns once round)
#: and a zig-zag of four 10.6 mm legs at +-45 deg to the fall line.
PLANE_PATHS = {
    "fall_line": ((-0.015, 0.0), (0.015, 0.0)),
    "level_line": ((0.0, -0.015), (0.0, 0.015)),
    "circle": _arc((0.0, 0.0), 0.006, 180.0, 540.0, 72),
    "zigzag": ((-0.015, -0.00375), (-0.0075, 0.00375), (0.0, -0.00375), (0.0075, 0.00375), (0.015, -0.00375)),
}


@dataclass(frozen=True)
class NormalRun:
    """Per estimate while sliding: time, estimated and true normal, their angle, contact point (x, y),
    and the slide's start and end."""

    time_s: np.ndarray
    normal_world: np.ndarray
    true_normal_world: np.ndarray
    error_deg: np.ndarray
    contact_xy_m: np.ndarray
    slide_start_s: float
    slide_end_s: float


def _slide(name: str, surface, offset_xy_m: tuple[float, float], points_m, speed_m_s: float) -> SurfaceSlide:
    xy = [(offset_xy_m[0] + x, offset_xy_m[1] + y) for x, y in points_m]
    return SurfaceSlide(name, surface, xy[0], xy[-1], via_xy_m=tuple(xy[1:-1]), speed_m_s=speed_m_s)


def membrane_path(name: str, speed_m_s: float = 0.012) -> SurfaceSlide:
    """One of :data:`MEMBRANE_PATHS` on the tabulated membrane at :data:`MEMBRANE_CENTRE_M`."""
    scale = MembraneConfig().scale_xy_m
    points = [(scale * u, scale * v) for u, v in MEMBRANE_PATHS[name]]
    return _slide(f"membrane {name}", tabulated_membrane(), MEMBRANE_CENTRE_M[:2], points, speed_m_s)


def plane_path(tilt_deg: float, name: str, speed_m_s: float = 0.012) -> SurfaceSlide:
    """One of :data:`PLANE_PATHS` on a plane tilted by ``tilt_deg`` (rising towards -x)."""
    return _slide(f"plane {tilt_deg:g} deg {name}", tilted_plane(tilt_deg), PLANE_POINT_M[:2], PLANE_PATHS[name], speed_m_s)


def normal_run(scenario: SurfaceSlide, pipeline: PipelineConfig | None = None, noise: SensorNoise | None = None,
               speed_noise_m_s: float = 0.0, seed: int = 0) -> NormalRun:
    """Approach, dwell and slide on the plant; the errors of every estimate from the slide's start on."""
    plant_config = PlantConfig(noise=noise if noise is not None else SensorNoise(seed=seed))
    plant = Plant(scenario, plant_config)
    config = pipeline if pipeline is not None else PipelineConfig()
    estimator = EstimationPipeline(replace(config, holder_mass_kg=plant_config.holder_mass_kg,
                                           holder_com_sensor_m=plant_config.holder_com_sensor_m))
    _, slide_start, slide_end, _, _ = scenario.phase_ends_s
    rng = np.random.default_rng(seed + 1000)
    tare_blocks: list[tuple[SensorBlock, RobotBlock]] | None = []
    times, normals, truths, xy = [], [], [], []
    while plant.time_s < slide_end:
        b = plant.step(BLOCK_SAMPLES)
        speed = np.hstack([b.tcp_velocity_m_s, b.tcp_angular_velocity_rad_s])
        if speed_noise_m_s > 0:  # one draw per robot tick, held over its F/T samples
            ticks = np.floor(b.time_s * ROBOT_RATE_HZ).astype(np.int64)
            fresh = np.concatenate([[True], np.diff(ticks) > 0])
            draws = rng.standard_normal((int(fresh.sum()), 3)) * speed_noise_m_s
            speed[:, :3] += draws[np.cumsum(fresh) - 1]
        sensor = SensorBlock(b.time_s, b.wrench_sensor, b.status, is_saturated(b.status))
        robot = RobotBlock.from_pose(np.hstack([b.tcp_position_m, b.tcp_rotvec]), speed, np.zeros(len(b), bool))
        if tare_blocks is not None:
            if b.time_s[-1] < TARE_S:
                tare_blocks.append((sensor, robot))
                continue
            estimator.tare(_concat([s for s, _ in tare_blocks]), _concat([r for _, r in tare_blocks]))
            tare_blocks = None
        out = estimator.process(sensor, robot)
        nearest = np.clip(np.searchsorted(b.time_s, out.time_s), 0, len(b) - 1)
        truth = b.normal_world[nearest]
        keep = (out.time_s >= slide_start) & np.isfinite(truth).all(axis=1)
        times.append(out.time_s[keep])
        normals.append(out.normal_world[keep])
        truths.append(truth[keep])
        xy.append(b.contact_point_world_m[nearest][keep][:, :2])
    estimated, true = np.concatenate(normals), np.concatenate(truths)
    return NormalRun(np.concatenate(times), estimated, true, angle_between_deg(estimated, true), np.concatenate(xy),
                     slide_start, slide_end)


def _concat(blocks):
    return type(blocks[0])(**{k: np.concatenate([getattr(b, k) for b in blocks]) for k in vars(blocks[0])})


def _crease_band(membrane: MembraneSurface, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Within ``CREASE_BAND_M`` of the membrane's edge: the 8 points that far around disagree on 'inside'."""
    m = CREASE_BAND_M
    offsets = [(m * np.cos(a), m * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    inside = np.array([membrane.contains(x + dx, y + dy) for dx, dy in offsets])
    return inside.any(axis=0) & ~inside.all(axis=0)


@dataclass(frozen=True)
class MembraneJudgement:
    """The figures, which estimates were judged, and when the path crossed a crease [s]."""

    figures: dict[str, float]
    judged: np.ndarray
    crease_times_s: np.ndarray


def membrane_figures(run: NormalRun, transient_s: float = 0.5) -> MembraneJudgement:
    """Error statistics on the membrane with and without the crease band, and the worst re-convergence
    after a crease (module docstring)."""
    membrane = MembraneSurface(MembraneConfig(origin_m=MEMBRANE_CENTRE_M))
    x, y = run.contact_xy_m[:, 0], run.contact_xy_m[:, 1]
    finite = np.isfinite(x) & np.isfinite(y)
    x, y = np.where(finite, x, 0.0), np.where(finite, y, 0.0)
    inside = membrane.contains(x, y)
    judged = (run.time_s >= run.slide_start_s + transient_s) & finite & inside
    judged &= membrane.away_from_corner(x, y, CORNER_MARGIN_M)
    band = _crease_band(membrane, x, y) | ~finite
    interior = judged & ~band
    crossings = np.flatnonzero(finite[1:] & finite[:-1] & (inside[1:] != inside[:-1])) + 1
    reconverge = 0.0
    for c in crossings:  # from the crossing until the path enters the next crease band
        left = c + int(np.argmax(~band[c:])) if (~band[c:]).any() else len(band)
        entered = np.flatnonzero(band[left:])
        stop = left + int(entered[0]) if len(entered) else len(band)
        above = np.flatnonzero(run.error_deg[c:stop] >= RECONVERGED_DEG)
        if len(above):
            reconverge = max(reconverge, float(run.time_s[c + above[-1]] - run.time_s[c]) + 1.0 / ROBOT_RATE_HZ)
    e, ei = run.error_deg[judged], run.error_deg[interior]
    figures = {"mean_deg": float(e.mean()), "std_deg": float(e.std()), "max_deg": float(e.max()),
               "mean_deg_interior": float(ei.mean()), "max_deg_interior": float(ei.max()),
               "reconverge_s": reconverge, "creases_crossed": int(len(crossings)),
               "judged_s": float(judged.sum() / ROBOT_RATE_HZ), "transient_s": transient_s}
    return MembraneJudgement(figures, judged, run.time_s[crossings])


def plane_figures(run: NormalRun) -> dict[str, float]:
    """Time from the slide's start until the error stays below 2° (``converged_s``) and until it first
    drops below 2° (``reached_s``); the largest error after that (a zig-zag's corners) and the time spent
    above 2° after it; the error at the end."""
    since = run.time_s - run.slide_start_s
    above = run.error_deg >= PLANE_CONVERGED_DEG
    late = np.flatnonzero(above)
    settled = since[late[-1]] + 1.0 / ROBOT_RATE_HZ if len(late) else 0.0
    first = int(np.argmax(~above)) if (~above).any() else len(above)
    after = run.error_deg[first:]
    return {"converged_s": float(settled), "reached_s": float(since[first]) if first < len(above) else float("nan"),
            "max_deg_after_reached": float(after.max()) if len(after) else float("nan"),
            "above_after_reached_s": float(np.count_nonzero(above[first:]) / ROBOT_RATE_HZ),
            "final_deg": float(run.error_deg[-1]), "initial_deg": float(run.error_deg[0]),
            "slide_s": float(run.slide_end_s - run.slide_start_s)}
