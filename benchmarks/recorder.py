"""Benchmark: ``flexserve record`` against a daemon-like publisher at 7812 Hz + 500 Hz, then replay.

A child process publishes what the daemon does, with the daemon's QoS (CongestionControl.DROP, so
a recorder that falls behind loses data instead of stalling the publisher): raw F/T batches of 16
samples at 7812 Hz (488 messages/s, rdt_sequence 1, 2, 3, ...), robot states at 500 Hz, one
estimate per 2 ms and a status at 5 Hz, paced on absolute times; it also answers the ``config``
query. ``flexserve record`` runs in another child process and is stopped with SIGTERM. With
``--block`` the publisher blocks instead of dropping, so a sample missing from the file is then
the recorder's loss alone (with DROP it may be the publisher's, when it is starved and bursts).

Prints: samples published and found in the file (every rdt_sequence number checked), recorder CPU
(fraction of one core, from the child's rusage), file size and write throughput, with and
without the per-sample Foxglove view; then ``replay --estimate`` speed on the recorded file
(x real time, wall and CPU, and wall writing the estimates as the command does) with the shipped
estimators and with the quasi-static one alone.

    python benchmarks/recorder.py [--seconds 60] [--long] [--block] [--skip-no-view] [--skip-replay]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from flexserve.bus.schema import Estimate, RobotState, WrenchBatch
from flexserve.record.columns import binary_columns
from flexserve.record.configs import config_from_snapshot
from flexserve.record.mcap_io import Recording, RecordingWriter
from flexserve.record.replay import EstimateReplay
from flexserve.testing import free_port

ROBOT = "bench"
PUBLISHER = r"""
import json, sys, time
import numpy as np, zenoh
from flexserve.bus.client import Bus
from flexserve.bus.schema import ConfigSnapshot, Estimate, RobotState, Status, WrenchBatch
from flexserve.daemon.config import load_config
from flexserve.record.configs import config_snapshot
import dataclasses
port, seconds, robot, congestion = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3], sys.argv[4]
config = load_config()
config = dataclasses.replace(config, robot=dataclasses.replace(config.robot, id=robot))
snapshot = config_snapshot(config)
rng = np.random.default_rng(0)
n, rate, robot_rate = 16, 7812.0, 500.0
drop = zenoh.CongestionControl.DROP if congestion == "drop" else zenoh.CongestionControl.BLOCK
with Bus({"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}) as bus:
    wrench = bus.publisher(robot, WrenchBatch, congestion_control=drop, priority=zenoh.Priority.DATA_LOW)
    estimate = bus.publisher(robot, Estimate, congestion_control=drop, priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
    state = bus.publisher(robot, RobotState, congestion_control=drop, priority=zenoh.Priority.DATA)
    status = bus.publisher(robot, Status, congestion_control=drop, priority=zenoh.Priority.DATA_HIGH)
    bus.serve(robot, "config", lambda _p: ConfigSnapshot(robot_id=robot, stamp_ns=time.time_ns(), config=snapshot))
    bus.declare_alive(robot)
    deadline = time.monotonic() + 30
    while not (wrench.matching and state.matching) and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(1.0)
    print("streaming", flush=True)
    noise = rng.normal(0, 0.02, (4096, 6))
    t0 = time.monotonic(); wall0 = time.time_ns()
    batches = robots = estimates = 0
    max_lag = 0.0
    total = int(seconds * rate) // n
    while batches < total:
        now = time.monotonic() - t0
        due_batches = min(total, int(now * rate / n) + 1)
        while batches < due_batches:
            seq = batches * n + 1 + np.arange(n)
            stamps = wall0 + np.rint(seq / rate * 1e9).astype(np.int64)
            wrench.put(WrenchBatch(robot_id=robot, stamp_ns=time.time_ns(), host_receive_ns=stamps, sample_stamp_ns=stamps,
                                   wrench_sensor=noise[(batches * n) % 4080:][:n], rdt_sequence=seq, ft_sequence=seq,
                                   status=np.zeros(n, np.uint32)))
            batches += 1
        due_robots = int(min(now, batches * n / rate) * robot_rate)
        while robots < due_robots:
            t = robots / robot_rate
            stamp = wall0 + int(t * 1e9)
            state.put(RobotState(robot_id=robot, stamp_ns=time.time_ns(), controller_timestamp_s=[t], host_receive_ns=[stamp],
                                 sample_stamp_ns=[stamp], tcp_pose_base=np.array([[0.45, 0.0, 0.2, np.pi, 0.0, 0.0]]),
                                 tcp_speed_base=np.zeros((1, 6)), robot_mode=[7], safety_mode=[1], runtime_state=[2]))
            estimate.put(Estimate(robot_id=robot, stamp_ns=time.time_ns(), estimator="quasistatic", n_elements=1,
                                  sample_stamp_ns=np.array([stamp]), ft_sequence=np.array([robots]), q=np.zeros((1, 2, 2)),
                                  tip_position_nozzle=np.array([[0.015, 0, 0]]), tip_position_world=np.zeros((1, 3)),
                                  tip_force_nozzle=np.zeros((1, 3)), tip_force_world=np.zeros((1, 3)), axial_force_N=np.zeros(1),
                                  contact_point_world=np.full((1, 3), np.nan), contact_velocity_world=np.zeros((1, 3)),
                                  normal_world=np.array([[0, 0, 1.0]]), in_contact=np.array([False]), valid=np.array([True]),
                                  invalid_reason=np.array([""])))
            robots += 1
            estimates += 1
            if robots % 100 == 0:
                status.put(Status(robot_id=robot, stamp_ns=time.time_ns(), ft_rate_hz=rate))
        max_lag = max(max_lag, time.monotonic() - t0 - batches * n / rate)
        time.sleep(max(0.0, t0 + batches * n / rate - time.monotonic()))
    cpu = time.process_time()
    print(json.dumps({"batches": batches, "samples": batches * n, "robot_states": robots, "estimates": estimates,
                      "seconds": time.monotonic() - t0, "max_lag_s": max_lag, "cpu_s": cpu}), flush=True)
    time.sleep(1.0)
"""
RECORD = ("import argparse, sys; from flexserve.record import record as r; p = argparse.ArgumentParser(); "
          "r.add_arguments(p); sys.exit(r.run(p.parse_args(sys.argv[1:])))")


def record_once(folder: Path, seconds: float, sample_view: bool, congestion: str = "drop") -> tuple[dict, Path]:
    port = free_port()
    client = folder / "client.json5"
    client.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    out = folder / f"bench-{'view' if sample_view else 'raw'}.mcap"
    publisher = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(port), str(seconds), ROBOT, congestion],
                                 stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)
    args = [sys.executable, "-c", RECORD, str(out), "--robot", ROBOT, "--zenoh-config", str(client)]
    recorder = subprocess.Popen(args + ([] if sample_view else ["--no-sample-view"]), stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(recorder.stderr), daemon=True)
    reader.start()
    try:
        assert publisher.stdout.readline().strip() == "streaming", "publisher did not start"
        started = time.monotonic()
        published = json.loads(publisher.stdout.readline())
        time.sleep(1.0)
        recorder.send_signal(signal.SIGTERM)
        _pid, status, usage = os.wait4(recorder.pid, 0)
        wall = time.monotonic() - started
        recorder.returncode = os.waitstatus_to_exitcode(status)
    finally:
        for process in (recorder, publisher):
            if process.poll() is None:
                process.kill()
        publisher.wait(timeout=10)
        publisher.stdout.close()
        reader.join(timeout=5)
    recording = Recording(out)
    wrench = [m.payload for m in recording.messages({WrenchBatch})]
    columns, _counts = binary_columns(wrench, WrenchBatch)
    sequence = np.sort(columns["rdt_sequence"].astype(np.int64))
    expected = np.arange(1, published["samples"] + 1)
    missing = np.setdiff1d(expected, sequence)
    duplicate = len(sequence) - len(np.unique(sequence))
    robots = sum(1 for _ in recording.messages({RobotState}))
    estimates = sum(1 for _ in recording.messages({Estimate}))
    size = out.stat().st_size
    figures = {
        "sample view": sample_view, "publisher congestion": congestion, "published samples": published["samples"], "samples in file": len(sequence),
        "missing rdt_sequence": len(missing), "duplicates": duplicate,
        "robot states": f"{robots}/{published['robot_states']}", "estimates": f"{estimates}/{published['estimates']}",
        "config stored": recording.config_json() is not None, "complete file": not recording.truncated,
        "recorder exit": recorder.returncode,
        "recorder CPU (one core)": f"{(usage.ru_utime + usage.ru_stime) / wall:.1%}",
        "file": f"{size / 1e6:.1f} MB, {size / 1e6 / published['seconds']:.2f} MB/s",
        "publisher max lag": f"{published['max_lag_s'] * 1e3:.1f} ms", "publisher CPU": f"{published['cpu_s'] / published['seconds']:.1%}",
        "last progress line": lines[-1].strip() if lines else "",
    }
    return figures, out


def replay_speed(path: Path, estimators: tuple[str, ...] | None) -> dict:
    """x real time of ``replay --estimate`` on ``path``: opening the file and estimating (what the
    estimators cost), and the same again writing the estimates to an MCAP as the command does (one
    JSON Estimate per recorded batch, as a live recording holds them)."""
    wall, cpu = time.perf_counter(), time.process_time()
    recording = Recording(path)
    config = config_from_snapshot(recording.config_json(), str(path))
    if estimators is not None:
        config = dataclasses.replace(config, estimation=dataclasses.replace(config.estimation, estimators=estimators))
    figures = EstimateReplay(config).run(recording)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    with tempfile.TemporaryDirectory() as folder:
        written = time.perf_counter()
        with RecordingWriter(Path(folder) / "estimates.mcap", robot_id=config.robot.id, source="benchmark") as writer:
            EstimateReplay(config).run(Recording(path), writer)
        written = time.perf_counter() - written
    return {"estimators": ",".join(config.estimation.estimators), "recorded s": round(figures.recorded_s, 1),
            "estimates": figures.estimates, "x real time (wall)": round(figures.recorded_s / wall, 1),
            "x real time (CPU)": round(figures.recorded_s / cpu, 1),
            "x real time writing them (wall)": round(figures.recorded_s / written, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--long", action="store_true", help="10 minutes")
    parser.add_argument("--skip-no-view", action="store_true", help="only the default (with the per-sample view)")
    parser.add_argument("--skip-replay", action="store_true")
    parser.add_argument("--block", action="store_true",
                        help="publish with CongestionControl.BLOCK instead of the daemon's DROP: any loss is then the recorder's")
    args = parser.parse_args()
    seconds = 600.0 if args.long else args.seconds
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as folder:
        runs = [True] if args.skip_no_view else [True, False]
        files = []
        for view in runs:
            figures, out = record_once(Path(folder), seconds, view, "block" if args.block else "drop")
            files.append(out)
            print(f"\nrecord {seconds:.0f} s at 7812 Hz + 500 Hz:")
            for key, value in figures.items():
                print(f"  {key:26s} {value}")
        if not args.skip_replay:
            for estimators in (None, ("quasistatic",)):
                print("\nreplay --estimate (default block, 0.5 s):")
                for key, value in replay_speed(files[-1], estimators).items():
                    print(f"  {key:26s} {value}")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
