"""Cost of the deflection/force estimators per F/T input sample, decimation included.

A stream of >= 1e5 sensor samples at 7812 Hz (a 1 N, 1 Hz tip force in both planes at p = 2 N, seen
through the default mount, with Axia80-class noise) is fed in blocks of 16-70 samples (2-9 ms), as
the daemon reads them. Each block goes through tare removal → 7812 → 500 Hz block mean → sensor-to-
root mapping → estimator; the UIO also runs on the raw 7812 Hz samples (its design rate). Printed per
pipeline: median over blocks of (block time / block samples), the amortised mean (total time / total
samples), the cost per 500 Hz output and the share of one core at 7812 Hz. The contact-point + normal
step (eq. 21-25, 30-32) is timed on the quasi-static estimates. Designs are warmed up before timing.

    python benchmarks/estimator.py [--samples 131072] [--seed 0]
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import time
from collections.abc import Callable

import numpy as np

from flexserve.estimation.decimation import Decimator
from flexserve.estimation.estimator import RootReactionBlock
from flexserve.estimation.kalman import KalmanEstimator
from flexserve.estimation.quasistatic import QuasiStaticEstimator, WrenchNoise
from flexserve.estimation.result import DeflectionEstimate
from flexserve.estimation.tare import tare
from flexserve.model import BeamModel, BeamParameters, ToolMount

SENSOR_RATE_HZ = 7812.0
ESTIMATION_RATE_HZ = 500.0
AXIAL_FORCE_N = 2.0
WARM_UP_SAMPLES = 4000
TARE_SAMPLES = 2000  # force-free start of the stream, within the warm-up


def _available(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def sensor_stream(mount: ToolMount, n: int, seed: int) -> np.ndarray:
    """Readings (n, 6) [N, N·m]: quasi-static root reaction of a 1 N, 1 Hz tip force + bias + white noise.

    The first TARE_SAMPLES are force-free (the tare window)."""
    model = BeamModel(BeamParameters())
    rng = np.random.default_rng(seed)
    t = np.arange(n) / SENSOR_RATE_HZ
    loaded = np.arange(n) >= TARE_SAMPLES
    force = loaded[:, None] * np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)], axis=1)
    lever = model.length_m + AXIAL_FORCE_N * model.tip_compliance(AXIAL_FORCE_N)
    q_m = np.stack([-force, -lever * force], axis=-1)  # G(p) F, eq. 17 static
    f_s, t_s = mount.root_to_wrench(q_m, np.full(n, AXIAL_FORCE_N))
    noise = WrenchNoise()
    sigma = np.array([noise.force_std_N] * 3 + [noise.torque_std_Nm] * 3)
    return np.hstack([f_s, t_s]) + np.array([0.3, -0.2, 0.5, 0.004, -0.003, 0.001]) + rng.standard_normal((n, 6)) * sigma


Stage = Callable[[np.ndarray], DeflectionEstimate | None]


def _inputs(q_m: np.ndarray, p: np.ndarray) -> RootReactionBlock:
    return RootReactionBlock(q_m, p, np.ones(p.shape[0], bool))


def decimated(mount: ToolMount, estimate: Callable[[RootReactionBlock], DeflectionEstimate] | None) -> Stage:
    """Decimate a block of tared readings to 500 Hz, map to the root, run ``estimate`` (None: stop there)."""
    decimator = Decimator(SENSOR_RATE_HZ, ESTIMATION_RATE_HZ)

    def stage(readings: np.ndarray) -> DeflectionEstimate | None:
        block = decimator.process(readings)
        q_m, p = mount.wrench_to_root(block.values[:, :3], block.values[:, 3:])
        return None if estimate is None else estimate(_inputs(q_m, p))

    return stage


def raw_rate(mount: ToolMount, estimate: Callable[[RootReactionBlock], DeflectionEstimate]) -> Stage:
    def stage(readings: np.ndarray) -> DeflectionEstimate:
        q_m, p = mount.wrench_to_root(readings[:, :3], readings[:, 3:])
        return estimate(_inputs(q_m, p))

    return stage


def pipelines(mount: ToolMount) -> dict[str, Stage]:
    """Every estimator present in the tree, each behind its own decimator."""
    spe = SENSOR_RATE_HZ / ESTIMATION_RATE_HZ
    stages: dict[str, Stage] = {
        "decimation + mapping only": decimated(mount, None),
        "quasi-static WLS (N=2), 500 Hz": decimated(
            mount, QuasiStaticEstimator(BeamModel(BeamParameters(n_elements=2)), mount, WrenchNoise(), spe).estimate
        ),
        "Kalman smoother (N=2, lag 2), 500 Hz": decimated(
            mount,
            KalmanEstimator(BeamModel(BeamParameters(n_elements=2)), mount, WrenchNoise(), ESTIMATION_RATE_HZ, spe).estimate,
        ),
    }
    if _available("flexserve.estimation.uio"):
        from flexserve.estimation.uio import UIOConfig, UnknownInputObserver

        stages["UIO (N=1), 7812 Hz, no decimation"] = raw_rate(
            mount, UnknownInputObserver(UIOConfig(sample_rate_hz=SENSOR_RATE_HZ)).estimate
        )
        stages["UIO (N=1), 500 Hz"] = decimated(
            mount, UnknownInputObserver(UIOConfig(sample_rate_hz=ESTIMATION_RATE_HZ)).estimate
        )
    return stages


def contact_and_normal(mount: ToolMount) -> Callable[[DeflectionEstimate], None] | None:
    """The contact-point + normal step on a block of estimates, if both modules exist."""
    if not (_available("flexserve.estimation.contact") and _available("flexserve.estimation.normal")):
        return None
    from flexserve.core.pipeline import PipelineConfig
    from flexserve.estimation.contact import contact_kinematics
    from flexserve.estimation.normal import NormalEstimator
    from flexserve.estimation.rate import FilteredRate

    models: dict[int, BeamModel] = {}  # by the estimate's element count
    normal = NormalEstimator(initial_normal=(0.0, 0.0, 1.0))
    rate = FilteredRate(PipelineConfig().contact_velocity_time_s, 1.0 / ESTIMATION_RATE_HZ)  # eq. 23 as d/dt of eq. 21
    steps_done = [0]
    pose = np.array([0.4, -0.1, 0.3, np.pi, 0.0, 0.0])
    speed = np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])

    def step(estimate: DeflectionEstimate) -> None:
        n = estimate.n_samples
        elements = estimate.n_dof // 2
        model = models.setdefault(elements, BeamModel(BeamParameters(n_elements=elements)))
        time_s = (steps_done[0] + np.arange(n)) / ESTIMATION_RATE_HZ
        steps_done[0] += n
        moving = np.tile(pose, (n, 1))
        moving[:, 0] += speed[0] * time_s  # sliding along x at the reported speed
        kinematics = contact_kinematics(model, mount, moving, np.tile(speed, (n, 1)), estimate)
        velocity, _ = rate.update(time_s, kinematics.point_m, np.zeros(n, bool))
        normal.update(velocity, kinematics.force_N, np.ones(n, bool), 1.0 / ESTIMATION_RATE_HZ)

    return step


def time_blocks(
    readings: np.ndarray, bounds: np.ndarray, run: Callable[[np.ndarray], object]
) -> tuple[np.ndarray, float]:
    """Per-block cost per input sample [µs] and the total time [s]."""
    per_sample = np.empty(bounds.shape[0] - 1)
    total = 0.0
    for i, (start, stop) in enumerate(itertools.pairwise(bounds)):
        began = time.perf_counter()
        run(readings[start:stop])
        elapsed = time.perf_counter() - began
        per_sample[i] = elapsed / (stop - start) * 1e6
        total += elapsed
    return per_sample, total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=131072, help="timed input samples at 7812 Hz (>= 1e5)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    mount = ToolMount()
    raw = sensor_stream(mount, WARM_UP_SAMPLES + args.samples, args.seed)
    offset = tare(raw[:TARE_SAMPLES])
    sizes = np.random.default_rng(args.seed).integers(16, 71, size=raw.shape[0] // 16 + 1)
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    bounds = bounds[bounds < raw.shape[0]]
    bounds = np.append(bounds, raw.shape[0])
    timed = np.searchsorted(bounds, WARM_UP_SAMPLES)
    outputs_per_input = ESTIMATION_RATE_HZ / SENSOR_RATE_HZ

    print(f"{args.samples} input samples at {SENSOR_RATE_HZ:g} Hz -> {ESTIMATION_RATE_HZ:g} Hz, blocks of 16-70 samples")
    print(f"{'pipeline (tare + decimation + mapping + estimator)':<52} {'median':>8} {'mean':>8} {'per out':>9} {'core':>7}")
    print(f"{'':<52} {'us/in':>8} {'us/in':>8} {'us':>9} {'@7.8k':>7}")
    step = contact_and_normal(mount)
    for name, stage in pipelines(mount).items():
        estimates: list[DeflectionEstimate] = []
        keep = step is not None and name.startswith("quasi-static")  # the contact step runs on these

        def run(block: np.ndarray, stage=stage, estimates=estimates, keep=keep) -> None:
            estimate = stage(offset.remove(block))
            if keep and estimate is not None:
                estimates.append(estimate)

        time_blocks(raw, bounds[: timed + 1], run)  # warm-up: lazy designs, caches
        per_sample, total = time_blocks(raw, bounds[timed:], run)
        mean_us = total / (raw.shape[0] - bounds[timed]) * 1e6
        print(
            f"{name:<52} {np.median(per_sample):8.2f} {mean_us:8.2f} {mean_us / outputs_per_input:9.1f} "
            f"{mean_us * SENSOR_RATE_HZ / 1e4:6.2f}%"
        )
        if keep:
            warm = estimates[: len(estimates) // 10]
            rest = estimates[len(estimates) // 10 :]
            for estimate in warm:
                step(estimate)
            began = time.perf_counter()
            for estimate in rest:
                step(estimate)
            elapsed = time.perf_counter() - began
            outputs = sum(e.n_samples for e in rest)
            per_output = elapsed / outputs * 1e6
            print(
                f"{'  + contact point + normal (eq. 21-25, 30-32)':<52} {'':>8} "
                f"{per_output * outputs_per_input:8.2f} {per_output:9.1f} "
                f"{per_output * outputs_per_input * SENSOR_RATE_HZ / 1e4:6.2f}%"
            )
    print("median: over blocks of (block time / block samples); mean: total time / total samples (amortised)")


if __name__ == "__main__":
    main()
