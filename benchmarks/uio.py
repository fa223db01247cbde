"""Cost of the paper's UIO per F/T input sample at 7812 Hz (both bending planes, lifted block recursion).

Prints the median over blocks of (block time / block length) in µs, for the 500 Hz output rate
(blocks of 16 samples) and a few other block lengths, plus the one-off cost of a design (per grid
point of the axial-force schedule). Run: ``python benchmarks/uio.py``.
"""

from __future__ import annotations

import time

import numpy as np

from flexserve.estimation.uio import UIOConfig, UnknownInputObserver

RATE_HZ = 7812.0
N_SAMPLES = 200_000


def root_reaction(n: int) -> np.ndarray:
    """Quasi-static Q_m of a 1 N, 1 Hz tip force in plane y and 0.5 N in plane z: (-F, -F L) per plane."""
    t = np.arange(n) / RATE_HZ
    force = np.sin(2.0 * np.pi * t)[:, None] * np.array([1.0, 0.5])
    return np.stack([-force, -0.015 * force], axis=-1)


def median_cost_us(observer: UnknownInputObserver, q_m: np.ndarray, p: np.ndarray, block: int) -> float:
    observer.reset()
    costs = []
    for start in range(0, q_m.shape[0] - block + 1, block):
        tic = time.perf_counter()
        observer.update(q_m[start : start + block], p[start : start + block])
        costs.append((time.perf_counter() - tic) / block)
    return 1e6 * float(np.median(costs))


def main() -> None:
    q_m, p = root_reaction(N_SAMPLES), np.zeros(N_SAMPLES)
    for discretisation in ("discrete", "continuous"):
        config = UIOConfig(sample_rate_hz=RATE_HZ, discretisation=discretisation)
        observer = UnknownInputObserver(config)
        tic = time.perf_counter()
        observer.design(0.0)
        design_ms = 1e3 * (time.perf_counter() - tic)
        print(
            f"UIO ({discretisation}), {N_SAMPLES} samples at {RATE_HZ:.0f} Hz, 2 planes; design {design_ms:.0f} ms per p grid point"
        )
        for block in (1, 16, 32, 70, 256):
            label = " (500 Hz output)" if block == 16 else ""
            print(
                f"  block {block:4d}{label}: median {median_cost_us(observer, q_m, p, block):6.2f} µs per input sample"
            )


if __name__ == "__main__":
    main()
