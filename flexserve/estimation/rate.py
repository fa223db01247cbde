"""A streaming filtered time derivative, for rates the estimates do not carry.

Two users: the contact velocity and the quasi-static estimator's damping correction.

**Contact velocity (eq. 23) as the rate of the contact point.** Eq. 23 is the time derivative of
eq. 21, p_c = p_e + R_e e_r. Evaluated term by term (eq. 24) it needs the TCP's reported velocity
and the deflection rate e_r-dot; the quasi-static estimator has no deflection rate (it assumes
equilibrium), so the tip seems to move with the TCP. That is wrong where the deflection changes
quickly: at a path's corner the friction turns, the deflection turns with it, and the TCP moves
sideways while the tip hardly does. Differentiating the estimated p_c itself gives all three terms
of eq. 23 at once, including e_r-dot, and does not use the reported TCP speed at all (its noise does
not enter; the pose the UR reports is its encoders' position).

**Tip-force rate** (:class:`~flexserve.estimation.quasistatic.QuasiStaticEstimator`): the first-order
term of the beam's response, which lags the root reaction behind the tip force.

The derivative is a difference quotient of consecutive samples (their own time stamps, or a fixed
spacing), low-passed by two first-order stages of time constant tau/2 each:

    d_k = (x_k - x_{k-1}) / (t_k - t_{k-1}),
    s_k = s_{k-1} + a (d_k - s_{k-1}),   r_k = r_{k-1} + a (s_k - r_{k-1}),   a = 1 - exp(-2 dt / tau)

with dt the nominal sample time. The rate lags the true one by about tau (tau/2 per stage). Why two
stages: a difference quotient of white noise grows with frequency, and one stage passes it at a gain
of about 1/tau right up to the sampling rate; the second stage rolls that off, so at the same lag
the noise is lower (on the membrane with datasheet F/T noise the normal's mean error dropped, and a
zig-zag's corners stayed below 2 deg at a lag one stage could not reach). After a restart (the
first sample, or a sample the caller marks, e.g. after a gap, a stale pose or a non-finite input)
the derivative needs one more sample: that sample is reported not ready, and both stages start
from the first difference quotient.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

__all__ = ["FilteredRate"]

_SHORT_RUN = 8  # rows up to which a Python loop beats lfilter's call overhead


class FilteredRate:
    """Filtered derivative of a stream of (n, m) samples over consecutive blocks (module docstring).

    time_constant_s: tau, the lag of the two-stage low-pass [s] (> 0).
    sample_time_s: the nominal spacing of the samples [s] (> 0), for the filter's coefficient.
    smoothing: each stage's coefficient a = 1 - exp(-2 sample_time_s / time_constant_s).
    """

    def __init__(self, time_constant_s: float, sample_time_s: float) -> None:
        for name, value in (("time_constant_s", time_constant_s), ("sample_time_s", sample_time_s)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"FilteredRate.{name} = {value!r}: must be a finite number > 0 [s]")
        self.time_constant_s = float(time_constant_s)
        self.sample_time_s = float(sample_time_s)
        self.smoothing = -float(np.expm1(-2.0 * sample_time_s / time_constant_s))
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next sample restarts the derivative."""
        self._last_time_s = np.nan
        self._last_value: np.ndarray | None = None
        self._stages: np.ndarray | None = None  # (2, m): the last outputs of both stages, None = not ready

    def update(self, time_s: np.ndarray | None, value: np.ndarray, restart: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rates (n, m) of ``value`` (n, m) at the times ``time_s`` (n,) [s], and whether each is ready (n,).

        ``time_s`` None: the samples are ``sample_time_s`` apart (a fixed-rate stream).
        ``restart`` (n,) bool: the derivative starts again at that sample (its value is the new
        reference; the rate there is not ready and reads 0). A non-increasing or non-finite time
        step restarts it too.
        """
        x = np.asarray(value, dtype=float)
        restart = np.asarray(restart, dtype=bool)
        n = x.shape[0] if x.ndim else -1
        t = None if time_s is None else np.asarray(time_s, dtype=float)
        if x.ndim != 2 or restart.shape != (n,) or (t is not None and t.shape != (n,)):
            raise ValueError(f"FilteredRate.update: time_s ({n},) or None, value (n, m), restart ({n},); "
                             f"got {None if t is None else t.shape}, {x.shape}, {restart.shape}")
        if n == 0:
            return np.zeros_like(x), np.zeros(0, dtype=bool)
        carried = self._last_value is not None and self._last_value.shape == x.shape[1:]
        quotient = np.empty_like(x)
        quotient[0] = x[0] - self._last_value if carried else np.nan
        np.subtract(x[1:], x[:-1], out=quotient[1:])
        # a sample has a difference quotient if it and its predecessor are a clean pair
        usable = ~restart
        if t is None:
            quotient /= self.sample_time_s
        else:
            step = np.empty(n)
            step[0] = t[0] - self._last_time_s if carried else np.nan
            np.subtract(t[1:], t[:-1], out=step[1:])
            advancing = step > 0  # False for NaN too
            usable &= advancing
            np.divide(quotient, step[:, None], out=quotient, where=advancing[:, None])
        usable &= np.isfinite(quotient).all(axis=1)
        stages = self._stages if carried else None
        if usable.all() and stages is not None:  # the usual block: one run, continuing
            rate, stages = self._filtered(quotient, stages)
        else:
            rate = np.zeros_like(x)
            edges = np.flatnonzero(np.diff(np.concatenate([[False], usable, [False]]).astype(np.int8)))
            for start, stop in zip(edges[::2], edges[1::2]):  # runs of usable samples
                # a run at the block's start continues the filter if the last block ended ready
                initial = stages if start == 0 and stages is not None else np.stack([quotient[start]] * 2)
                rate[start:stop], stages = self._filtered(quotient[start:stop], initial)
        self._last_time_s = float(t[-1]) if t is not None else 0.0
        self._last_value = x[-1].copy() if math.isfinite(sum(x[-1].tolist()) + self._last_time_s) else None
        self._stages = stages if usable[-1] else None
        return rate, usable

    def impulse_weights(self) -> tuple[float, float]:
        """(h_0, sum over j >= 1 of h_j^2) of the rate r_k = sum_j h_j x_{k-j} at the fixed spacing [1/s, 1/s^2].

        For a white x of variance s^2 the rate's variance is s^2 (h_0^2 + the sum); a quantity
        y = x_k - b r_k has variance s^2 ((1 - b h_0)^2 + b^2 sum) (the quasi-static estimator's
        predicted noise). From the response to a unit sample, run until it has decayed.
        """
        samples = int(np.ceil(60.0 / self.smoothing)) + 2  # (1 - a)^k below e^-60 well before the end
        impulse = np.zeros((samples, 1))
        impulse[0, 0] = 1.0
        quotient = np.diff(np.vstack([np.zeros((1, 1)), impulse]), axis=0) / self.sample_time_s
        h, _ = self._filtered(quotient, np.zeros((2, 1)))
        return float(h[0, 0]), float(np.sum(h[1:, 0] ** 2))

    def _filtered(self, quotient: np.ndarray, stages: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both stages over one run of difference quotients (k, m), from their last outputs ``stages``
        (2, m); returns the rates (k, m) and the stages' new last outputs."""
        a = self.smoothing
        if quotient.shape[0] > _SHORT_RUN:
            first = lfilter([a], [1.0, a - 1.0], quotient, axis=0, zi=((1.0 - a) * stages[0])[None, :])[0]
            second = lfilter([a], [1.0, a - 1.0], first, axis=0, zi=((1.0 - a) * stages[1])[None, :])[0]
            return second, np.stack([first[-1], second[-1]])
        out = np.empty_like(quotient)  # a few rows (one estimation window per call): cheaper than lfilter
        first, second = stages[0], stages[1]
        for k in range(quotient.shape[0]):
            first = first + a * (quotient[k] - first)
            second = out[k] = second + a * (first - second)
        last = np.empty_like(stages)
        last[0], last[1] = first, second
        return out, last
