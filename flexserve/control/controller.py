"""Adaptive parallel force/position controller (the paper's Fig. 3), pure and synchronous.

One step per estimate (500 Hz): the estimated contact point p_c, contact force f_c (on the tip, world)
and surface normal n (unit, out of the surface) from the estimation pipeline, the TCP pose, and a
:class:`~flexserve.control.reference.PathReference` give a TCP twist in the robot base frame, in
UR ``speedl`` convention (linear velocity [m/s], angular velocity [rad/s]):

* **force loop along n** (PI with anti-windup): e = f_d - n . f_c, the speed into the surface
  u = kp e + ki int(e) is clipped to ``max_normal_speed_m_s``; the integral only grows while u is not
  saturated in the direction of e (conditional integration) and |ki int(e)| is clamped as well;
* **path tracking tangent to n**: the shadow of p_c on the path plane follows the path at
  ``speed_m_s`` times the feed factor max(0, 1 - |e| / f_d) (no sliding before the tool presses, and
  slower while a crease or a bump drives the force off its set point) with a proportional cross-track
  correction, u_p = speed t + k_p (r - P_d p_c) (the feed slows down as k_p times the distance left
  near the path's end), lifted
  into the tangent plane of the *current* normal estimate, v_t = u_p - d (n . u_p) / (n . d); as the
  estimate moves, both directions move with it (the adaptation of Fig. 3);
* **orientation hold**: omega = k_R rotvec(R_hold R^T) keeps the tool orientation;
* **approach**: out of contact (for longer than ``contact_loss_s``) the tool moves along -n at
  ``approach_speed_m_s`` and the integral is preset so that the speed into the surface is continuous
  at the first contact (bumpless);
* **limits**: norms of linear / angular velocity, then of their change per step (acceleration);
* **stops** (latched until :meth:`ParallelForcePositionController.reset`): an invalid, stale,
  non-finite or missing estimate, |f_c| above ``force_limit_N``, the axial force above
  ``axial_limit_fraction`` of the nozzle's buckling load, or a normal estimate tilted beyond
  ``max_tilt_deg`` from the projection axis. A stop commands the zero twist at once; the robot side
  (:class:`~flexserve.sim.register_executor.RegisterExecutor`, or ``stopl`` on the UR) decelerates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.config_loader import require_positive_fields
from flexserve.control.reference import PathPoint, PathReference

__all__ = [
    "ControlCommand",
    "ControlInput",
    "ControllerConfig",
    "ControllerState",
    "ParallelForcePositionController",
    "control_inputs",
]

Mode = Literal["approach", "contact", "stopped"]


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and limits (SI units), validated (errors name the field).

    Default force gains: the loop s^2 + k kp s + k ki is critically damped (20 rad/s) on the simulated
    2e4 N/m contact and slower where the nozzle's bending adds compliance (k ~ 4e3 N/m at 40 deg).
    They are set by the loop's transport delay, not by the contact: k (kp s + ki) e^(-s tau) / s^2
    crosses over at 41 rad/s with 76 deg of phase margin, a delay margin of 32 ms, against the live
    loop's ~14 ms (closed_loop.LIVE_DELAY_CYCLES: estimation block, daemon, RTDE, the robot's cycle);
    twice these gains (40 rad/s) leave 16 ms and the live loop oscillates into the force limit. A stiffer surface needs kp and ki
    scaled by 1/k. Limits are UR-like but conservative; the axial force limit is half the buckling load.

    force_kp_m_per_N_s: proportional gain of the force loop [(m/s)/N].
    force_ki_m_per_N_s2: integral gain of the force loop [(m/s)/(N s)].
    max_normal_speed_m_s: clip of the force loop's speed along the normal [m/s].
    approach_speed_m_s: speed along -n while out of contact [m/s].
    path_gain_per_s: cross-track (and end-point) gain of the path loop [1/s].
    orientation_gain_per_s: gain of the orientation hold [1/s].
    max_speed_m_s / max_angular_speed_rad_s: norm limits of the commanded twist.
    max_acceleration_m_s2 / max_angular_acceleration_rad_s2: norm limits of its change per step.
    force_limit_N: |f_c| above this stops.
    axial_limit_fraction: axial force above this fraction of the buckling load stops (< 1).
    max_estimate_age_s: an estimate older than this (against ``now_s``), or a gap this long between
        estimates, stops.
    max_tilt_deg: a normal estimate more than this from the path's projection axis stops (the lift
        into the tangent plane divides by n . d).
    contact_loss_s: the force loop keeps running this long after the pipeline's contact flag drops
        (a flicker near the contact threshold does not restart the approach).
    path_end_tolerance_m: the path is done when the progress is this close to its end.
    rate_hz: the step rate (the estimation rate); the integral and the acceleration use 1 / rate_hz.
    """

    force_kp_m_per_N_s: float = 2.0e-3
    force_ki_m_per_N_s2: float = 2.0e-2
    max_normal_speed_m_s: float = 0.01
    approach_speed_m_s: float = 0.003
    path_gain_per_s: float = 5.0
    orientation_gain_per_s: float = 2.0
    max_speed_m_s: float = 0.05
    max_angular_speed_rad_s: float = 0.3
    max_acceleration_m_s2: float = 0.5
    max_angular_acceleration_rad_s2: float = 1.0
    force_limit_N: float = 6.0
    axial_limit_fraction: float = 0.5
    max_estimate_age_s: float = 0.05
    max_tilt_deg: float = 70.0
    contact_loss_s: float = 0.05
    path_end_tolerance_m: float = 1.0e-4
    rate_hz: float = 500.0

    def __post_init__(self) -> None:
        require_positive_fields(self)
        if not self.axial_limit_fraction < 1.0:
            raise ValueError(f"ControllerConfig.axial_limit_fraction = {self.axial_limit_fraction!r}: must be < 1 (below buckling)")
        if not self.max_tilt_deg < 90.0:
            raise ValueError(f"ControllerConfig.max_tilt_deg = {self.max_tilt_deg!r}: must be < 90")
        if self.approach_speed_m_s > self.max_normal_speed_m_s:
            raise ValueError(
                f"ControllerConfig.approach_speed_m_s = {self.approach_speed_m_s!r}: must not exceed max_normal_speed_m_s"
            )
        if self.max_normal_speed_m_s > self.max_speed_m_s:
            raise ValueError(f"ControllerConfig.max_normal_speed_m_s = {self.max_normal_speed_m_s!r}: must not exceed max_speed_m_s")


@dataclass(frozen=True)
class ControlInput:
    """One estimate, world frame (robot base): what the controller needs of a pipeline output row.

    time_s: estimate time [s] (the clock of ``now_s``). tcp_pose (6,): UR pose (m, rotation vector).
    contact_point_m (3,): p_c. contact_force_N (3,): f_c, the force of the surface on the tip.
    normal (3,): surface normal estimate (out of the surface). axial_force_N: p, compression > 0.
    in_contact / valid / invalid_reason: the pipeline's flags.
    """

    time_s: float
    tcp_pose: np.ndarray
    contact_point_m: np.ndarray
    contact_force_N: np.ndarray
    normal: np.ndarray
    axial_force_N: float
    in_contact: bool
    valid: bool = True
    invalid_reason: str = ""


def control_inputs(output: Any) -> list[ControlInput]:
    """The rows of a :class:`flexserve.core.pipeline.PipelineOutput` as controller inputs, in order."""
    axial = output.estimates[output.primary].axial_force_N
    return [
        ControlInput(
            time_s=float(output.time_s[i]),
            tcp_pose=output.tcp_pose[i],
            contact_point_m=output.contact.point_m[i],
            contact_force_N=output.contact.force_N[i],
            normal=output.normal_world[i],
            axial_force_N=float(axial[i]),
            in_contact=bool(output.in_contact[i]),
            valid=bool(output.valid[i]),
            invalid_reason=output.invalid_reason[i],
        )
        for i in range(output.n_samples)
    ]


@dataclass(frozen=True)
class ControlCommand:
    """One step's result.

    twist (6,): (vx, vy, vz [m/s], wx, wy, wz [rad/s]) in the base frame, for ``speedl``.
    active: the controller commands motion (False once stopped). mode: approach / contact / stopped.
    stop_reason: why it stopped ("" while active). normal_force_N: n . f_c measured.
    force_error_N: set point minus it (NaN out of contact). path_arc_m: progress along the path.
    cross_track_m: estimated distance of p_c's shadow from the path reference point.
    path_done: the progress reached the last waypoint.
    """

    twist: np.ndarray
    active: bool
    mode: Mode
    stop_reason: str
    normal_force_N: float
    force_error_N: float
    path_arc_m: float
    cross_track_m: float
    path_done: bool


@dataclass
class ControllerState:
    """Everything the controller remembers between steps (explicit, copyable).

    integral_N_s: integral of the force error. previous_twist (6,): the last command (acceleration
    limit). previous_time_s: time of the last estimate (gap check), None before the first.
    path_arc_m: path progress. hold_rotvec: orientation to hold, None until the first step.
    stop_reason: latched stop ("" = armed). steps_without_contact: consecutive estimates out of
    contact (starts "long ago": the first contact is approached).
    """

    integral_N_s: float = 0.0
    previous_twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    previous_time_s: float | None = None
    path_arc_m: float = 0.0
    hold_rotvec: np.ndarray | None = None
    stop_reason: str = ""
    steps_without_contact: float = float("inf")

    def copy(self) -> ControllerState:
        return ControllerState(
            self.integral_N_s, self.previous_twist.copy(), self.previous_time_s, self.path_arc_m,
            None if self.hold_rotvec is None else self.hold_rotvec.copy(), self.stop_reason, self.steps_without_contact,
        )


def _clip_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.sqrt(vector @ vector))
    return vector * (limit / norm) if norm > limit else vector


class ParallelForcePositionController:
    """Force control along the estimated normal, path tracking in its tangent plane (module docstring)."""

    def __init__(self, config: ControllerConfig, reference: PathReference, buckling_load_N: float) -> None:
        if not (np.isfinite(buckling_load_N) and buckling_load_N > 0):
            raise ValueError(f"buckling_load_N = {buckling_load_N!r}: must be a finite number > 0")
        self.config = config
        self.axial_limit_N = config.axial_limit_fraction * float(buckling_load_N)
        self._dt = 1.0 / config.rate_hz
        self._cos_max_tilt = float(np.cos(np.deg2rad(config.max_tilt_deg)))
        self._state = ControllerState()
        self.set_reference(reference)

    # --- commands ---------------------------------------------------------------------------------
    @property
    def reference(self) -> PathReference:
        return self._reference

    @property
    def state(self) -> ControllerState:
        """A copy of the current state."""
        return self._state.copy()

    def set_reference(self, reference: PathReference) -> None:
        """A new path and set point; progress restarts at the path's start."""
        cfg = self.config
        if reference.speed_m_s > cfg.max_speed_m_s:
            raise ValueError(f"PathReference.speed_m_s = {reference.speed_m_s!r}: exceeds ControllerConfig.max_speed_m_s = {cfg.max_speed_m_s!r}")
        limit = min(cfg.force_limit_N, self.axial_limit_N)
        if not reference.normal_force_N < limit:
            raise ValueError(
                f"PathReference.normal_force_N = {reference.normal_force_N!r}: must be below the force limit "
                f"{cfg.force_limit_N!r} N and the axial limit {self.axial_limit_N:.3g} N"
            )
        self._reference = reference
        self._state.path_arc_m = 0.0
        self._state.hold_rotvec = None if reference.tool_rotvec is None else np.asarray(reference.tool_rotvec, dtype=float)

    def stop(self, reason: str) -> None:
        """Latch a stop from outside (an operator, a shutdown); the next step commands zero with ``reason``."""
        if not reason:
            raise ValueError("stop: a reason is needed")
        self._state.stop_reason = reason

    def reset(self) -> None:
        """Re-arm after a stop: clear the latched reason, the integral, the last command and time.

        The path progress and the held orientation are kept (the task resumes where it stopped).
        """
        s = self._state
        s.stop_reason, s.integral_N_s, s.previous_twist, s.previous_time_s = "", 0.0, np.zeros(6), None
        s.steps_without_contact = float("inf")

    # --- one step ---------------------------------------------------------------------------------
    def step(self, estimate: ControlInput, now_s: float | None = None) -> ControlCommand:
        """The twist for one estimate; ``now_s`` (same clock as ``estimate.time_s``) enables the age check."""
        s, cfg, ref = self._state, self.config, self._reference
        reason = s.stop_reason or self._stop_reason(estimate, now_s)
        if reason:
            return self._stop(reason, estimate)
        s.previous_time_s = float(estimate.time_s)
        normal = np.asarray(estimate.normal, dtype=float)
        normal = normal / np.sqrt(normal @ normal)
        point = np.asarray(estimate.contact_point_m, dtype=float)
        normal_force = float(normal @ np.asarray(estimate.contact_force_N, dtype=float))
        s.steps_without_contact = 0 if estimate.in_contact else s.steps_without_contact + 1
        in_contact = s.steps_without_contact * self._dt <= cfg.contact_loss_s
        path = ref.locate(point, s.path_arc_m) if in_contact else ref.at(s.path_arc_m)
        cross_track = path.point_m - ref.shadow(point)

        if in_contact:
            s.path_arc_m = path.arc_m
            error = ref.normal_force_N - normal_force
            feed = max(0.0, 1.0 - abs(error) / ref.normal_force_N)
            linear = -self._force_speed(error) * normal + self._tangent_velocity(path, cross_track, normal, feed)
            mode: Mode = "contact"
        else:
            error = float("nan")
            # bumpless: at the first contact kp e + ki I starts at the approach speed (e = set point)
            preset = (cfg.approach_speed_m_s - cfg.force_kp_m_per_N_s * ref.normal_force_N) / cfg.force_ki_m_per_N_s2
            s.integral_N_s = float(np.clip(preset, -self._integral_limit, self._integral_limit))
            linear = -cfg.approach_speed_m_s * normal
            mode = "approach"

        angular = self._orientation_hold(np.asarray(estimate.tcp_pose, dtype=float)[3:])
        twist = self._limited(np.concatenate([_clip_norm(linear, cfg.max_speed_m_s), _clip_norm(angular, cfg.max_angular_speed_rad_s)]))
        s.previous_twist = twist
        return ControlCommand(
            twist=twist.copy(), active=True, mode=mode, stop_reason="", normal_force_N=normal_force,
            force_error_N=error, path_arc_m=s.path_arc_m, cross_track_m=float(np.sqrt(cross_track @ cross_track)),
            path_done=ref.length_m - s.path_arc_m <= cfg.path_end_tolerance_m,
        )

    # --- parts --------------------------------------------------------------------------------------
    @property
    def _integral_limit(self) -> float:
        return self.config.max_normal_speed_m_s / self.config.force_ki_m_per_N_s2

    def _force_speed(self, error_N: float) -> float:
        """PI with conditional integration: speed into the surface [m/s] for a force error [N]."""
        cfg, s = self.config, self._state
        raw = cfg.force_kp_m_per_N_s * error_N + cfg.force_ki_m_per_N_s2 * s.integral_N_s
        speed = min(max(raw, -cfg.max_normal_speed_m_s), cfg.max_normal_speed_m_s)
        if raw == speed or (raw > speed) != (error_N > 0):  # not saturated, or the error unwinds it
            s.integral_N_s = min(max(s.integral_N_s + error_N * self._dt, -self._integral_limit), self._integral_limit)
        return speed

    def _tangent_velocity(self, path: PathPoint, cross_track: np.ndarray, normal: np.ndarray, feed: float) -> np.ndarray:
        """Path loop in the path plane (feed speed scaled by ``feed``), lifted into the tangent plane of n."""
        cfg, ref = self.config, self._reference
        # feed along the path, slowing down exponentially over the last speed / path_gain of it (no overshoot)
        along = min(feed * ref.speed_m_s, cfg.path_gain_per_s * (ref.length_m - path.arc_m))
        planar = along * path.tangent + cfg.path_gain_per_s * cross_track
        planar = _clip_norm(planar, cfg.max_speed_m_s)
        axis = ref.axis
        return _clip_norm(planar - axis * ((normal @ planar) / (normal @ axis)), cfg.max_speed_m_s)

    def _orientation_hold(self, tcp_rotvec: np.ndarray) -> np.ndarray:
        s = self._state
        if s.hold_rotvec is None:
            s.hold_rotvec = tcp_rotvec.copy()
        error = (Rotation.from_rotvec(s.hold_rotvec) * Rotation.from_rotvec(tcp_rotvec).inv()).as_rotvec()
        return self.config.orientation_gain_per_s * error

    def _limited(self, twist: np.ndarray) -> np.ndarray:
        """Acceleration limits: the change from the last command, per step, linear and angular norms."""
        cfg, previous = self.config, self._state.previous_twist
        change = twist - previous
        return previous + np.concatenate([
            _clip_norm(change[:3], cfg.max_acceleration_m_s2 * self._dt),
            _clip_norm(change[3:], cfg.max_angular_acceleration_rad_s2 * self._dt),
        ])

    def _stop_reason(self, estimate: ControlInput, now_s: float | None) -> str:
        cfg, s = self.config, self._state
        arrays = (estimate.tcp_pose, estimate.contact_point_m, estimate.contact_force_N, estimate.normal)
        shapes_ok = [np.shape(a) for a in arrays] == [(6,), (3,), (3,), (3,)]
        if not shapes_ok or not (np.isfinite(estimate.time_s) and np.isfinite(estimate.axial_force_N)
                                 and all(np.all(np.isfinite(a)) for a in arrays)):
            return "non-finite or malformed estimate"
        normal = np.asarray(estimate.normal, dtype=float)
        if not np.linalg.norm(normal) > 0.5:
            return "normal estimate not a unit vector"
        if s.previous_time_s is not None:
            gap = estimate.time_s - s.previous_time_s
            if gap <= 0:
                return f"estimate time not increasing ({gap * 1e3:.3f} ms after the last)"
            if gap > cfg.max_estimate_age_s:
                return f"estimate gap of {gap * 1e3:.1f} ms"
        if now_s is not None and now_s - estimate.time_s > cfg.max_estimate_age_s:
            return f"stale estimate ({(now_s - estimate.time_s) * 1e3:.1f} ms old)"
        if not estimate.valid:
            return f"invalid estimate: {estimate.invalid_reason or 'no reason given'}"
        force = float(np.linalg.norm(estimate.contact_force_N))
        if force > cfg.force_limit_N:
            return f"contact force {force:.2f} N above the limit {cfg.force_limit_N:g} N"
        if estimate.axial_force_N > self.axial_limit_N:
            return f"axial force {estimate.axial_force_N:.2f} N above the limit {self.axial_limit_N:.2f} N"
        if (normal @ self._reference.axis) / np.linalg.norm(normal) < self._cos_max_tilt:
            return f"normal estimate tilted more than {cfg.max_tilt_deg:g} deg from the path's projection axis"
        return ""

    def _stop(self, reason: str, estimate: ControlInput) -> ControlCommand:
        s = self._state
        s.stop_reason, s.integral_N_s, s.previous_twist = reason, 0.0, np.zeros(6)
        if np.isfinite(estimate.time_s):
            s.previous_time_s = float(estimate.time_s)
        force = np.asarray(estimate.contact_force_N, dtype=float)
        normal = np.asarray(estimate.normal, dtype=float)
        measured = float(force @ normal) if force.shape == normal.shape == (3,) else float("nan")
        return ControlCommand(
            twist=np.zeros(6), active=False, mode="stopped", stop_reason=reason, normal_force_N=measured,
            force_error_N=float("nan"), path_arc_m=s.path_arc_m, cross_track_m=float("nan"), path_done=False,
        )
