"""`flexserve echo KEY`: print the messages on a flexserve key as JSON lines, one per message.

For a first look before writing a subscriber: ``flexserve echo status`` (the key after
``flexserve/<robot_id>/``, robot from ``--robot``), or a full key expression such as
``flexserve/*/estimate`` or ``flexserve/ur5e/**``. Every payload is decoded with
:mod:`flexserve.bus.schema` (binary ``WrenchBatch`` included) and printed as the schema's JSON
with the key it came on, ``{"key": ..., "message": {...}}``; a payload that does not decode is
printed as ``{"key": ..., "error": ...}`` and counted, never fatal. Stops after ``--count``
messages, ``--duration`` seconds or Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh

from flexserve.bus import keys
from flexserve.bus.client import Bus
from flexserve.bus.schema import SchemaError, decode, encode_json
from flexserve.config_loader import ConfigError

#: the daemon's endpoint as the shipped configuration has it (the viewer connects there too)
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("key", help="key after flexserve/<robot>/ (status, estimate, wrench/raw, ...) or a full "
                                    "key expression starting with 'flexserve/'")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT_ID, help="robot id for a short key (default: %(default)s)")
    parser.add_argument("--connect", default=DEFAULT_CONNECT, help="Zenoh endpoint of the daemon (default: %(default)s)")
    parser.add_argument("--count", type=int, default=None, help="stop after this many messages")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")


def key_expression(key: str, robot_id: str) -> str:
    """The full key expression of a short key (``status`` -> ``flexserve/ur5e/status``)."""
    key = key.strip().strip("/")
    if not key:
        raise ValueError("key = '': give a key such as status, estimate or flexserve/*/status")
    if key == keys.ROOT or key.startswith(f"{keys.ROOT}/"):
        return key
    return keys.RobotKeys(keys.validate_robot_id(robot_id)).key(key)


def json_line(key: str, payload: bytes) -> tuple[str, bool]:
    """One output line for one sample, and whether its payload decoded."""
    try:
        message = json.loads(encode_json(decode(payload)))
    except SchemaError as error:
        return json.dumps({"key": key, "error": str(error)}), False
    return json.dumps({"key": key, "message": message}, separators=(",", ":")), True


def run(args: argparse.Namespace) -> int:
    try:
        expression = key_expression(args.key, args.robot)
        zenoh.KeyExpr(expression)
    except (ValueError, zenoh.ZError) as error:
        print(f"flexserve echo: {error}", file=sys.stderr)
        return 2
    for name in ("count", "duration"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            print(f"flexserve echo: --{name} = {value!r}: must be > 0", file=sys.stderr)
            return 2
    done = threading.Event()
    counts = {"printed": 0, "undecodable": 0}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        line, ok = json_line(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            if done.is_set():
                return
            print(line, flush=True)
            counts["printed"] += 1
            counts["undecodable"] += not ok
            if args.count is not None and counts["printed"] >= args.count:
                done.set()

    try:
        with Bus({"connect": {"endpoints": [args.connect]}}) as bus:
            subscriber = bus.session.declare_subscriber(expression, on_sample)
            try:
                print(f"flexserve echo: {expression} via {args.connect} (Ctrl-C stops)", file=sys.stderr, flush=True)
                deadline = None if args.duration is None else time.monotonic() + args.duration
                while not done.wait(0.1):
                    if deadline is not None and time.monotonic() > deadline:
                        break
            finally:
                done.set()
                subscriber.undeclare()
    except (zenoh.ZError, ConfigError) as error:
        print(f"flexserve echo: cannot connect to {args.connect}: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        done.set()
    if counts["undecodable"]:
        print(f"flexserve echo: {counts['undecodable']} payload(s) did not decode", file=sys.stderr)
    return 0
