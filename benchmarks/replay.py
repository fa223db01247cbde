"""``flexserve replay --estimate`` on a plant recording of the membrane in contact: x real time.

A 10 s recording of the physics plant sliding the nozzle over the membrane (the ``membrane``
scenario, the shipped daemon configuration with the membrane as its reference surface, the
plant's truth included) is written offline with :func:`flexserve.record.simulate.write_plant_recording`.
Then, alternating ``--repeat`` times:

* the command as a user runs it (a child process; its own "replayed in X s: N x real time" line,
  which counts the estimation and the writing of the estimates, not the interpreter's start);
* in this process, :class:`~flexserve.record.replay.EstimateReplay` without writing, with the shipped
  estimators and with the quasi-static one alone (CPU time, so other processes' load counts less).

Issue 11 asks for >= 100x real time.

    python benchmarks/replay.py [--seconds 10] [--repeat 2]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the command sets it

import argparse
import dataclasses
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from flexserve.daemon.config import load_config
from flexserve.record.configs import config_from_snapshot
from flexserve.record.mcap_io import Recording
from flexserve.record.replay import EstimateReplay
from flexserve.record.simulate import write_plant_recording
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.scenarios import make_scenario

TARGET_X = 100.0


def make_recording(path: Path, seconds: float) -> None:
    config = load_config()
    config = dataclasses.replace(config, reference=dataclasses.replace(config.reference, surface="membrane"))
    write_plant_recording(path, Plant(make_scenario("membrane"), PlantConfig()), seconds, config)


def command_x(path: Path, out: Path) -> float:
    """The command's own x real time."""
    done = subprocess.run([sys.executable, "-m", "flexserve", "replay", str(path), "--estimate", "--out", str(out)],
                          capture_output=True, text=True, check=True)
    return float(re.search(r"replayed in [\d.]+ s: ([\d.]+) x real time", done.stdout).group(1))


def in_process_x(path: Path, estimators: tuple[str, ...] | None) -> float:
    """x real time of estimating alone (CPU), designs made when first needed as the command does."""
    recording = Recording(path)
    config = config_from_snapshot(recording.config_json(), str(path))
    if estimators is not None:
        config = dataclasses.replace(config, estimation=dataclasses.replace(config.estimation, estimators=estimators))
    cpu = time.process_time()
    figures = EstimateReplay(config).run(recording)
    return figures.recorded_s / (time.process_time() - cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "membrane.mcap"
        make_recording(path, args.seconds)
        print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
              f"{args.seconds:.0f} s membrane plant recording, {path.stat().st_size / 1e6:.1f} MB")
        shipped = ",".join(load_config().estimation.estimators)
        for run in range(1, args.repeat + 1):
            print(f"run {run}: flexserve replay --estimate (shipped estimators {shipped}, writing the estimates) "
                  f"{command_x(path, Path(folder) / 'estimates.mcap'):.1f}x; estimating alone (CPU): "
                  f"shipped {in_process_x(path, None):.1f}x, quasi-static {in_process_x(path, ('quasistatic',)):.1f}x")
    print(f"target: the command >= {TARGET_X:.0f}x real time; load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
