"""`flexserve reproduce`: the paper's simulated experiments on a plant that is not the estimators' model.

Fig. 6 (the unknown-input observer on a sinusoidal tip force) is rerun three ways — noise-free,
with Axia80-class noise, and with the coarser noise of a third-party Axia80-M20 datasheet — for the
paper's UIO and for the default quasi-static estimator; Fig. 9 (normal estimation along a path over
the L-shaped membrane) is rerun on the full plant (contact, friction, noise, bias). The plant is a
10-element beam with a first-order hold of the force; the estimators use the paper's 1-element model
fed through the same pipeline as the daemon. Errors are in percent of the truth's RMS and degrees.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flexserve.core.pipeline import EstimationPipeline, PipelineConfig, RobotBlock, SensorBlock
from flexserve.devices.rdt import is_saturated
from flexserve.estimation.result import DeflectionEstimate
from flexserve.sim.sensor import SensorNoise
from flexserve.sim.tip_force_test import TipForceRun, TipForceTest, relative_rms_error_pct, run_tip_force_test

PAPER_MEMBRANE = {"mean_deg": 8.02, "std_deg": 3.22, "max_deg": 15.0}
SETTLE_S = 0.2  # errors are judged from this long after the force starts
BLOCK_SAMPLES = 64  # ~8 ms of sensor samples per pipeline call, as the daemon does


@dataclass(frozen=True)
class TipForceFigures:
    """Errors of one estimator on one tip-force run, in percent of the truth's RMS."""

    deflection_rms_pct: float
    force_rms_pct: float
    deflection_max_pct: float
    force_max_pct: float


@dataclass(frozen=True)
class TipForceResult:
    run: TipForceRun
    time_s: np.ndarray
    estimates: dict[str, DeflectionEstimate]
    figures: dict[str, TipForceFigures]


def run_pipeline_on_tip_force(run: TipForceRun, config: PipelineConfig) -> tuple[np.ndarray, dict[str, DeflectionEstimate]]:
    """Tare on the force-free start, then feed the readings block by block; robot at rest."""
    n = run.time_s.shape[0]
    pose = np.tile([0.4, 0.1, 0.3, np.pi, 0.0, 0.0], (n, 1))  # tool pointing down, as on the robot
    robot = RobotBlock(pose, np.zeros((n, 6)), np.zeros(n, dtype=bool))
    sensor = SensorBlock(run.time_s, run.wrench_sensor, np.zeros(n, dtype=np.uint32), np.zeros(n, dtype=bool))
    pipeline = EstimationPipeline(config)
    pipeline.tare(_rows(sensor, run.rest), _rows(robot, run.rest))
    outputs = [pipeline.process(_rows(sensor, slice(s, s + BLOCK_SAMPLES)), _rows(robot, slice(s, s + BLOCK_SAMPLES)))
               for s in range(0, n, BLOCK_SAMPLES)]
    time_s = np.concatenate([o.time_s for o in outputs])
    return time_s, {name: DeflectionEstimate.concatenate([o.estimates[name] for o in outputs]) for name in config.estimators}


def _rows(block, index):
    """The same dataclass with every array indexed by ``index``."""
    return type(block)(**{k: v[index] for k, v in vars(block).items()})


def tip_force_experiment(noise: SensorNoise, estimators=("quasistatic", "uio")) -> TipForceResult:
    run = run_tip_force_test(TipForceTest(noise=noise))
    time_s, estimates = run_pipeline_on_tip_force(run, PipelineConfig(estimators=estimators))
    judged = time_s >= run.force_start_s + SETTLE_S
    truth_w = np.interp(time_s, run.time_s, run.tip_deflection_m[:, 0])[judged]
    truth_f = np.interp(time_s, run.time_s, run.tip_force_N[:, 0])[judged]
    figures = {}
    for name, e in estimates.items():
        w, f = e.tip_deflection_m[judged, 0], e.tip_force_N[judged, 0]
        figures[name] = TipForceFigures(
            deflection_rms_pct=relative_rms_error_pct(w, truth_w),
            force_rms_pct=relative_rms_error_pct(f, truth_f),
            deflection_max_pct=float(100 * np.max(np.abs(w - truth_w)) / np.max(np.abs(truth_w))),
            force_max_pct=float(100 * np.max(np.abs(f - truth_f)) / np.max(np.abs(truth_f))),
        )
    return TipForceResult(run, time_s, estimates, figures)


@dataclass(frozen=True)
class MembraneResult:
    """Normal estimation along the path over the L-shaped membrane (the paper's Fig. 9)."""

    time_s: np.ndarray  # (k,) estimate times in the judged window
    angular_error_deg: np.ndarray  # (k,)
    figures: dict[str, float]


def membrane_normal_experiment(seed: int = 0, transient_s: float = 0.5) -> MembraneResult:
    """Slide across the membrane on the full plant; angle between estimated and true normal.

    Judged while sliding on the membrane, from ``transient_s`` after the slide starts (the estimate
    starts along the tool axis, up to 40° off on the membrane's slopes), away from the re-entrant
    corner (5 mm), not on the flat base around it (the slope jumps at the membrane's edge).
    """
    from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, angle_between_deg
    from flexserve.sim.plant import Plant, PlantConfig
    from flexserve.sim.scenarios import MEMBRANE_CENTRE_M, make_scenario

    scenario = make_scenario("membrane")
    plant_config = PlantConfig(noise=SensorNoise(seed=seed))
    plant = Plant(scenario, plant_config)
    _, slide_start, slide_end, _, _ = scenario.phase_ends_s
    pipeline = EstimationPipeline(PipelineConfig(holder_mass_kg=plant_config.holder_mass_kg,
                                                 holder_com_sensor_m=plant_config.holder_com_sensor_m))
    times, normals, truth, contact_xy = [], [], [], []
    tare_blocks: list[tuple[SensorBlock, RobotBlock]] | None = []
    while plant.time_s < slide_end:
        b = plant.step(BLOCK_SAMPLES)
        sensor = SensorBlock(b.time_s, b.wrench_sensor, b.status, is_saturated(b.status))
        robot = RobotBlock(np.hstack([b.tcp_position_m, b.tcp_rotvec]),
                           np.hstack([b.tcp_velocity_m_s, b.tcp_angular_velocity_rad_s]), np.zeros(len(b), bool))
        if tare_blocks is not None:  # the approach starts out of contact: tare over its first 0.5 s
            if b.time_s[-1] < 0.5:
                tare_blocks.append((sensor, robot))
                continue
            pipeline.tare(_concat([x[0] for x in tare_blocks]), _concat([x[1] for x in tare_blocks]))
            tare_blocks = None
        out = pipeline.process(sensor, robot)
        nearest = np.clip(np.searchsorted(b.time_s, out.time_s), 0, len(b) - 1)
        times.append(out.time_s)
        normals.append(out.normal_world)
        truth.append(b.normal_world[nearest])
        contact_xy.append(b.contact_point_world_m[nearest, :2])
    time_s, estimated, reference, xy = (np.concatenate(a) for a in (times, normals, truth, contact_xy))
    membrane = MembraneSurface(MembraneConfig(origin_m=MEMBRANE_CENTRE_M))
    judged = (time_s >= slide_start + transient_s) & (time_s <= slide_end) & np.isfinite(reference).all(axis=1)
    judged &= membrane.contains(xy[:, 0], xy[:, 1]) & membrane.away_from_corner(xy[:, 0], xy[:, 1], 0.005)
    error = angle_between_deg(estimated[judged], reference[judged])
    figures = {"mean_deg": float(error.mean()), "std_deg": float(error.std()), "max_deg": float(error.max()),
               "judged_s": float(judged.sum() / pipeline.config.estimation_rate_hz), "transient_s": transient_s}
    return MembraneResult(time_s[judged], error, figures)


def _concat(blocks):
    return type(blocks[0])(**{k: np.concatenate([getattr(b, k) for b in blocks]) for k in vars(blocks[0])})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write PNG figures like the paper's Fig. 6 and 9 here")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")


def run(args: argparse.Namespace) -> int:
    axia80 = SensorNoise(seed=args.seed)
    datasheet = SensorNoise.datasheet_m20(seed=args.seed)
    clean = tip_force_experiment(SensorNoise.noise_free())
    noisy = tip_force_experiment(axia80)
    coarse = tip_force_experiment(datasheet)
    results = {
        "uio_noise_free": clean.figures["uio"],
        "uio_noisy": noisy.figures["uio"],
        "robust_noise_free": clean.figures["quasistatic"],
        "robust_noisy": noisy.figures["quasistatic"],
        "uio_datasheet_noise": coarse.figures["uio"],
        "robust_datasheet_noise": coarse.figures["quasistatic"],
    }
    report: dict[str, object] = {name: vars(f) for name, f in results.items()}
    membrane = membrane_normal_experiment(seed=args.seed)
    report["normal_membrane"] = membrane.figures
    from flexserve.experiments.control_experiment import closed_loop_experiment

    report["closed_loop_membrane"] = closed_loop_experiment("membrane", seed=args.seed).figures
    report["paper"] = {"normal_membrane": PAPER_MEMBRANE, "fig6": "UIO tip deflection and force 'almost identical' (no figure)"}
    report["noise"] = {"axia80": _noise_dict(axia80), "datasheet": _noise_dict(datasheet)}
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
    else:
        print(_table(results, report["normal_membrane"], report["closed_loop_membrane"]))
    if args.plots:
        from flexserve.plots import write_figures

        for path in write_figures(args.plots, clean=clean, noisy=noisy, membrane=membrane):
            print(f"wrote {path}", file=sys.stderr)
    return 0


def _noise_dict(noise: SensorNoise) -> dict[str, float]:
    return {"force_sigma_N": noise.force_sigma_N, "torque_sigma_Nm": noise.torque_sigma_Nm}


def _table(results: dict[str, TipForceFigures], membrane: dict, closed_loop: dict) -> str:
    lines = [
        "Fig. 6 - 1 N, 1 Hz tip force, 10-element plant, 7812 Hz sensor, 500 Hz estimates",
        f"{'case':<26}{'deflection RMS %':>18}{'force RMS %':>14}{'deflection max %':>18}{'force max %':>14}",
    ]
    for name, f in results.items():
        lines.append(f"{name:<26}{f.deflection_rms_pct:>18.3g}{f.force_rms_pct:>14.3g}{f.deflection_max_pct:>18.3g}{f.force_max_pct:>14.3g}")
    lines.append("noise: axia80 = 0.02 N, 0.0005 N m per sample; datasheet = 0.125 N, 0.0075 N m (Axia80-M20)")
    lines += [
        "",
        "Fig. 9 - normal angular error along the path over the L-shaped membrane",
        f"{'':<26}{'mean deg':>12}{'std deg':>12}{'max deg':>12}",
        f"{'flexserve':<26}{membrane['mean_deg']:>12.2f}{membrane['std_deg']:>12.2f}{membrane['max_deg']:>12.2f}",
        f"{'paper (experiment)':<26}{PAPER_MEMBRANE['mean_deg']:>12.2f}{PAPER_MEMBRANE['std_deg']:>12.2f}{'< 15':>12}",
        "",
        f"Closed loop - force/position control along the membrane line, set point {closed_loop['force_setpoint_N']:g} N, "
        f"{closed_loop['speed_mm_s']:g} mm/s, {closed_loop['transport_delay_ms']:g} ms transport delay",
        f"  normal force error RMS {closed_loop['force_rms_error_N']:.3f} N, max {closed_loop['force_max_error_N']:.3f} N "
        f"(5 mm inside the edges: {closed_loop['force_rms_error_interior_N']:.3f} / {closed_loop['force_max_error_interior_N']:.3f} N)",
        f"  path error in the tangent plane RMS {closed_loop['path_rms_error_mm']:.3f} mm, max {closed_loop['path_max_error_mm']:.3f} mm",
        f"  normal angular error while controlled mean {closed_loop['normal_mean_error_deg']:.2f} deg, max {closed_loop['normal_max_error_deg']:.2f} deg",
        f"  time in contact {closed_loop['time_in_contact_s']:.2f} s ({100 * closed_loop['contact_fraction']:.0f} %), "
        f"path completed: {closed_loop['path_completed']}",
    ]
    return "\n".join(lines)
