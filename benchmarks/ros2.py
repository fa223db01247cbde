"""Benchmark: what the ROS 2 publication adds to the daemon per F/T block, in-process.

Synthetic blocks (16 samples at 7812 Hz, the robot at rest, a steady 1 N push at the tip so every
topic is in use) run through the daemon's own EstimationStep first, untimed; then the timed part is
exactly what the daemon calls per block, :meth:`flexserve.ros2.node.Ros2Node.publish_block`
(columnar CDR encoding plus the Zenoh puts with rmw_zenoh attachments), paced at the daemon's block
rate (7812 Hz / 16 = 488 blocks/s), on a session that a subscriber in another process reads over
loopback TCP (``**``), so every put is really sent. Both loops also put one daemon-sized estimate
payload per block, as the daemon does: it publishes ROS 2 in the same burst, and Zenoh's cost is
mostly per wake-up of its transmit thread, which that estimate already pays. The cost is the process
CPU of the loop with ROS 2 (Zenoh's own threads included) minus the same paced loop without it, as a
share of one core; issue 14 asks for <= 3 %. The encoding alone (:meth:`BlockEncoder.block`) is timed per block too. Also with
``wrench_full_rate`` (every raw sample as a WrenchStamped).

    python benchmarks/ros2.py [--blocks 3000]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time

import numpy as np
import zenoh

from flexserve.core.step import EstimationStep, StepConfig
from flexserve.ros2.config import Ros2Config
from flexserve.ros2.encode import BlockEncoder
from flexserve.ros2.node import Ros2Node
from flexserve.testing import free_port

BLOCK = 16
T0_NS = 1_766_000_000_000_000_000


def _blocks(step: EstimationStep, count: int) -> list[tuple[object, np.ndarray, np.ndarray]]:
    """(StepOutput, sample_ns, wrench) of ``count`` consecutive blocks, computed before timing."""
    rate = step.config.pipeline.sensor_rate_hz
    mount, length = step.config.pipeline.mount, step.pipeline.model.length_m
    f, tau = mount.root_to_wrench(np.array([[-1.0, -length], [0.0, 0.0]]), np.array(0.5))
    wrench = np.tile(np.concatenate([f, tau]), (BLOCK, 1))
    pose = np.array([0.45, 0.0, 0.1, np.pi, 0.0, 0.0])
    span_ns = int(count * BLOCK * 1e9 / rate) + 100_000_000
    robot_ns = np.arange(T0_NS - 50_000_000, T0_NS + span_ns, 2_000_000, dtype=np.int64)
    step.add_robot_states(robot_ns, np.tile(pose, (len(robot_ns), 1)), np.zeros((len(robot_ns), 6)))
    out = []
    for i in range(count):
        sample_ns = T0_NS + np.rint((i * BLOCK + np.arange(BLOCK)) * 1e9 / rate).astype(np.int64)
        seq = (i * BLOCK + np.arange(BLOCK)).astype(np.uint32)
        result = step.process(sample_ns, wrench, np.zeros(BLOCK, np.uint32), np.zeros(BLOCK, bool), seq)
        out.append((result, sample_ns, wrench))
    return out


def _report(name: str, micros: np.ndarray, blocks_per_s: float) -> None:
    median, p99 = np.median(micros), np.percentile(micros, 99)
    share = np.mean(micros) * blocks_per_s / 1e4  # µs per block × blocks/s → % of one core
    print(f"{name:38s} median {median:7.1f} µs  p99 {p99:7.1f} µs  mean {np.mean(micros):7.1f} µs  "
          f"= {share:5.2f} % of a core at {blocks_per_s:.0f} blocks/s")


def run(blocks: int, full_rate: bool) -> None:
    config = Ros2Config(enabled=True, wrench_full_rate=full_rate)
    step = EstimationStep(StepConfig(tare_at_start_s=0.0))
    data = _blocks(step, blocks)
    blocks_per_s = step.config.pipeline.sensor_rate_hz / BLOCK
    encoder = BlockEncoder(config, step)
    micros = []
    for result, sample_ns, wrench in data:
        start = time.perf_counter_ns()
        encoder.block(result, sample_ns, wrench)
        micros.append((time.perf_counter_ns() - start) / 1e3)
    label = "full-rate wrench" if full_rate else "default"
    _report(f"encode only ({label})", np.array(micros[blocks // 10:]), blocks_per_s)

    port = free_port()
    publisher = zenoh.open(zenoh.Config.from_json5(
        f'{{mode: "peer", listen: {{endpoints: ["tcp/127.0.0.1:{port}"]}}, scouting: {{multicast: {{enabled: false}}}}}}'))
    subscriber = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(port)], stdout=subprocess.PIPE, text=True)
    node = Ros2Node(publisher, config, "ur5e", step, lambda name: (True, name))
    try:
        time.sleep(1.5)  # the subscriber connects, declarations propagate
        estimate = publisher.declare_publisher("flexserve/ur5e/estimate")
        idle_cpu = _paced(data, blocks_per_s, None, estimate)  # the same paced loop without ROS 2
        node.encoder = BlockEncoder(config, step)  # fresh decimator: the same windows as above
        busy_cpu = _paced(data, blocks_per_s, node, estimate)
        time.sleep(0.5)
    finally:
        node.close()
        publisher.close()
        subscriber.terminate()
        received = subscriber.communicate(timeout=10)[0].strip() or "?"
    seconds = len(data) / blocks_per_s
    print(f"publish_block ({label}), paced at {blocks_per_s:.0f} blocks/s, subscriber in another process: "
          f"{100 * (busy_cpu - idle_cpu) / seconds:5.2f} % of a core (process CPU, Zenoh's threads included)")
    print(f"{'':38s} {received} samples received by the subscriber")


SUBSCRIBER = """
import os, signal, sys, zenoh
port = sys.argv[1]
s = zenoh.open(zenoh.Config.from_json5('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:%s"]}, scouting: {multicast: {enabled: false}}}' % port))
count = [0]
sub = s.declare_subscriber("**", lambda _sample: count.__setitem__(0, count[0] + 1))
signal.signal(signal.SIGTERM, lambda *_: (print(count[0], flush=True), os._exit(0)))
signal.pause()
"""


ESTIMATE_PAYLOAD = bytes(1400)  # about a daemon Estimate of one 16-sample window


def _paced(data, blocks_per_s: float, node, estimate) -> float:
    """Process CPU [s] of feeding ``data`` at the daemon's block rate: the estimate put, then ROS 2 if ``node``."""
    start_cpu, start = _cpu(), time.monotonic()
    for i, (result, sample_ns, wrench) in enumerate(data):
        due = start + i / blocks_per_s
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        estimate.put(ESTIMATE_PAYLOAD)
        if node is not None:
            node.publish_block(result, sample_ns, wrench)
    return _cpu() - start_cpu


def _cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=3000, help="blocks per run (default %(default)s, ~6 s of data)")
    args = parser.parse_args()
    for full_rate in (False, True):
        run(args.blocks, full_rate)


if __name__ == "__main__":
    main()
