"""The estimator daemon: devices → time alignment → estimation pipeline → Zenoh, plus status and commands.

One thread does all the work (the pipeline is not thread-safe and needs none): it takes whatever
F/T records have arrived as one block (a few ms), aligns the robot state to their times, runs the
pipeline and publishes. The device clients read their sockets in their own threads; Zenoh's
queryable callbacks only hand commands to this loop and wait for its answer.

Quality of service, per key (all on loopback peer-to-peer or through a router):
* ``wrench/raw`` (~490 batches/s, binary): CongestionControl.DROP, Priority.DATA_LOW — a slow
  recorder or network must never block the estimator; drops there show up as sequence gaps.
* ``estimate`` (one batch per block): DROP, Priority.INTERACTIVE_HIGH, express (no batching delay).
* ``robot/state``, ``reference/normal``: DROP, Priority.DATA.
* ``status`` (5 Hz): DROP, Priority.DATA_HIGH. Nothing the daemon publishes can stall it.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import zenoh

from flexserve.bus.client import Bus, command_request
from flexserve.bus.schema import (
    STATUS_FLAGS,
    CommandReply,
    ConfigSnapshot,
    Estimate,
    Gains,
    ReferenceNormal,
    RobotState,
    Status,
    WrenchBatch,
    decode,
)
from flexserve.bus import messages
from flexserve.daemon import device_messages
from flexserve.daemon.config import DaemonConfig, config_snapshot
from flexserve.daemon.control_link import ControlLink
from flexserve.daemon.design_cache import DesignCache
from flexserve.core.step import EstimationStep, StepOutput
from flexserve.core.timesync import ControllerClock, RdtClock, hold_increasing
from flexserve.devices.netft import NetFTClient, WrenchBlock
from flexserve.devices.rdt import RdtStatus, is_saturated
from flexserve.devices.rtde import RTDEClient
from flexserve.ros2.node import Ros2Node  # ros2

COMMAND_TIMEOUT_S = 1.5
READ_TIMEOUT_S = 0.01  # longest wait for F/T records before housekeeping runs anyway
SENSOR_RETRY_S = 1.0
NOTE_LIFETIME_S = 10.0  # how long an event stays in the status notes
RATE_WINDOW_S = 1.0  # rates on the status key are counted over this long (a status period is bursty)
LATENCY_WINDOW = 2500  # blocks whose latency the p50/p99 on the status key are taken over (~5 s)
LOOP_ERROR_PAUSE_S = 0.01  # after an unexpected error in the loop: a short pause, then the next iteration
FROZEN_MIN_SAMPLES = 50  # this many bit-identical readings in a row (6 ms at 7812 Hz) = a frozen signal
# Status bits that mean the sensor reports a fault (not saturation, which is its own flag).
SENSOR_ERROR_BITS = int(RdtStatus.ANY_ERROR | RdtStatus.BROKEN_GAGE | RdtStatus.CALIBRATION_CHECKSUM
                        | RdtStatus.MONITOR_CONDITION_LATCHED | RdtStatus.SUPPLY_VOLTAGE)


@dataclass
class Command:
    """A queryable call handed to the daemon loop; ``reply`` is set before ``done``."""

    name: str
    payload: bytes | None
    done: threading.Event = field(default_factory=threading.Event)
    reply: CommandReply | None = None


class PeriodStats:
    """What the status message reports about the last status period (reset after each)."""

    def __init__(self) -> None:
        self.ft_samples = 0
        self.robot_samples = 0
        self.estimates = 0
        self.valid_estimates = 0
        self.status_or = 0
        self.status_and = ~0
        self.saturated = False
        self.frozen = False  # FROZEN_MIN_SAMPLES identical readings in a row were seen
        self.loop_errors = 0


class RateWindow:
    """Events per second over the last ``window_s`` (a sliding count, robust to bursty arrival).

    The count runs up to the newest :meth:`add`, so the span does too: the loop adds a block's
    events a little before it publishes the status that asks for the rate, and events that arrived
    meanwhile are not counted yet. Measuring the span up to *now* read ~0.1 % low at rest and
    0.5 % low on a busy machine. Only after ``hold_s`` without an add (a stalled stream, not a
    loop that has not come round yet) does the span run on to now, so the rate falls towards 0.
    """

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        self.window_s = window_s
        self.hold_s = 0.1 * window_s
        self._marks: deque[tuple[float, int]] = deque()
        self._total = 0

    def add(self, count: int, now_s: float) -> None:
        self._total += count
        self._marks.append((now_s, self._total))
        while len(self._marks) > 2 and now_s - self._marks[1][0] >= self.window_s:
            self._marks.popleft()

    def rate_hz(self, now_s: float) -> float:
        if not self._marks:
            return 0.0
        t0, total0 = self._marks[0]
        newest = self._marks[-1][0]
        span = max((newest if now_s - newest <= self.hold_s else now_s) - t0, 1e-9)
        return (self._total - total0) / span if span >= 0.5 * self.window_s else (self._total - total0) / self.window_s


class Daemon:
    """``flexserve run``: build it from a validated :class:`DaemonConfig`, then :meth:`run` until ``stop`` is set."""

    def __init__(self, config: DaemonConfig) -> None:
        self.config = config
        self.robot_id = config.robot.id
        self.step = EstimationStep(config.step_config(), DesignCache())  # after the device clocks; replay runs the same
        self.pipeline = self.step.pipeline
        self.rdt_clock = RdtClock(config.ft_sensor.internal_rate_hz)  # ft_sequence ticks, not records
        self.controller_clock = ControllerClock()
        self.commands: queue.Queue[Command] = queue.Queue()
        self.started_mono = time.monotonic()
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self.period = PeriodStats()
        self.rates = {name: RateWindow() for name in ("ft", "robot", "estimates")}
        self.latency_s: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.loop_errors = 0  # unexpected exceptions in the loop since start (each counted, noted once per kind)
        self._last_loop_error = ""
        self.notes: deque[tuple[float, str]] = deque(maxlen=8)  # (monotonic time, text), see _note
        self.ft: NetFTClient | None = None
        self._ft_starting: threading.Thread | None = None  # the sensor's start-up, off the loop
        self._pending_ft: NetFTClient | None = None  # a client that start-up thread started
        self._ft_start_error = ""
        self._last_wrench: np.ndarray | None = None  # the newest reading, for the frozen-signal check
        self._identical_run = 0
        self._contact_now = False  # the newest estimate is in contact (the tare guard)
        self.control = ControlLink(config.control, self.pipeline.model.buckling_load_N()) if config.control.enabled else None
        rtde_config = config.robot_controller
        if self.control is not None:  # the command path: an input recipe on the same connection
            rtde_config = dataclasses.replace(rtde_config, input_variables=self.control.input_variables)
        self.rtde = RTDEClient(rtde_config)
        self._tare_command: Command | None = None  # a cmd/tare waiting for the tare to finish
        self._next_status = 0.0
        self._next_sensor_try = 0.0
        self._ft_stale = True
        self._robot_stale = True
        self.published_estimates = 0  # total, for tests and benchmarks
        self._last_sample_ns = np.iinfo(np.int64).min // 2
        self.clock_corrections = 0  # F/T sample times moved forward to stay increasing
        self.ros2: Ros2Node | None = None  # ros2: made in _declare when [ros2] enabled
        self._rate_mismatch = ""  # the sensor's reported RDT rate disagrees with the configuration
        self._previous_health = (None, None)  # device counters at the last status, to flag what is new

    # --- lifecycle ------------------------------------------------------------------------------
    def prepare(self, stop: threading.Event | None = None) -> None:
        """Slow start-up work before the devices stream (the UIO's designs over the configured p range);
        returns early once ``stop`` is set, so a SIGTERM during start-up is honoured at once."""
        self.step.prepare(stop)

    def run(self, stop: threading.Event, bus: Bus | None = None, ready: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set; opens its own Zenoh session unless ``bus`` is given."""
        own_bus = bus is None
        bus = bus if bus is not None else Bus(self.config.zenoh_config_path())
        try:
            self._declare(bus)
            self.rtde.start()
            if self.control is not None:
                self.control.start(self.rtde.send_inputs)
            if ready is not None:
                ready.set()
            while not stop.is_set():
                try:
                    self._step()
                except Exception as error:  # noqa: BLE001 - counted, flagged and noted; the loop must not die
                    self._loop_failed(error)
                    stop.wait(LOOP_ERROR_PAUSE_S)
        finally:
            if self.ros2 is not None:  # ros2
                self.ros2.close()  # ros2
            if self.control is not None:
                self.control.close(self.rtde.send_inputs)
            if self.ft is not None:
                self.ft.close()  # sends the RDT stop command
            self.rtde.close()
            if own_bus:
                bus.close()

    def _loop_failed(self, error: Exception) -> None:
        self.loop_errors += 1
        self.period.loop_errors += 1
        kind = f"{type(error).__name__}: {error}"
        if kind != self._last_loop_error:  # one note per kind, not one per window; Status.loop_errors counts all
            self._note(f"loop error #{self.loop_errors}: {kind}")
            self._last_loop_error = kind
        try:
            if time.monotonic() >= self._next_status:
                self._publish_status()  # the status goes on even while every step fails
        except Exception:  # noqa: BLE001 - a failing status must not stop the loop either
            pass

    def _declare(self, bus: Bus) -> None:
        rid = self.robot_id
        drop = zenoh.CongestionControl.DROP
        self.pub_wrench = bus.publisher(rid, WrenchBatch, congestion_control=drop, priority=zenoh.Priority.DATA_LOW)
        self.pub_estimate = bus.publisher(rid, Estimate, congestion_control=drop, priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
        self.pub_robot = bus.publisher(rid, RobotState, congestion_control=drop, priority=zenoh.Priority.DATA)
        self.pub_reference = bus.publisher(rid, ReferenceNormal, congestion_control=drop, priority=zenoh.Priority.DATA)
        self.pub_status = bus.publisher(rid, Status, congestion_control=drop, priority=zenoh.Priority.DATA_HIGH)
        for name in ("tare", "reset", "gains", "control"):
            bus.serve_command(rid, name, lambda payload, name=name: self._submit(name, payload))
        bus.serve(rid, "config", lambda _payload: ConfigSnapshot(robot_id=rid, stamp_ns=time.time_ns(), config=config_snapshot(self.config)))
        bus.declare_alive(rid)
        if self.config.ros2.enabled:  # ros2
            self.ros2 = Ros2Node(bus.session, self.config.ros2, rid, self.step, self._trigger)  # ros2

    def _trigger(self, name: str) -> tuple[bool, str]:  # ros2: a std_srvs/Trigger service runs the same command
        command = {"tare": "tare", "reset_normal": "reset"}[name]  # ros2: the explicit request, no force
        reply = self._submit(command, command_request(command))  # ros2
        return reply.ok, reply.message  # ros2

    # --- commands (called on zenoh's threads) ------------------------------------------------------
    def _submit(self, name: str, payload: bytes | None) -> CommandReply:
        command = Command(name, payload)
        self.commands.put(command)
        if not command.done.wait(COMMAND_TIMEOUT_S):
            return self._reply(False, f"{name}: the daemon did not answer within {COMMAND_TIMEOUT_S} s")
        assert command.reply is not None
        return command.reply

    def _note(self, text: str) -> None:
        """An event worth telling on the status key (for NOTE_LIFETIME_S)."""
        self.notes.append((time.monotonic(), text))

    def _reply(self, ok: bool, text: str) -> CommandReply:
        return CommandReply(robot_id=self.robot_id, stamp_ns=time.time_ns(), ok=ok, message=text)

    def _handle_commands(self) -> None:
        while True:
            try:
                command = self.commands.get_nowait()
            except queue.Empty:
                return
            try:
                self._handle(command)
            except Exception as error:  # noqa: BLE001 - a bad command is answered, never fatal
                self._finish(command, False, f"{command.name}: {error}")

    def _handle(self, command: Command) -> None:
        self._note(f"command {command.name} received")
        if command.name in EXPLICIT_COMMANDS:
            options = command_options(command.name, command.payload)
        if command.name == "reset":
            self.pipeline.reset_normal()
            self._note("normal estimator reset")
            self._finish(command, True, "normal estimator reset; it restarts from the tool axis")
        elif command.name == "gains":
            gains = decode(command.payload or b"", Gains)
            new = dataclasses.replace(self.pipeline.normal_estimator.config, gamma1=gains.gamma1, gamma2=gains.gamma2, beta_per_s=gains.beta)
            self.pipeline.set_normal_gains(new)
            self._note(f"gains set: gamma1={gains.gamma1:g} gamma2={gains.gamma2:g} beta={gains.beta:g}")
            self._finish(command, True, f"gamma1={gains.gamma1:g}, gamma2={gains.gamma2:g}, beta={gains.beta:g} 1/s")
        elif command.name == "control":
            if self.control is None:
                self._finish(command, False, "control is disabled ([control] enabled = false)")
            else:
                self.control.rearm()
                self._note("controller re-armed")
                self._finish(command, True, "controller re-armed")
        elif command.name == "tare":
            if self.step.taring:
                self._finish(command, False, "tare: already in progress")
            elif self._contact_now and not options.get("force", False):
                self._finish(command, False, "tare refused: the tool is in contact (the contact force would become the "
                                             'bias); lift it off, or add "force": true to the payload to tare anyway')
            else:
                self.step.start_tare()
                self._tare_command = command  # answered when the tare is done
        else:
            self._finish(command, False, f"unknown command {command.name!r}")

    def _finish(self, command: Command, ok: bool, text: str) -> None:
        self._note(f"command {command.name}: {'done' if ok else 'refused'}: {text}")
        command.reply = self._reply(ok, text)
        command.done.set()

    # --- the loop ---------------------------------------------------------------------------------
    def _wall(self, mono_ns: np.ndarray) -> np.ndarray:
        return np.asarray(mono_ns, dtype=np.int64) + self.wall_offset_ns

    def _step(self) -> None:
        """One loop iteration: wait for an estimation window of F/T samples, take the robot states
        that came meanwhile (one RobotState message for all of them: every put costs the bus about
        the same), estimate, then publish: the estimate first, the raw streams after it."""
        self._handle_commands()
        block = self._read_sensor()
        robot = self._read_robot()
        if block is not None and len(block):
            self._process(block, robot)
        elif robot is not None:
            self.pub_robot.put(robot)
        if time.monotonic() >= self._next_status:
            self._publish_status()

    def _read_sensor(self) -> WrenchBlock | None:
        if self.ft is None:
            self._start_sensor()
            time.sleep(READ_TIMEOUT_S)
            return None
        # wake once per estimation window, right when it closes (the raw batch goes out with it)
        return self.ft.read_block(READ_TIMEOUT_S, min_records=self.pipeline.samples_until_next_estimate())

    def _start_sensor(self) -> None:
        """Start the F/T client in a thread of its own (its calibration fetch may take seconds), retrying
        every SENSOR_RETRY_S: the loop keeps serving commands and status meanwhile."""
        starting = self._ft_starting
        if starting is not None:
            if starting.is_alive():
                return
            self._ft_starting = None
            if self._pending_ft is not None:
                self.ft, self._pending_ft = self._pending_ft, None
                self._ft_start_error = ""
                self._rate_mismatch = sensor_rate_note(self.ft.settings.rdt_rate_hz, self.config.estimation.sensor_rate_hz)
                return
        if time.monotonic() < self._next_sensor_try:
            return
        self._next_sensor_try = time.monotonic() + SENSOR_RETRY_S

        def start() -> None:
            client = NetFTClient(self.config.ft_sensor)
            try:
                client.start()
            except Exception as error:  # noqa: BLE001 - unreachable sensor, bad calibration: retry, say why
                self._ft_start_error = f"F/T sensor not started: {error}"
                return
            self._pending_ft = client

        self._pending_ft = None
        self._ft_starting = threading.Thread(target=start, name="netft-start", daemon=True)
        self._ft_starting.start()

    def _read_robot(self) -> RobotState | None:
        """Give the step every robot state received since the last iteration; their message."""
        block = self.rtde.drain()
        if not len(block):
            return None
        receive_ns = self._wall(block.host_monotonic_ns)
        sample_ns = self.controller_clock.update(block.timestamp_s, receive_ns)
        self.step.add_robot_states(sample_ns, block.tcp_pose, block.tcp_speed)
        self.period.robot_samples += len(block)
        self.rates["robot"].add(len(block), time.monotonic())
        return device_messages.robot_state(self.robot_id, time.time_ns(), block, receive_ns, sample_ns)

    def _process(self, block: WrenchBlock, robot: RobotState | None) -> None:
        receive_ns = self._wall(block.receive_time_ns)
        # sample times at least half a period apart, even where the clock's fit moved back
        fitted_ns = self.rdt_clock.update(block.ft_sequence, receive_ns)
        sample_ns = hold_increasing(fitted_ns, self._last_sample_ns, int(0.5e9 / self.config.estimation.sensor_rate_hz))
        self.clock_corrections += int(np.count_nonzero(sample_ns != fitted_ns))
        self._last_sample_ns = int(sample_ns[-1])
        try:
            self._estimate(block, receive_ns, sample_ns)
        finally:  # the raw streams go out after the estimate, and even when estimating failed
            if self.config.publish.raw_wrench:
                self.pub_wrench.put(device_messages.wrench_batch(self.robot_id, time.time_ns(), block, receive_ns, sample_ns))
            if robot is not None:
                self.pub_robot.put(robot)

    def _estimate(self, block: WrenchBlock, receive_ns: np.ndarray, sample_ns: np.ndarray) -> None:
        self.period.ft_samples += len(block)
        self.rates["ft"].add(len(block), time.monotonic())
        self.period.status_or |= int(np.bitwise_or.reduce(block.status))
        self.period.status_and &= int(np.bitwise_and.reduce(block.status))
        saturated = is_saturated(block.status)
        self.period.saturated |= bool(saturated.any())
        self._check_frozen(block.wrench_sensor)
        result = self.step.process(sample_ns, block.wrench_sensor, block.status, saturated, block.ft_sequence)
        self._robot_stale = result.robot_stale
        if result.tare is not None:
            self._note(result.tare.note)
            if result.tare.ok and self._tare_command is not None:
                self._finish(self._tare_command, True, result.tare.note)
                self._tare_command = None
        out = result.pipeline
        if out is not None and out.n_samples:
            self._publish_estimates(result, block)
        if self.ros2 is not None:  # ros2
            self.ros2.publish_block(result, sample_ns, block.wrench_sensor)  # ros2

    def _publish_estimates(self, result: StepOutput, block: WrenchBlock) -> None:
        out = result.pipeline
        estimates, reference = messages.step_messages(self.robot_id, time.time_ns(), result, self.step, self.config.mount)
        for message in estimates:
            self.pub_estimate.put(message)
        if reference is not None:
            self.pub_reference.put(reference)
        self.latency_s.append((time.monotonic_ns() - int(block.receive_time_ns[-1])) * 1e-9)
        self.published_estimates += out.n_samples
        if self.control is not None:
            # the estimate's age is how long its newest data has been in the daemon: measured from the
            # datagram's arrival, so a re-fit of the sensor clock cannot make fresh data look stale
            in_daemon_s = (time.monotonic_ns() - int(block.receive_time_ns[-1])) * 1e-9
            self.control.step(out, float(out.time_s[-1]) + in_daemon_s)
        self.period.estimates += out.n_samples
        self.rates["estimates"].add(out.n_samples, time.monotonic())
        self.period.valid_estimates += int(out.valid.sum())
        self._contact_now = bool(out.in_contact[-1])

    def _check_frozen(self, wrench: np.ndarray) -> None:
        """Track runs of bit-identical readings (a live sensor's noise never repeats for long)."""
        previous = self._last_wrench
        self._last_wrench = wrench[-1].copy()
        steps = np.any(wrench[1:] != wrench[:-1], axis=1)  # reading k+1 differs from reading k
        first = previous is None or bool(np.any(previous != wrench[0]))  # the block's first from the last one before
        if first and steps.all():  # the usual block of a live sensor
            self._identical_run = 0
            return
        changed = steps if previous is None else np.concatenate([[first], steps])
        changes = np.flatnonzero(changed)
        runs = np.diff(np.concatenate([[-1], changes, [len(changed)]])) - 1  # identical steps per segment
        runs[0] += self._identical_run  # the run carried over from earlier blocks
        self._identical_run = int(runs[-1])
        self.period.frozen |= int(runs.max()) >= FROZEN_MIN_SAMPLES

    # --- status -------------------------------------------------------------------------------------
    def _publish_status(self) -> None:
        period_s = 1.0 / self.config.publish.status_rate_hz
        now = time.monotonic()
        self._next_status = now + period_s
        p, e = self.period, self.config.estimation
        ft_health = self.ft.health() if self.ft is not None else None
        rtde = self.rtde.status()
        self._ft_stale = ft_health is None or not ft_health.connected
        latency = np.fromiter(self.latency_s, float, len(self.latency_s)) if self.latency_s else np.array([np.nan])
        latency_p50_s, latency_p99_s = np.percentile(latency, (50, 99)).tolist()
        ft_jitter_ns, rtde_jitter_ns = self.rdt_clock.jitter_ns(50, 99), self.controller_clock.jitter_ns(50, 99)
        notes = [text for at, text in self.notes if now - at < NOTE_LIFETIME_S]
        if self._ft_start_error and self.ft is None:
            notes.append(self._ft_start_error)
        if rtde.not_found:
            notes.append("The robot controller lacks the variables " + ", ".join(rtde.not_found) + ".")
        if rtde.last_error and rtde.state != "streaming":
            notes.append(f"Robot controller ({rtde.state}): {rtde.last_error}")
        if self.step.taring:
            notes.append("Taring: keep the tool free of contact.")
        if self._rate_mismatch:
            notes.append(self._rate_mismatch)
        if self.clock_corrections:
            notes.append(f"{self.clock_corrections} F/T sample times were moved forward to keep them in order "
                         "after the sensor clock was re-fitted.")
        estimator = self.pipeline.health()
        if estimator.note:
            notes.append(estimator.note)
        control_state, stop_reason = ("off", "") if self.control is None else self.control.state()
        if self.control is not None:
            notes.append(self.control.note())
        flags = self._flags(ft_health, rtde, p, control_state, tool_mismatch=estimator.tool_mismatch)
        level = "fault" if any(STATUS_FLAGS[f][0] == "fault" for f in flags) else "degraded" if flags else "ok"
        worst = next((f for f in flags if STATUS_FLAGS[f][0] == level), "")
        status = Status(
            robot_id=self.robot_id, stamp_ns=time.time_ns(), uptime_s=now - self.started_mono,
            ft_rate_hz=self.rates["ft"].rate_hz(now), ft_rate_fit_hz=self.rdt_clock.rate_hz,
            rtde_rate_hz=self.rates["robot"].rate_hz(now), estimate_rate_hz=self.rates["estimates"].rate_hz(now),
            rdt_lost=ft_health.lost if ft_health else 0, rdt_out_of_order=ft_health.out_of_order if ft_health else 0,
            rdt_duplicate=ft_health.duplicate if ft_health else 0, rdt_malformed=ft_health.malformed if ft_health else 0,
            rdt_bogus=ft_health.bogus if ft_health else 0, rdt_implausible=ft_health.implausible if ft_health else 0,
            rdt_ft_stalls=ft_health.ft_stalls if ft_health else 0, rtde_rejected=rtde.rejected, loop_errors=self.loop_errors,
            rdt_clock_resets=self.rdt_clock.resets, rtde_gaps=rtde.timestamp_gaps, rtde_reconnects=rtde.reconnects,
            rtde_clock_resets=self.controller_clock.resets,
            sensor_status_last=ft_health.last_status if ft_health else 0, sensor_status_or=p.status_or,
            saturated=p.saturated, ft_stale=self._ft_stale, robot_stale=self._robot_stale or rtde.state != "streaming",
            ft_time_offset_s=_seconds(self.rdt_clock.offset_ns), ft_jitter_p50_s=ft_jitter_ns[0] * 1e-9,
            ft_jitter_p99_s=ft_jitter_ns[1] * 1e-9, rtde_time_offset_s=_seconds(self.controller_clock.offset_ns),
            rtde_jitter_p50_s=rtde_jitter_ns[0] * 1e-9, rtde_jitter_p99_s=rtde_jitter_ns[1] * 1e-9,
            latency_p50_s=latency_p50_s, latency_p99_s=latency_p99_s,
            estimator_name=e.estimators[0], estimator_force_noise_std_N=estimator.predicted_force_std_N,
            estimator_valid_fraction=p.valid_estimates / p.estimates if p.estimates else float("nan"),
            control_active=self.control is not None and self.control.active, notes=tuple(notes),
            tare_force_noise_std_N=_nanmax(estimator.measured_noise_std[:3]),
            tare_torque_noise_std_Nm=_nanmax(estimator.measured_noise_std[3:]),
            tool_residual_ratio=estimator.tool_residual_ratio,
            flags=flags, health=level, health_reason=STATUS_FLAGS[worst][1] if worst else "All good.",
            control_state=control_state, control_stop_reason=stop_reason,
        )
        self.pub_status.put(status)
        if self.ros2 is not None:  # ros2
            self.ros2.publish_status(status)  # ros2
        self._previous_health = (ft_health, rtde)
        self.period = PeriodStats()
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()

    def _flags(self, ft_health, rtde, p: PeriodStats, control_state: str, tool_mismatch: bool) -> tuple[str, ...]:
        """What is wrong now, as STATUS_FLAGS names (most severe kinds first)."""
        before_ft, before_rtde = self._previous_health
        flags = []
        if self.ft is None:
            flags.append("ft_not_started")
        if rtde.state in ("failed",) or not self.rtde.reader_alive:  # the F/T client has no thread to die
            flags.append("reader_dead")
        if p.loop_errors:
            flags.append("loop_error")
        if ft_health is not None:
            if not ft_health.connected:
                flags.append("ft_stale")
            if ft_health.last_receive_age_s is not None and ft_health.last_receive_age_s < 0.2 and p.ft_samples == 0:
                flags.append("ft_rate_zero")
            stalls_before = before_ft.ft_stalls if before_ft is not None else 0
            if p.frozen or (p.ft_samples and ft_health.ft_stalls - stalls_before >= p.ft_samples // 2):
                flags.append("ft_frozen")
        if p.ft_samples and p.status_and & SENSOR_ERROR_BITS:
            flags.append("sensor_error")
        if self._robot_stale or rtde.state != "streaming":
            flags.append("robot_stale")
        if p.saturated:
            flags.append("saturated")
        rejected = (ft_health.bogus + ft_health.implausible + ft_health.malformed if ft_health else 0) + rtde.rejected + rtde.malformed
        rejected_before = ((before_ft.bogus + before_ft.implausible + before_ft.malformed if before_ft else 0)
                           + (before_rtde.rejected + before_rtde.malformed if before_rtde else 0))
        if rejected > rejected_before:
            flags.append("input_rejected")
        if self._rate_mismatch:
            flags.append("rate_mismatch")
        if control_state == "stopped":
            flags.append("control_stopped")
        if tool_mismatch:
            flags.append("tool_mismatch")
        order = list(STATUS_FLAGS)
        return tuple(sorted(flags, key=order.index))


EXPLICIT_COMMANDS = ("tare", "reset", "control")


def command_options(name: str, payload: bytes | None) -> dict[str, object]:
    """The JSON object a state-changing command must carry: ``{"command": "<name>"}``
    (:func:`flexserve.bus.client.command_request`); tare also takes ``"force": true`` to tare in contact.
    Anything else (an empty payload, another command's name) runs nothing."""
    try:
        options = json.loads(payload or b"")
    except (UnicodeDecodeError, json.JSONDecodeError):
        options = None
    if not isinstance(options, dict) or options.get("command") != name:
        raise ValueError(f'needs the explicit payload {{"command": "{name}"}}'
                         + (' (add "force": true to tare in contact)' if name == "tare" else ""))
    return options


def sensor_rate_note(reported_hz: float | None, configured_hz: float) -> str:
    """A status note if the sensor's RDT output rate (from its web page) is not the configured one ("" if it is or is unknown)."""
    if reported_hz is None or abs(reported_hz / configured_hz - 1.0) < 0.01:
        return ""
    return (f"the F/T sensor reports an RDT output rate of {reported_hz:g} Hz but [estimation] sensor_rate_hz = "
            f"{configured_hz:g}: estimates are mistimed; set sensor_rate_hz (or `flexserve run --ft-rate`)")


def _nanmax(values: tuple[float, ...]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return max(finite) if finite else float("nan")


def _seconds(ns: int | None) -> float:
    return float("nan") if ns is None else ns * 1e-9
