"""`flexserve run`: the estimator daemon people start on the robot PC."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from flexserve.config_loader import ConfigError
from flexserve.daemon.config import DEFAULT_CONFIG, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help=f"daemon configuration (default {DEFAULT_CONFIG})")
    parser.add_argument("--robot-id", help="overrides [robot] id")
    parser.add_argument("--ft-host", help="overrides [ft_sensor] host")
    parser.add_argument("--robot-host", help="overrides [robot_controller] host")
    parser.add_argument("--ft-rate", type=float, metavar="HZ",
                        help="overrides [estimation] sensor_rate_hz: the RDT output rate the sensor is set to")
    parser.add_argument("--estimators", help="overrides [estimation] estimators, comma-separated (the first is primary), e.g. quasistatic")
    parser.add_argument("--enable-control", action="store_true",
                        help="command the robot: sets [control] enabled = true (the robot must run deploy/urscript/flexserve_speedl.script)")


def overrides_from(args: argparse.Namespace) -> dict[str, dict[str, object]]:
    table = {("robot", "id"): args.robot_id, ("ft_sensor", "host"): args.ft_host, ("robot_controller", "host"): args.robot_host,
             ("control", "enabled"): True if args.enable_control else None, ("estimation", "sensor_rate_hz"): args.ft_rate,
             ("estimation", "estimators"): args.estimators.split(",") if args.estimators else None}
    out: dict[str, dict[str, object]] = {}
    for (section, key), value in table.items():
        if value is not None:
            out.setdefault(section, {})[key] = value
    return out


def install_stop_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` so that every device and the Zenoh session close cleanly."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())


def run(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.config, overrides_from(args))
    except ConfigError as error:
        print(f"flexserve run: configuration error: {error}", file=sys.stderr)
        return 2
    from flexserve.bus.client import Bus
    from flexserve.daemon.service import Daemon

    stop = threading.Event()
    install_stop_signals(stop)
    daemon = Daemon(config)
    try:
        bus = Bus(config.zenoh_config_path())
    except Exception as error:  # noqa: BLE001 - zenoh.ZError: a busy port, an endpoint that cannot be bound
        print(f"flexserve run: cannot open the Zenoh session of [zenoh] config_file = {config.zenoh.config_file!r}: "
              f"{' '.join(str(error).split())} (is another daemon using its port?)", file=sys.stderr)
        return 2
    print(f"flexserve run: robot {config.robot.id!r}, F/T sensor {config.ft_sensor.host}:{config.ft_sensor.port}, "
          f"controller {config.robot_controller.host}:{config.robot_controller.port}, Zenoh {config.zenoh_config_path()}", flush=True)
    if config.control.enabled:
        print("flexserve run: CONTROL ENABLED - the daemon commands the robot through RTDE input registers", flush=True)
    try:
        daemon.prepare(stop)
        if not stop.is_set():
            daemon.run(stop, bus)
    finally:
        bus.close()
    print("flexserve run: stopped", flush=True)
    return 0
