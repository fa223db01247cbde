"""Small helpers for tests and benchmarks that run the real processes on loopback."""

from __future__ import annotations

import json
import random
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def free_port(kind: int = socket.SOCK_STREAM, host: str = "127.0.0.1") -> int:
    """A port free on ``host`` now, taken below the kernel's ephemeral range.

    The kernel never hands such a port to an outgoing connection or to a socket bound to port 0, so
    it stays free until the test binds it. A port from the ephemeral range itself (binding port 0
    and closing) can be given meanwhile to a Zenoh session's or an HTTP client's local end:
    "Address already in use" at the bind. Zenoh cannot report the port it bound for
    ``tcp/127.0.0.1:0``, hence ports chosen in advance at all.
    """
    low = _ephemeral_low()
    for _ in range(_PORT_TRIES):
        port = random.randrange(max(1024, low - _PORT_SPAN), low)
        if port in _HANDED_OUT:  # chosen earlier, maybe not bound yet: two callers must not share it
            continue
        with socket.socket(socket.AF_INET, kind) as probe:
            try:
                probe.bind((host, port))
            except OSError:  # taken: try another
                continue
        _HANDED_OUT.add(port)
        return port
    raise OSError(f"no free port on {host} in [{max(1024, low - _PORT_SPAN)}, {low}) after {_PORT_TRIES} tries")


_PORT_SPAN, _PORT_TRIES = 12_000, 200
_HANDED_OUT: set[int] = set()  # ports this process has returned


def _ephemeral_low() -> int:
    """First port of the kernel's ephemeral range (Linux's default where it cannot be read)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def wait_for(predicate: Callable[[], T], timeout_s: float, what: str, poll_s: float = 0.05) -> T:
    """The first truthy value of ``predicate()`` within ``timeout_s``; AssertionError naming ``what`` otherwise."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@dataclass(frozen=True)
class LoopbackDaemon:
    """Free loopback ports for a simulated rig and a daemon, and the daemon's config file for them."""

    ports: dict[str, int]  # ft (udp), http, rtde, zenoh
    config_file: Path

    @property
    def zenoh_client(self) -> dict:
        """A Zenoh session config that connects to the daemon's listener."""
        return {"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{self.ports['zenoh']}"]},
                "scouting": {"multicast": {"enabled": False}}}


def write_loopback_daemon_config(folder: Path, estimators: tuple[str, ...] = ("quasistatic",), surface: str = "plane",
                                 control: bool = False, sensor_rate_hz: float = 7812.0) -> LoopbackDaemon:
    """``flexserve.toml`` + Zenoh JSON5 in ``folder`` for `flexserve run` against a rig on free 127.0.0.1 ports.

    The holder is the simulator's (0.2 kg at 40 mm), so the daemon's gravity compensation matches the plant.
    control: enable the closed loop (the shipped [control] path across the membrane).
    sensor_rate_hz: the RDT output rate of the rig's sensor.
    """
    ports = {"ft": free_port(socket.SOCK_DGRAM), "http": free_port(), "rtde": free_port(), "zenoh": free_port()}
    zenoh_file = folder / "zenoh.json5"
    zenoh_file.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{ports['zenoh']}"]},
                                      "scouting": {"multicast": {"enabled": False}}}))
    config_file = folder / "flexserve.toml"
    config_file.write_text(
        f"[ft_sensor]\nport = {ports['ft']}\nhttp_port = {ports['http']}\n"
        f"[robot_controller]\nport = {ports['rtde']}\n"
        f"[estimation]\nsensor_rate_hz = {sensor_rate_hz}\nestimators = {json.dumps(list(estimators))}\n"
        "holder_mass_kg = 0.2\nholder_com_sensor_m = [0.0, 0.0, 0.04]\n"
        f"[reference]\nsurface = \"{surface}\"\n"
        f"[zenoh]\nconfig_file = \"{zenoh_file}\"\n"
        + ("[control]\nenabled = true\n" if control else "")
    )
    return LoopbackDaemon(ports, config_file)
