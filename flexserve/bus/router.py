"""`flexserve router`: a Zenoh router from the Python binding, for hosts without ``zenohd``.

A session opened with ``mode: "router"`` routes between every session connected to it (no
``zenohd`` binary is needed). On the robot PC (deploy/README.md, docs/security.md) the router is
the one door to the daemon: it listens on loopback and the LAN address (plain TCP for anonymous,
read-only sessions; TLS with client certificates for operators), connects to the daemon's
loopback TLS listener with its own certificate, and applies ``deploy/zenoh-access-control.json5``.

Safe by default: it listens on ``tcp/127.0.0.1:7447`` only, and multicast scouting is off unless a
config file switches it on. ``--listen`` / ``--connect`` replace the endpoints of ``--config``;
``--access-control`` takes the ``access_control`` section of another JSON5 file (e.g.
``deploy/zenoh-access-control.json5``). Runs until SIGINT or SIGTERM, then closes the session.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


@dataclass(frozen=True)
class RouterSettings:
    """What the router is asked to do; ``None`` = take it from the config file (or the safe default)."""

    config_file: Path | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    access_control_file: Path | None = None


def _get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


def _load(path: Path, what: str) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as error:
        raise ValueError(f"{what} {path}: rejected by zenoh: {error}") from None


def router_config(settings: RouterSettings) -> zenoh.Config:
    """The zenoh.Config of the router: mode router, explicit endpoints, scouting off unless configured.

    ValueError naming the key or file for a config that is not a router config or not loadable.
    """
    config = _load(settings.config_file, "--config") if settings.config_file else zenoh.Config()
    mode = _get(config, "mode")
    if mode not in (None, "router"):
        raise ValueError(f"mode = {mode!r} in {settings.config_file}: flexserve router needs mode \"router\"")
    config.insert_json5("mode", '"router"')
    listen = settings.listen
    if listen is None:  # a list in the file is explicit; anything else is zenoh's wildcard default
        configured = _get(config, "listen/endpoints")
        listen = tuple(configured) if isinstance(configured, list) and configured else DEFAULT_LISTEN
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if settings.connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if _get(config, "scouting/multicast/enabled") is None:
        config.insert_json5("scouting/multicast/enabled", "false")
    if settings.access_control_file is not None:
        section = _get(_load(settings.access_control_file, "--access-control"), "access_control")
        config.insert_json5("access_control", json.dumps(section))
    return config


def describe(config: zenoh.Config) -> str:
    """One line per fact a user needs: where it listens, what it connects to, scouting, ACL."""
    acl = _get(config, "access_control") or {}
    lines = [
        "listening on: " + ", ".join(_get(config, "listen/endpoints")),
        "connecting to: " + (", ".join(_get(config, "connect/endpoints") or []) or "nothing"),
        "multicast scouting: " + ("on" if _get(config, "scouting/multicast/enabled") else "off"),
        "access control: " + (f"on (default {acl.get('default_permission')})" if acl.get("enabled") else "off"),
        "TLS client certificates: " + ("required (mutual TLS)" if _get(config, "transport/link/tls/enable_mtls")
                                       else "not required"),
    ]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="zenoh JSON5 router config (e.g. deploy/zenoh-router.json5)")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT",
        help=f"listen endpoint, repeatable (replaces the config's; default {DEFAULT_LISTEN[0]})",
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT",
        help="endpoint to connect to, repeatable (e.g. the daemon's tcp/127.0.0.1:7447)",
    )
    parser.add_argument(
        "--access-control", type=Path, metavar="FILE",
        help="JSON5 file whose access_control section is applied (deploy/zenoh-access-control.json5)",
    )


def _serve(config: zenoh.Config, stop: threading.Event) -> None:
    with zenoh.open(config) as session:
        print(f"flexserve router {session.zid()} running", flush=True)
        print(describe(config), flush=True)
        stop.wait()
        print("flexserve router: stopping", flush=True)


def run(args: argparse.Namespace) -> int:
    """Open the router session and keep it until SIGINT/SIGTERM; 0 after a clean stop, 2 on a bad config."""
    settings = RouterSettings(
        config_file=args.config,
        listen=tuple(args.listen) if args.listen else None,
        connect=tuple(args.connect) if args.connect else None,
        access_control_file=args.access_control,
    )
    try:
        config = router_config(settings)
    except (ValueError, OSError) as error:
        print(f"flexserve router: {error}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        _serve(config, stop)
    except zenoh.ZError as error:  # e.g. the listen address is busy or not on this host
        listen = ", ".join(_get(config, "listen/endpoints"))
        print(f"flexserve router: cannot start: {error}\n(is the port free and every address in {listen} "
              "an address of this host? `ip -brief addr`; deploy/zenoh-router.json5 ships the "
              "placeholder 192.0.2.10; for tls/ endpoints the files in transport/link/tls must be "
              "readable: `python -m flexserve.bus.auth` makes them)", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="flexserve router", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
