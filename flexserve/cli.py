"""The `flexserve` command: one subcommand per job, each a thin call into the module that does it."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from flexserve.priority import follow_in_autogroup

# Small matrices everywhere: multi-threaded BLAS only fights the device threads for the two cores
# (a 42 x 42 matrix exponential is ~28x slower with it here). Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# Every flexserve process has I/O threads on a 0.13-2 ms cycle (RDT datagrams, RTDE packages, the
# plant's blocks) beside a busy numpy thread. CPython hands the GIL to a waiting thread only after
# the switch interval (5 ms by default): the simulated Axia80 then sends in bursts and falls ~30 %
# short of 7812 Hz, and the closed loop gains that much delay. 0.5 ms keeps both on time here.
GIL_SWITCH_INTERVAL_S = 5e-4

# subcommand -> (module with add_arguments(parser) and run(args) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("flexserve.demo", "simulated devices + daemon + viewer in one command; open the printed URL"),
    "reproduce": ("flexserve.reproduce", "run the paper's simulated experiments and print the figures"),
    "sim": ("flexserve.sim.cli", "start the simulated Axia80 (RDT/UDP) and UR controller (RTDE/TCP)"),
    "run": ("flexserve.daemon.cli", "run the estimator daemon: devices -> estimators -> Zenoh"),
    "probe": ("flexserve.daemon.probe", "check the F/T sensor and the robot controller before the first run"),
    "echo": ("flexserve.echo", "print any flexserve key's messages as JSON lines (flexserve echo status)"),
    "router": ("flexserve.bus.router", "run a Zenoh router (for subscribers on other hosts)"),
    "view": ("flexserve.viewer.cli", "serve the live 3D viewer in the browser"),
    "record": ("flexserve.record.record", "record a daemon's streams into an MCAP file (Foxglove opens it)"),
    "replay": ("flexserve.record.replay", "rerun the estimators on a recording (--estimate) or republish it (--publish)"),
    "recover": ("flexserve.record.recover", "make a recording cut short by a crash readable by every MCAP tool (re-indexed copy)"),
    "calibrate": ("flexserve.record.calibrate", "identify the nozzle's EI, f1, mass per length and damping from a recording"),
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """All subcommands are listed; only the ``selected`` one's module is imported (fast start-up)."""
    parser = argparse.ArgumentParser(prog="flexserve", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = importlib.import_module(module_name)
            module.add_arguments(command)
            command.set_defaults(run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    selected = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(selected).parse_args(argv)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    follow_in_autogroup()  # a demo child (its own session) keeps the priority the demo gave it
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
