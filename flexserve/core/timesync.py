"""Time alignment: device counters -> host wall-clock time, and the robot pose at F/T sample times.

Pure: every time comes in as an array (host wall-clock ns since the epoch, as stamped by the reader
threads); nothing here reads a clock.

Clock model (both devices)
--------------------------
A device counter x (RDT ``ft_sequence`` in ticks, RTDE ``timestamp`` in s) advances at a fixed
rate of its own, and each sample reaches the host after a non-negative, random delay::

    arrival_k = offset + period * x_k + delay_k,      delay_k >= 0

so the sample's own time (offset + period x_k) lies on the *lower envelope* of the (x, arrival)
points. :class:`SequenceClock` keeps, per bin of ``bin_s``, the sample of least delay, and fits over
the last ``window_s`` of bins the line that lies below every bin minimum and as close to them as
possible in total (the linear programme min sum(y - a - b x) s.t. y >= a + b x, whose optimum is
the lower-convex-hull edge above the mean x: Moon, Skelly & Towsley, "Estimation and removal of
clock skew from network delay measurements", INFOCOM 1999). Queueing bursts and scheduling stalls
only raise points above the envelope, so they do not bias it. Until a slope can be fitted, and
whenever the fitted rate is more than ``max_rate_error`` off the nominal one, the nominal rate is
used (the prior). If a new sample arrives *below* the line (delay < 0 is impossible: the host clock
slewed, or the device runs fast), the line is lowered at once.

The reconstructed time is the sample's time plus the *minimum* transport delay, which no passive
method can observe (a constant of tens of µs on a direct cable).

Resets and gaps: a gap (lost datagrams, a silent sensor, an RTDE reconnect) leaves the counter
consistent with the elapsed host time and is bridged by the fit. A sample whose arrival is more
than ``reset_late_s`` after, or ``reset_early_s`` before, the fitted time means the counter was
restarted (device power cycle, controller reboot) or the host clock stepped, and so does a counter
that runs backwards by more than ``reset_backward_s``: the clock starts a new epoch (``resets``
counts them) from the nominal prior. RDT ``ft_sequence`` is unsigned 32-bit and
wraps: each value is unwrapped to the one nearest the previous sample's, which is unambiguous for
steps below 2^31 ticks (3 days at 7.8 kHz).

Jitter = arrival - reconstructed time (>= 0), p50/p99 over the last ``jitter_samples`` samples.

Measured (tests/daemon/test_timesync.py, seeded synthetic truth): RDT at 7812.7 Hz true against a
7812 Hz prior, exponential delays of mean 80 µs, 4 ms bursts every 0.25 s, a 0.5 s outage and a
u32 wrap, fed in blocks of 16: reconstruction error max 3 µs and p99 1 µs after the first 0.2 s
(max 0.3 ms before, on the prior), fitted rate within 1e-9 of the truth. RTDE at 500 Hz with
20 ppm skew, exponential delays of mean 150 µs and a 6 ms reader stall every second: max 0.7 µs
after the first second. Cost: ~30 µs per ``update`` of 16 RDT samples.

Pose interpolation
------------------
:class:`PoseInterpolator` buffers RTDE TCP poses and twists (at host times from
:class:`ControllerClock`) and evaluates them at F/T sample times: position and twist linearly,
rotation by slerp (quaternions kept in one hemisphere, so each pair takes the short arc). A query up to ``max_extrapolation_s`` past the newest state (the F/T block is
usually a little newer than the last RTDE package) is extrapolated with the reported twist and
flagged ``extrapolated``; later queries, queries before the buffer and queries across a gap longer
than ``max_gap_s`` are flagged not ``valid`` (stale robot stream) instead of being guessed. A call
is vectorised over the queries (numpy quaternions, :mod:`flexserve.model.rotations`): call it once per
block with all its sample times.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.model.rotations import continuous_quaternions, quat_from_rotvec, quat_multiply, quat_slerp, rotvec_from_quat

_U32 = 2**32


@dataclass(frozen=True)
class ClockConfig:
    """Parameters of :class:`SequenceClock` (rates in counter units per second of host time).

    nominal_rate_hz   expected counter rate (the prior; e.g. 7812 ticks/s, 1.0 s/s)
    window_s          span of bins the line is fitted over [s]; longer = better slope, slower to
                      follow a host clock that NTP slews
    bin_s             one minimum-delay point is kept per bin [s]
    max_rate_error    relative deviation of the fitted rate from nominal beyond which the prior is
                      used (0.2 admits an Axia whose counter runs at 7000 Hz, the rate an older
                      manual gives, against the 7812 Hz default)
    reset_late_s      arrival later than the fit by more than this: counter restarted [s]
    reset_early_s     arrival earlier than the fit by more than this: counter restarted [s]
    reset_backward_s  counter more than this (in nominal time) behind the largest value seen:
                      restarted (UDP reordering is far shorter) [s]
    min_fit_span_s    minimum span of bins before the slope is fitted rather than taken nominal [s]
    jitter_samples    residuals kept for the jitter percentiles
    counter_bits      32: the counter is an unsigned 32-bit integer that wraps; None: no wrap
    """

    nominal_rate_hz: float
    window_s: float = 4.0
    bin_s: float = 0.05
    max_rate_error: float = 0.2
    reset_late_s: float = 1.0
    reset_early_s: float = 0.05
    reset_backward_s: float = 0.05
    min_fit_span_s: float = 0.5
    jitter_samples: int = 8192
    counter_bits: int | None = None

    def __post_init__(self) -> None:
        for name in (
            "nominal_rate_hz",
            "window_s",
            "bin_s",
            "max_rate_error",
            "reset_late_s",
            "reset_early_s",
            "reset_backward_s",
            "min_fit_span_s",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ClockConfig.{name} = {value!r}: must be a finite number > 0")
        if self.bin_s * 2 > self.window_s or self.min_fit_span_s > self.window_s:
            raise ValueError(f"ClockConfig.window_s = {self.window_s}: must be >= 2 bin_s and >= min_fit_span_s")
        if not (isinstance(self.jitter_samples, int) and self.jitter_samples >= 1):
            raise ValueError(f"ClockConfig.jitter_samples = {self.jitter_samples!r}: must be an integer >= 1")
        if self.counter_bits not in (None, 32):
            raise ValueError(f"ClockConfig.counter_bits = {self.counter_bits!r}: must be 32 or None")


def _lower_hull(x: list[float], y: list[float]) -> list[int]:
    """Indices of the lower convex hull of points sorted by x (Andrew's monotone chain); Python
    floats, since a loop over numpy scalars costs several times more."""
    hull: list[int] = []
    for k in range(len(x)):
        while len(hull) >= 2:
            i, j = hull[-2], hull[-1]
            if (x[j] - x[i]) * (y[k] - y[i]) - (y[j] - y[i]) * (x[k] - x[i]) <= 0:  # j not below i-k
                hull.pop()
            else:
                break
        hull.append(k)
    return hull


def _envelope_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Slope of the line below all points minimising the summed gap (LP, see module doc).

    The line itself is the lower-hull edge above mean(x); its intercept is min(y - slope x).
    """
    x_mean = float(np.mean(x))
    x, y = x.tolist(), y.tolist()
    hull = _lower_hull(x, y)
    for i, j in itertools.pairwise(hull):
        if x[i] <= x_mean <= x[j] and x[j] > x[i]:
            return (y[j] - y[i]) / (x[j] - x[i])
    raise ValueError("envelope fit needs points at two distinct counter values")


class SequenceClock:
    """Online map of a device counter to host time (module docstring: model, fit, resets)."""

    def __init__(self, config: ClockConfig):
        self.config = config
        self._nominal_ns = 1e9 / config.nominal_rate_hz  # host ns per counter unit
        self._bin_units = config.bin_s * config.nominal_rate_hz
        self._window_units = config.window_s * config.nominal_rate_hz
        self._backward_units = config.reset_backward_s * config.nominal_rate_hz
        self._residuals = np.zeros(config.jitter_samples)
        self.resets = 0
        self.samples = 0
        self._start_epoch(None, None)

    # ---- public state ------------------------------------------------------------------------

    @property
    def rate_hz(self) -> float:
        """Fitted counter rate [units per host second] (nominal until fitted)."""
        return 1e9 / self._slope

    @property
    def fitted(self) -> bool:
        """True once the slope comes from the data rather than the nominal prior."""
        return self._slope_fitted

    @property
    def offset_ns(self) -> int | None:
        """Host time [epoch ns] at which the (unwrapped) counter of this epoch read 0 (None before data)."""
        if self._ref_ns is None:
            return None
        return self._ref_ns + round(self._intercept - self._slope * self._x_ref)

    def jitter_ns(self, *percentiles: float) -> tuple[float, ...]:
        """Percentiles of arrival minus reconstructed time over the recent samples [ns] (NaN before
        data), one per argument: ``p50, p99 = clock.jitter_ns(50, 99)`` sorts the residuals once."""
        filled = min(self._n_residuals, len(self._residuals))
        if filled == 0:
            return (float("nan"),) * len(percentiles)
        return tuple(np.percentile(self._residuals[:filled], percentiles).tolist())

    # ---- update ------------------------------------------------------------------------------

    def update(self, counter: np.ndarray, arrival_ns: np.ndarray) -> np.ndarray:
        """Host times [epoch ns, int64] of samples with these counters, given in arrival order."""
        counter = np.asarray(counter)
        arrival_ns = np.asarray(arrival_ns, dtype=np.int64)
        if counter.shape != arrival_ns.shape or counter.ndim != 1:
            raise ValueError(f"counter {counter.shape} and arrival_ns {arrival_ns.shape} must be equal 1-D shapes")
        stamps = np.empty(len(counter), dtype=np.int64)
        start = 0
        while start < len(counter):
            start += self._update_epoch(counter[start:], arrival_ns[start:], stamps[start:])
        self.samples += len(counter)
        return stamps

    def _start_epoch(self, x_first: float | None, arrival_first: int | None) -> None:
        self._x_ref = x_first  # absolute (unwrapped) counter at the epoch start
        self._ref_ns = arrival_first
        self._x_last = x_first
        self._x_max = 0.0  # largest counter seen in this epoch, relative to _x_ref
        self._bins: deque[tuple[float, float]] = deque()  # closed bins' minimum-delay (x, y), relative
        self._open: tuple[int, float, float] | None = None  # (bin id, x, y) of the open bin
        self._slope = self._nominal_ns
        self._slope_fitted = False
        self._intercept = 0.0 if arrival_first is None else np.inf  # set by the first points
        self._n_residuals = 0

    def _unwrap(self, counter: np.ndarray) -> np.ndarray:
        """Absolute counter values (float64) continuing from the previous sample.

        Each wrapped counter is placed within ±2^31 of the previous call's last sample (a block
        never spans 2^31 ticks).
        """
        if self.config.counter_bits is None:
            return counter.astype(np.float64)
        step = (counter.astype(np.int64) - (int(self._x_last) % _U32) + _U32 // 2) % _U32 - _U32 // 2
        return self._x_last + step.astype(np.float64)

    def _update_epoch(self, counter: np.ndarray, arrival_ns: np.ndarray, out: np.ndarray) -> int:
        """Process samples up to (not including) the next reset; return how many were used."""
        if self._ref_ns is None:
            first = float(counter[0]) if self.config.counter_bits is None else float(int(counter[0]) % _U32)
            self._start_epoch(first, int(arrival_ns[0]))
        x = self._unwrap(counter) - self._x_ref
        y = (arrival_ns - self._ref_ns).astype(np.float64)
        used = len(x)
        backward = x < np.maximum(np.maximum.accumulate(x), self._x_max) - self._backward_units
        if np.isfinite(self._intercept):
            residual = y - (self._intercept + self._slope * x)
            backward |= (residual > self.config.reset_late_s * 1e9) | (residual < -self.config.reset_early_s * 1e9)
        bad = np.flatnonzero(backward)
        if bad.size:
            used = int(bad[0])
        if used:
            self._absorb(x[:used], y[:used])
            line = self._intercept + self._slope * x[:used]
            lowest = float((y[:used] - line).min())
            if lowest < 0:  # delay cannot be negative: lower the envelope now
                self._intercept += lowest
                line += lowest
            out[:used] = self._ref_ns + np.round(line).astype(np.int64)
            self._record_residuals(y[:used] - line)
            self._x_last = self._x_ref + float(x[used - 1])
            self._x_max = max(self._x_max, float(x[:used].max()))
        if used < len(x):
            self.resets += 1
            self._ref_ns = None  # the next call of _update_epoch starts a new epoch at this sample
        return used

    def _absorb(self, x: np.ndarray, y: np.ndarray) -> None:
        """Fold samples into the per-bin minima; refit the line if a bin closed."""
        ids = np.maximum.accumulate(np.floor(x / self._bin_units).astype(np.int64))  # late ones join the newest bin
        if self._open is not None:
            ids = np.maximum(ids, self._open[0])
        detrended = y - self._slope * x
        starts = [0, *(np.flatnonzero(ids[1:] != ids[:-1]) + 1).tolist()] if ids[0] != ids[-1] else [0]
        closed_any = False
        for begin, end in zip(starts, [*starts[1:], len(x)]):
            k = begin + int(np.argmin(detrended[begin:end]))
            candidate = (int(ids[begin]), float(x[k]), float(y[k]))
            if self._open is None:
                self._open = candidate
            elif candidate[0] == self._open[0]:
                if candidate[2] - self._slope * candidate[1] < self._open[2] - self._slope * self._open[1]:
                    self._open = candidate
            else:
                self._bins.append(self._open[1:])
                self._open = candidate
                closed_any = True
        while self._bins and self._bins[0][0] < self._open[1] - self._window_units:
            self._bins.popleft()
        if closed_any or not np.isfinite(self._intercept):
            self._fit()

    def _fit(self) -> None:
        points = np.array([*self._bins, self._open[1:]])
        bx, by = points[:, 0], points[:, 1]
        self._slope_fitted = False
        if len(self._bins) >= 2 and bx[-2] - bx[0] >= self.config.min_fit_span_s * self.config.nominal_rate_hz:
            slope = _envelope_slope(bx[:-1], by[:-1])  # closed bins only: the open one is still moving
            if abs(slope / self._nominal_ns - 1) <= self.config.max_rate_error:
                self._slope, self._slope_fitted = slope, True
        if not self._slope_fitted:
            self._slope = self._nominal_ns
        self._intercept = float(np.min(by - self._slope * bx))  # touch the envelope from below

    def _record_residuals(self, residual: np.ndarray) -> None:
        size = len(self._residuals)
        residual = residual[-size:]
        index = (self._n_residuals + np.arange(len(residual))) % size
        self._residuals[index] = residual
        self._n_residuals += len(residual)


def hold_increasing(sample_ns: np.ndarray, last_ns: int, min_step_ns: int) -> np.ndarray:
    """``sample_ns`` moved forward where needed so that each time is at least ``min_step_ns`` after
    the one before it (and the first after ``last_ns``): s_i = max(t_i, s_(i-1) + min_step).

    A clock's fit may move its estimate back by a few ms (first seconds, resets); held times slew
    back onto the fit at the rate the step leaves, and no two samples share a time.
    """
    offsets = min_step_ns * np.arange(len(sample_ns), dtype=np.int64)
    lowered = np.asarray(sample_ns, dtype=np.int64) - offsets
    if len(lowered):
        lowered[0] = max(int(lowered[0]), int(last_ns) + int(min_step_ns))
    return np.maximum.accumulate(lowered) + offsets


class RdtClock(SequenceClock):
    """Host times of ATI RDT records from their ``ft_sequence`` (u32, wraps) and arrival times.

    ``nominal_rate_hz`` is the rate at which the counter advances: the sensor's internal sample
    rate for ``ft_sequence`` (7812 Hz on an Axia80, whatever the RDT output rate), or the output
    rate if the caller feeds ``rdt_sequence`` instead (which restarts at 1 with each request: a
    reset).
    """

    def __init__(self, nominal_rate_hz: float = 7812.0, **config: object):
        super().__init__(ClockConfig(nominal_rate_hz=nominal_rate_hz, counter_bits=32, **config))


class ControllerClock(SequenceClock):
    """Host times of RTDE packages from the controller ``timestamp`` [s] and their arrival times.

    The counter is in seconds (nominal rate 1 s/s); a controller reboot restarts it and starts a
    new epoch. Bins of 0.1 s hold 50 packages at 500 Hz.
    """

    def __init__(self, **config: object):
        settings = {"bin_s": 0.1, "window_s": 8.0} | config
        super().__init__(ClockConfig(nominal_rate_hz=1.0, counter_bits=None, **settings))

    def update(self, timestamp_s: np.ndarray, arrival_ns: np.ndarray) -> np.ndarray:
        """Host times [epoch ns, int64] of packages with these controller timestamps [s]."""
        return super().update(np.asarray(timestamp_s, dtype=np.float64), arrival_ns)


# --------------------------------------------------------------------------------------------
# Pose interpolation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseSamples:
    """The TCP pose and twist at n query times, base frame.

    position_base (n, 3) [m]; quaternion_base (n, 4): TCP orientation, scalar last (x, y, z, w);
    linear_velocity_base (n, 3) [m/s]; angular_velocity_base (n, 3) [rad/s];
    valid (n,): inside the buffered span (or a short extrapolation) and not across a gap;
    extrapolated (n,): past the newest state, predicted with its twist.
    Invalid rows hold the nearest state (NaN if the buffer is empty).
    """

    position_base: np.ndarray
    quaternion_base: np.ndarray
    linear_velocity_base: np.ndarray
    angular_velocity_base: np.ndarray
    valid: np.ndarray
    extrapolated: np.ndarray

    @property
    def rotation_base(self) -> Rotation:
        """The orientations as a scipy Rotation (for callers that want its API; not on the hot path)."""
        return Rotation.from_quat(self.quaternion_base)

    @property
    def tcp_pose_base(self) -> np.ndarray:
        """(n, 6): position [m] and rotation vector [rad], the RTDE ``actual_TCP_pose`` layout."""
        return np.hstack([self.position_base, rotvec_from_quat(self.quaternion_base)])


class _NewestRows:
    """The newest ``capacity`` rows of a stream and their stamps, contiguous (for searchsorted).

    Rows are appended into room for twice the capacity; when that is full the newest are moved to
    the front, so an append copies only its own rows, and a whole buffer once per ``capacity``.
    """

    def __init__(self, capacity: int, width: int) -> None:
        self.capacity = capacity
        self._stamps = np.empty(2 * capacity, dtype=np.int64)
        self._rows = np.empty((2 * capacity, width))
        self._begin = self._end = 0
        self.stamps, self.rows = self._stamps[:0], self._rows[:0]  # views of the held span

    def append(self, stamps: np.ndarray, rows: np.ndarray) -> None:
        stamps, rows = stamps[-self.capacity:], rows[-self.capacity:]
        m = len(stamps)
        held = min(self._end - self._begin, self.capacity - m)
        if self._end + m > len(self._stamps):  # full: the newest held rows to the front
            self._stamps[:held] = self._stamps[self._end - held:self._end]
            self._rows[:held] = self._rows[self._end - held:self._end]
            self._end = held
        self._stamps[self._end:self._end + m], self._rows[self._end:self._end + m] = stamps, rows
        self._end += m
        self._begin = self._end - held - m
        self.stamps, self.rows = self._stamps[self._begin:self._end], self._rows[self._begin:self._end]


class PoseInterpolator:
    """Buffer of robot states at host times; TCP pose and twist at arbitrary (F/T) times.

    capacity             states kept (1000 = 2 s at 500 Hz)
    max_gap_s            states further apart than this are not interpolated between [s]
    max_extrapolation_s  how far past the newest state a query is still predicted [s]
    """

    def __init__(self, capacity: int = 1000, max_gap_s: float = 0.02, max_extrapolation_s: float = 0.006):
        if not (isinstance(capacity, int) and capacity >= 2):
            raise ValueError(f"PoseInterpolator capacity = {capacity!r}: must be an integer >= 2")
        for name, value in (("max_gap_s", max_gap_s), ("max_extrapolation_s", max_extrapolation_s)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"PoseInterpolator {name} = {value!r}: must be a finite number >= 0")
        self.capacity = capacity
        self._max_gap_ns = max_gap_s * 1e9
        self._max_extrapolation_ns = max_extrapolation_s * 1e9
        # per state: position (3) [m], orientation (4, in one hemisphere along the buffer), twist (6)
        self._buffer = _NewestRows(capacity, 13)
        self.rejected = 0  # states not newer than the newest buffered one

    @property
    def _stamp_ns(self) -> np.ndarray:
        return self._buffer.stamps

    @property
    def _states(self) -> np.ndarray:
        return self._buffer.rows

    @property
    def span_ns(self) -> tuple[int, int] | None:
        """(oldest, newest) buffered host time [epoch ns], None if empty."""
        if len(self._stamp_ns) == 0:
            return None
        return int(self._stamp_ns[0]), int(self._stamp_ns[-1])

    def add(self, stamp_ns: np.ndarray, tcp_pose_base: np.ndarray, tcp_speed_base: np.ndarray) -> int:
        """Append m states (host times, RTDE pose (m, 6) and speed (m, 6)); return how many were kept.

        States must come in time order; one not newer than its predecessor is dropped and counted.
        """
        stamp_ns = np.atleast_1d(np.asarray(stamp_ns, dtype=np.int64))
        pose = np.asarray(tcp_pose_base, dtype=np.float64).reshape(-1, 6)
        speed = np.asarray(tcp_speed_base, dtype=np.float64).reshape(-1, 6)
        if not (len(stamp_ns) == len(pose) == len(speed)):
            raise ValueError(
                f"stamp_ns {stamp_ns.shape}, tcp_pose_base {pose.shape}, tcp_speed_base {speed.shape}: need m, (m, 6), (m, 6)"
            )
        m, held = len(stamp_ns), len(self._stamp_ns)
        newest = self._stamp_ns[-1] if held else np.iinfo(np.int64).min
        keep = stamp_ns > (newest if m == 1 else np.maximum.accumulate(np.concatenate([[newest], stamp_ns[:-1]])))
        keep &= np.isfinite(pose.sum(axis=1) + speed.sum(axis=1))  # a sum of finite numbers is finite
        kept = int(np.count_nonzero(keep))
        self.rejected += m - kept
        if not kept:
            return 0
        if kept < m:
            stamp_ns, pose, speed = stamp_ns[keep], pose[keep], speed[keep]
        previous = self._states[-1, 3:7] if held else None
        quaternion = continuous_quaternions(quat_from_rotvec(pose[:, 3:]), previous)
        self._buffer.append(stamp_ns, np.concatenate([pose[:, :3], quaternion, speed], axis=1))
        return kept

    def interpolate(self, query_ns: np.ndarray) -> PoseSamples:
        """Pose and twist at the query host times [epoch ns] (module docstring: flags)."""
        query_ns = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
        n, m = len(query_ns), len(self._stamp_ns)
        if m == 0:
            nan3 = np.full((n, 3), np.nan)
            identity = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
            return PoseSamples(nan3, identity, nan3.copy(), nan3.copy(), np.zeros(n, bool), np.zeros(n, bool))
        stamps, states = self._stamp_ns, self._states
        # bracketing states i, i+1 (clipped; out-of-span rows are handled below)
        i = np.maximum(np.minimum(np.searchsorted(stamps, query_ns, side="right") - 1, m - 2), 0)
        j = np.minimum(i + 1, m - 1)
        start, end = states[i], states[j]
        dt = (stamps[j] - stamps[i]).astype(np.float64)
        frac = np.divide((query_ns - stamps[i]).astype(np.float64), dt, out=np.zeros(n), where=dt > 0)
        np.minimum(np.maximum(frac, 0.0, out=frac), 1.0, out=frac)  # np.clip's Python wrapper costs more
        out = start + frac[:, None] * (end - start)  # position and twist linear
        out[:, 3:7] = quat_slerp(start[:, 3:7], end[:, 3:7], frac)
        valid = (query_ns >= stamps[0]) & (query_ns <= stamps[-1]) & (dt <= self._max_gap_ns)

        ahead = query_ns - stamps[-1]
        extrapolated = (ahead > 0) & (ahead <= self._max_extrapolation_ns)
        if extrapolated.any():  # constant twist from the newest state: exp(w h) R
            h = ahead[extrapolated, None] * 1e-9
            newest = states[-1]
            predicted = np.repeat(newest[None], h.shape[0], axis=0)
            predicted[:, :3] += h * newest[7:10]
            predicted[:, 3:7] = quat_multiply(quat_from_rotvec(h * newest[10:13]), newest[3:7])
            out[extrapolated] = predicted
            valid |= extrapolated
        return PoseSamples(out[:, :3], out[:, 3:7], out[:, 7:10], out[:, 10:], valid, extrapolated)
