"""``flexserve sim``: run the physics plant with the simulated Axia80 and UR controller until Ctrl-C.

The lead's ``flexserve/cli.py`` wires :func:`add_arguments` and :func:`run` into the subcommand.
Defaults: 127.0.0.1, RDT 49152/udp, calibration web page 8081/tcp (the real sensor uses 80, which
needs privileges), RTDE 30004/tcp, 7812 Hz, Axia80-class noise.

While it runs, a line every ``TERMINAL_PERIOD_S`` says so when the plant fell behind real time in
that period (late blocks, padded F/T samples, how far behind); the exit summary has the totals.

With ``--zenoh-config FILE`` it also publishes a :class:`~flexserve.bus.schema.SimStatus` every
period on ``flexserve/<robot-id>/sim/status`` (the viewer's health banner shows it). Without that
option it opens no Zenoh session at all. Zenoh peers do not forward between other peers, so a
simulator that only connects to the daemon's peer is reached by the viewer only if it also listens
(on loopback): the shipped ``zenoh-sim.json5`` does both, and ``flexserve demo`` uses it.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType

from flexserve.bus.keys import DEFAULT_ROBOT_ID, validate_robot_id
from flexserve.bus.schema import SimStatus
from flexserve.priority import lower_nice
from flexserve.sim.netft_server import MAX_RDT_RATE_HZ, Axia80Faults
from flexserve.sim.rig import NOISE_LEVELS, RigConfig, RigStats, SimulatedRig
from flexserve.sim.rtde_server import RTDEFaults
from flexserve.sim.scenarios import SCENARIOS

DEFAULT_HTTP_PORT = 8081
STATUS_PERIOD_S = 1.0  # how often SimStatus is sent (with --zenoh-config)
TERMINAL_PERIOD_S = 2.0  # how often the terminal may say that the simulator is behind real time
#: Lag the served streams absorb: the plant runs ``lead_blocks`` ahead, so a late block only delays
#: some datagrams (jitter the daemon's clock fit removes); a padded reading or more lag than this
#: is behind real time as a user sees it.
LAG_TOLERANCE_S = 0.010


def kept_real_time(before: RigStats, after: RigStats) -> bool:
    """No F/T reading padded in the period and at most LAG_TOLERANCE_S behind real time now."""
    return after.padded == before.padded and after.behind_s <= LAG_TOLERANCE_S


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value} is not a port number 0..65535")
    return value


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{value} is not a probability in [0, 1]")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``flexserve sim``."""
    parser.add_argument(
        "--scenario", choices=sorted(SCENARIOS), default="membrane", help="scripted TCP motion (default membrane)"
    )
    parser.add_argument("--host", default="127.0.0.1", help="address both devices bind to (default 127.0.0.1)")
    parser.add_argument("--ft-port", type=_port, default=49152, help="Axia80 RDT UDP port (default 49152)")
    parser.add_argument(
        "--http-port",
        type=_port,
        default=DEFAULT_HTTP_PORT,
        help=f"netftapi2.xml HTTP port (default {DEFAULT_HTTP_PORT})",
    )
    parser.add_argument("--no-http", action="store_true", help="do not serve the calibration web page")
    parser.add_argument("--rtde-port", type=_port, default=30004, help="RTDE TCP port (default 30004)")
    parser.add_argument(
        "--ft-rate", type=float, default=MAX_RDT_RATE_HZ, metavar="HZ", help="F/T sample rate (default 7812)"
    )
    parser.add_argument("--seed", type=int, default=0, help="noise and fault seed (default 0)")
    parser.add_argument("--noise", choices=NOISE_LEVELS, default="axia80", help="F/T noise level (default axia80)")
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until Ctrl-C)"
    )
    parser.add_argument(
        "--zenoh-config", type=Path, default=None, metavar="FILE",
        help="publish SimStatus (real-time health) through a Zenoh session from this JSON5 file "
        "(default: no Zenoh session)",
    )
    parser.add_argument(
        "--robot-id", default=DEFAULT_ROBOT_ID, help=f"robot id of the SimStatus key (default {DEFAULT_ROBOT_ID})"
    )
    faults = parser.add_argument_group("fault injection")
    faults.add_argument(
        "--ft-drop", type=_probability, default=0.0, metavar="P", help="drop RDT datagrams with probability P"
    )
    faults.add_argument("--ft-duplicate", type=_probability, default=0.0, metavar="P", help="send RDT datagrams twice")
    faults.add_argument(
        "--ft-reorder", type=_probability, default=0.0, metavar="P", help="swap RDT datagrams with the next"
    )
    faults.add_argument(
        "--ft-wrong-length", type=_probability, default=0.0, metavar="P", help="add a wrong-length datagram"
    )
    faults.add_argument(
        "--ft-status-bits",
        type=lambda text: int(text, 0),
        default=0,
        metavar="BITS",
        help="OR into every status word (e.g. 0x40000000)",
    )
    faults.add_argument("--ft-stall-sequence", action="store_true", help="ft_sequence stops advancing")
    faults.add_argument("--ft-silent", action="store_true", help="the sensor sends nothing and ignores commands")
    faults.add_argument(
        "--rtde-stall-after", type=float, default=None, metavar="S", help="RTDE goes quiet after S seconds"
    )
    faults.add_argument(
        "--rtde-stall-for", type=float, default=float("inf"), metavar="S", help="... for S seconds (default forever)"
    )
    faults.add_argument(
        "--rtde-close-after", type=float, default=None, metavar="S", help="close every RTDE connection after S seconds"
    )
    faults.add_argument(
        "--rtde-protective-stop-after", type=float, default=None, metavar="S", help="safety_mode = 3 after S seconds"
    )
    faults.add_argument(
        "--rtde-protective-stop-for", type=float, default=float("inf"), metavar="S", help="... for S seconds"
    )
    faults.add_argument(
        "--rtde-not-found",
        action="append",
        default=[],
        metavar="NAME",
        help="answer NOT_FOUND for this output (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> RigConfig:
    """The rig configuration the parsed options describe (errors name the option)."""
    if not 0 < args.ft_rate <= MAX_RDT_RATE_HZ:
        raise ValueError(f"--ft-rate {args.ft_rate}: must be in (0, {MAX_RDT_RATE_HZ}]")
    return RigConfig(
        scenario=args.scenario,
        host=args.host,
        ft_port=args.ft_port,
        http_port=None if args.no_http else args.http_port,
        rtde_port=args.rtde_port,
        ft_rate_hz=args.ft_rate,
        seed=args.seed,
        noise=args.noise,
        axia80_faults=Axia80Faults(
            seed=args.seed,
            drop_probability=args.ft_drop,
            duplicate_probability=args.ft_duplicate,
            reorder_probability=args.ft_reorder,
            wrong_length_probability=args.ft_wrong_length,
            status_bits=args.ft_status_bits,
            stall_ft_sequence=args.ft_stall_sequence,
            silent=args.ft_silent,
        ),
        rtde_faults=RTDEFaults(
            stall_after_s=args.rtde_stall_after,
            stall_duration_s=args.rtde_stall_for,
            close_after_s=args.rtde_close_after,
            protective_stop_after_s=args.rtde_protective_stop_after,
            protective_stop_duration_s=args.rtde_protective_stop_for,
            not_found=frozenset(args.rtde_not_found),
        ),
    )


def behind_line(before: RigStats, after: RigStats, period_s: float) -> str | None:
    """The terminal line for one status period, or None if the plant kept real time in it."""
    if kept_real_time(before, after):
        return None
    late, padded = after.late_blocks - before.late_blocks, after.padded - before.padded
    return (
        f"flexserve sim: behind real time: {late} late plant blocks, {padded} padded F/T samples in the last "
        f"{period_s:g} s; now {1e3 * max(after.behind_s, 0.0):.1f} ms behind, at worst {1e3 * after.max_behind_s:.1f} ms"
    )


def sim_status(before: RigStats, after: RigStats, period_s: float, robot_id: str, scenario: str) -> SimStatus:
    """The SimStatus message of one status period (``period_s`` measured, > 0), from the same
    counters as :func:`behind_line` (:func:`kept_real_time`)."""
    late, padded = after.late_blocks - before.late_blocks, after.padded - before.padded
    return SimStatus(
        robot_id=robot_id,
        stamp_ns=time.time_ns(),
        realtime_ok=kept_real_time(before, after),
        behind_s=after.behind_s,
        max_behind_s=after.max_behind_s,
        late_blocks=late,
        padded=padded,
        ft_rate_hz=(after.delivered - before.delivered) / period_s,
        scenario=scenario,
    )


def _report_while_running(rig: SimulatedRig, stop: threading.Event, duration_s: float | None,
                          publish: Callable[[SimStatus], None] | None, robot_id: str, scenario: str) -> None:
    """Wait for ``stop`` (or ``duration_s``), printing :func:`behind_line` every period it applies
    and handing every period's :func:`sim_status` to ``publish`` (when given)."""
    deadline = None if duration_s is None else time.monotonic() + duration_s
    before, since = rig.stats(), time.monotonic()
    printed, printed_at = before, since
    while True:
        wait_s = STATUS_PERIOD_S if deadline is None else min(STATUS_PERIOD_S, deadline - time.monotonic())
        if stop.wait(max(wait_s, 0.0)) or (deadline is not None and time.monotonic() >= deadline):
            return
        after, now = rig.stats(), time.monotonic()
        if now - printed_at >= TERMINAL_PERIOD_S - 1e-3:
            line = behind_line(printed, after, TERMINAL_PERIOD_S)
            if line is not None:
                print(line, flush=True)
            printed, printed_at = after, now
        if publish is not None:
            publish(sim_status(before, after, now - since, robot_id, scenario))
        before, since = after, now


def _status_publisher(stack: contextlib.ExitStack, config_file: Path | None,
                      robot_id: str) -> Callable[[SimStatus], None] | None:
    """The SimStatus publisher of a Zenoh session from ``config_file`` (closed with ``stack``), or
    None without a file. Zenoh is imported only here: a bare simulator never loads it."""
    if config_file is None:
        return None
    import zenoh

    from flexserve.bus.client import Bus

    try:
        bus = stack.enter_context(Bus(config_file))
    except OSError as error:  # e.g. no such file
        raise OSError(f"--zenoh-config {config_file}: {error.strerror or error}") from None
    except zenoh.ZError as error:  # e.g. its listen port in use
        raise OSError(f"--zenoh-config {config_file}: {error}") from None
    except ValueError as error:
        raise ValueError(f"--zenoh-config {config_file}: {error}") from None
    return bus.publisher(robot_id, SimStatus).put


def run(args: argparse.Namespace) -> int:
    """Start the rig, print where the devices listen, run until Ctrl-C / SIGTERM (or --duration)."""
    try:
        config = config_from_args(args)
    except ValueError as error:
        print(f"flexserve sim: {error}")
        return 2
    try:
        validate_robot_id(args.robot_id)
    except ValueError as error:  # "robot_id = '…': must be …"
        print(f"flexserve sim: --robot-id {args.robot_id!r}: {str(error).split(': ', 1)[-1]}")
        return 2
    lower_nice()  # where allowed: simulated devices keep real time beside busy neighbours (a browser)
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.ExitStack() as stack:
            publish = _status_publisher(stack, args.zenoh_config, args.robot_id)
            rig = stack.enter_context(SimulatedRig(config))
            host, ft_port = rig.ft_address
            rtde_host, rtde_port = rig.rtde_address
            print(
                f"flexserve sim: scenario {config.scenario!r}, {config.ft_rate_hz:g} Hz, noise {config.noise}, seed {config.seed}"
            )
            print(f"  Axia80 RDT    udp://{host}:{ft_port}")
            if rig.http_port is not None:
                print(f"  Axia80 web    http://{host}:{rig.http_port}/netftapi2.xml")
            print(f"  UR RTDE       tcp://{rtde_host}:{rtde_port}")
            if publish is not None:
                print(f"  SimStatus     flexserve/{args.robot_id}/sim/status (Zenoh, every {STATUS_PERIOD_S:g} s)")
            print("Ctrl-C to stop.", flush=True)
            _report_while_running(rig, stop, args.duration, publish, args.robot_id, config.scenario)
            stats = rig.stats()
        print(
            f"flexserve sim: stopped after {stats.plant_time_s:.1f} s of plant time; "
            f"{stats.delivered} F/T samples served, {stats.dropped} dropped, {stats.padded} padded, "
            f"{stats.late_blocks} late blocks (at worst {1e3 * stats.max_behind_s:.1f} ms behind real time), "
            f"{stats.unconverged_blocks} unconverged contact samples, {stats.axial_clips} axial clips, "
            f"{stats.watchdog_trips} twist-watchdog trips"
        )
        return 0
    except OSError as error:  # e.g. a port in use
        print(f"flexserve sim: {error}")
        return 1
    except ValueError as error:  # a Zenoh config that zenoh rejects
        print(f"flexserve sim: {error}")
        return 2
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
