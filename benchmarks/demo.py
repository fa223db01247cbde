"""The whole demo on this machine: simulator + daemon + viewer + one headless Chromium showing the page.

Starts ``flexserve demo`` (membrane scenario, the shipped configuration) exactly as a user does,
waits for its "live" line, opens the printed URL in Debian's Chromium (software WebGL, the 3D canvas
drawn), and for ``--seconds`` measures, in the same run:

* what reaches the daemon: its own status key (F/T records/s, estimates/s, RDT losses, health);
* what reaches a second subscriber beside the viewer (a Zenoh session of this process, subscribed
  to ``estimate`` and ``wrench/raw`` as the viewer is): estimates/s and F/T samples/s delivered over
  the bus, and the newest estimate's age on arrival;
* whether the simulator kept real time (its ``sim/status`` key);
* the CPU of each process (sim, daemon, viewer, the browser's processes), from /proc, as a share of
  one core.

Issue 11 asks for >= 7 800 F/T records/s and >= 495 estimates/s reaching the daemon and the
viewer, on 2 cores. Needs /usr/bin/chromium and playwright.

    python benchmarks/demo.py [--seconds 30] [--port 8097]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "viewer"))

from browser_support import launch_chromium  # noqa: E402
from proc import descendants, tree_cpu_s  # noqa: E402

from flexserve.bus.client import Bus  # noqa: E402
from flexserve.bus.schema import Estimate, SimStatus, Status, WrenchBatch  # noqa: E402
from flexserve.daemon.service import RATE_WINDOW_S  # noqa: E402
from flexserve.echo import DEFAULT_CONNECT  # noqa: E402

ROBOT = "ur5e"
URL = re.compile(r"(http://127\.0\.0\.1:\d+/\?token=\S+)")


def watched(demo_pid: int) -> dict[int, str]:
    """The demo's processes and the browser's (playwright's Chromium is a child of this process)."""
    mine = {pid: name for pid, name in descendants(os.getpid()).items() if "chrom" in name}
    return {**descendants(demo_pid), **mine}


def role(cmdline: str) -> str:
    for word, name in (("flexserve sim", "simulator"), (" sim ", "simulator"), ("multiprocessing.forkserver", "simulator's plant"),
                       (" run", "daemon"), (" view", "viewer"),
                       ("chrom", "browser"), (" demo", "demo (supervisor)")):
        if word in f" {cmdline} ":
            return name
    return "other"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--port", type=int, default=8097, help="viewer port")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    demo = subprocess.Popen([sys.executable, "-m", "flexserve", "demo", "--port", str(args.port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    url: list[str] = []
    live = threading.Event()

    def read_output() -> None:
        assert demo.stdout is not None
        for line in demo.stdout:
            match = URL.search(line)
            if match and not url:
                url.append(match.group(1))
                live.set()

    threading.Thread(target=read_output, daemon=True).start()
    try:
        if not live.wait(90):
            raise SystemExit("flexserve demo did not go live within 90 s")
        from playwright.sync_api import sync_playwright

        with tempfile.TemporaryDirectory() as profile, sync_playwright() as playwright, \
                Bus({"connect": {"endpoints": [DEFAULT_CONNECT]}}) as bus:
            context = launch_chromium(playwright, Path(profile))
            page = context.pages[0] if context.pages else context.new_page()
            page.goto(url[0])
            estimates = bus.subscribe(ROBOT, Estimate, capacity=4096)
            wrench = bus.subscribe(ROBOT, WrenchBatch, capacity=4096)
            statuses = bus.subscribe(ROBOT, Status, capacity=256)
            sim = bus.subscribe(ROBOT, SimStatus, capacity=256)
            time.sleep(5.0)  # the page loads and draws; the tare is done
            for subscription in (estimates, wrench, statuses, sim):
                subscription.drain()
            tree = watched(demo.pid)
            start_cpu = tree_cpu_s(tree)  # browser helpers come and go: an exited one counts 0
            start = time.monotonic()
            n_estimates = n_samples = 0
            ages_ms: list[float] = []
            status_list, sim_list = [], []
            while time.monotonic() - start < args.seconds:
                time.sleep(0.05)
                now_ns = time.time_ns()
                for msg in estimates.drain():
                    if msg.n_samples and msg.estimator == "quasistatic":
                        n_estimates += msg.n_samples
                        ages_ms.append((now_ns - int(msg.sample_stamp_ns[-1])) / 1e6)
                n_samples += sum(m.n_samples for m in wrench.drain())
                status_list += statuses.drain()
                sim_list += sim.drain()
            elapsed = time.monotonic() - start
            tree.update(watched(demo.pid))
            end_cpu = tree_cpu_s(tree)
            used = {pid: end_cpu.get(pid, 0.0) - start_cpu.get(pid, 0.0) for pid in tree}
            context.close()
        load = os.getloadavg()[0]
    finally:
        os.killpg(demo.pid, signal.SIGINT)
        try:
            demo.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(demo.pid, signal.SIGKILL)

    print(f"whole demo for {elapsed:.0f} s (membrane, one headless Chromium on the page); load average at the end {load:.2f}")
    last = status_list[-1] if status_list else None
    if last is not None:
        # the mean of its rate windows (RATE_WINDOW_S); the subscriber's own count is printed beside it
        ft = np.mean([s.ft_rate_hz for s in status_list])
        est = np.mean([s.estimate_rate_hz for s in status_list])
        print(f"  daemon (its status, mean over {len(status_list)} {RATE_WINDOW_S:g} s windows): {ft:7.0f} F/T records/s, {est:5.0f} estimates/s; "
              f"rdt_lost {last.rdt_lost}; health {last.health}" + (f" ({last.health_reason})" if last.health_reason else ""))
    print(f"  a subscriber beside the viewer: {n_samples / elapsed:7.0f} F/T samples/s, {n_estimates / elapsed:5.0f} estimates/s; "
          f"newest estimate's age on arrival p50 {np.median(ages_ms):.1f} ms, p99 {np.percentile(ages_ms, 99):.1f} ms"
          if ages_ms else "  a subscriber beside the viewer: no estimates")
    if sim_list:
        behind = [s for s in sim_list if not s.realtime_ok]
        print(f"  simulator: {len(behind)} of {len(sim_list)} periods behind real time; at worst "
              f"{1e3 * max(s.max_behind_s for s in sim_list):.1f} ms; {sum(s.padded for s in sim_list)} padded samples")
    else:
        print("  simulator: no sim/status received")
    shares: dict[str, float] = {}
    for pid, seconds in used.items():
        shares[role(tree[pid])] = shares.get(role(tree[pid]), 0.0) + seconds
    print("  CPU, % of one core: " + ", ".join(f"{name} {100 * s / elapsed:.1f}" for name, s in sorted(shares.items(), key=lambda kv: -kv[1])))
    print(f"  total {100 * sum(shares.values()) / elapsed:.1f} % of one core (2 cores = 200 %)")


if __name__ == "__main__":
    main()
