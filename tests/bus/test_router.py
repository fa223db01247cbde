"""`flexserve router` in its own process routes between two sessions that can only reach it.

Topologies (all on 127.0.0.1, every process ended by the test):

* publisher (peer, no listener, connects to the router) -> router -> subscriber (client);
* deploy layout: the daemon-like publisher listens on loopback only and the *router* connects to
  it (``--connect``), the subscriber is a client of the router (deploy/zenoh-router.json5).

Neither publisher nor subscriber has an endpoint of the other and scouting is off, so a message
that arrives has crossed the router.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from flexserve.bus import keys
from flexserve.bus.router import DEFAULT_LISTEN, RouterSettings, describe, router_config
from flexserve.testing import free_port

pytestmark = pytest.mark.live

KEY = keys.RobotKeys("router-test").key(keys.STATUS)
TIMEOUT_S = 10.0

SESSION = textwrap.dedent(
    """
    import json, sys, time, zenoh
    mode, listen, connect, key, role, payload = sys.argv[1:7]
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", listen)
    cfg.insert_json5("connect/endpoints", connect)
    cfg.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(cfg) as session:
        if role == "sub":
            sub = session.declare_subscriber(key)   # FIFO handler: no callback thread at exit
            print("ready", flush=True)
            sample = sub.recv()
            print("got " + sample.payload.to_bytes().decode(), flush=True)
        else:
            pub = session.declare_publisher(key)
            print("ready", flush=True)
            for i in range(400):                    # 20 s at most; the test ends us sooner
                pub.put(payload)
                time.sleep(0.05)
    """
)


class Child:
    """A Python subprocess whose stdout is read line by line with a deadline, ended by :meth:`stop`."""

    def __init__(self, *argv: str) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        self._pending = bytearray()  # read from the raw fd past the last returned line

    def line_with(self, needle: str, timeout_s: float = TIMEOUT_S) -> str:
        """The first stdout line containing ``needle`` (earlier lines are dropped); fails on timeout/exit.

        Reads the raw fd: a buffered readline could swallow lines the selector no longer reports.
        """
        deadline = time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        with selectors.DefaultSelector() as selector:
            selector.register(fd, selectors.EVENT_READ)
            while True:
                while b"\n" in self._pending:
                    line, _, rest = bytes(self._pending).partition(b"\n")
                    self._pending[:] = rest
                    if needle in line.decode():
                        return line.decode()
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not selector.select(remaining):
                    break
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                self._pending += chunk
        self.stop()
        pytest.fail(f"no {needle!r} from {self.proc.args[1:3]} within {timeout_s} s; stderr: {self.stderr[-2000:]}")

    def wait(self, timeout_s: float = TIMEOUT_S) -> int:
        return self.proc.wait(timeout_s)

    def stop(self) -> int:
        """SIGTERM, SIGKILL after 5 s; collects stderr; the exit code. Idempotent."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        if not self.proc.stderr.closed:
            _, stderr = self.proc.communicate(timeout=5.0)
            self.stderr = stderr.decode(errors="replace")
        return self.proc.returncode

    stderr = ""


def session(mode: str, listen: list[str], connect: list[str], role: str, payload: str = "") -> Child:
    return Child("-c", SESSION, mode, json.dumps(listen), json.dumps(connect), KEY, role, payload)


@pytest.mark.parametrize("layout", ["publisher_connects", "router_connects"])
def test_message_crosses_router(layout: str) -> None:
    router_ep, daemon_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    payload = f"hello via router ({layout}, {time.time_ns()})"
    router_args = ["-m", "flexserve.bus.router", "--listen", router_ep]
    if layout == "router_connects":
        router_args += ["--connect", daemon_ep]
    children: list[Child] = []
    try:
        router = Child(*router_args)
        children.append(router)
        assert router_ep in router.line_with("listening on")
        subscriber = session("client", [], [router_ep], "sub")
        children.append(subscriber)
        if layout == "publisher_connects":
            children.append(session("peer", [], [router_ep], "pub", payload))
        else:
            children.append(session("peer", [daemon_ep], [], "pub", payload))
        subscriber.line_with("ready")
        assert subscriber.line_with("got ").strip() == f"got {payload}"
        assert subscriber.wait() == 0
        assert router.stop() == 0, f"router did not stop cleanly on SIGTERM: {router.stderr}"
    finally:
        for child in children:
            child.stop()


def test_router_refuses_a_busy_port() -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen(1)
        router = Child("-m", "flexserve.bus.router", "--listen", f"tcp/127.0.0.1:{blocker.getsockname()[1]}")
        try:
            assert router.wait() == 1
        finally:
            router.stop()
        assert "cannot start" in router.stderr


def test_default_config_is_loopback_router_without_scouting() -> None:
    config = router_config(RouterSettings())
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == list(DEFAULT_LISTEN) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert "access control: off" in describe(config)


def test_flags_replace_file_endpoints_and_acl_is_merged(tmp_path: Path) -> None:
    file = tmp_path / "router.json5"
    file.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.5:7447"] }, scouting: { multicast: { enabled: true } } }')
    acl = tmp_path / "acl.json5"
    acl.write_text('{ access_control: { enabled: true, default_permission: "deny" } }')
    from_file = router_config(RouterSettings(config_file=file))
    assert json.loads(from_file.get_json("listen/endpoints")) == ["tcp/127.0.0.5:7447"]
    assert json.loads(from_file.get_json("scouting/multicast/enabled")) is True  # configured: kept
    overridden = router_config(
        RouterSettings(config_file=file, listen=("tcp/127.0.0.6:1234",), connect=("tcp/127.0.0.1:7448",),
                       access_control_file=acl)
    )
    assert json.loads(overridden.get_json("listen/endpoints")) == ["tcp/127.0.0.6:1234"]
    assert json.loads(overridden.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(overridden.get_json("access_control/enabled")) is True
    assert "access control: on (default deny)" in describe(overridden)


def test_a_peer_config_is_refused(tmp_path: Path) -> None:
    file = tmp_path / "peer.json5"
    file.write_text('{ mode: "peer" }')
    with pytest.raises(ValueError, match="mode = 'peer'"):
        router_config(RouterSettings(config_file=file))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ listen: { endpoints: 7 } }")
    with pytest.raises(ValueError, match="--config"):
        router_config(RouterSettings(config_file=bad))
