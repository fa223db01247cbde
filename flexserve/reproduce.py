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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from flexserve.core.pipeline import EstimationPipeline, PipelineConfig, RobotBlock, SensorBlock
from flexserve.estimation.normal import NormalEstimatorConfig
from flexserve.estimation.quasistatic import FORCE_RATE_TIME_S
from flexserve.estimation.result import DeflectionEstimate
from flexserve.experiments.normal_paths import (
    MEMBRANE_PATHS,
    PLANE_PATHS,
    NormalRun,
    membrane_figures,
    membrane_path,
    normal_run,
    plane_figures,
    plane_path,
)
from flexserve.model import BeamModel, BeamParameters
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


def run_pipeline_on_tip_force(run: TipForceRun, config: PipelineConfig, pipeline: EstimationPipeline | None = None,
                              ) -> tuple[np.ndarray, dict[str, DeflectionEstimate]]:
    """Tare on the force-free start, then feed the readings block by block; robot at rest.

    ``pipeline``: one made from ``config`` by the caller (to read its health afterwards), else a new one.
    """
    n = run.time_s.shape[0]
    pose = np.tile([0.4, 0.1, 0.3, np.pi, 0.0, 0.0], (n, 1))  # tool pointing down, as on the robot
    robot = RobotBlock.from_pose(pose, np.zeros((n, 6)), np.zeros(n, dtype=bool))
    sensor = SensorBlock(run.time_s, run.wrench_sensor, np.zeros(n, dtype=np.uint32), np.zeros(n, dtype=bool))
    pipeline = pipeline if pipeline is not None else EstimationPipeline(config)
    pipeline.tare(_rows(sensor, run.rest), _rows(robot, run.rest))
    outputs = [pipeline.process(_rows(sensor, slice(s, s + BLOCK_SAMPLES)), _rows(robot, slice(s, s + BLOCK_SAMPLES)))
               for s in range(0, n, BLOCK_SAMPLES)]
    time_s = np.concatenate([o.time_s for o in outputs])
    return time_s, {name: DeflectionEstimate.concatenate([o.estimates[name] for o in outputs]) for name in config.estimators}


def _rows(block, index):
    """The same dataclass with every array indexed by ``index``."""
    return type(block)(**{k: v[index] for k, v in vars(block).items()})


def tip_force_experiment(noise: SensorNoise, estimators=("quasistatic", "uio"), test: TipForceTest | None = None,
                         config: PipelineConfig | None = None) -> TipForceResult:
    """One tip-force run (default: the paper's 1 N, 1 Hz) through the pipeline; the errors of each estimator."""
    test = replace(test if test is not None else TipForceTest(), noise=noise)
    run = run_tip_force_test(test)
    config = replace(config if config is not None else PipelineConfig(), estimators=tuple(estimators))
    time_s, estimates = run_pipeline_on_tip_force(run, config)
    return TipForceResult(run, time_s, estimates, {name: _figures(run, time_s, e) for name, e in estimates.items()})


def step_settling(result: TipForceResult, name: str, lag_s: float, band: float = 0.02) -> dict[str, float]:
    """A step run: the time from the step until the estimate stays within ``band`` of it (estimate time
    and, adding the estimator's lag, the time it is published), and the largest error in the first 100 ms."""
    run, f = result.run, result.estimates[name].tip_force_N[:, 0]
    amplitude = float(run.tip_force_N[-1, 0])
    after = result.time_s >= run.step_s
    outside = after & (np.abs(f - amplitude) > band * abs(amplitude))
    settle = float(result.time_s[outside].max() - run.step_s) if outside.any() else 0.0
    early = after & (result.time_s < run.step_s + 0.1)
    return {"settle_s": settle, "settle_published_s": settle + lag_s, "max_error_first_100ms_N": float(np.abs(f[early] - amplitude).max())}


@dataclass(frozen=True)
class MembraneResult:
    """Normal estimation along a path over the L-shaped membrane (the paper's Fig. 9)."""

    time_s: np.ndarray  # (k,) estimate times in the judged window
    angular_error_deg: np.ndarray  # (k,)
    crease_times_s: np.ndarray  # when the path crossed the membrane's edge
    figures: dict[str, float]


def membrane_normal_experiment(seed: int = 0, path: str = "line", transient_s: float = 0.5, noise: SensorNoise | None = None,
                               speed_noise_m_s: float = 0.0, normal: NormalEstimatorConfig | None = None,
                               config: PipelineConfig | None = None) -> MembraneResult:
    """Slide across the membrane on the full plant (:mod:`flexserve.experiments.normal_paths`); ``normal``
    replaces the law's settings in ``config`` (default: the pipeline's defaults)."""
    config = config if config is not None else PipelineConfig()
    config = config if normal is None else replace(config, normal=normal)
    run = normal_run(membrane_path(path), config, noise=noise, speed_noise_m_s=speed_noise_m_s, seed=seed)
    judgement = membrane_figures(run, transient_s)
    return MembraneResult(run.time_s[judgement.judged], run.error_deg[judgement.judged], judgement.crease_times_s,
                          judgement.figures)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write PNG figures like the paper's Fig. 6 and 9 here")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")


class _Progress:
    """One line per experiment on stderr, so a run of a minute or two says what it is doing."""

    def __init__(self, total: int) -> None:
        self.total, self.done = total, 0

    def __call__(self, what: str) -> None:
        self.done += 1
        print(f"reproduce [{self.done}/{self.total}] {what}", file=sys.stderr, flush=True)


DYNAMIC_FREQUENCIES_HZ = (1.0, 5.0, 10.0, 20.0)
DYNAMIC_ESTIMATORS = ("kalman", "quasistatic")
PLANE_TILTS_DEG = (10.0, 30.0, 45.0)
#: TCP-speed noise of the coarse-data rows [m/s], one draw per robot tick
SPEED_NOISE_M_S = (0.002, 0.010)
#: Buckling rows of the quasi-static estimator: key, elements, time constant of its damping correction
BUCKLING_QUASI_STATIC = (("quasistatic_1_elements", 1, FORCE_RATE_TIME_S), ("quasistatic_2_elements", 2, FORCE_RATE_TIME_S),
                         ("quasistatic_4_elements", 4, FORCE_RATE_TIME_S), ("quasistatic_2_elements_static", 2, None))
EXPERIMENTS = (3 + len(DYNAMIC_FREQUENCIES_HZ) + 1 + len(BUCKLING_QUASI_STATIC) + 1 + 3 + len(MEMBRANE_PATHS)
               + len(SPEED_NOISE_M_S) + 1 + len(PLANE_TILTS_DEG) * len(PLANE_PATHS) + 1)  # progress lines


def dynamic_force_rows(noise: SensorNoise, progress) -> tuple[dict[str, object], dict[str, TipForceResult]]:
    """Issue 13 item 2: the tip force at 1/5/10/20 Hz and a 2 N step, the smoother beside the quasi-static WLS."""
    rows: dict[str, object] = {}
    results: dict[str, TipForceResult] = {}
    for frequency in DYNAMIC_FREQUENCIES_HZ:
        progress(f"tip force {frequency:g} Hz")
        result = tip_force_experiment(noise, DYNAMIC_ESTIMATORS, TipForceTest(frequency_hz=frequency, duration_s=2.0))
        results[f"{frequency:g}_hz"] = result
        rows[f"{frequency:g}_hz"] = {name: vars(f) for name, f in result.figures.items()}
    progress("2 N tip-force step")
    step = tip_force_experiment(noise, DYNAMIC_ESTIMATORS, TipForceTest(waveform="step", amplitude_N=2.0, duration_s=1.5))
    results["step_2N"] = step
    lag_s = PipelineConfig().kalman.smoothing_lag_steps / PipelineConfig().estimation_rate_hz
    rows["step_2N"] = {"kalman": step_settling(step, "kalman", lag_s), "quasistatic": step_settling(step, "quasistatic", 0.0)}
    return rows, results


def buckling_rows(noise: SensorNoise, progress) -> dict[str, object]:
    """Issue 13 item 2: 1 N, 1 Hz at an axial force of 0.8 of the buckling load: 1-, 2- and 4-element
    models, and the 2-element static inversion without the damping correction (the bias is the
    damping's lag, not the discretisation)."""
    p_N = 0.8 * BeamModel(BeamParameters(n_elements=10)).buckling_load_N()
    test = TipForceTest(axial_force_N=p_N, duration_s=2.0)
    rows: dict[str, object] = {"axial_force_N": p_N}
    for key, elements, rate_time_s in BUCKLING_QUASI_STATIC:
        progress(f"axial force 0.8 P_cr, {elements}-element quasi-static model" + ("" if rate_time_s else ", static inversion"))
        config = PipelineConfig(quasistatic_elements=elements, max_compression_fraction=0.85, quasistatic_force_rate_time_s=rate_time_s)
        rows[key] = vars(tip_force_experiment(noise, ("quasistatic",), test, config).figures["quasistatic"])
    progress("axial force 0.8 P_cr, Kalman smoother")
    config = PipelineConfig(max_compression_fraction=0.85, kalman=replace(PipelineConfig().kalman, max_compression_fraction=0.85))
    rows["kalman"] = vars(tip_force_experiment(noise, ("kalman",), test, config).figures["kalman"])
    return rows


def tool_rows(noise: SensorNoise, progress) -> dict[str, object]:
    """Issue 13 item 3: the tare's noise in the weights; a nozzle twice as long, configured or not."""
    rows: dict[str, object] = {}
    long_beam = BeamParameters(n_elements=10, length_m=0.030)
    test = TipForceTest(plant_params=long_beam, duration_s=2.0)
    for name, beam in (("long_tool_configured", replace(BeamParameters(), length_m=0.030)), ("long_tool_defaults", BeamParameters())):
        progress(f"tool twice as long, {name.split('_', 2)[2]}")
        config = PipelineConfig(beam=beam)
        pipeline = EstimationPipeline(config)
        run = run_tip_force_test(replace(test, noise=noise))
        time_s, estimates = run_pipeline_on_tip_force(run, config, pipeline)
        figures = _figures(run, time_s, estimates["quasistatic"])
        health = pipeline.health()
        rows[name] = {**vars(figures), "tool_residual_ratio": health.tool_residual_ratio,
                      "measured_lever_arm_mm": 1e3 * health.measured_lever_arm_m,
                      "configured_lever_arm_mm": 1e3 * health.configured_lever_arm_m, "note": health.note}
    progress("noise measured by the tare")
    pipeline = EstimationPipeline(PipelineConfig())
    run_pipeline_on_tip_force(run_tip_force_test(TipForceTest(noise=noise, duration_s=1.0)), PipelineConfig(), pipeline)
    health = pipeline.health()
    rows["tare_noise"] = {"measured_std": list(health.measured_noise_std), "true_std": [noise.force_sigma_N] * 3 + [noise.torque_sigma_Nm] * 3,
                          "predicted_force_std_N": health.predicted_force_std_N}
    return rows


def _figures(run: TipForceRun, time_s: np.ndarray, e: DeflectionEstimate) -> TipForceFigures:
    """Errors of plane y from ``SETTLE_S`` after the force starts, against the truth at the estimates' times."""
    judged = time_s >= run.force_start_s + SETTLE_S
    truth_w = np.interp(time_s, run.time_s, run.tip_deflection_m[:, 0])[judged]
    truth_f = np.interp(time_s, run.time_s, run.tip_force_N[:, 0])[judged]
    w, f = e.tip_deflection_m[judged, 0], e.tip_force_N[judged, 0]
    return TipForceFigures(
        deflection_rms_pct=relative_rms_error_pct(w, truth_w), force_rms_pct=relative_rms_error_pct(f, truth_f),
        deflection_max_pct=float(100 * np.max(np.abs(w - truth_w)) / np.max(np.abs(truth_w))),
        force_max_pct=float(100 * np.max(np.abs(f - truth_f)) / np.max(np.abs(truth_f))))


def normal_rows(seed: int, progress, line: MembraneResult) -> tuple[dict[str, object], dict[str, MembraneResult], dict[str, NormalRun]]:
    """Issue 13 item 1: the membrane along several paths (``line``: the Fig. 9 run already made), tilted
    planes, and with coarser data."""
    paths: dict[str, MembraneResult] = {"line": line}
    rows: dict[str, object] = {"membrane_line": line.figures}
    for name in MEMBRANE_PATHS:
        if name in paths:
            continue
        progress(f"normal on the membrane, path {name}")
        paths[name] = membrane_normal_experiment(seed=seed, path=name)
        rows[f"membrane_{name}"] = paths[name].figures
    for speed_noise in SPEED_NOISE_M_S:
        mm_s = f"{1e3 * speed_noise:g}"
        progress(f"normal on the membrane, datasheet noise and {mm_s} mm/s TCP-speed noise")
        coarse = membrane_normal_experiment(seed=seed, noise=SensorNoise.datasheet_m20(seed=seed), speed_noise_m_s=speed_noise)
        rows[f"membrane_line_datasheet_noise_speed_noise_{mm_s}mm_s"] = coarse.figures
    progress("normal on the membrane, the same with eq. 24's reported TCP speed")
    reported = membrane_normal_experiment(seed=seed, noise=SensorNoise.datasheet_m20(seed=seed), speed_noise_m_s=SPEED_NOISE_M_S[-1],
                                          config=PipelineConfig(contact_velocity="reported"))
    rows[f"membrane_line_datasheet_noise_speed_noise_{1e3 * SPEED_NOISE_M_S[-1]:g}mm_s_reported_velocity"] = reported.figures
    planes: dict[str, object] = {}
    plane_runs: dict[str, NormalRun] = {}
    for tilt in PLANE_TILTS_DEG:
        for name in PLANE_PATHS:
            label = f"{tilt:g}_deg_{name}"
            progress(f"normal on a plane tilted {tilt:g} deg, {name.replace('_', ' ')}")
            plane_runs[label] = normal_run(plane_path(tilt, name), seed=seed)
            planes[label] = plane_figures(plane_runs[label])
    rows["planes"] = planes
    return rows, paths, plane_runs


def run(args: argparse.Namespace) -> int:
    progress = _Progress(EXPERIMENTS)
    axia80 = SensorNoise(seed=args.seed)
    datasheet = SensorNoise.datasheet_m20(seed=args.seed)
    progress("Fig. 6, noise-free")
    clean = tip_force_experiment(SensorNoise.noise_free())
    progress("Fig. 6, Axia80-class noise")
    noisy = tip_force_experiment(axia80)
    progress("Fig. 6, datasheet noise")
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
    dynamic, dynamic_results = dynamic_force_rows(axia80, progress)
    report["dynamic_force"] = dynamic
    report["buckling"] = buckling_rows(axia80, progress)
    report["tool"] = tool_rows(axia80, progress)
    progress("Fig. 9, membrane line (the paper's path)")
    membrane = membrane_normal_experiment(seed=args.seed)
    report["normal_membrane"] = membrane.figures
    normal, paths, plane_runs = normal_rows(args.seed, progress, membrane)
    report["normal"] = normal
    from flexserve.experiments.control_experiment import closed_loop_experiment

    progress("closed loop on the membrane")
    closed_loop = closed_loop_experiment("membrane", seed=args.seed)
    report["closed_loop_membrane"] = closed_loop.figures
    report["paper"] = {"normal_membrane": PAPER_MEMBRANE, "fig6": "UIO tip deflection and force 'almost identical' (no figure)"}
    report["noise"] = {"axia80": _noise_dict(axia80), "datasheet": _noise_dict(datasheet)}
    report["seed"] = args.seed
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
    else:
        print(_table(results, report))
    if args.plots:
        from flexserve.plots import write_figures

        for path in write_figures(args.plots, clean=clean, noisy=noisy, membrane=membrane, dynamic=dynamic_results,
                                  paths=paths, planes=plane_runs, closed_loop=closed_loop):
            print(f"wrote {path}", file=sys.stderr)
    return 0


def _noise_dict(noise: SensorNoise) -> dict[str, float]:
    return {"force_sigma_N": noise.force_sigma_N, "torque_sigma_Nm": noise.torque_sigma_Nm}


def _table(results: dict[str, TipForceFigures], report: dict) -> str:
    closed_loop = report["closed_loop_membrane"]
    lines = [
        "Fig. 6 - 1 N, 1 Hz tip force, 10-element plant, 7812 Hz sensor, 500 Hz estimates",
        f"{'case':<26}{'deflection RMS %':>18}{'force RMS %':>14}{'deflection max %':>18}{'force max %':>14}",
    ]
    for name, f in results.items():
        lines.append(f"{name:<26}{f.deflection_rms_pct:>18.3g}{f.force_rms_pct:>14.3g}{f.deflection_max_pct:>18.3g}{f.force_max_pct:>14.3g}")
    lines.append("noise: axia80 = 0.02 N, 0.0005 N m per sample; datasheet = 0.125 N, 0.0075 N m (Axia80-M20)")
    lines += ["", "Faster tip forces - 1 N sine (2 N step), Axia80-class noise; Kalman smoother (N = 2) / quasi-static WLS",
              f"{'case':<26}{'Kalman defl./force RMS %':>28}{'WLS defl./force RMS %':>26}"]
    dynamic = report["dynamic_force"]
    for frequency in DYNAMIC_FREQUENCIES_HZ:
        row = dynamic[f"{frequency:g}_hz"]
        k, q = row["kalman"], row["quasistatic"]
        lines.append(f"{f'{frequency:g} Hz':<26}{k['deflection_rms_pct']:>14.3g} / {k['force_rms_pct']:<11.3g}"
                     f"{q['deflection_rms_pct']:>12.3g} / {q['force_rms_pct']:<11.3g}")
    step = dynamic["step_2N"]
    lines.append(f"{'2 N step: within 2 % after':<26}{1e3 * step['kalman']['settle_published_s']:>12.0f} ms (published)"
                 f"{1e3 * step['quasistatic']['settle_s']:>14.0f} ms")
    buckling = report["buckling"]
    lines += ["", f"Axial force 0.8 P_cr ({buckling['axial_force_N']:.1f} N), 1 N 1 Hz: deflection / force RMS %"]
    for name in [key for key, *_ in BUCKLING_QUASI_STATIC] + ["kalman"]:
        f = buckling[name]
        lines.append(f"  {name:<24}{f['deflection_rms_pct']:>8.3g} / {f['force_rms_pct']:.3g}")
    tool = report["tool"]
    lines += ["", "A nozzle twice as long (30 mm) as the default"]
    for name in ("long_tool_configured", "long_tool_defaults"):
        f = tool[name]
        lines.append(f"  {name:<24} deflection / force RMS {f['deflection_rms_pct']:.3g} / {f['force_rms_pct']:.3g} %, "
                     f"lever arm {f['measured_lever_arm_mm']:.1f} mm measured vs {f['configured_lever_arm_mm']:.1f} mm configured, "
                     f"residual ratio {f['tool_residual_ratio']:.3g}")
        if f["note"]:
            lines.append(f"    status note: {f['note']}")
    measured = tool["tare_noise"]["measured_std"]
    lines.append(f"  tare-measured noise: F {np.round(measured[:3], 4).tolist()} N, T {np.round(measured[3:], 6).tolist()} N m")
    lines += [
        "",
        "Fig. 9 - normal angular error along the path over the L-shaped membrane",
        f"{'':<52}{'mean deg':>10}{'std deg':>10}{'max deg':>10}{'max >= 5 mm from a crease':>28}{'re-converged < 5 deg':>22}",
        f"{'paper (experiment)':<52}{PAPER_MEMBRANE['mean_deg']:>10.2f}{PAPER_MEMBRANE['std_deg']:>10.2f}{'< 15':>10}",
    ]
    rows = [(f"flexserve, {name.removeprefix('membrane_').replace('_', ' ')}", f)
            for name, f in report["normal"].items() if name.startswith("membrane_")]
    for label, f in rows:
        lines.append(f"{label[:52]:<52}{f['mean_deg']:>10.2f}{f['std_deg']:>10.2f}{f['max_deg']:>10.2f}"
                     f"{f['max_deg_interior']:>28.2f}{1e3 * f['reconverge_s']:>19.0f} ms")
    lines += ["", "Normal on tilted planes (vertical tool, 12 mm/s; lines, a circle, a zig-zag): time until the error stays below 2 deg"]
    for label, f in report["normal"]["planes"].items():
        lines.append(f"  {label.replace('_', ' '):<26}{1e3 * f['converged_s']:>8.0f} ms (from {f['initial_deg']:.1f} deg; first below "
                     f"{1e3 * f['reached_s']:.0f} ms, then max {f['max_deg_after_reached']:.2f} deg), final {f['final_deg']:.3f} deg")
    lines += [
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
