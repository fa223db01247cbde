"""`flexserve probe`: first contact with the Axia80 and the UR controller, with a verdict per device.

What a user runs first on the robot PC. For the F/T sensor it reads calibration and settings over
HTTP (``netftapi2.xml``: cpf/cpt, units, RDT rate and buffer size), streams RDT for ``--duration``
seconds and measures the real rate, loss / out-of-order / duplicates and the status bits by name.
For the controller it does the RTDE v2 handshake, reports the controller version, asks for the
daemon's variables (:class:`~flexserve.devices.rtde.RTDEClientConfig`), names any ``NOT_FOUND``,
and measures the real rate (distinct ``timestamp`` values per second) and the robot / safety modes.

Two halves: ``measure_sensor`` / ``measure_robot`` do the I/O and return plain measurements;
``judge_sensor`` / ``judge_robot`` are pure functions turning a measurement into findings (severity,
what is wrong, what to fix) for each failure mode seen in the field: wrong address or
nothing answering, firewall (HTTP answers but no UDP arrives), another RDT client owning the stream
(data stops), an RDT rate setting that differs from what the daemon expects (a rate it suggests is
always one the Axia80 offers, :data:`AXIA80_RATES_HZ`), a frozen signal (every record the same
wrench), saturation and error status bits, ``NOT_FOUND`` (controller too old), protective and other
safety stops. Addresses, ports and rates come from the daemon's configuration (the shipped one
unless ``--config`` names another), then the flags.
"""

from __future__ import annotations

import argparse
import enum
import errno
import ipaddress
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from flexserve.devices.netft import (
    NetFTCalibrationError,
    NetFTClient,
    NetFTClientConfig,
    fetch_settings,
)
from flexserve.devices.rdt import (
    SEQUENCE_MODULUS,
    Calibration,
    NetFTSettings,
    RdtStatus,
    status_names,
)
from flexserve.devices.rtde import RTDEClientConfig, RTDEConnection
from flexserve.devices.rtde_protocol import (
    PROTOCOL_VERSION,
    ControllerVersion,
    PackageType,
    RTDEError,
    RTDEFramingError,
    RTDEMalformedPackage,
    RTDEVariableNotFound,
    decode_text_message,
)

_NS_PER_S = 1_000_000_000


class RobotMode(enum.IntEnum):
    """``robot_mode`` values of UR's RTDE interface."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(enum.IntEnum):
    """``safety_mode`` values of UR's RTDE interface."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


_SAFETY_STOPS = frozenset(SafetyMode) - {SafetyMode.NORMAL, SafetyMode.REDUCED, SafetyMode.RECOVERY,
                                         SafetyMode.PROTECTIVE_STOP}


def mode_name(kind: type[enum.IntEnum], value: int) -> str:
    """``RUNNING`` for 7 etc.; ``UNKNOWN(v)`` for values this version does not know."""
    try:
        return kind(value).name
    except ValueError:
        return f"UNKNOWN({value})"


class Reachability(enum.Enum):
    """How a TCP port (or a host name) answered."""

    OK = "answers"
    TIMEOUT = "no answer (timeout)"
    REFUSED = "connection refused"
    UNREACHABLE = "host or network unreachable"
    UNRESOLVED = "name does not resolve"
    ERROR = "socket error"


class Severity(enum.IntEnum):
    WARNING = 1  # works, but worth fixing
    PROBLEM = 2  # the daemon will not work (well) until this is fixed


@dataclass(frozen=True)
class Finding:
    """One thing the probe found: ``code`` is stable (tests, scripts), ``what`` and ``fix`` are for people."""

    severity: Severity
    code: str
    what: str
    fix: str


@dataclass(frozen=True)
class DeviceVerdict:
    device: str
    findings: tuple[Finding, ...] = ()

    @property
    def ok(self) -> bool:
        return all(f.severity < Severity.PROBLEM for f in self.findings)

    @property
    def codes(self) -> tuple[str, ...]:
        return tuple(f.code for f in self.findings)


def fit_rate_hz(arrival_s: np.ndarray, index: np.ndarray) -> float | None:
    """Events per second: least-squares slope of the event index over its arrival time.

    Unlike (n - 1) / span, a fit is not biased by datagrams that arrive in bursts (the simulated
    sensor sends each 1 ms tick's records together). None without two distinct arrival times.
    """
    arrival_s, index = np.asarray(arrival_s, dtype=float), np.asarray(index, dtype=float)
    if len(arrival_s) < 2 or np.ptp(arrival_s) <= 0:
        return None
    return float(np.polyfit(arrival_s, index, 1)[0])


# ================================================================================= F/T sensor


@dataclass(frozen=True)
class SensorTarget:
    host: str = "127.0.0.1"
    rdt_port: int = 49152
    http_port: int = 80
    timeout_s: float = 2.0  # HTTP and TCP reachability checks
    bind_host: str | None = None  # local address of the RDT socket; None: chosen for the sensor's address


@dataclass(frozen=True)
class SensorExpectation:
    """What the daemon needs from the sensor, and the tolerances of the probe."""

    rate_hz: float = 7812.0  # [estimation] sensor_rate_hz
    rate_tolerance: float = 0.05  # relative
    stop_gap_s: float = 0.25  # no data for this long before the end: the stream stopped (not a load hiccup)
    pause_gap_s: float = 0.05  # a pause this long while data flowed is worth a warning
    loss_problem_fraction: float = 0.01  # lost records above this fraction is a problem, any loss a warning


@dataclass(frozen=True)
class SensorMeasurement:
    """What the probe saw of one sensor. Times in s after the start command; counters from the client."""

    target: SensorTarget
    listen_s: float
    http: Reachability  # of the web server's TCP port
    http_error: str = ""  # why the settings could not be read ("" = read)
    settings: NetFTSettings | None = None
    udp_error: str = ""  # the RDT socket could not be opened / connected
    records: int = 0  # well-formed records received (late and duplicate ones included)
    delivered: int = 0  # records in order
    lost: int = 0
    out_of_order: int = 0
    duplicate: int = 0
    malformed: int = 0  # datagrams that are not 36 * k bytes
    receive_errors: int = 0  # e.g. ICMP port unreachable reported on the connected socket
    first_arrival_s: float | None = None
    last_arrival_s: float | None = None
    max_gap_s: float = 0.0  # longest silence between two datagrams while data flowed
    status_or: int = 0  # OR of every status word
    status_records: int = 0  # records with any status bit set
    saturated_records: int = 0
    ft_stalls: int = 0
    ft_step: float | None = None  # mean ft_sequence increment per record (internal rate / output rate)
    received_rate_hz: float | None = None  # records received per second while data flowed
    sensor_rate_hz: float | None = None  # records the sensor sent per second (by rdt_sequence, losses included)
    wrench_mean: tuple[float, ...] | None = None  # Fx Fy Fz [N], Tx Ty Tz [N m] over the probe: the load at rest
    wrench_std: tuple[float, ...] | None = None  # sample standard deviation per axis: the sensor noise at rest


#: the RDT output rates an Axia80 offers [Hz] (its ADC rates; 7812 Hz is the ceiling)
AXIA80_RATES_HZ = (488.0, 976.0, 1953.0, 3906.0, 7812.0)


def offered_rate(rate_hz: float, tolerance: float) -> float | None:
    """The Axia80 rate within ``tolerance`` (relative) of ``rate_hz``, or None if there is none."""
    nearest = min(AXIA80_RATES_HZ, key=lambda offered: abs(offered - rate_hz))
    return nearest if abs(nearest - rate_hz) <= tolerance * nearest else None


def _rate_fix(rate_hz: float, setting_hz: float | None, tolerance: float) -> str:
    """What to write into the daemon's config for a measured rate: the sensor's own setting when it
    streams at it, else only a rate the Axia80 offers (never a measured figure such as 2966 Hz)."""
    if setting_hz and abs(rate_hz - setting_hz) <= tolerance * setting_hz:
        return f"set [estimation] sensor_rate_hz = {setting_hz:g}"
    offered = offered_rate(rate_hz, tolerance)
    if offered is not None:
        return f"set [estimation] sensor_rate_hz = {offered:g}"
    rates = ", ".join(f"{r:g}" for r in AXIA80_RATES_HZ)
    return (f"{rate_hz:.0f} Hz is not an Axia80 rate ({rates} Hz): the stream does not follow the setting (slower: "
            "records are lost on the way; faster: a source catching up, e.g. a simulator behind real time); fix "
            "that first, then set [estimation] sensor_rate_hz to the rate the sensor is set to")


#: a standard deviation below this fraction of the axis' mean magnitude (or of 1 N / 1 N m) is float
#: rounding of identical records, far below one count of any calibration (1e-6 N for an Axia80)
FROZEN_RELATIVE_STD = 1e-9


def is_frozen(m: SensorMeasurement) -> bool:
    """Every record carried the very same wrench: a live sensor's noise never gives 0 on all six axes."""
    if m.records < 2 or m.wrench_std is None:
        return False
    means = m.wrench_mean if m.wrench_mean is not None else (0.0,) * len(m.wrench_std)
    return all(std <= FROZEN_RELATIVE_STD * max(1.0, abs(mean)) for std, mean in zip(m.wrench_std, means))


_SATURATION = RdtStatus.FT_OUT_OF_RANGE | RdtStatus.GAGE_OUT_OF_RANGE
_STATUS_WARNINGS = RdtStatus.MONITOR_CONDITION_LATCHED | RdtStatus.BUSY


def _sensor_silent(m: SensorMeasurement) -> Finding:
    """The finding when not one record arrived, by what else answered."""
    host, port, http_port = m.target.host, m.target.rdt_port, m.target.http_port
    address_fix = (
        f"check the address: ping {host}; the Axia80 ships as 192.168.1.1/24, so this PC needs an address in "
        "that subnet on the sensor's port (ip addr); check power and the cable / PoE injector"
    )
    if m.http is Reachability.UNRESOLVED:
        return Finding(Severity.PROBLEM, "no_answer", f"{host} does not resolve: {m.http_error}",
                       "use the sensor's IP address (--ft-host)")
    if m.udp_error:
        return Finding(Severity.PROBLEM, "no_answer", f"cannot send to {host}:{port}/udp: {m.udp_error}", address_fix)
    if m.receive_errors:
        return Finding(
            Severity.PROBLEM, "nothing_listening",
            f"{host} answers but nothing listens on UDP port {port} (ICMP port unreachable)",
            f"is {host} the sensor? Use the RDT port shown on its Communication page (--ft-port, default 49152)",
        )
    if m.http is Reachability.OK:
        return Finding(
            Severity.PROBLEM, "firewall",
            f"the sensor's web server answers (tcp/{http_port}) but no RDT datagram arrived from udp/{port} "
            f"in {m.listen_s:.1f} s",
            f"a firewall on this PC drops UDP from {host}: allow it (e.g. `sudo ufw allow from {host} to any proto udp` "
            f"or an nftables accept for udp sport {port}); also check that RDT is enabled on the sensor",
        )
    if m.http is Reachability.REFUSED:
        return Finding(
            Severity.PROBLEM, "no_answer",
            f"{host} refuses tcp/{http_port} and sends no RDT data: probably not the sensor",
            f"{address_fix}; if the web port was changed, pass it with --http-port",
        )
    return Finding(Severity.PROBLEM, "no_answer",
                   f"no answer from {host}: HTTP {m.http.value}, no RDT data in {m.listen_s:.1f} s", address_fix)


def _status_findings(m: SensorMeasurement) -> list[Finding]:
    word = m.status_or
    if not word:
        return []
    findings = []
    names = ", ".join(status_names(word)) or "reserved bits only"
    seen = f"status 0x{word:08x} ({names}) in {m.status_records} of {m.records} records"
    if word & _SATURATION:
        findings.append(Finding(
            Severity.PROBLEM, "saturation", f"sensing range exceeded: {seen}",
            "unload the sensor (nothing may touch the tool during the probe), check the mounting bolts, and "
            "keep contact forces inside the calibrated range; saturated samples make estimates invalid",
        ))
    errors = RdtStatus(word) & ~(_SATURATION | _STATUS_WARNINGS | RdtStatus.ANY_ERROR)
    if errors or (word & RdtStatus.ANY_ERROR and not word & _SATURATION):
        findings.append(Finding(
            Severity.PROBLEM, "sensor_error", f"the sensor reports an error: {seen}",
            "see the Axia80 manual's status table (temperature, supply voltage, broken gage, calibration); "
            "power-cycle the sensor; if it persists, contact ATI",
        ))
    if word & _STATUS_WARNINGS:
        findings.append(Finding(
            Severity.WARNING, "status_warning", f"{seen}",
            "a latched monitor condition clears with the sensor's monitor reset (web page) or a power cycle",
        ))
    return findings


def judge_sensor(m: SensorMeasurement, expect: SensorExpectation = SensorExpectation()) -> DeviceVerdict:
    """Findings for one sensor measurement (pure)."""
    device = f"F/T sensor {m.target.host}"
    bind = m.target.bind_host
    if bind is not None and _is_loopback(bind) and not _is_loopback(m.target.host):
        return DeviceVerdict(device, (Finding(
            Severity.PROBLEM, "bind_host",
            f"the RDT socket is bound to {bind} but the sensor {m.target.host} is not on loopback",
            'set [ft_sensor] bind_host = "0.0.0.0" (or this PC\'s address on the sensor\'s network)',
        ),))
    if m.records == 0:
        return DeviceVerdict(device, (_sensor_silent(m),))
    findings: list[Finding] = []
    host, port = m.target.host, m.target.rdt_port
    if m.settings is None:
        findings.append(Finding(
            Severity.PROBLEM, "http_unreadable",
            f"RDT data arrives but the calibration could not be read over HTTP: {m.http_error}",
            f"the daemon reads cpf/cpt from http://{host}:{m.target.http_port}/netftapi2.xml at start: pass the "
            "sensor's web port (--http-port, [ft_sensor] http_port) or allow tcp to it in the firewall",
        ))
    assert m.last_arrival_s is not None
    quiet_at_end = m.listen_s - m.last_arrival_s
    if quiet_at_end > expect.stop_gap_s:
        findings.append(Finding(
            Severity.PROBLEM, "stream_taken",
            f"the stream stopped {m.last_arrival_s:.2f} s after the start command ({quiet_at_end:.2f} s quiet "
            "until the end): another RDT client took it over (the sensor streams to whoever sent the last "
            "command)",
            "stop every other RDT client (a running flexserve daemon: `sudo systemctl stop flexserve-daemon`, a "
            "ROS driver, netft tools, the ATI demo) and run the probe again; only the daemon may stream and it "
            "fans the data out over Zenoh",
        ))
    elif m.max_gap_s > expect.pause_gap_s:
        findings.append(Finding(
            Severity.WARNING, "stream_paused",
            f"the stream paused for {m.max_gap_s * 1e3:.0f} ms while it flowed",
            "another client may be sending commands to the sensor, or this PC is overloaded; "
            "use a dedicated NIC or a direct cable",
        ))
    sent = m.delivered + m.lost
    loss = m.lost / sent if sent else 0.0
    if m.lost:
        findings.append(Finding(
            Severity.PROBLEM if loss > expect.loss_problem_fraction else Severity.WARNING, "loss",
            f"{m.lost} of {sent} records lost ({100 * loss:.2f} %)",
            "UDP is dropped on the way or in this PC's receive buffer: use a direct cable or a dedicated NIC, "
            "raise net.core.rmem_max (sysctl) to at least 4 MiB, keep the robot PC lightly loaded",
        ))
    if m.out_of_order or m.duplicate:
        findings.append(Finding(
            Severity.WARNING, "reorder", f"{m.out_of_order} records out of order, {m.duplicate} duplicated",
            "a switch or a second path reorders datagrams: connect the sensor directly",
        ))
    if m.malformed:
        findings.append(Finding(
            Severity.WARNING, "malformed", f"{m.malformed} datagrams from {host}:{port} were not RDT records",
            "another device or program answers on that port; check the address",
        ))
    rate, setting = m.sensor_rate_hz, (m.settings.rdt_rate_hz if m.settings else None)
    if rate is not None:
        if setting and abs(rate - setting) > expect.rate_tolerance * setting:
            findings.append(Finding(
                Severity.PROBLEM, "rate_not_setting",
                f"the sensor streams {rate:.0f} records/s although its RDT output rate setting says {setting:g} Hz",
                "re-apply the RDT output rate on the sensor's Communication web page and power-cycle it; until "
                f"then {_rate_fix(rate, None, expect.rate_tolerance)}",
            ))
        elif abs(rate - expect.rate_hz) > expect.rate_tolerance * expect.rate_hz:
            findings.append(Finding(
                Severity.PROBLEM, "rate_setting",
                f"RDT rate {rate:.0f} Hz, the daemon expects {expect.rate_hz:g} Hz",
                f"set the RDT output rate to {expect.rate_hz:g} Hz on the sensor's Communication web page "
                f"(comm.cgi?commrdtrate&{expect.rate_hz:g}), or {_rate_fix(rate, setting, expect.rate_tolerance)}",
            ))
    findings.extend(_status_findings(m))
    if is_frozen(m):
        findings.append(Finding(
            Severity.PROBLEM, "ft_frozen",
            f"all {m.records} records carry the same wrench (noise 0 on every axis): the signal is frozen",
            "a live sensor always shows some noise: the sensor (or a simulator behind real time) repeats its last "
            "reading; power-cycle the sensor, check its status on its web page, and probe again",
        ))
    if m.ft_stalls:
        findings.append(Finding(
            Severity.WARNING, "ft_stall", f"ft_sequence did not advance in {m.ft_stalls} records",
            "the sensor repeats samples: power-cycle it; the daemon's clock fit treats repeats as stalls",
        ))
    return DeviceVerdict(device, tuple(findings))


def _classify(error: OSError) -> Reachability:
    """What a failed connect says about the far end."""
    if isinstance(error, socket.gaierror):
        return Reachability.UNRESOLVED
    if isinstance(error, ConnectionRefusedError):
        return Reachability.REFUSED
    if isinstance(error, TimeoutError):
        return Reachability.TIMEOUT
    if error.errno in (errno.EHOSTUNREACH, errno.ENETUNREACH):
        return Reachability.UNREACHABLE
    return Reachability.ERROR


def _reachability(host: str, port: int, timeout_s: float) -> Reachability:
    """How a TCP connect to host:port ends (used to explain an HTTP failure)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return Reachability.OK
    except OSError as error:
        return _classify(error)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name
        return host == "localhost"


def _bind_host_for(target: SensorTarget) -> str:
    """Local address of the RDT socket: as configured, else loopback for a loopback sensor, else any."""
    if target.bind_host is not None:
        return target.bind_host
    return "127.0.0.1" if _is_loopback(target.host) else "0.0.0.0"


@dataclass
class _Arrivals:
    """Blocks of records as the client hands them out, concatenated at the end."""

    receive_ns: list[np.ndarray] = field(default_factory=list)
    rdt_sequence: list[np.ndarray] = field(default_factory=list)
    ft_sequence: list[np.ndarray] = field(default_factory=list)
    status: list[np.ndarray] = field(default_factory=list)
    wrench: list[np.ndarray] = field(default_factory=list)

    def summary(self, t0_ns: int) -> dict[str, object]:
        if not self.receive_ns:
            return {}
        arrival_s = (np.concatenate(self.receive_ns) - t0_ns) / _NS_PER_S
        ft = np.concatenate(self.ft_sequence).astype(np.int64)
        status = np.concatenate(self.status).astype(np.uint32)
        steps = np.diff(ft) % SEQUENCE_MODULUS
        # rdt_sequence unwrapped (delivered records are in order); a restart at 1 would only shorten the fit
        sent = np.concatenate([[0], np.cumsum(np.diff(np.concatenate(self.rdt_sequence).astype(np.int64))
                                                % SEQUENCE_MODULUS)])
        wrench = np.concatenate(self.wrench)
        return {
            "wrench_mean": tuple(float(v) for v in wrench.mean(axis=0)),
            "wrench_std": tuple(float(v) for v in wrench.std(axis=0, ddof=1)) if len(wrench) > 1 else None,
            "received_rate_hz": fit_rate_hz(arrival_s, np.arange(len(arrival_s))),
            "sensor_rate_hz": fit_rate_hz(arrival_s, sent),
            "first_arrival_s": float(arrival_s[0]),
            "last_arrival_s": float(arrival_s[-1]),
            "max_gap_s": float(np.max(np.diff(arrival_s), initial=0.0)),
            "status_or": int(np.bitwise_or.reduce(status)),
            "ft_step": float(np.mean(steps)) if len(steps) else None,
        }


def measure_sensor(target: SensorTarget, listen_s: float) -> SensorMeasurement:
    """Read the settings over HTTP, then stream RDT for ``listen_s`` (sent stop and closed afterwards)."""
    settings, http_error, http = None, "", Reachability.OK
    try:
        socket.getaddrinfo(target.host, None)
    except socket.gaierror as error:
        return SensorMeasurement(target, listen_s, Reachability.UNRESOLVED, http_error=str(error))
    try:
        settings = fetch_settings(target.host, target.http_port, target.timeout_s)
    except NetFTCalibrationError as error:
        http_error = str(error)
        http = _reachability(target.host, target.http_port, target.timeout_s)
    config = NetFTClientConfig(
        host=target.host, port=target.rdt_port, http_port=target.http_port, bind_host=_bind_host_for(target),
        # without the sensor's own calibration, counts are scaled as an Axia80's; only rates and bits matter here
        calibration=settings.calibration if settings else Calibration.axia80(),
        silence_timeout_s=listen_s + 1.0, max_backoff_s=listen_s + 1.0,  # no re-start: a stolen stream stays stolen
    )
    client = NetFTClient(config)
    arrivals = _Arrivals()
    t0_ns = time.monotonic_ns()
    try:
        client.start()
    except OSError as error:
        return SensorMeasurement(target, listen_s, http, http_error, settings, udp_error=str(error))
    try:
        end_ns = t0_ns + int(listen_s * _NS_PER_S)
        while (remaining_ns := end_ns - time.monotonic_ns()) > 0:
            block = client.read_block(timeout_s=min(0.05, remaining_ns / _NS_PER_S))
            if len(block):
                arrivals.receive_ns.append(block.receive_time_ns)
                arrivals.rdt_sequence.append(block.rdt_sequence)
                arrivals.ft_sequence.append(block.ft_sequence)
                arrivals.status.append(block.status)
                arrivals.wrench.append(block.wrench_sensor)
        health = client.health()
    finally:
        client.close()
    return SensorMeasurement(
        target, listen_s, http, http_error, settings,
        records=health.records, delivered=health.delivered, lost=health.lost, out_of_order=health.out_of_order,
        duplicate=health.duplicate, malformed=health.malformed, receive_errors=health.receive_errors,
        status_records=health.status_nonzero, saturated_records=health.saturated, ft_stalls=health.ft_stalls,
        **arrivals.summary(t0_ns),  # type: ignore[arg-type]
    )


# ============================================================================== UR controller


@dataclass(frozen=True)
class RobotTarget:
    host: str = "127.0.0.1"
    port: int = 30004
    frequency_hz: float = 500.0
    variables: tuple[str, ...] = RTDEClientConfig().recipe_variables
    timeout_s: float = 2.0  # connect and each handshake reply


@dataclass(frozen=True)
class RobotExpectation:
    rate_tolerance: float = 0.1  # distinct timestamps/s against the requested frequency, relative
    stop_gap_s: float = 0.25


@dataclass(frozen=True)
class RobotMeasurement:
    """What the probe saw of one controller. Times in s after the start request was accepted."""

    target: RobotTarget
    listen_s: float
    connect: Reachability
    connect_error: str = ""
    protocol_accepted: bool | None = None
    controller_version: ControllerVersion | None = None
    not_found: tuple[str, ...] = ()  # requested names the controller answered NOT_FOUND
    handshake_error: str = ""  # a refused recipe / start, a missing reply ("" = handshake done)
    speaks_rtde: bool = True  # False: the bytes that came back are not RTDE packages at all
    stream_error: str = ""  # the link failed while streaming
    packages: int = 0
    malformed: int = 0
    distinct_timestamps: int = 0
    timestamp_regressions: int = 0
    first_arrival_s: float | None = None
    last_arrival_s: float | None = None
    robot_modes: tuple[int, ...] = ()  # distinct values, in order of appearance
    safety_modes: tuple[int, ...] = ()
    messages: tuple[str, ...] = ()  # text messages from the controller
    rate_hz: float | None = None  # distinct controller timestamps per second of host time


def _robot_unreachable(m: RobotMeasurement) -> Finding:
    host, port = m.target.host, m.target.port
    if m.connect is Reachability.REFUSED:
        return Finding(
            Severity.PROBLEM, "refused", f"{host} refuses tcp/{port}: nothing serves RTDE there",
            f"is {host} the controller (or URSim) and has it finished booting? On PolyScope 5.10+ check that "
            "RTDE is enabled in the controller's security / services settings",
        )
    return Finding(
        Severity.PROBLEM, "no_answer", f"no RTDE from {host}:{port}: {m.connect.value} ({m.connect_error})",
        f"check the address (ping {host}; the robot's IP is on the teach pendant under the network settings), "
        "the cable, and that no firewall between this PC and the robot drops tcp/30004",
    )


def _mode_findings(m: RobotMeasurement) -> list[Finding]:
    findings = []
    safety = set(m.safety_modes)
    seen = ", ".join(mode_name(SafetyMode, v) for v in m.safety_modes)
    if SafetyMode.PROTECTIVE_STOP in safety:
        findings.append(Finding(
            Severity.PROBLEM, "protective_stop", f"the robot is in a protective stop (safety mode seen: {seen})",
            "find the cause (collision, force or joint limit), then unlock the protective stop on the teach pendant",
        ))
    if stops := sorted(safety & _SAFETY_STOPS):
        findings.append(Finding(
            Severity.PROBLEM, "safety_stop", f"safety mode {', '.join(mode_name(SafetyMode, v) for v in stops)}",
            "release the emergency / safeguard stop and confirm on the teach pendant",
        ))
    if other := sorted(v for v in safety if v not in (SafetyMode.NORMAL, SafetyMode.PROTECTIVE_STOP)
                       and v not in _SAFETY_STOPS):
        findings.append(Finding(
            Severity.WARNING, "safety_mode", f"safety mode {', '.join(mode_name(SafetyMode, v) for v in other)}",
            "reduced mode / recovery limit speeds; contact tasks expect NORMAL",
        ))
    if not_running := [v for v in m.robot_modes if v != RobotMode.RUNNING]:
        findings.append(Finding(
            Severity.WARNING, "robot_not_running",
            f"robot mode {', '.join(mode_name(RobotMode, v) for v in not_running)} (estimates work, the arm does not move)",
            "power on and release the brakes on the teach pendant before contact tasks",
        ))
    return findings


def judge_robot(m: RobotMeasurement, expect: RobotExpectation = RobotExpectation()) -> DeviceVerdict:
    """Findings for one controller measurement (pure)."""
    device = f"UR controller {m.target.host}"
    if m.connect is not Reachability.OK:
        return DeviceVerdict(device, (_robot_unreachable(m),))
    findings: list[Finding] = []
    version = m.controller_version
    if not m.speaks_rtde:
        return DeviceVerdict(device, (Finding(
            Severity.PROBLEM, "not_rtde",
            f"something answers on {m.target.host}:{m.target.port} but it does not speak RTDE ({m.handshake_error})",
            "wrong address or port: that is not a UR controller (a web server or proxy answered)",
        ),))
    if m.protocol_accepted is False:
        findings.append(Finding(
            Severity.PROBLEM, "protocol", f"the controller refused RTDE protocol version {PROTOCOL_VERSION}",
            "update PolyScope (RTDE v2 needs 3.5+ / 5.x)",
        ))
    if m.not_found:
        findings.append(Finding(
            Severity.PROBLEM, "not_found",
            f"controller {version or '(version unknown)'} does not know: {', '.join(m.not_found)}",
            "update PolyScope (these outputs need a newer controller), or remove them from "
            "[robot_controller] variables if the daemon can do without",
        ))
    if m.handshake_error:
        fix = ("it accepts TCP but does not answer the RTDE handshake: wrong address or port, or a controller "
               "still booting" if m.protocol_accepted is None else
               "check the controller's messages on the pendant; retry after a controller restart")
        findings.append(Finding(Severity.PROBLEM, "handshake", f"RTDE handshake failed: {m.handshake_error}", fix))
    if version is not None and version.major < 5:
        findings.append(Finding(
            Severity.WARNING, "cb3", f"controller {version} is a CB-Series (RTDE at most 125 Hz)",
            "ask for [robot_controller] frequency_hz = 125",
        ))
    if m.protocol_accepted is False or m.handshake_error:
        return DeviceVerdict(device, tuple(findings))
    if m.packages == 0:
        findings.append(Finding(
            Severity.PROBLEM, "no_data", f"the controller accepted the recipe but sent no data in {m.listen_s:.1f} s",
            m.stream_error or "restart the controller's RTDE (reboot the controller) and retry",
        ))
        return DeviceVerdict(device, tuple(findings))
    assert m.last_arrival_s is not None
    if m.stream_error or m.listen_s - m.last_arrival_s > expect.stop_gap_s:
        findings.append(Finding(
            Severity.PROBLEM, "data_stopped",
            f"data stopped {m.last_arrival_s:.2f} s after start{': ' + m.stream_error if m.stream_error else ''}",
            "the controller dropped the link: check the network (direct cable) and the controller log",
        ))
    rate = m.rate_hz
    if rate is not None and abs(rate - m.target.frequency_hz) > expect.rate_tolerance * m.target.frequency_hz:
        findings.append(Finding(
            Severity.PROBLEM, "rate",
            f"{rate:.0f} distinct samples/s, asked for {m.target.frequency_hz:g} Hz",
            "a CB-Series controller gives 125 Hz at most; otherwise the controller skips packages under load "
            "or the network delays them: use a direct cable and a lightly loaded robot PC",
        ))
    if m.timestamp_regressions or m.malformed:
        findings.append(Finding(
            Severity.WARNING, "bad_packages",
            f"{m.malformed} malformed packages, {m.timestamp_regressions} timestamp regressions",
            "another device answers on that port, or the controller restarted during the probe",
        ))
    findings.extend(_mode_findings(m))
    return DeviceVerdict(device, tuple(findings))


def _distinct_in_order(values: np.ndarray) -> tuple[int, ...]:
    _, first = np.unique(values, return_index=True)
    return tuple(int(values[i]) for i in sorted(first))


def measure_robot(target: RobotTarget, listen_s: float) -> RobotMeasurement:
    """Handshake, stream ``listen_s`` seconds, pause, close. NOT_FOUND names are reported and the
    probe goes on with the variables the controller knows (for rate and modes)."""
    try:
        connection = RTDEConnection(target.host, target.port, target.timeout_s, target.timeout_s)
    except OSError as error:
        return RobotMeasurement(target, listen_s, _classify(error), connect_error=str(error) or type(error).__name__)
    facts: dict[str, object] = {}
    try:
        _handshake_and_stream(connection, target, listen_s, facts)
    finally:
        connection.close()
    return RobotMeasurement(target, listen_s, Reachability.OK, **facts)  # type: ignore[arg-type]


def _handshake_and_stream(connection: RTDEConnection, target: RobotTarget, listen_s: float,
                          facts: dict[str, object]) -> None:
    """Fill ``facts`` (RobotMeasurement fields) step by step, so a failure keeps what was learnt."""
    try:
        facts["protocol_accepted"] = connection.negotiate_protocol_version(PROTOCOL_VERSION)
        if not facts["protocol_accepted"]:
            return
        facts["controller_version"] = connection.get_controller_version()
        names = target.variables
        try:
            recipe = connection.setup_outputs(names, target.frequency_hz)
        except RTDEVariableNotFound as error:
            facts["not_found"] = error.names
            names = tuple(n for n in names if n not in error.names)
            recipe = connection.setup_outputs(names, target.frequency_hz)
        connection.start()
    except RTDEFramingError as error:
        facts.update(speaks_rtde=False, handshake_error=f"{type(error).__name__}: {error}")
        return
    except (OSError, RTDEError, ValueError) as error:
        facts["handshake_error"] = f"{type(error).__name__}: {error}"
        return
    payloads: list[bytes] = []
    arrivals: list[int] = []
    messages: list[str] = []
    malformed = 0
    t0_ns = time.monotonic_ns()
    end_ns = t0_ns + int(listen_s * _NS_PER_S)
    try:
        while (remaining_ns := end_ns - time.monotonic_ns()) > 0:
            for received_ns, package in connection.read(min(0.05, remaining_ns / _NS_PER_S)):
                if package.type == PackageType.DATA_PACKAGE:
                    try:
                        recipe.check_payload(package.payload)
                    except RTDEMalformedPackage:
                        malformed += 1
                        continue
                    payloads.append(package.payload)
                    arrivals.append(received_ns)
                elif package.type == PackageType.TEXT_MESSAGE:
                    try:
                        messages.append(decode_text_message(package.payload).message)
                    except RTDEMalformedPackage:
                        malformed += 1
        try:
            connection.pause()
        except (OSError, RTDEError):
            pass  # closing the socket ends the stream as well
    except (OSError, RTDEError) as error:
        facts["stream_error"] = f"{type(error).__name__}: {error}"
    facts.update(packages=len(payloads), malformed=malformed, messages=tuple(messages))
    if not payloads:
        return
    values = recipe.unpack_block(payloads)
    timestamps = values["timestamp"]
    arrival_s = (np.asarray(arrivals, dtype=np.int64) - t0_ns) / _NS_PER_S
    new = np.concatenate([[True], timestamps[1:] != timestamps[:-1]])
    facts.update(
        distinct_timestamps=int(np.count_nonzero(new)),
        rate_hz=fit_rate_hz(arrival_s[new], np.arange(np.count_nonzero(new))),
        timestamp_regressions=int(np.count_nonzero(np.diff(timestamps) < 0)),
        first_arrival_s=float(arrival_s[0]),
        last_arrival_s=float(arrival_s[-1]),
    )
    for name, key in (("robot_mode", "robot_modes"), ("safety_mode", "safety_modes")):
        if name in values:
            facts[key] = _distinct_in_order(values[name])


# ================================================================================= the report


def _fmt_rate(rate: float | None) -> str:
    return "n/a" if rate is None else f"{rate:.1f} Hz"


def sensor_lines(m: SensorMeasurement) -> list[str]:
    t = m.target
    lines = [f"F/T sensor {t.host} (RDT udp/{t.rdt_port}, web tcp/{t.http_port})"]
    if m.settings is not None:
        s, cal = m.settings, m.settings.calibration
        rate = f"{s.rdt_rate_hz:g} Hz" if s.rdt_rate_hz else "rate not reported"
        buffer = f", buffer {s.rdt_buffer_size}" if s.rdt_buffer_size else ""
        lines += [
            f"  product      {s.product_name or '(not reported)'}",
            (f"  calibration  {cal.counts_per_force:.10g} counts/{cal.force_unit}, "
             f"{cal.counts_per_torque:.10g} counts/{cal.torque_unit}"),
            f"  RDT setting  {rate}{buffer}",
        ]
    else:
        lines.append(f"  web server   {m.http.value}")
    lines.append(
        f"  streamed     {m.listen_s:.2f} s: {m.records} records, received {_fmt_rate(m.received_rate_hz)}, "
        f"sensor sent {_fmt_rate(m.sensor_rate_hz)}"
    )
    lines.append(f"  integrity    lost {m.lost}, out of order {m.out_of_order}, duplicate {m.duplicate}, "
                 f"malformed {m.malformed}, ICMP/receive errors {m.receive_errors}")
    if m.ft_step is not None:
        lines.append(f"  ft_sequence  +{m.ft_step:.3f} per record (internal rate / output rate)")
    if m.wrench_mean is not None:
        assumed = "" if m.settings else " (counts scaled as an Axia80: calibration not read)"
        lines.append("  at rest      F = (" + ", ".join(f"{v:+.3f}" for v in m.wrench_mean[:3]) + ") N, T = ("
                     + ", ".join(f"{v:+.4f}" for v in m.wrench_mean[3:]) + f") N m{assumed}")
    if m.wrench_std is not None:
        use = ("FROZEN: identical records, see the verdict" if is_frozen(m)
               else "for [estimation] force_noise_std_N / torque_noise_std_Nm")
        lines.append("  noise (1 sd) F " + "/".join(f"{v:.4f}" for v in m.wrench_std[:3]) + " N, T "
                     + "/".join(f"{v:.5f}" for v in m.wrench_std[3:]) + f" N m  ({use})")
    if m.records:
        names = ", ".join(status_names(m.status_or)) or "healthy"
        lines.append(f"  status       0x{m.status_or:08x} ({names})")
    return lines


def robot_lines(m: RobotMeasurement) -> list[str]:
    t = m.target
    lines = [f"UR controller {t.host} (RTDE tcp/{t.port})"]
    if m.connect is not Reachability.OK:
        lines.append(f"  connection   {m.connect.value}")
        return lines
    answer = {True: "accepted", False: "refused", None: "no valid answer"}[m.protocol_accepted]
    lines.append(f"  protocol     v{PROTOCOL_VERSION} {answer}")
    if m.controller_version is not None:
        lines.append(f"  controller   {m.controller_version}")
    missing = f", NOT_FOUND: {', '.join(m.not_found)}" if m.not_found else ", all known"
    lines.append(f"  variables    {len(t.variables)} requested{missing}")
    lines.append(f"  stream       {m.packages} packages, {_fmt_rate(m.rate_hz)} distinct timestamps "
                 f"(asked {t.frequency_hz:g} Hz)")
    if m.robot_modes or m.safety_modes:
        lines.append(f"  modes        robot {', '.join(mode_name(RobotMode, v) for v in m.robot_modes) or '?'}, "
                     f"safety {', '.join(mode_name(SafetyMode, v) for v in m.safety_modes) or '?'}")
    for message in m.messages[-3:]:
        lines.append(f"  message      {message}")
    return lines


def verdict_lines(verdict: DeviceVerdict) -> list[str]:
    lines = [f"  VERDICT      {'OK' if verdict.ok else 'PROBLEM'}"]
    for finding in sorted(verdict.findings, key=lambda f: -f.severity):
        lines.append(f"   - {finding.severity.name}: {finding.what}")
        lines.append(f"     fix: {finding.fix}")
    return lines


# ==================================================================================== the CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path,
                        help="daemon config (flexserve.toml) whose addresses, ports and rates are checked "
                             "(default: the shipped one, as `flexserve run` reads it)")
    parser.add_argument("--ft-host", help="sensor address (default: config, else 127.0.0.1)")
    parser.add_argument("--ft-port", type=int, help="sensor RDT port (default 49152)")
    parser.add_argument("--http-port", type=int, help="sensor web port (default 80)")
    parser.add_argument("--robot-host", help="controller address (default: config, else 127.0.0.1)")
    parser.add_argument("--rtde-port", type=int, help="controller RTDE port (default 30004)")
    parser.add_argument("--duration", type=float, default=1.0, help="seconds of streaming per device (default 1)")
    parser.add_argument("--ft-rate", type=float, help="RDT rate the daemon expects [Hz] (default: config, else 7812)")
    parser.add_argument("--rtde-frequency", type=float, help="RTDE frequency to ask for [Hz] (default: config, else 500)")
    parser.add_argument("--timeout", type=float, default=2.0, help="connect / HTTP timeout [s] (default 2)")
    parser.add_argument("--only", choices=("sensor", "robot"), help="probe one device only")


def _targets(args: argparse.Namespace) -> tuple[SensorTarget, SensorExpectation, RobotTarget]:
    """Defaults from the daemon's config (``--config``, else the shipped one), then the flags.

    The flags go through the clients' own config classes, so a bad port or frequency is refused
    (ValueError naming it) exactly as the daemon would refuse it.
    """
    from flexserve.daemon.config import (  # here, not at the top: the daemon pulls in the estimators
        DEFAULT_CONFIG,
        load_config,
    )

    daemon = load_config(DEFAULT_CONFIG if args.config is None else args.config)
    ft, robot, ft_rate = daemon.ft_sensor, daemon.robot_controller, daemon.estimation.sensor_rate_hz
    flags = {"host": args.ft_host, "port": args.ft_port, "http_port": args.http_port}
    ft = replace(ft, **{k: v for k, v in flags.items() if v is not None})
    flags = {"host": args.robot_host, "port": args.rtde_port, "frequency_hz": args.rtde_frequency}
    robot = replace(robot, **{k: v for k, v in flags.items() if v is not None})
    return (
        # the config's bind address goes with the config's sensor address; --ft-host picks its own
        SensorTarget(ft.host, ft.port, ft.http_port, args.timeout, ft.bind_host if args.ft_host is None else None),
        SensorExpectation(rate_hz=ft_rate if args.ft_rate is None else args.ft_rate),
        RobotTarget(robot.host, robot.port, robot.frequency_hz, robot.recipe_variables, args.timeout),
    )


def run(args: argparse.Namespace) -> int:
    """Probe, print the report; 0 only if every probed device is OK, 1 otherwise, 2 on bad arguments."""
    if not 0.1 <= args.duration <= 60:
        print("flexserve probe: --duration must be in [0.1, 60] s", file=sys.stderr)
        return 2
    try:
        sensor_target, expectation, robot_target = _targets(args)
    except ValueError as error:  # ConfigError is a ValueError; so is a bad port in a client config
        print(f"flexserve probe: {error}", file=sys.stderr)
        return 2
    verdicts = []
    if args.only != "robot":
        measurement = measure_sensor(sensor_target, args.duration)
        verdicts.append(judge_sensor(measurement, expectation))
        print("\n".join(sensor_lines(measurement) + verdict_lines(verdicts[-1])), flush=True)
    if args.only != "sensor":
        robot = measure_robot(robot_target, args.duration)
        verdicts.append(judge_robot(robot))
        print("\n".join(robot_lines(robot) + verdict_lines(verdicts[-1])), flush=True)
    bad = [v.device for v in verdicts if not v.ok]
    print(f"RESULT: {'all OK' if not bad else 'PROBLEM with ' + ' and '.join(bad)}", flush=True)
    return 0 if not bad else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="flexserve probe", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
