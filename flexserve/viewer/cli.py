"""Serve the live 3D viewer of a running daemon in the browser (``flexserve view``).

Flags override ``web_config/viewer.toml``. The page is self-contained (no assets fetched from
elsewhere), served on 127.0.0.1:8080 by default; Ctrl-C or SIGTERM stops it cleanly.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
from types import FrameType

from flexserve.config_loader import ConfigError
from flexserve.viewer.app import ViewerApp, run_viewer
from flexserve.viewer.config import DEFAULT_CONFIG_PATH, load_viewer_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(DEFAULT_CONFIG_PATH), help="viewer TOML (default: %(default)s)")
    parser.add_argument("--robot", dest="robot_id", help="robot id of the daemon to watch (viewer.robot_id)")
    parser.add_argument("--host", help="address to serve the page on (viewer.host; default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port to serve the page on (viewer.port; default 8080)")
    parser.add_argument("--zenoh-config", help="Zenoh JSON5 config file (instead of viewer.zenoh_connect)")


def _raise_system_exit(signum: int, _frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def run(args: argparse.Namespace) -> int:
    try:
        config = load_viewer_config(args.config)
        overrides = {name: getattr(args, name) for name in ("robot_id", "host", "port") if getattr(args, name) is not None}
        config = dataclasses.replace(config, **overrides)  # re-validated by __post_init__
    except ConfigError as error:
        print(f"flexserve view: {error}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _raise_system_exit)  # SIGTERM unwinds like Ctrl-C: sessions close

    def announce(app: ViewerApp) -> None:
        print(f"flexserve view: watching robot {app.robot_id!r}; open {app.url}", flush=True)

    return run_viewer(config, zenoh_config_file=args.zenoh_config, on_started=announce)
