"""The daemon's Status in plain words: window rates and losses, the red/amber/green verdict, the
controller's state."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from flexserve.bus.schema import SimStatus, Status
from flexserve.viewer.health import StatusWindow, control_words, status_health
from flexserve.viewer.panels import status_markdown, viewer_health

pytestmark = pytest.mark.unit

BASE = Status(robot_id="ur5e", stamp_ns=10**18, uptime_s=10.0, ft_rate_hz=7812.0, rtde_rate_hz=500.0,
              estimate_rate_hz=500.0, estimator_name="quasistatic", estimator_valid_fraction=1.0,
              latency_p50_s=0.003, latency_p99_s=0.004)


def _series(rates: list[float], lost: list[int], period_s: float = 0.2) -> StatusWindow:
    window = StatusWindow(window_s=5.0)
    for k, (rate, total_lost) in enumerate(zip(rates, lost)):
        window.add(replace(BASE, stamp_ns=BASE.stamp_ns + int(k * period_s * 1e9), uptime_s=10.0 + k * period_s,
                           ft_rate_hz=rate, rdt_lost=total_lost))
    return window


def test_window_rate_smooths_a_burst_below_what_the_sensor_can_produce() -> None:
    # one period read as a burst (9750 Hz), its neighbours short: the window mean is the sensor's rate
    rates = [7812.0] * 10 + [9750.0, 5874.0] + [7812.0] * 10
    figures = _series(rates, [0] * len(rates)).figures()
    assert figures is not None and figures.ft_rate_hz == pytest.approx(7812.0, rel=1e-3)


def test_losses_are_counted_over_the_window_not_since_start() -> None:
    lost = [539_190 + 4 * k for k in range(26)]  # a big total from an old outage, 4 per period now
    figures = _series([7812.0] * 26, lost).figures()
    assert figures.window_s == pytest.approx(5.0)
    assert figures.ft_lost == 100 and figures.ft_lost_fraction == pytest.approx(100 / (7812.0 * 5.0 + 100))
    text = status_markdown(_series([7812.0] * 26, lost))
    assert "F/T samples lost in the last 5 s | 100 (0.26 %)" in text
    assert "F/T sample rate (sensor clock) | — Hz" in text  # the sensor's own rate, not arrivals (not fitted here)


def test_old_messages_leave_the_window_and_a_restart_clears_it() -> None:
    window = _series([7812.0] * 40, [0] * 40)
    assert window.figures().window_s <= 5.0
    window.add(replace(BASE, stamp_ns=BASE.stamp_ns, uptime_s=0.1))  # the daemon restarted
    assert window.latest.uptime_s == 0.1 and window.figures().window_s == 0.0


@pytest.mark.parametrize(("flags", "level"), [((), "ok"), (("saturated",), "degraded"), (("ft_frozen",), "fault"),
                                              (("robot_stale", "reader_dead"), "fault")])
def test_health_is_judged_from_the_flags_when_the_daemon_gives_no_verdict(flags: tuple[str, ...], level: str) -> None:
    status = replace(BASE, flags=flags, health="")
    got, reason = status_health(status)
    assert got == level
    assert (reason == "") == (not flags)
    if "ft_frozen" in flags:
        assert "frozen" in reason


def test_the_daemons_own_verdict_wins() -> None:
    assert status_health(replace(BASE, health="degraded", health_reason="The robot pose is out of date.",
                                 flags=("robot_stale",))) == ("degraded", "The robot pose is out of date.")
    assert status_health(replace(BASE, flags=("mystery",)))[0] == "degraded"  # a flag newer than this viewer
    assert status_health(BASE) == ("ok", "")


def test_the_viewer_adds_waiting_and_stale() -> None:
    assert viewer_health(None, None, 1.0)[0] == "waiting"
    level, reason = viewer_health(BASE, 3.5, 1.0)
    assert level == "fault" and "3.5 s" in reason


def test_controller_state_in_words_with_the_stop_reason() -> None:
    assert control_words(None) == "—"
    assert control_words(BASE).startswith("off")
    stopped = replace(BASE, control_state="stopped", control_stop_reason="stale estimate (172.5 ms old)")
    assert control_words(stopped) == "STOPPED: stale estimate (172.5 ms old)"
    assert control_words(replace(BASE, control_state="following")).startswith("following")


def test_markdown_has_notes_as_a_list_and_no_nan() -> None:
    window = StatusWindow()
    window.add(replace(BASE, latency_p99_s=math.nan, notes=("Sample times were corrected 14605 times.", "Tare done.")))
    text = status_markdown(window)
    assert "- Sample times were corrected 14605 times." in text and "- Tare done." in text
    assert "nan" not in text.lower()


SIM_LATE = SimStatus(robot_id="ur5e", stamp_ns=10**18, realtime_ok=False, behind_s=0.0124, max_behind_s=0.03,
                     late_blocks=3, padded=40, ft_rate_hz=7700.0, scenario="membrane")


def test_a_late_simulator_is_named_in_the_banner_in_plain_words() -> None:
    level, reason = viewer_health(BASE, 0.01, 1.0, SIM_LATE)
    assert level == "degraded"
    assert reason == "simulator behind real time by 12 ms (3 late plant blocks, 40 F/T readings repeated in its last report)"
    caught_up = replace(SIM_LATE, behind_s=-0.001, padded=0)
    assert viewer_health(BASE, 0.01, 1.0, caught_up)[1] == \
        "simulator fell behind real time, at worst 30 ms (3 late plant blocks in its last report)"
    # the daemon's "all good" no longer holds: the simulator's sentence replaces it
    assert viewer_health(replace(BASE, health="ok", health_reason="All good."), 0.01, 1.0, SIM_LATE) == \
        ("degraded", reason)
    # a worse daemon verdict stays, with the simulator's sentence after its own reason
    level, reason = viewer_health(BASE, 5.0, 1.0, SIM_LATE)
    assert level == "fault" and reason.startswith("no estimate for 5.0 s; simulator behind real time by 12 ms")
    frozen = replace(BASE, health="fault", health_reason="The F/T signal is frozen: the sensor repeats the same reading.")
    assert viewer_health(frozen, 0.01, 1.0, SIM_LATE)[1].startswith(
        "The F/T signal is frozen: the sensor repeats the same reading; simulator behind real time by 12 ms")


def test_no_word_about_the_simulator_when_it_keeps_real_time_or_sends_nothing() -> None:
    on_time = replace(SIM_LATE, realtime_ok=True, late_blocks=0, padded=0, behind_s=-0.002)
    assert viewer_health(BASE, 0.01, 1.0, on_time) == viewer_health(BASE, 0.01, 1.0, None) == ("ok", "")
