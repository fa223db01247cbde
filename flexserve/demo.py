"""`flexserve demo`: the whole system on this machine in one command.

Starts three processes — the estimator daemon (`flexserve run`, the shipped web_config), the viewer
(`flexserve view`) and then the simulated Axia80 and UR controller (`flexserve sim`, membrane
scenario, publishing its real-time health on ``sim/status``) — and prints the URL to open only once
the page will show live data (the daemon's liveliness token seen and its first estimate received);
until then one progress line. Separate processes, so the plant, the daemon and the viewer each get
a core's worth of Python rather than sharing one interpreter's lock. Everything listens on 127.0.0.1 only.

The terminal shows what a user needs, not the start-up's own noise: the children run in their own
session (Ctrl-C reaches the demo alone, which stops them in reverse order) and their output passes
through the demo. Until the first estimate it is held back (the components' start banners; the
daemon's RTDE client retrying until the simulator listens: "Connection refused", "no data
package") and shown only if the start fails; while live every line is passed on, prefixed with its
component; while stopping, the lines the stop order itself causes are dropped again. The
controller's state changes (and its stop reason) are printed from the daemon's status.

The printed URL carries the viewer's access token (:mod:`flexserve.viewer.access`): the page
opened with it may tare, reset, set gains and re-arm; without it, it is read-only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO

# Only the standard library at import time: `flexserve demo` imports this module before it can
# catch Ctrl-C, so everything heavy (the daemon's estimators, Viser, Zenoh) is imported in run()
# after the stop handler is installed.

STARTUP_TIMEOUT_S = 60.0
VIEWER_STARTUP_S = 2.0
STOP_TIMEOUT_S = 10.0
#: lines held back before the first estimate, shown if the start fails
HELD_LINES = 40
#: child output dropped while starting and stopping: caused by the start/stop order, not by a fault
STARTUP_NOISE = re.compile(r"Connection refused|no data package|controller closed the connection")
#: child output never shown: banners and URLs the demo prints itself
ALWAYS_DROPPED = re.compile(r"^[\s│╭╰╷╵─]*$|[│╭╰]|^flexserve view: watching|^\s+(operator|read-only)\b|\(viser\)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="membrane", help="simulated motion (membrane, plane, free, ...)")
    parser.add_argument("--port", type=int, default=8080, help="viewer port on 127.0.0.1 (default 8080)")
    parser.add_argument("--config", type=Path, default=None, help="daemon configuration (default: the shipped one)")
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


def zenoh_listen_ports(path: Path) -> list[int]:
    """TCP ports of the ``tcp/127.0.0.1:PORT`` listen endpoints of a Zenoh JSON5 file."""
    import zenoh

    from flexserve.config_loader import ConfigError

    try:
        endpoints = json.loads(zenoh.Config.from_file(str(path)).get_json("listen/endpoints"))
    except (zenoh.ZError, OSError, ValueError) as error:
        raise ConfigError(f"Zenoh config {str(path)!r}: {error}") from None
    ports = []
    for endpoint in endpoints if isinstance(endpoints, list) else []:
        match = re.fullmatch(r"tcp/(?:127\.0\.0\.1|localhost):(\d+)", str(endpoint).split("#")[0])
        if match:
            ports.append(int(match.group(1)))
    return ports


class _Progress:
    """One line that is rewritten in place on a terminal (printed once per stage otherwise)."""

    def __init__(self, stream: IO[str]):
        self._stream = stream
        self._tty = stream.isatty()
        self._shown = ""

    def show(self, text: str, elapsed_s: float) -> None:
        """``text`` with the elapsed time on a terminal; elsewhere ``text`` once per change."""
        if text == self._shown and not self._tty:
            return
        if self._tty:
            self._stream.write(f"\r\033[K{text} ({elapsed_s:.0f} s)")
        else:
            self._stream.write(text + "\n")
        self._stream.flush()
        self._shown = text

    def end(self) -> None:
        if self._tty and self._shown:
            self._stream.write("\r\033[K")
            self._stream.flush()
        self._shown = ""


class _Children:
    """The demo's child processes and the threads that pass their output on, filtered."""

    def __init__(self, token: str):
        from flexserve.viewer.cli import TOKEN_ENV

        self.processes: list[tuple[str, subprocess.Popen]] = []
        self._live = threading.Event()
        self._env = {**os.environ, TOKEN_ENV: token}
        self._lock = threading.Lock()
        self._held: list[str] = []

    def start(self, name: str, *args: str) -> None:
        process = subprocess.Popen(
            [sys.executable, "-m", "flexserve", *args], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, errors="replace", bufsize=1, env=self._env,
            start_new_session=True,  # Ctrl-C reaches the demo only; it stops the children in order
        )
        self.processes.append((name, process))
        threading.Thread(target=self._pass_on, args=(name, process), name=f"demo-{name}-output", daemon=True).start()

    def _pass_on(self, name: str, process: subprocess.Popen) -> None:
        assert process.stdout is not None
        for line in process.stdout:
            line = line.rstrip()
            if not line or ALWAYS_DROPPED.search(line):
                continue
            with self._lock:
                if self._live.is_set():
                    print(f"[{name}] {line}", flush=True)
                elif not STARTUP_NOISE.search(line):
                    self._held = [*self._held[-HELD_LINES + 1:], f"[{name}] {line}"]

    @property
    def live(self) -> bool:
        return self._live.is_set()

    def go_live(self) -> None:
        """From now on pass every line on (the held start-up lines are dropped)."""
        with self._lock:
            self._live.set()
            self._held.clear()

    def held_lines(self) -> list[str]:
        """What the children said before going live (noise excluded)."""
        with self._lock:
            return list(self._held)

    def failed(self) -> str | None:
        """The name of a child that has exited, if any."""
        return next((name for name, process in self.processes if process.poll() is not None), None)

    def stop(self) -> None:
        """SIGINT in reverse start order, then wait (kill after STOP_TIMEOUT_S)."""
        with self._lock:
            self._live.clear()  # the daemon's RTDE client complains once the simulator is gone
        for _name, process in reversed(self.processes):
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for _name, process in reversed(self.processes):
            try:
                process.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    import zenoh

    from flexserve.config_loader import ConfigError
    from flexserve.daemon.config import DEFAULT_CONFIG, load_config
    from flexserve.priority import lower_nice
    from flexserve.viewer.access import make_token

    if stop.is_set():  # Ctrl-C while the modules loaded
        return 130
    # where allowed, the daemon, viewer and simulator (children inherit it) come before a browser that
    # renders without a GPU: that one renders fewer frames instead of the simulator falling behind
    lower_nice()
    if args.config is None:
        args.config = DEFAULT_CONFIG
    try:
        config = load_config(args.config)
        needed = [(socket.SOCK_DGRAM, config.ft_sensor.port, "F/T sensor (RDT)"),
                  (socket.SOCK_STREAM, config.ft_sensor.http_port, "F/T web page"),
                  (socket.SOCK_STREAM, config.robot_controller.port, "RTDE"), (socket.SOCK_STREAM, args.port, "viewer")]
        needed += [(socket.SOCK_STREAM, port, "Zenoh") for port in zenoh_listen_ports(config.zenoh_config_path())]
    except ValueError as error:  # ConfigError, and what a file that is not TOML text raises
        where = "" if isinstance(error, ConfigError) else f"{args.config}: "
        print(f"flexserve demo: configuration error: {where}{error}", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print(f"flexserve demo: --duration = {args.duration!r}: must be > 0", file=sys.stderr)
        return 2
    busy = [f"{what} port {port}" for kind, port, what in needed if _busy(kind, port)]
    if busy:
        print(f"flexserve demo: already in use on 127.0.0.1: {', '.join(busy)} (another demo, `flexserve run` or "
              "`flexserve sim` running?)", file=sys.stderr)
        return 1
    token = make_token()
    children = _Children(token)
    try:
        return _supervise(args, config, children, stop, token)
    except zenoh.ZError as error:
        print(f"flexserve demo: Zenoh: {error}", file=sys.stderr)
        return 1
    finally:
        children.stop()
        print("flexserve demo: stopped", flush=True)


def _supervise(args: argparse.Namespace, config, children: _Children, stop: threading.Event, token: str) -> int:
    """Start the children, wait for live data, print the URL, then watch until stop."""
    from flexserve.bus.client import Bus
    from flexserve.bus.schema import Estimate, Status
    from flexserve.viewer.access import AccessGuard

    progress = _Progress(sys.stdout)
    started = time.monotonic()
    # closed loop: the default estimator alone, so the daemon keeps up on two shared cores
    control = ["--enable-control", "--estimators", "quasistatic"] if args.control else []
    progress.show("flexserve demo: starting the daemon and the viewer", 0.0)
    children.start("run", "run", "--config", str(args.config), *control)
    children.start("view", "view", "--robot", config.robot.id, "--port", str(args.port))
    zenoh_dir = config.zenoh_config_path().parent  # the shipped sessions beside the daemon's: client, simulator
    with Bus(zenoh_dir / "zenoh-client.json5") as bus:
        estimates = bus.subscribe(config.robot.id, Estimate, newest_only=True)
        statuses = bus.subscribe(config.robot.id, Status, newest_only=True)
        stage = "daemon"
        while not children.live:
            elapsed = time.monotonic() - started
            if stop.is_set():
                progress.end()
                return 130
            failed = children.failed()
            if failed is not None or elapsed > STARTUP_TIMEOUT_S:
                progress.end()
                what = f"`flexserve {failed}` exited during start-up" if failed else \
                    f"no estimate within {STARTUP_TIMEOUT_S:.0f} s (last stage: {stage})"
                print(f"flexserve demo: {what}", file=sys.stderr)
                for line in children.held_lines():
                    print(f"  {line}", file=sys.stderr)
                return 1
            if stage == "daemon" and config.robot.id in bus.live_robots(timeout_s=0.5):
                # the daemon tares on its first samples and the viewer's start-up loads both cores for
                # a moment: start the (simulated) robot once both are up
                stop.wait(VIEWER_STARTUP_S)
                children.start("sim", "sim", "--scenario", "twist" if args.control else args.scenario, "--seed",
                               str(args.seed), "--ft-port", str(config.ft_sensor.port), "--http-port",
                               str(config.ft_sensor.http_port), "--rtde-port", str(config.robot_controller.port),
                               "--zenoh-config", str(zenoh_dir / "zenoh-sim.json5"), "--robot-id", config.robot.id)
                stage = "simulator"
            elif stage == "simulator" and estimates.recv(timeout_s=0.5) is not None:
                children.go_live()
            else:
                stop.wait(0.2)
            progress.show("flexserve demo: starting — " + ("simulator started, waiting for the first estimate"
                                                          if stage == "simulator" else "waiting for the daemon"), elapsed)
        progress.end()
        url = AccessGuard(token=token).url(f"http://127.0.0.1:{args.port}")
        print(f"flexserve demo: live after {time.monotonic() - started:.0f} s — open {url}\n"
              f"  (that URL may tare, reset and re-arm; http://127.0.0.1:{args.port} is read-only). Ctrl-C stops everything.",
              flush=True)
        return _watch(args, children, statuses, stop)


def _watch(args: argparse.Namespace, children: _Children, statuses, stop: threading.Event) -> int:
    """Until Ctrl-C / --duration: report a dead component and every change of the controller's state."""
    deadline = None if args.duration is None else time.monotonic() + args.duration
    control_seen = ""
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        failed = children.failed()
        if failed is not None:
            print(f"flexserve demo: `flexserve {failed}` stopped unexpectedly; shutting down", file=sys.stderr)
            return 1
        status = statuses.recv(timeout_s=0.5)
        if status is None:
            continue
        state, reason = status.control_state, status.control_stop_reason
        described = f"{state}: {reason}" if state == "stopped" and reason else state
        if described and described != control_seen and (args.control or state != "off"):
            print(f"flexserve demo: controller {described}", flush=True)
            control_seen = described
    return 0
