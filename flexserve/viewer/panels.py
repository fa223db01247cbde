"""The viewer's GUI: connection and health, readouts, controller state, daemon controls, display
list (legend + visibility), view options, and the live plots in their own wide panel.

:class:`Panels` builds the widgets once and is updated by the app's loop with plain values; it knows
nothing of Zenoh. User actions (commands to the daemon, robot choice, trail reset, display toggles)
go out through the callables of :class:`PanelActions`. A command refused because the page was
opened without the access token raises :class:`PermissionError` in ``PanelActions.command``; the
refusal is shown to that browser only. Text readouts are re-sent only when their text changes, so
an idle value costs no websocket traffic.
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

from flexserve.bus.schema import Estimate, SimStatus, Status
from flexserve.estimation.surfaces import angle_between_deg
from flexserve.viewer.buffers import History
from flexserve.viewer.config import ViewerConfig
from flexserve.viewer.daemon_config import FALLBACK_GAINS
from flexserve.viewer.health import HEALTH_RGB, StatusWindow, control_words, status_health, with_simulator
from flexserve.viewer.scene import DISPLAY_ITEMS

#: Plot windows offered in the GUI [s] (the configured one is added if missing).
PLOT_WINDOWS_S = (2.0, 5.0, 10.0, 30.0, 60.0)
#: Points sent per plot series and update: enough for a panel a few hundred pixels wide.
PLOT_POINTS = 300
#: Width of the value axis of every plot [CSS px]: room for "-1000" and a minus sign.
PLOT_AXIS_PX = 64
#: The plots' floating panel at the bottom left [CSS px]: below the tool, which the camera centres.
PLOT_PANEL_PX = (560, 260)

# History columns, one ring per plot (see flexserve.viewer.app for what feeds them).
WRENCH_COLUMNS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
ESTIMATE_COLUMNS = ("w_y", "w_z", "f_y", "f_z", "p", "|F|")


@dataclass(frozen=True)
class PanelActions:
    """What the GUI can ask for. ``command(name, payload, client_id)`` returns (ok, message) and
    raises PermissionError for a read-only client; ``show(item, visible)`` toggles a display item."""

    command: Callable[[str, dict[str, float] | None, int | None], tuple[bool, str]]
    select_robot: Callable[[str], None]
    clear_trail: Callable[[], None]
    show: Callable[[str, bool], None]


@dataclass(frozen=True)
class Readouts:
    """The numbers shown for the newest estimate (NaN = not available)."""

    force_magnitude_N: float
    tip_deflection_mm: float
    tip_force_N: float
    axial_force_N: float
    angular_error_deg: float
    in_contact: bool
    valid: bool
    reason: str

    @classmethod
    def from_estimate(cls, estimate: Estimate, reference_normal: np.ndarray | None) -> Readouts:
        """Last sample of the block: |f_c|, |(w_y, w_z)(L)|, |(f_y, f_z)|, p and the angle between
        the estimated and the reference normal (the paper's Fig. 9 metric)."""
        tip = estimate.tip_position_nozzle[-1]
        force = estimate.tip_force_nozzle[-1]
        error = math.nan
        if reference_normal is not None and estimate.in_contact[-1]:
            error = float(angle_between_deg(estimate.normal_world[-1], reference_normal))
        return cls(
            force_magnitude_N=float(np.linalg.norm(force)),
            tip_deflection_mm=1e3 * float(np.hypot(tip[1], tip[2])),
            tip_force_N=float(np.hypot(force[1], force[2])),
            axial_force_N=float(estimate.axial_force_N[-1]),
            angular_error_deg=error,
            in_contact=bool(estimate.in_contact[-1]),
            valid=bool(estimate.valid[-1]),
            reason=str(estimate.invalid_reason[-1]),
        )


def format_clock(stamp_ns: int) -> str:
    """UTC wall-clock time of a stamp with milliseconds, e.g. ``08:31:02.123``."""
    moment = datetime.datetime.fromtimestamp(stamp_ns / 1e9, tz=datetime.UTC)
    return moment.strftime("%H:%M:%S.") + f"{moment.microsecond // 1000:03d}"


def _number(value: float, digits: int) -> str:
    return "—" if not math.isfinite(value) else f"{value:.{digits}f}"


def health_html(level: str, reason: str) -> str:
    """The red/amber/green banner: a coloured dot, the state in words and the reason."""
    words = {"ok": "OK", "degraded": "DEGRADED", "fault": "FAULT", "waiting": "WAITING"}
    colour = HEALTH_RGB.get(level, "#868e96")
    text = reason or {"ok": "live data, no fault flagged"}.get(level, "")
    return (f'<div style="padding:4px 8px;border-left:8px solid {colour};font-size:0.9em">'
            f'<b style="color:{colour}">{words.get(level, level.upper())}</b> {_escape(text)}</div>')


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def viewer_health(status: Status | None, age_s: float | None, stale_after_s: float,
                  simulator: SimStatus | None = None) -> tuple[str, str]:
    """(level, reason) as the page shows it: the daemon's verdict, or the viewer's own when the
    daemon is silent or its estimates stop; a late simulator's report added (None: no report)."""
    if status is None and age_s is None:
        verdict = "waiting", "no data from the daemon yet"
    elif age_s is not None and age_s > stale_after_s:
        verdict = "fault", f"no estimate for {age_s:.1f} s"
    elif status is None:
        verdict = "degraded", "no status from the daemon"
    else:
        verdict = status_health(status)
    return with_simulator(*verdict, simulator)


def status_markdown(window: StatusWindow) -> str:
    """The daemon's Status in plain words: rates and losses over the window, latency, notes."""
    status, figures = window.latest, window.figures()
    if status is None or figures is None:
        return "*no status received*"
    lost = (f"{figures.ft_lost} ({_number(100 * figures.ft_lost_fraction, 2)} %)" if figures.ft_lost
            else "none")
    rows = [
        ("F/T sample rate (sensor clock)", f"{_number(status.ft_rate_fit_hz, 0)} Hz"),
        (f"F/T received (mean over {figures.window_s:.0f} s)", f"{_number(figures.ft_rate_hz, 0)} /s"),
        ("robot state rate", f"{_number(figures.robot_rate_hz, 0)} Hz"),
        ("estimate rate", f"{_number(figures.estimate_rate_hz, 0)} Hz"),
        (f"F/T samples lost in the last {figures.window_s:.0f} s", lost),
        ("robot packages missed (window)", str(figures.robot_gaps)),
        ("latency sensor → estimate p50 · p99 (window)",
         f"{_number(1e3 * status.latency_p50_s, 1)} · {_number(1e3 * figures.latency_p99_s, 1)} ms"),
        ("estimator · valid", f"{status.estimator_name or '—'} · {_number(100 * status.estimator_valid_fraction, 0)} %"),
        ("flags", ", ".join(status.flags) or "none"),
        ("since start: lost · reconnects", f"{status.rdt_lost} · {status.rtde_reconnects}"),
    ]
    lines = ["| | |", "|:--|--:|"] + [f"| {name} | {value} |" for name, value in rows]
    if status.notes:
        lines += ["", "**Daemon notes**", ""] + [f"- {_escape(note)}" for note in status.notes]
    return "\n".join(lines)


def legend_html(hidden_items: tuple[str, ...]) -> str:
    """Every drawn item with its colour swatch (the toggles below use the same names); the items
    in ``hidden_items`` are marked as off at start, to be ticked below."""
    rows = "".join(
        f'<div><span style="display:inline-block;width:12px;height:12px;margin-right:6px;'
        f'background:rgb{rgb};border:1px solid #555"></span>{label}'
        f'{" — <i>off at start: tick it below</i>" if name in hidden_items else ""}</div>'
        for name, label, rgb in DISPLAY_ITEMS)
    return f'<div style="font-size:0.85em;line-height:1.5em">{rows}</div>'


class _Readout:
    """A read-only text field that is re-sent only when its text changes."""

    def __init__(self, gui: viser.GuiApi, label: str, hint: str | None = None):
        self.handle = gui.add_text(label, "—", disabled=True, hint=hint)

    def set(self, text: str) -> None:
        if self.handle.value != text:
            self.handle.value = text


def _series(labels: tuple[str, ...], colors: tuple[str, ...]) -> tuple[dict, ...]:
    return ({"label": "t − now [s]"},) + tuple({"label": l, "stroke": c, "width": 1.5} for l, c in zip(labels, colors))


_COLORS = ("#d62728", "#2ca02c", "#1f77b4", "#ff7f0e", "#9467bd", "#8c564b")


class _Plot:
    """One uPlot panel over a history ring: x = time relative to now [s], selected columns scaled
    into ``unit`` (units chosen so that typical values read as plain numbers, not 0.000x)."""

    def __init__(self, gui: viser.GuiApi, title: str, unit: str, labels: tuple[str, ...], columns: tuple[int, ...],
                 scale: float = 1.0):
        self.columns = columns
        self.scale = scale
        empty = tuple(np.zeros(1) for _ in range(len(columns) + 1))
        self.handle = gui.add_uplot(
            empty, _series(labels, _COLORS[: len(labels)]), title=f"{title} [{unit}]", aspect=3.0,
            scales={"x": {"time": False}}, legend={"show": True},
            axes=({"label": "t − now [s]"}, {"size": PLOT_AXIS_PX, "label": unit}),
        )

    def update(self, history: History, now_s: float, window_s: float, back_s: float) -> None:
        end_s = now_s - back_s
        time_s, values = history.between(end_s - window_s, end_s, PLOT_POINTS)
        if len(time_s) == 0:
            time_s, values = np.array([-back_s]), np.full((1, history.width), np.nan)
        else:
            time_s = time_s - now_s
        data = [time_s] + [self.scale * values[:, c] for c in self.columns]
        self.handle.data = tuple(np.asarray(d, dtype=np.float64) for d in data)


class Panels:
    """All GUI widgets of the viewer. Build once; call the ``show_*`` methods from the loop."""

    def __init__(self, server: viser.ViserServer, config: ViewerConfig, actions: PanelActions):
        self._actions = actions
        self._status_window = StatusWindow()
        gui = server.gui
        gui.configure_theme(show_share_button=False, control_width="large")
        # docked beside the 3D view rather than floating over it: the canvas then spans only the
        # pixels left of the panel, and a browser without a GPU draws every canvas pixel per frame
        gui.main_panel.dock_right()
        self.health = gui.add_html(health_html("waiting", "no data from the daemon yet"))
        with gui.add_folder("Connection"):
            self.robot = gui.add_dropdown("Robot", (config.robot_id,), initial_value=config.robot_id,
                                          hint="daemons found by liveliness")
            self.robot.on_update(lambda _: actions.select_robot(self.robot.value))
            self.state = _Readout(gui, "State")
            self.sample_time = _Readout(gui, "Sample time", "UTC time of the newest estimate's F/T sample")
            self.age = _Readout(gui, "Data age [ms]", "now minus the newest estimate's publish stamp")
        with gui.add_folder("Readouts"):
            self.force = _Readout(gui, "|F| [N]", "magnitude of the estimated contact force on the tip")
            self.deflection = _Readout(gui, "Tip deflection [mm]", "|(w_y, w_z)| at the tip")
            self.tip_force = _Readout(gui, "Tip force [N]", "transverse tip force |(f_y, f_z)|")
            self.axial = _Readout(gui, "Axial force p [N]", "compression positive")
            self.error = _Readout(gui, "Normal error [deg]", "angle between estimated and reference normal")
            self.contact = _Readout(gui, "Contact")
        with gui.add_folder("Closed loop"):
            self.control = _Readout(gui, "Controller", "off / armed / pressing / following / stopped (+ reason)")
            self.rearm = gui.add_button("Re-arm control", hint="clear a latched stop (cmd/control; needs the access token)")
        with gui.add_folder("Daemon status"):
            self.status = gui.add_markdown(status_markdown(self._status_window))
        with gui.add_folder("Controls"):
            self.tare = gui.add_button("Tare", hint="zero the F/T sensor bias (cmd/tare)")
            self.reset = gui.add_button("Reset normal", hint="restart the normal estimator (cmd/reset)")
            self.gamma1 = gui.add_number("γ1", FALLBACK_GAINS["gamma1"], min=0.0, step=0.1)
            self.gamma2 = gui.add_number("γ2", FALLBACK_GAINS["gamma2"], min=0.0, step=0.1)
            self.beta = gui.add_number("β [1/s]", FALLBACK_GAINS["beta"], min=0.0, step=0.1)
            self.apply_gains = gui.add_button("Apply gains", hint="send γ1, γ2, β (cmd/gains)")
            self.reply = _Readout(gui, "Last command")
            gui.add_markdown("*Changing the daemon needs the page opened with the `?token=…` URL printed at start.*")
        self.tare.on_click(lambda event: self._command(event, "tare", None))
        self.reset.on_click(lambda event: self._command(event, "reset", None))
        self.rearm.on_click(lambda event: self._command(event, "control", None))
        self.apply_gains.on_click(lambda event: self._command(event, "gains", {
            "gamma1": float(self.gamma1.value), "gamma2": float(self.gamma2.value), "beta": float(self.beta.value)}))
        with gui.add_folder("Display"):
            hidden = config.scene.hidden_items
            gui.add_html(legend_html(hidden))
            self.display = {}
            for name, label, _rgb in DISPLAY_ITEMS:
                box = gui.add_checkbox(label, name not in hidden)
                box.on_update(lambda _event, name=name, box=box: actions.show(name, bool(box.value)))
                self.display[name] = box
        with gui.add_folder("View"):
            self.pause = gui.add_checkbox("Pause", False, hint="freeze the scene and plots (data keeps arriving); "
                                                            "then drag in a plot to zoom, double-click to unzoom")
            scene = config.scene
            self.exaggeration = gui.add_slider("Exaggeration", 0.0, scene.max_exaggeration, 0.5, scene.exaggeration,
                                               hint="factor on the drawn deflection (the tip is then labelled)")
            self.follow = gui.add_checkbox("Follow tool", scene.follow_camera, hint="camera follows the contact point")
            self.clear_trail = gui.add_button("Clear trail")
            self.clear_trail.on_click(lambda _: actions.clear_trail())
        self._build_plots(gui, config)

    def _build_plots(self, gui: viser.GuiApi, config: ViewerConfig) -> None:
        """The plots in a wide floating panel at the bottom left of the page (movable, resizable,
        minimisable), below the tool the camera keeps in the middle of the canvas."""
        self.plot_panel = gui.add_panel()
        windows = sorted({w for w in PLOT_WINDOWS_S if w <= config.plot_history_s} | {config.plot_window_s})
        with self.plot_panel.add_tab("Plots"):
            self.window = gui.add_dropdown("Window [s]", tuple(f"{w:g}" for w in windows), initial_value=f"{config.plot_window_s:g}")
            self.look_back = gui.add_slider("Look back [s]", 0.0, config.plot_history_s - min(windows), 1.0, 0.0,
                                            hint="end of the plotted window before now (pause first to read it)")
            self.force_plot = _Plot(gui, "Sensor force", "N", WRENCH_COLUMNS[:3], (0, 1, 2))
            self.torque_plot = _Plot(gui, "Sensor torque", "N·mm", WRENCH_COLUMNS[3:], (3, 4, 5), scale=1e3)
            self.contact_plot = _Plot(gui, "Contact force |F| and axial force p", "N", ("|F|", "p"), (5, 4))
            self.tip_force_plot = _Plot(gui, "Tip force", "N", ("f_y", "f_z"), (2, 3))
            self.deflection_plot = _Plot(gui, "Tip deflection", "µm", ("w_y", "w_z"), (0, 1), scale=1e6)
            self.error_plot = _Plot(gui, "Normal error", "deg", ("error",), (0,))
        self.plot_panel.float(x=10, y=-10, width=PLOT_PANEL_PX[0], height=PLOT_PANEL_PX[1])

    # -- actions -------------------------------------------------------------------------------
    def _command(self, event: viser.GuiEvent, name: str, payload: dict[str, float] | None) -> None:
        try:
            ok, message = self._actions.command(name, payload, event.client_id)
        except PermissionError as refusal:
            if event.client is not None:
                event.client.add_notification("Read-only page", str(refusal), color="red", auto_close_seconds=6.0)
            return
        self.reply.set(f"{name}: {'ok' if ok else 'FAILED'}{' — ' + message if message else ''}")

    def set_gains(self, gains: dict[str, float]) -> None:
        self.gamma1.value, self.gamma2.value, self.beta.value = gains["gamma1"], gains["gamma2"], gains["beta"]

    # -- per-tick updates ----------------------------------------------------------------------
    @property
    def window_s(self) -> float:
        return float(self.window.value)

    def show_robots(self, robots: tuple[str, ...]) -> None:
        """Offer the live daemons (the watched one stays listed even when it is gone)."""
        options = tuple(sorted(set(robots) | {self.robot.value}))
        if options != tuple(self.robot.options):
            self.robot.options = options

    def show_connection(self, state: str, sample_stamp_ns: int | None, age_s: float | None) -> None:
        self.state.set(state)
        self.sample_time.set("—" if sample_stamp_ns is None else format_clock(sample_stamp_ns))
        self.age.set("—" if age_s is None else f"{1e3 * age_s:.0f}")

    def show_health(self, level: str, reason: str) -> None:
        content = health_html(level, reason)
        if self.health.content != content:
            self.health.content = content

    def show_readouts(self, readouts: Readouts | None) -> None:
        if readouts is None:
            for readout in (self.force, self.deflection, self.tip_force, self.axial, self.error, self.contact):
                readout.set("—")
            return
        self.force.set(_number(readouts.force_magnitude_N, 3))
        self.deflection.set(_number(readouts.tip_deflection_mm, 4))
        self.tip_force.set(_number(readouts.tip_force_N, 3))
        self.axial.set(_number(readouts.axial_force_N, 3))
        self.error.set(_number(readouts.angular_error_deg, 2))
        state = ("in contact" if readouts.in_contact else "free") + ("" if readouts.valid else f", INVALID: {readouts.reason}")
        self.contact.set(state)

    def add_status(self, status: Status) -> None:
        self._status_window.add(status)

    def show_status(self) -> None:
        text = status_markdown(self._status_window)
        if self.status.content != text:
            self.status.content = text
        self.control.set(control_words(self._status_window.latest))

    def show_plots(self, wrench: History, estimate: History, error: History, now_s: float) -> None:
        window, back = self.window_s, float(self.look_back.value)
        self.force_plot.update(wrench, now_s, window, back)
        self.torque_plot.update(wrench, now_s, window, back)
        self.contact_plot.update(estimate, now_s, window, back)
        self.tip_force_plot.update(estimate, now_s, window, back)
        self.deflection_plot.update(estimate, now_s, window, back)
        self.error_plot.update(error, now_s, window, back)
