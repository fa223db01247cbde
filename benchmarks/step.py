"""The daemon's per-window work alone: EstimationStep.process on a membrane plant run, as the daemon feeds it.

The physics plant slides the nozzle over the membrane (the ``membrane`` scenario) and is stepped in
blocks of one estimation window (16 samples at 7812 Hz, as the daemon reads them); the robot
states arrive at 500 Hz before each block, host-stamped like the daemon's. Each block goes through
:class:`flexserve.core.step.EstimationStep` with the shipped configuration (its reference surface
included), and the CPU time of every call is taken. Printed: CPU per window (mean, p50, p90) over
the windows after the tare, the share in contact, what that is as a share of one core at 500
windows/s, and the Python-level function calls per window (a cProfile pass, which does not time).
``--paced`` feeds one window per 2 ms and sleeps in between, as the daemon does: on a machine whose
cores idle between windows (a VM especially) the same work then costs more CPU.

    python benchmarks/step.py [--seconds 10] [--estimators quasistatic] [--paced]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import os
import pstats
import time

import numpy as np

from flexserve.core.step import EstimationStep
from flexserve.daemon.config import load_config
from flexserve.devices.rdt import is_saturated
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.scenarios import make_scenario

EPOCH_NS = 1_800_000_000_000_000_000
WINDOW = 16
ROBOT_PERIOD_S = 0.002


def plant_blocks(seconds: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple]]:
    """(sample ns, wrench, status, ft_sequence, robot states (ns, pose, speed) due before the block) per window."""
    plant = Plant(make_scenario("membrane"), PlantConfig())
    out, next_robot, produced = [], 0, 0
    while produced < seconds * plant.config.sample_rate_hz:
        block = plant.step(WINDOW)
        times = np.arange(next_robot, int(np.floor(block.time_s[-1] / ROBOT_PERIOD_S)) + 1) * ROBOT_PERIOD_S
        next_robot += len(times)
        motion = plant.scenario.motion(times)
        robot = (EPOCH_NS + np.rint(times * 1e9).astype(np.int64), np.column_stack([motion.position_m, motion.rotvec]),
                 np.column_stack([motion.velocity_m_s, motion.angular_velocity_rad_s]))
        sequence = (produced + np.arange(len(block))).astype(np.uint32)
        out.append((EPOCH_NS + np.rint(block.time_s * 1e9).astype(np.int64), block.wrench_sensor, block.status, sequence, robot))
        produced += len(block)
    return out


def run(step: EstimationStep, blocks: list, timings: list[float] | None = None, contact: list[bool] | None = None,
        period_s: float = 0.0) -> None:
    """Feed the blocks; with ``period_s`` > 0 one block per period, sleeping in between (as the daemon)."""
    next_s = time.monotonic()
    for sample_ns, wrench, status, sequence, robot in blocks:
        if period_s:
            next_s += period_s
            time.sleep(max(0.0, next_s - time.monotonic()))
        if len(robot[0]):
            step.add_robot_states(*robot)
        start = time.process_time()
        result = step.process(sample_ns, wrench, status, is_saturated(status), sequence)
        if timings is not None and result.pipeline is not None and result.pipeline.n_samples:
            timings.append(time.process_time() - start)
            if contact is not None:
                contact.append(bool(result.pipeline.in_contact[-1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--estimators", default="quasistatic")
    parser.add_argument("--paced", action="store_true", help="one window per 2 ms with sleeps in between, as the daemon runs")
    args = parser.parse_args()
    config = load_config()
    config = dataclasses.replace(config, estimation=dataclasses.replace(config.estimation, estimators=tuple(args.estimators.split(","))))
    blocks = plant_blocks(args.seconds)
    step = EstimationStep(config.step_config())
    step.prepare()
    timings, contact = [], []
    run(step, blocks, timings, contact, 1.0 / config.estimation.estimation_rate_hz if args.paced else 0.0)
    us = np.array(timings) * 1e6
    profiled = EstimationStep(config.step_config())
    profiled.prepare()
    profile = cProfile.Profile()
    profile.enable()
    run(profiled, blocks)
    profile.disable()
    calls = sum(stats[1] for stats in pstats.Stats(profile).stats.values()) / len(blocks)
    print(f"load average {os.getloadavg()[0]:.2f}; estimators {args.estimators}; {'paced' if args.paced else 'back to back'}; "
          f"{len(us)} windows after the tare, "
          f"{100 * np.mean(contact):.0f} % in contact")
    print(f"EstimationStep.process CPU per window: mean {us.mean():.0f} us, p50 {np.percentile(us, 50):.0f} us, "
          f"p90 {np.percentile(us, 90):.0f} us = {us.mean() * 500 / 1e4:.1f} % of a core at 500 windows/s")
    print(f"Python-level function calls per window: {calls:.0f}")


if __name__ == "__main__":
    main()
