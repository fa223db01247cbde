"""Cost of the physics plant per F/T sample, out of contact and in contact.

Each scenario is warmed up (the slides until the tip slides on the surface, so that the beam's
discretisation cache holds the axial forces in use), then stepped in blocks of 16 and of 32 samples
(~2 and ~4 ms at 7812 Hz; the rig uses 4 ms). Printed per scenario: median and 90th percentile over blocks of CPU
time per sample (process time, so other processes' load counts less), the wall-clock median, and
the share of one core needed at 7812 Hz (real time allows 128 µs per sample).

BLAS threads are limited to one before numpy loads: multi-threaded OpenBLAS makes the plant's
small matrix exponentials ~30x slower on a 2-core machine.

    python benchmarks/plant.py [--blocks 400]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import time

import numpy as np

from flexserve.sim.plant import Plant, PlantConfig

SAMPLE_RATE_HZ = 7812.0
# scenario -> warm-up [s]: until the steady part (the slides: approach + dwell + 0.7 s of sliding)
CASES = {"free": 0.2, "sinusoid": 0.6, "plane": 2.0, "membrane": 3.0}


def time_scenario(name: str, warm_up_s: float, blocks: int, block_samples: int) -> dict[str, float]:
    plant = Plant(name, PlantConfig(sample_rate_hz=SAMPLE_RATE_HZ))
    for _ in range(int(warm_up_s * SAMPLE_RATE_HZ / block_samples)):
        plant.step(block_samples)
    cpu, wall, contact = [], [], 0
    for _ in range(blocks):
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        block = plant.step(block_samples)
        cpu.append((time.process_time() - start_cpu) / block_samples)
        wall.append((time.perf_counter() - start_wall) / block_samples)
        contact += int(block.in_contact.sum())
    cpu_us, wall_us = np.asarray(cpu) * 1e6, np.asarray(wall) * 1e6
    return {
        "cpu_median_us": float(np.median(cpu_us)),
        "cpu_p90_us": float(np.percentile(cpu_us, 90)),
        "wall_median_us": float(np.median(wall_us)),
        "in_contact": contact / (blocks * block_samples),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=400)
    args = parser.parse_args()
    budget_us = 1e6 / SAMPLE_RATE_HZ
    print(f"plant step cost per sample at {SAMPLE_RATE_HZ:g} Hz (real time: {budget_us:.0f} µs/sample)")
    print(
        f"{'scenario':10s} {'block':>5s} {'in contact':>10s} {'CPU median':>11s} {'CPU p90':>9s} {'wall median':>12s} {'core share':>11s}"
    )
    for block_samples in (16, 32):
        for name, warm_up_s in CASES.items():
            r = time_scenario(name, warm_up_s, args.blocks, block_samples)
            print(
                f"{name:10s} {block_samples:>5d} {r['in_contact']:>9.0%} {r['cpu_median_us']:>9.1f}µs {r['cpu_p90_us']:>7.1f}µs "
                f"{r['wall_median_us']:>10.1f}µs {r['cpu_median_us'] / budget_us:>10.0%}"
            )
    print(f"load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
