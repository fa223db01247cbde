"""Cost of the physics plant per F/T sample, out of contact and in contact.

Each scenario is warmed up (the slides until 0.7 s into the slide, so that the beam's
discretisation cache holds the axial forces in use), then stepped in blocks of 16 and of 32 samples
(~2 and ~4 ms at 7812 Hz; the rig uses 4 ms). Printed per scenario: median and 90th percentile over
blocks of CPU time per sample (process time, so other processes' load counts less), the wall-clock
median, the share of one core needed at 7812 Hz (real time allows 128 µs per sample), and the
contact solve's residual evaluations per block (mean and most). ``--transitions`` also times the
slides' stick-slip onset (from rest on the surface into sliding), the hardest blocks of the solve:
most evaluations and most CPU time of one block there.

BLAS threads are limited to one before numpy loads: multi-threaded OpenBLAS makes the plant's
small matrix exponentials ~30x slower on a 2-core machine.

    python benchmarks/plant.py [--blocks 400] [--transitions]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import time

import numpy as np

from flexserve.sim.plant import Plant, PlantConfig

SAMPLE_RATE_HZ = 7812.0
SCENARIOS = ("free", "sinusoid", "plane", "membrane")
SLIDING_WARM_UP_S = 0.7  # into the slide: the steady part
OUT_OF_CONTACT_WARM_UP_S = 0.6


def warm_up_s(plant: Plant) -> float:
    """Plant time after which the scenario is in its steady part [s]."""
    phase_ends = getattr(plant.scenario, "phase_ends_s", None)
    return OUT_OF_CONTACT_WARM_UP_S if phase_ends is None else phase_ends[1] + SLIDING_WARM_UP_S


def time_blocks(plant: Plant, blocks: int, block_samples: int) -> dict[str, float]:
    cpu, wall, evaluations, contact = [], [], [], 0
    for _ in range(blocks):
        start_cpu, start_wall, start_evaluations = time.process_time(), time.perf_counter(), plant.contact_evaluations
        block = plant.step(block_samples)
        cpu.append((time.process_time() - start_cpu) / block_samples)
        wall.append((time.perf_counter() - start_wall) / block_samples)
        evaluations.append(plant.contact_evaluations - start_evaluations)
        contact += int(block.in_contact.sum())
    cpu_us, wall_us = np.asarray(cpu) * 1e6, np.asarray(wall) * 1e6
    return {
        "cpu_median_us": float(np.median(cpu_us)),
        "cpu_p90_us": float(np.percentile(cpu_us, 90)),
        "cpu_max_block_ms": float(cpu_us.max() * block_samples * 1e-3),
        "wall_median_us": float(np.median(wall_us)),
        "in_contact": contact / (blocks * block_samples),
        "evaluations_mean": float(np.mean(evaluations)),
        "evaluations_max": float(np.max(evaluations)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=400)
    parser.add_argument("--transitions", action="store_true", help="also time the stick-slip onset of the slides")
    args = parser.parse_args()
    budget_us = 1e6 / SAMPLE_RATE_HZ
    print(f"plant step cost per sample at {SAMPLE_RATE_HZ:g} Hz (real time: {budget_us:.0f} µs/sample)")
    print(
        f"{'scenario':10s} {'block':>5s} {'in contact':>10s} {'CPU median':>11s} {'CPU p90':>9s} {'wall median':>12s} "
        f"{'core share':>11s} {'evaluations/block':>18s}"
    )
    for block_samples in (16, 32):
        for name in SCENARIOS:
            plant = Plant(name, PlantConfig(sample_rate_hz=SAMPLE_RATE_HZ))
            while plant.time_s < warm_up_s(plant):
                plant.step(block_samples)
            r = time_blocks(plant, args.blocks, block_samples)
            print(
                f"{name:10s} {block_samples:>5d} {r['in_contact']:>9.0%} {r['cpu_median_us']:>9.1f}µs {r['cpu_p90_us']:>7.1f}µs "
                f"{r['wall_median_us']:>10.1f}µs {r['cpu_median_us'] / budget_us:>10.0%} "
                f"{r['evaluations_mean']:>9.2f} (max {r['evaluations_max']:.0f})"
            )
    if args.transitions:
        print("stick-slip onset (from 50 ms before the slide starts, 32-sample blocks, 0.35 s):")
        for name in ("plane", "membrane"):
            plant = Plant(name, PlantConfig(sample_rate_hz=SAMPLE_RATE_HZ))
            while plant.time_s < plant.scenario.phase_ends_s[1] - 0.05:
                plant.step(32)
            r = time_blocks(plant, round(0.35 * SAMPLE_RATE_HZ / 32), 32)
            print(
                f"{name:10s} evaluations/block mean {r['evaluations_mean']:.2f}, max {r['evaluations_max']:.0f}; "
                f"CPU of the costliest block {r['cpu_max_block_ms']:.1f} ms (a block lasts {32e3 / SAMPLE_RATE_HZ:.1f} ms); "
                f"unconverged samples {plant.unconverged_blocks}"
            )
    print(f"load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
