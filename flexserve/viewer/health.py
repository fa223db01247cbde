"""The daemon's Status in plain words: one red/amber/green state with its reason, rates and losses
over a window, the controller's state.

The daemon publishes Status at a few Hz with rates over its own last period (noisy: one period
may hold a burst, so a 7812 Hz sensor can read 9750 Hz) and loss counters since start (meaningless
alone after a long run). :class:`StatusWindow` keeps the messages of the last
``window_s`` seconds and reports rates as received samples over the window (counter-free: the mean of
the per-period rates weighted by the period length), losses as the counter increase over the window
and its share of what should have arrived. Health comes from the daemon (``health``,
``health_reason``), else from its ``flags``; the viewer adds its own "waiting" and "no estimate"
states (:func:`flexserve.viewer.panels.viewer_health`) and, when a simulator publishes its
:class:`SimStatus` and says it is late, that it is behind real time (:func:`with_simulator`): its
data then lag the wall clock, which no daemon flag can tell from a slow daemon.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from flexserve.bus.schema import STATUS_FLAGS, SimStatus, Status

#: the three states of the banner, worst last
HEALTH_LEVELS = ("ok", "degraded", "fault")
HEALTH_RGB = {"ok": "#2f9e44", "degraded": "#f08c00", "fault": "#e03131"}
CONTROL_WORDS = {
    "off": "off (the daemon does not command the robot)",
    "armed": "armed, waiting for contact",
    "pressing": "pressing onto the surface",
    "following": "following the path in contact",
    "stopped": "STOPPED",
}


def status_health(status: Status) -> tuple[str, str]:
    """(level, reason): the daemon's own verdict, else the worst of its flags (:data:`STATUS_FLAGS`)."""
    if status.health in HEALTH_LEVELS:
        return status.health, status.health_reason
    known = [STATUS_FLAGS.get(flag, ("degraded", flag)) for flag in status.flags]
    if not known:
        return "ok", ""
    return max(known, key=lambda level_sentence: HEALTH_LEVELS.index(level_sentence[0]))


def simulator_sentence(sim: SimStatus | None) -> str:
    """What the banner says about the simulator: nothing while it keeps real time (or publishes
    nothing), else how far behind it is and what that cost in its last report."""
    if sim is None or sim.realtime_ok:
        return ""
    lateness = (f"behind real time by {1e3 * sim.behind_s:.0f} ms" if sim.behind_s > 0
                else f"fell behind real time, at worst {1e3 * sim.max_behind_s:.0f} ms")
    cost = f"{sim.late_blocks} late plant blocks"
    if sim.padded:
        cost += f", {sim.padded} F/T readings repeated"
    return f"simulator {lateness} ({cost} in its last report)"


def with_simulator(level: str, reason: str, sim: SimStatus | None) -> tuple[str, str]:
    """(level, reason) with the simulator's lateness added: at least "degraded", the sentence of
    :func:`simulator_sentence` after the daemon's own reason (instead of it when that was "ok")."""
    sentence = simulator_sentence(sim)
    if not sentence:
        return level, reason
    if level == "ok":
        return "degraded", sentence
    if level in HEALTH_LEVELS:
        level = max(level, "degraded", key=HEALTH_LEVELS.index)
    return level, f"{reason.rstrip('.')}; {sentence}" if reason else sentence


@dataclass(frozen=True)
class WindowFigures:
    """Rates [Hz] and losses over the window of a :class:`StatusWindow` (NaN: not measured)."""

    window_s: float
    ft_rate_hz: float
    robot_rate_hz: float
    estimate_rate_hz: float
    ft_lost: int
    ft_lost_fraction: float
    robot_gaps: int
    latency_p99_s: float


class StatusWindow:
    """The Status messages of the last ``window_s`` seconds (by their stamps)."""

    def __init__(self, window_s: float = 5.0):
        if not math.isfinite(window_s) or window_s <= 0:
            raise ValueError(f"window_s = {window_s!r}: must be a finite number > 0")
        self.window_s = window_s
        self._messages: deque[Status] = deque()

    def add(self, status: Status) -> None:
        if self._messages and status.robot_id != self._messages[-1].robot_id:
            self._messages.clear()  # another daemon is watched now
        if self._messages and status.stamp_ns <= self._messages[-1].stamp_ns:
            if status.uptime_s < self._messages[-1].uptime_s:
                self._messages.clear()  # a restarted daemon: its counters start again
            else:
                return  # a repeat
        self._messages.append(status)
        while self._messages and status.stamp_ns - self._messages[0].stamp_ns > 1e9 * self.window_s:
            self._messages.popleft()

    @property
    def latest(self) -> Status | None:
        return self._messages[-1] if self._messages else None

    def figures(self) -> WindowFigures | None:
        """Window figures; rates are period-weighted means, never a single period's burst."""
        if not self._messages:
            return None
        messages = list(self._messages)
        first, last = messages[0], messages[-1]
        span_s = (last.stamp_ns - first.stamp_ns) / 1e9
        periods = [(b.stamp_ns - a.stamp_ns) / 1e9 for a, b in zip(messages, messages[1:])]

        def mean_rate(name: str) -> float:
            values = [getattr(m, name) for m in messages[1:]]
            pairs = [(v, w) for v, w in zip(values, periods) if math.isfinite(v) and w > 0]
            if not pairs:
                return float(getattr(last, name))
            return sum(v * w for v, w in pairs) / sum(w for _, w in pairs)

        ft_rate = mean_rate("ft_rate_hz")
        lost = max(0, last.rdt_lost - first.rdt_lost)
        expected = ft_rate * span_s + lost if math.isfinite(ft_rate) else math.nan
        p99 = [m.latency_p99_s for m in messages if math.isfinite(m.latency_p99_s)]
        return WindowFigures(
            window_s=span_s,
            ft_rate_hz=ft_rate,
            robot_rate_hz=mean_rate("rtde_rate_hz"),
            estimate_rate_hz=mean_rate("estimate_rate_hz"),
            ft_lost=lost,
            ft_lost_fraction=lost / expected if expected and expected > 0 else math.nan,
            robot_gaps=max(0, last.rtde_gaps - first.rtde_gaps),
            latency_p99_s=max(p99) if p99 else math.nan,
        )


def control_words(status: Status | None) -> str:
    """The controller's state in words, with the stop reason when stopped."""
    if status is None:
        return "—"
    words = CONTROL_WORDS.get(status.control_state, status.control_state)
    reason = status.control_stop_reason
    return f"{words}: {reason}" if status.control_state == "stopped" and reason else words
