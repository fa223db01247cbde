"""`flexserve demo`: the whole system on this machine in one command.

Starts three processes — the simulated Axia80 and UR controller (`flexserve sim`, membrane
scenario), the estimator daemon (`flexserve run`, the shipped web_config) and the viewer
(`flexserve view`) — prints the URL to open, and runs until Ctrl-C, then stops them in reverse
order. Separate processes, so the plant, the daemon and the viewer each get a core's worth of
Python rather than sharing one interpreter's lock. Everything listens on 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from flexserve.bus.client import Bus
from flexserve.daemon.config import DEFAULT_CONFIG, load_config

STARTUP_TIMEOUT_S = 60.0
VIEWER_STARTUP_S = 2.0
#: The closed loop sets the simulated Axia80 to 3906 Hz, one of its RDT rates. At 7812 Hz the physics
#: plant, the two simulated devices and the daemon need ~1.7 of two cores: any hiccup makes the
#: plant fall behind real time, which the loop sees as delay, and it stops on an estimate gap or
#: presses too hard (measured here: 1 run in 2). At 3906 Hz the plant keeps real time (0 padded
#: samples in 12 s runs) and the estimates stay at 500 Hz.
CONTROL_FT_RATE_HZ = 3906.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="membrane", help="simulated motion (membrane, plane, free, ...)")
    parser.add_argument("--port", type=int, default=8080, help="viewer port on 127.0.0.1 (default 8080)")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="daemon configuration (default: the shipped one)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    parser.add_argument("--control", action="store_true",
                        help="closed loop: the simulated robot presses the nozzle on the membrane and follows the path")


def _busy(kind: int, port: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the servers do: TIME_WAIT is not "in use"
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def _child(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "flexserve", *args], stdin=subprocess.DEVNULL)


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    needed = [(socket.SOCK_DGRAM, config.ft_sensor.port, "F/T sensor (RDT)"), (socket.SOCK_STREAM, config.ft_sensor.http_port, "F/T web page"),
              (socket.SOCK_STREAM, config.robot_controller.port, "RTDE"), (socket.SOCK_STREAM, args.port, "viewer")]
    busy = [f"{what} port {port}" for kind, port, what in needed if _busy(kind, port)]
    if busy:
        print(f"flexserve demo: already in use on 127.0.0.1: {', '.join(busy)} (another demo or `flexserve sim` running?)", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    children: list[subprocess.Popen] = []
    try:
        # closed loop: the default estimator alone, so the daemon keeps up on two shared cores
        rate = ["--ft-rate", str(CONTROL_FT_RATE_HZ)] if args.control else []
        control = ["--enable-control", "--estimators", "quasistatic", *rate] if args.control else []
        children.append(_child("run", "--config", str(args.config), *control))
        children.append(_child("view", "--robot", config.robot.id, "--port", str(args.port)))
        # the daemon tares on its first samples and the viewer's start-up loads both cores for a
        # moment: start the (simulated) robot once both are up
        if not _wait_for_daemon(config, stop, children):
            return 1
        time.sleep(VIEWER_STARTUP_S)
        children.append(_child("sim", "--scenario", "twist" if args.control else args.scenario, "--seed", str(args.seed), *rate,
                               "--ft-port", str(config.ft_sensor.port), "--http-port", str(config.ft_sensor.http_port),
                               "--rtde-port", str(config.robot_controller.port)))
        print(f"\nflexserve demo: open http://127.0.0.1:{args.port} in a browser (Ctrl-C stops everything)\n", flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            if any(child.poll() is not None for child in children):
                print("flexserve demo: a component stopped unexpectedly; shutting down", file=sys.stderr)
                return 1
            stop.wait(0.5)
        return 0
    finally:
        for child in reversed(children):
            if child.poll() is None:
                child.send_signal(signal.SIGINT)
        for child in reversed(children):
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        print("flexserve demo: stopped", flush=True)


def _wait_for_daemon(config, stop: threading.Event, children: list[subprocess.Popen]) -> bool:
    """Wait until the daemon's liveliness token is visible (it starts in a few seconds)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    with Bus(config.zenoh_config_path().parent / "zenoh-client.json5") as bus:
        while not stop.is_set() and time.monotonic() < deadline:
            if any(child.poll() is not None for child in children):
                print("flexserve demo: a component failed to start", file=sys.stderr)
                return False
            if config.robot.id in bus.live_robots(timeout_s=0.5):
                return True
    print("flexserve demo: the daemon did not come up", file=sys.stderr)
    return False
