"""The daemon under load: `flexserve sim` + `flexserve run` (two processes) and a subscriber (this one).

Prints, over the measured window (default 20 s): F/T samples the daemon received vs the sensor sent
(drops), estimates/s delivered here, daemon and simulator CPU (% of one core, from /proc), resident
memory at the start and the end, and latencies: publish -> here, F/T datagram arrival (host clock,
stamped by the daemon) -> publish (the daemon's own figure on its status key, p50 and p99 over its
window) and arrival -> here (p50, p99). All on 127.0.0.1.

``--load N`` runs N busy-loop processes beside it (a robot PC that also runs other work);
``--daemon-prefix "chrt -r 20"`` starts the daemon under a scheduling policy (what the systemd unit's
CPUSchedulingPolicy= does), to show the difference it makes.

    python benchmarks/pipeline.py [--seconds 20] [--estimators quasistatic,uio] [--load 2] [--daemon-prefix "nice -n -10"]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flexserve.bus.client import Bus
from flexserve.bus.schema import Estimate, Status, WrenchBatch
from flexserve.testing import write_loopback_daemon_config
from proc import cpu_s, descendants, tree_cpu_s


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--estimators", default="quasistatic")
    parser.add_argument("--scenario", default="membrane")
    parser.add_argument("--load", type=int, default=0, help="busy-loop processes to run beside it")
    parser.add_argument("--daemon-prefix", default="", help='command prefix for the daemon, e.g. "chrt -r 20"')
    args = parser.parse_args()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    loopback = write_loopback_daemon_config(Path(tempfile.mkdtemp(prefix="flexserve-bench-")), tuple(args.estimators.split(",")), "membrane")
    ports = loopback.ports
    sim = subprocess.Popen([sys.executable, "-m", "flexserve", "sim", "--scenario", args.scenario, "--ft-port", str(ports["ft"]),
                            "--http-port", str(ports["http"]), "--rtde-port", str(ports["rtde"])], stdout=subprocess.DEVNULL)
    daemon = subprocess.Popen([*args.daemon_prefix.split(), sys.executable, "-m", "flexserve", "run", "--config", str(loopback.config_file)],
                              stdout=subprocess.DEVNULL)
    bus = Bus(loopback.zenoh_client)
    try:
        estimates = bus.subscribe("ur5e", Estimate, capacity=65536)
        wrench = bus.subscribe("ur5e", WrenchBatch, capacity=65536)
        status = bus.subscribe("ur5e", Status, capacity=1024)
        deadline = time.monotonic() + 30
        while "ur5e" not in bus.live_robots(0.5) or estimates.recv(0.5) is None:
            if time.monotonic() > deadline:
                raise SystemExit("the daemon did not start streaming within 30 s")
        time.sleep(1.0)  # past the tare
        estimates.drain(), wrench.drain(), status.drain()
        rss_start, t_start = rss_mb(daemon.pid), time.monotonic()
        sim_tree = descendants(sim.pid)  # the devices' process and the plant's
        cpu_start, sim_cpu_start = cpu_s(daemon.pid), sum(tree_cpu_s(sim_tree).values())
        latency, n_estimates, ft_sequences, rss = [], 0, [], []
        arrival_to_here, arrival_ns = [], {}  # ft_sequence -> host arrival of its datagram
        pending: list[tuple[int, int]] = []  # (newest ft_sequence of an estimate, time it arrived here)
        while time.monotonic() - t_start < args.seconds:
            message = estimates.recv(0.05)
            if message is not None:
                now = time.time_ns()
                n_estimates += message.n_samples
                latency.append((now - message.stamp_ns) * 1e-9)  # publish → here
                pending.append((int(message.ft_sequence[-1]), now))
            for batch in wrench.drain():
                ft_sequences.append(batch.ft_sequence)
                arrival_ns.update(zip(batch.ft_sequence.tolist(), batch.host_receive_ns.tolist()))
            still = []
            for seq, here in pending:
                if seq in arrival_ns:
                    arrival_to_here.append((here - arrival_ns[seq]) * 1e-9)
                elif len(pending) < 10_000:
                    still.append((seq, here))
            pending = still
            if len(arrival_ns) > 200_000:
                arrival_ns = dict(list(arrival_ns.items())[-50_000:])
            if int(time.monotonic() - t_start) > len(rss):
                rss.append(rss_mb(daemon.pid))
        elapsed = time.monotonic() - t_start
        cpu = (cpu_s(daemon.pid) - cpu_start) / elapsed
        sim_cpu = (sum(tree_cpu_s(sim_tree).values()) - sim_cpu_start) / elapsed
        statuses = status.drain()
    finally:
        bus.close()
        for process in (daemon, sim, *busy):
            process.terminate()
        for process in (daemon, sim, *busy):
            process.wait(timeout=15)
    seq = np.concatenate(ft_sequences).astype(np.int64) if ft_sequences else np.zeros(0, np.int64)
    gaps = int(np.sum(np.diff(seq) - 1)) if len(seq) > 1 else 0
    internal = [(s.latency_p50_s, s.latency_p99_s) for s in statuses if np.isfinite(s.latency_p50_s)]
    lat = np.array(latency)
    print(f"window {elapsed:.1f} s, estimators {args.estimators}, scenario {args.scenario}, {args.load} busy-loop "
          f"processes beside it, daemon prefix {args.daemon_prefix!r}, load average {os.getloadavg()[0]:.2f}")
    print(f"raw F/T samples republished by the daemon: {len(seq)} ({len(seq) / elapsed:.0f}/s), ft_sequence gaps {gaps}")
    print(f"estimates delivered here: {n_estimates} ({n_estimates / elapsed:.0f}/s)")
    print(f"simulator CPU (its process tree): {100 * sim_cpu:.1f} % of one core")
    print(f"daemon CPU: {100 * cpu:.1f} % of one core; RSS {rss_start:.0f} MB at start, {rss[-1] if rss else float('nan'):.0f} MB at end "
          f"(per second: {', '.join(f'{r:.0f}' for r in rss[:: max(1, len(rss) // 10)])})")
    print(f"latency publish -> subscriber: p50 {1e3 * np.median(lat):.2f} ms, p99 {1e3 * np.percentile(lat, 99):.2f} ms")
    if internal:
        p50, p99 = np.array(internal).T
        print(f"latency datagram arrival -> publish (daemon's status, over its window): p50 {1e3 * np.median(p50):.2f} ms, "
              f"p99 {1e3 * np.median(p99):.2f} ms (worst status {1e3 * p99.max():.2f} ms)")
    if arrival_to_here:
        a = np.array(arrival_to_here)
        print(f"latency datagram arrival -> subscriber here: p50 {1e3 * np.median(a):.2f} ms, p99 {1e3 * np.percentile(a, 99):.2f} ms")


if __name__ == "__main__":
    main()
