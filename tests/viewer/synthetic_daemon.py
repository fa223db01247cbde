"""A stand-in daemon for the viewer tests and benchmark: schema-correct, physically consistent messages.

The tool slides in a circle on the horizontal plane z = 0 with the nozzle pointing down; the contact
force is the normal load plus Coulomb friction against the motion, so the nozzle bends backwards.
The deflection is the beam model's static shape for that tip force, the tip and contact point follow
from the tool mount, and the sensor wrench is the static root reaction (the mount's inverse map).
The estimated normal starts tilted and converges on the true +z; ``cmd/reset`` restarts it (and is
counted, and reported in Status.notes), as the real daemon's normal estimator would.

It listens on its own loopback endpoint; the viewer under test connects to it.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Self

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from flexserve.bus.client import Bus
from flexserve.bus.schema import (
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
from flexserve.model import BeamModel, ToolMount

NORMAL_LOAD_N = 2.0
FRICTION = 0.4
CIRCLE_RADIUS_M = 0.03
CIRCLE_PERIOD_S = 4.0
NORMAL_TIME_CONSTANT_S = 4.0
INITIAL_NORMAL_TILT_RAD = 0.5
TOOL_TILT_RAD = np.deg2rad(20.0)
#: publishing period: the real daemon's loop puts everything of one 2 ms window in one burst [s]
TICK_S = 0.002
#: a stream behind by more than this skips ahead instead of publishing the backlog [s]
MAX_CATCH_UP_S = 0.1
#: TCP orientation: the flange (and so the nozzle) points down, tilted by TOOL_TILT_RAD about world x
R_WORLD_TCP = Rotation.from_rotvec([np.pi - TOOL_TILT_RAD, 0.0, 0.0]).as_matrix()
ROTVEC_WORLD_TCP = Rotation.from_matrix(R_WORLD_TCP).as_rotvec()
#: a mount other than the default, so that a viewer must take it from the config reply to draw right
MOUNT = ToolMount(sensor_to_nozzle_offset_m=(0.0, 0.0, 0.06))
CONFIG = {
    "normal": {"gamma1": 30.0, "gamma2": 20.0, "beta_per_s": 4.0},
    "reference": {"surface": "plane", "plane_point_m": [0.0, 0.0, 0.0], "plane_normal": [0.0, 0.0, 1.0]},
    "tool": {"mount": {name: list(getattr(MOUNT, name)) for name in (
        "tcp_to_sensor_rotvec", "tcp_to_sensor_offset_m", "sensor_to_nozzle_rotvec", "sensor_to_nozzle_offset_m")}},
}


@dataclass(frozen=True)
class SyntheticRates:
    """Publishing rates [Hz] (estimates carry ``samples_per_estimate`` samples each)."""

    estimate_hz: float = 100.0
    samples_per_estimate: int = 5
    robot_hz: float = 100.0
    wrench_hz: float = 50.0
    samples_per_wrench: int = 16
    status_hz: float = 5.0


class SyntheticDaemon:
    """Publishes on ``flexserve/<robot_id>/...`` from a thread until :meth:`close`; counts commands."""

    def __init__(self, robot_id: str, listen_endpoint: str, rates: SyntheticRates = SyntheticRates()):
        self.robot_id = robot_id
        self.rates = rates
        self.model = BeamModel()
        self.mount = MOUNT
        self.command_calls = {"tare": 0, "reset": 0, "gains": 0, "control": 0}
        self.last_gains: Gains | None = None
        self.published_estimates = 0
        self._normal_start_s = time.monotonic()
        self.start_ns = time.time_ns()  # sample times are start_ns + t, t the motion's time [s]
        self._stop = threading.Event()
        self._tick_states: dict[int, dict[str, np.ndarray]] = {}  # tool_state by time [ns], this tick's
        self._lock = threading.Lock()
        self.bus = Bus({"listen": {"endpoints": [listen_endpoint]}})
        try:
            self._estimate = self.bus.publisher(robot_id, Estimate)
            self._state = self.bus.publisher(robot_id, RobotState)
            # blocking, so that any wrench sample missing at the viewer was lost by the viewer
            self._wrench = self.bus.publisher(robot_id, WrenchBatch, congestion_control=zenoh.CongestionControl.BLOCK)
            self._status = self.bus.publisher(robot_id, Status)
            self._reference = self.bus.publisher(robot_id, ReferenceNormal)
            for name in self.command_calls:
                self.bus.serve_command(robot_id, name, self._handler(name))
            self.bus.serve(robot_id, "config", lambda _payload: ConfigSnapshot(
                robot_id=robot_id, stamp_ns=time.time_ns(), config=CONFIG))
            self.bus.declare_alive(robot_id)
        except BaseException:
            self.bus.close()
            raise
        self._thread = threading.Thread(target=self._run, name="synthetic-daemon", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _handler(self, name: str):
        def handle(payload: bytes | None) -> CommandReply:
            with self._lock:
                if name == "gains":
                    self.last_gains = decode(payload or b"", Gains)
                if name == "reset":
                    self._normal_start_s = time.monotonic()
                self.command_calls[name] += 1
                count = self.command_calls[name]
            return CommandReply(robot_id=self.robot_id, stamp_ns=time.time_ns(), ok=True, message=f"{name} #{count}")
        return handle

    # -- the synthetic motion ------------------------------------------------------------------
    def tool_state(self, t_s: float) -> dict[str, np.ndarray]:
        """Everything at time t: TCP pose, beam state, tip/contact, forces, in world and nozzle frames."""
        phase = 2 * np.pi * t_s / CIRCLE_PERIOD_S
        omega = 2 * np.pi / CIRCLE_PERIOD_S
        velocity = CIRCLE_RADIUS_M * omega * np.array([-np.sin(phase), np.cos(phase), 0.0])
        force_world = np.array([0.0, 0.0, NORMAL_LOAD_N]) - FRICTION * NORMAL_LOAD_N * velocity / np.linalg.norm(velocity)
        R_world_nozzle = R_WORLD_TCP @ self.mount.R_tcp_nozzle
        force_nozzle = R_world_nozzle.T @ force_world  # (-p, f_y, f_z)
        p = -force_nozzle[0]
        q = np.outer(force_nozzle[1:], self.model.static_deflection(1.0, p))  # linear in the tip force
        tip_nozzle = self.model.tip_position(q[0], q[1])
        root_world_offset = R_WORLD_TCP @ self.mount.r_tcp_nozzle_m
        contact = CIRCLE_RADIUS_M * np.array([np.cos(phase), np.sin(phase), 0.0])
        tcp = contact - root_world_offset - R_world_nozzle @ tip_nozzle
        q_m = np.array([[-force_nozzle[1], -self.model.length_m * force_nozzle[1]],
                        [-force_nozzle[2], -self.model.length_m * force_nozzle[2]]])
        force_sensor, torque_sensor = self.mount.root_to_wrench(q_m, np.array(p))
        with self._lock:
            since_reset = time.monotonic() - self._normal_start_s
        tilt = INITIAL_NORMAL_TILT_RAD * np.exp(-since_reset / NORMAL_TIME_CONSTANT_S)
        normal = np.array([np.sin(tilt) * np.cos(phase), np.sin(tilt) * np.sin(phase), np.cos(tilt)])
        return {"tcp": tcp, "q": q, "tip_nozzle": tip_nozzle, "tip_world": contact, "force_nozzle": force_nozzle,
                "force_world": force_world, "p": np.array(p), "velocity": velocity, "normal": normal,
                "wrench_sensor": np.concatenate([force_sensor, torque_sensor])}

    def _run(self) -> None:
        """One burst of puts per ``TICK_S``, as the real daemon puts everything of a loop iteration
        at once: each stream publishes the messages that fell due since the last tick, the robot
        states of one tick merged into one message (the daemon's batches). Zenoh's cost is per wake-up of its threads far more than per message, so this
        stand-in costs its host about what the daemon's publishing costs, not a wake-up per message.
        Behind by more than ``MAX_CATCH_UP_S`` (a stalled host), a stream skips ahead."""
        rates = self.rates
        start = time.monotonic() - (time.time_ns() - self.start_ns) / 1e9
        start_ns = self.start_ns
        rate = {"estimate": rates.estimate_hz, "robot": rates.robot_hz, "wrench": rates.wrench_hz, "status": rates.status_hz}
        sent = dict.fromkeys(rate, 0)  # messages published per stream; message k is due at k / rate
        rdt = 0
        while not self._stop.is_set():
            elapsed = time.monotonic() - start
            self._tick_states.clear()
            for stream, hz in rate.items():
                due = int(elapsed * hz) + 1
                sent[stream] = max(sent[stream], due - max(1, int(MAX_CATCH_UP_S * hz)))
                if due <= sent[stream]:
                    continue
                times_s = np.arange(sent[stream], due) / hz
                sent[stream] = due
                if stream == "estimate":
                    for t_s in times_s.tolist():
                        self._publish_estimate(start_ns, t_s)
                elif stream == "robot":
                    self._publish_states(times_s)
                elif stream == "wrench":
                    for t_s in times_s.tolist():
                        rdt = self._publish_wrench(start_ns, t_s, rdt)
                else:
                    self._publish_status(float(times_s[-1]))
            self._stop.wait(max(0.0, TICK_S - (time.monotonic() - start - elapsed)))

    def _state_at(self, t_s: float) -> dict[str, np.ndarray]:
        """:meth:`tool_state`, computed once per tick for a time several streams share."""
        key = round(t_s * 1e9)
        if key not in self._tick_states:
            self._tick_states[key] = self.tool_state(t_s)
        return self._tick_states[key]

    def _publish_estimate(self, start_ns: int, elapsed_s: float) -> None:
        n = self.rates.samples_per_estimate
        times = elapsed_s - (np.arange(n)[::-1]) / (n * self.rates.estimate_hz)
        states = [self._state_at(t) for t in times.tolist()]

        def stack(key: str) -> np.ndarray:
            return np.stack([state[key] for state in states])

        now = time.time_ns()
        self._estimate.put(Estimate(
            robot_id=self.robot_id, stamp_ns=now, estimator="synthetic", n_elements=self.model.params.n_elements,
            sample_stamp_ns=(start_ns + times * 1e9).astype(np.int64), ft_sequence=np.arange(n) + self.published_estimates * n,
            q=stack("q"), tip_position_nozzle=stack("tip_nozzle"), tip_position_world=stack("tip_world"),
            tip_force_nozzle=stack("force_nozzle"), tip_force_world=stack("force_world"), axial_force_N=stack("p"),
            contact_point_world=stack("tip_world"), contact_velocity_world=stack("velocity"), normal_world=stack("normal"),
            in_contact=np.ones(n, bool), valid=np.ones(n, bool), invalid_reason=np.array([""] * n),
        ))
        self._reference.put(ReferenceNormal(robot_id=self.robot_id, stamp_ns=now, surface="plane",
                                            contact_point_world=states[-1]["tip_world"], normal_world=np.array([0.0, 0.0, 1.0])))
        self.published_estimates += 1

    def _publish_states(self, times_s: np.ndarray) -> None:
        """One RobotState with a row per time in ``times_s`` (the motion's time [s])."""
        states = [self._state_at(t) for t in times_s.tolist()]
        now = time.time_ns()
        n = len(states)
        rotvec = ROTVEC_WORLD_TCP
        self._state.put(RobotState(
            robot_id=self.robot_id, stamp_ns=now, controller_timestamp_s=times_s, host_receive_ns=np.full(n, now),
            sample_stamp_ns=self.start_ns + np.round(times_s * 1e9).astype(np.int64),
            tcp_pose_base=np.stack([np.concatenate([s["tcp"], rotvec]) for s in states]),
            tcp_speed_base=np.stack([np.concatenate([s["velocity"], np.zeros(3)]) for s in states]),
            robot_mode=np.full(n, 7), safety_mode=np.full(n, 1), runtime_state=np.full(n, 2),
        ))

    def _publish_wrench(self, start_ns: int, elapsed_s: float, rdt: int) -> int:
        """One WrenchBatch of ``samples_per_wrench`` samples ending at ``elapsed_s``, all with the
        wrench of that time (so a batch's mean is the physics of its last stamp)."""
        n = self.rates.samples_per_wrench
        wrench = self._state_at(elapsed_s)["wrench_sensor"]
        stamps = (start_ns + elapsed_s * 1e9 - np.arange(n)[::-1] * 1e9 / (n * self.rates.wrench_hz)).astype(np.int64)
        sequence = (rdt + np.arange(n)).astype(np.uint32)
        self._wrench.put(WrenchBatch(
            robot_id=self.robot_id, stamp_ns=time.time_ns(), host_receive_ns=stamps, sample_stamp_ns=stamps,
            wrench_sensor=np.tile(wrench, (n, 1)), rdt_sequence=sequence, ft_sequence=sequence,
            status=np.zeros(n, np.uint32),
        ))
        return rdt + n

    def _publish_status(self, elapsed_s: float) -> None:
        with self._lock:
            resets = self.command_calls["reset"]
        rates = self.rates
        self._status.put(Status(
            robot_id=self.robot_id, stamp_ns=time.time_ns(), uptime_s=elapsed_s,
            ft_rate_hz=rates.wrench_hz * rates.samples_per_wrench, rtde_rate_hz=rates.robot_hz,
            estimate_rate_hz=rates.estimate_hz * rates.samples_per_estimate, estimator_name="synthetic",
            estimator_valid_fraction=1.0, notes=(f"normal estimator resets: {resets}",),
        ))
