"""Cost of the contact-point + surface-normal stage per 500 Hz estimation step.

Prints the median wall time [us] of one step -- contact kinematics (eq. 21-25 from a UR pose, twist
and a deflection estimate), the contact velocity as the filtered rate of the contact point (eq. 23,
the pipeline's default) and the normal estimator (eq. 30-32) -- for a block of one sample
(one call per step) and amortised over blocks of several steps (one call per block).

    python benchmarks/normal.py [--steps 5000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from flexserve.core.pipeline import PipelineConfig
from flexserve.estimation.contact import contact_kinematics
from flexserve.estimation.normal import NormalEstimator, NormalEstimatorConfig
from flexserve.estimation.rate import FilteredRate
from flexserve.estimation.result import DeflectionEstimate
from flexserve.model import BeamModel, BeamParameters, ToolMount

RATE_HZ = 500.0


def synthetic_inputs(model: BeamModel, n: int, seed: int = 0):
    """A tool pointing down, sliding at 20 mm/s along x with a slowly varying tip force."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE_HZ
    pose = np.column_stack([0.4 + 0.02 * t, np.full(n, -0.1), np.full(n, 0.3), np.full(n, np.pi), np.zeros(n), np.zeros(n)])
    speed = np.column_stack([np.full(n, 0.02), rng.normal(0, 1e-4, (n, 2)), rng.normal(0, 1e-3, (n, 3))])
    forces = np.column_stack([0.6 + 0.1 * np.sin(t), 0.1 * np.cos(t)])
    q = forces[:, :, None] * model.static_deflection(1.0, 2.0)[None, None, :]
    estimate = DeflectionEstimate(
        q=q, qdot=np.zeros_like(q), tip_deflection_m=q[:, :, -2], tip_force_N=forces, axial_force_N=np.full(n, 2.0)
    )
    return pose, speed, estimate


def block(estimate: DeflectionEstimate, start: int, stop: int) -> DeflectionEstimate:
    return DeflectionEstimate(
        q=estimate.q[start:stop],
        qdot=estimate.qdot[start:stop],
        tip_deflection_m=estimate.tip_deflection_m[start:stop],
        tip_force_N=estimate.tip_force_N[start:stop],
        axial_force_N=estimate.axial_force_N[start:stop],
    )


def median_step_us(block_size: int, steps: int) -> float:
    model, mount = BeamModel(BeamParameters()), ToolMount()
    pose, speed, estimate = synthetic_inputs(model, steps)
    estimator = NormalEstimator(NormalEstimatorConfig(), initial_normal=(0.0, 0.0, 1.0))
    rate = FilteredRate(PipelineConfig().contact_velocity_time_s, 1.0 / RATE_HZ)
    times = np.arange(steps) / RATE_HZ
    contact = np.ones(block_size, bool)
    restart = np.zeros(block_size, bool)
    costs = []
    for start in range(0, steps - block_size + 1, block_size):
        stop = start + block_size
        part = block(estimate, start, stop)  # slicing is the caller's cost, outside the timing
        began = time.perf_counter_ns()
        kinematics = contact_kinematics(model, mount, pose[start:stop], speed[start:stop], part)
        velocity, _ = rate.update(times[start:stop], kinematics.point_m, restart)
        estimator.update(velocity, kinematics.force_N, contact, 1.0 / RATE_HZ)
        costs.append((time.perf_counter_ns() - began) / block_size)
    return float(np.median(costs)) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="500 Hz steps per measurement")
    args = parser.parse_args()
    print("contact point + normal estimate, median cost per 500 Hz step")
    for size in (1, 5, 10, 50):
        print(f"  block of {size:3d} steps ({size / RATE_HZ * 1e3:5.1f} ms): {median_step_us(size, args.steps):7.1f} us/step")


if __name__ == "__main__":
    main()
