"""Serve the live 3D viewer of a running daemon in the browser (``flexserve view``).

Flags override ``web_config/viewer.toml``. The page is self-contained (no assets fetched from
elsewhere), served on 127.0.0.1:8080 by default; Ctrl-C or SIGTERM stops it cleanly.

Two URLs are printed: the plain one is read-only; the one with ``?token=...`` may change the
daemon (tare, reset, gains, re-arm; see :mod:`flexserve.viewer.access`). The token is new at every
start unless the environment variable :data:`TOKEN_ENV` gives one (``flexserve demo`` does, to
print the URL itself).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import warnings
from types import FrameType

from flexserve.config_loader import ConfigError
from flexserve.viewer.access import AccessGuard, make_token
from flexserve.viewer.app import ViewerApp, run_viewer
from flexserve.viewer.config import DEFAULT_CONFIG_PATH, load_viewer_config

#: Viser's warning for an update queued on a connection that a browser has just closed
DISCONNECT_RACE_WARNING = r"Queued a \w+ on a closed connection"
#: environment variable that sets the access token (unset: a fresh one per start)
TOKEN_ENV = "FLEXSERVE_VIEWER_TOKEN"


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
    # Viser warns when a camera or GUI update races a browser that just closed its tab: expected, not the user's concern
    warnings.filterwarnings("ignore", message=DISCONNECT_RACE_WARNING, category=UserWarning)
    access = AccessGuard(token=os.environ.get(TOKEN_ENV) or make_token())

    def announce(app: ViewerApp) -> None:
        print(f"flexserve view: watching robot {app.robot_id!r}\n"
              f"  operator (may tare, reset, set gains, re-arm): {app.operator_url}\n"
              f"  read-only:                                     {app.url}", flush=True)

    try:
        return run_viewer(config, zenoh_config_file=args.zenoh_config, on_started=announce, access=access)
    except OSError as error:
        print(f"flexserve view: cannot serve on {config.host}:{config.port}: {error}", file=sys.stderr)
        return 1
