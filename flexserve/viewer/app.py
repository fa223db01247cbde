"""The viewer process: a Viser server, the Zenoh subscriptions and one paced update loop.

Data flow per tick (``update_rate_hz``, 30 Hz by default): drain the subscriptions (none of them
blocks or backs up zenoh: the scene streams are newest-wins, the plot streams small rings that drop
their oldest), append every sample to the plot histories, then draw the scene and the readouts from
the NEWEST sample only, all in one ``server.atomic()`` so a tick reaches the browser as one batch
(no half-updated frame, no backlog of stale ones), flushed at once instead of waiting for Viser's
next 1/60 s window. The loop sleeps to its next tick and never catches up on missed ticks (a tight
loop starves Viser's event loop). Plots refresh at ``PLOT_RATE_HZ``. A simulator that publishes its
SimStatus (``flexserve sim --zenoh-config``) and says it is behind real time is named in the health
banner; a real rig publishes none, and then nothing is said.

Commands (tare, reset, gains, re-arm) run only for a page opened with :attr:`ViewerApp.operator_url`
and of the page's own origin (:mod:`flexserve.viewer.access`); every other page is read-only.

A second thread looks for live daemons (liveliness) every ``DISCOVERY_PERIOD_S`` for the robot picker.

    config = load_viewer_config()
    with ViewerApp(config) as viewer:        # serves viewer.operator_url / viewer.url until stop()
        viewer.wait()                        # until Ctrl-C (KeyboardInterrupt) or stop()
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Self, TypeVar

import numpy as np
import viser
import zenoh
from scipy.spatial.transform import Rotation

from flexserve.bus import keys
from flexserve.bus.client import STREAM_KEYS, Bus, Subscription
from flexserve.bus.schema import (Estimate, Gains, Message, ReferenceNormal, RobotState, SchemaError, SimStatus, Status,
                                  WrenchBatch)
from flexserve.estimation.surfaces import angle_between_deg
from flexserve.model import ToolMount
from flexserve.viewer.access import AccessGuard
from flexserve.viewer.buffers import History
from flexserve.viewer.config import ViewerConfig
from flexserve.viewer.daemon_config import find_gains, find_mount, find_surface
from flexserve.viewer.panels import ESTIMATE_COLUMNS, WRENCH_COLUMNS, PanelActions, Panels, Readouts, viewer_health
from flexserve.viewer.scene import SceneFrame, ToolScene, surface_mesh

PLOT_RATE_HZ = 10.0
DISCOVERY_PERIOD_S = 2.0
#: no estimate for this long -> the connection is shown as stale
STALE_AFTER_S = 1.0
#: a simulator's SimStatus older than this is not shown (it sends one a second; a real rig sends none)
SIM_STATUS_MAX_AGE_S = 3.0
#: a reference normal older than this is not drawn (the daemon stopped publishing one)
REFERENCE_MAX_AGE_S = 0.5
#: ring depths of the plot streams, in messages: several ticks' worth, so a slow tick loses nothing
PLOT_RING_MESSAGES = {Estimate: 256, WrenchBatch: 512}
#: robot states kept to find the pose at an estimate's sample time (500 Hz: 0.25 s, several latencies)
POSE_RING_MESSAGES = 128
#: rows kept per second of plot history (wrench: one mean row per WrenchBatch; estimates: per sample)
HISTORY_ROWS_PER_S = 1000


def bus_config(config: ViewerConfig, zenoh_config_file: str | Path | None = None) -> dict | Path:
    """The viewer's Zenoh config: a JSON5 file if given (CLI, then viewer.toml), else a peer that
    connects to ``zenoh_connect`` and listens nowhere (the Bus adds scouting off and peer mode)."""
    path = zenoh_config_file if zenoh_config_file is not None else config.zenoh_config_file
    if path is not None:
        return Path(path)
    return {"connect": {"endpoints": list(config.zenoh_connect)}}


def _ring_subscription(bus: Bus, robot_id: str, message_type: type[Message], capacity: int) -> Subscription:
    """A decoded subscription on a RingChannel(capacity): the newest ``capacity`` messages are kept,
    the oldest dropped when the consumer is late, and zenoh is never blocked (a FIFO would block its
    delivery to the whole session when full). The caller closes it."""
    key = keys.RobotKeys(robot_id).key(STREAM_KEYS[message_type])
    return Subscription(bus.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity)), message_type)


@dataclass
class ViewerStats:
    """Counters of the running viewer (read by the GUI, the tests and the benchmark)."""

    ticks: int = 0
    draws: int = 0
    late_ticks: int = 0
    wrench_samples_lost: int = 0
    last_tick_s: float = 0.0
    max_tick_s: float = 0.0
    tick_errors: int = 0
    last_error: str = ""


M = TypeVar("M", bound=Message)


def _fresh(latest: tuple[M, float] | None, now_s: float, max_age_s: float) -> M | None:
    """The message of a (message, arrival [s]) pair, or None if there is none or it is too old."""
    if latest is None or now_s - latest[1] > max_age_s:
        return None
    return latest[0]


class _RobotFeed:
    """The subscriptions and plot histories of the robot being watched."""

    def __init__(self, bus: Bus, robot_id: str, history_s: float):
        self.robot_id = robot_id
        self.estimate = _ring_subscription(bus, robot_id, Estimate, PLOT_RING_MESSAGES[Estimate])
        self.wrench = _ring_subscription(bus, robot_id, WrenchBatch, PLOT_RING_MESSAGES[WrenchBatch])
        # a ring of recent poses: the tool is drawn at the pose of the estimate's own sample time
        self.robot_state = bus.subscribe(robot_id, RobotState, newest_only=True, capacity=POSE_RING_MESSAGES)
        self._recent_states: deque[RobotState] = deque(maxlen=POSE_RING_MESSAGES)  # batches, newest last
        self.reference = bus.subscribe(robot_id, ReferenceNormal, newest_only=True)
        self.status = bus.subscribe(robot_id, Status, newest_only=True)
        self.sim = bus.subscribe(robot_id, SimStatus, newest_only=True)
        rows = int(history_s * HISTORY_ROWS_PER_S)
        self.wrench_history = History(rows, len(WRENCH_COLUMNS))
        self.estimate_history = History(rows, len(ESTIMATE_COLUMNS))
        self.error_history = History(rows, 1)
        self.latest_estimate: Estimate | None = None
        self.latest_reference: tuple[ReferenceNormal, float] | None = None  # with arrival [s]
        self.latest_sim: tuple[SimStatus, float] | None = None  # with arrival [s]
        self.latest_status: Status | None = None
        self.new_statuses: list[Status] = []
        self._last_rdt: int | None = None

    @property
    def subscriptions(self) -> tuple[Subscription, ...]:
        return (self.estimate, self.wrench, self.robot_state, self.reference, self.status, self.sim)

    def drain(self, now_s: float) -> int:
        """Take everything queued; returns the wrench samples found missing (RDT sequence gaps)."""
        for state in self.robot_state.drain():
            if state.n_samples:
                self._recent_states.append(state)
        for reference in self.reference.drain():
            self.latest_reference = (reference, now_s)
        for sim in self.sim.drain():
            self.latest_sim = (sim, now_s)
        self.new_statuses = self.status.drain()
        if self.new_statuses:
            self.latest_status = self.new_statuses[-1]
        lost = 0
        stamps_ns, means = [], []  # one plot row per batch, appended together
        for batch in self.wrench.drain():
            if batch.n_samples == 0:
                continue
            first = int(batch.rdt_sequence[0])
            if self._last_rdt is not None and first > self._last_rdt + 1:
                lost += first - self._last_rdt - 1
            self._last_rdt = int(batch.rdt_sequence[-1])
            stamps_ns.append(batch.sample_stamp_ns[-1])
            means.append(batch.wrench_sensor.mean(axis=0))
        if stamps_ns:
            self.wrench_history.extend(np.array(stamps_ns) / 1e9, np.array(means))
        reference = self.reference_normal(now_s)
        for estimate in self.estimate.drain():
            if estimate.n_samples == 0 or not self._is_primary(estimate):
                continue
            self.latest_estimate = estimate
            time_s = estimate.sample_stamp_ns / 1e9
            tip, force = estimate.tip_position_nozzle, estimate.tip_force_nozzle
            self.estimate_history.extend(
                time_s, np.column_stack([tip[:, 1], tip[:, 2], force[:, 1], force[:, 2], estimate.axial_force_N,
                                         np.linalg.norm(force, axis=1)]))
            if reference is not None:
                error = np.where(estimate.in_contact, angle_between_deg(estimate.normal_world, reference), np.nan)
                self.error_history.extend(time_s, error[:, None])
        return lost

    def pose_at(self, stamp_ns: int | None) -> np.ndarray | None:
        """The TCP pose (6,) nearest in time to ``stamp_ns`` (the newest if None): the pose the
        estimate's contact point belongs to, so that the drawn tip and the contact marker agree
        even while the robot moves (the newest pose is one estimate latency ahead)."""
        if not self._recent_states:
            return None
        if stamp_ns is None:
            return self._recent_states[-1].tcp_pose_base[-1]
        stamps = np.concatenate([state.sample_stamp_ns for state in self._recent_states])
        poses = np.concatenate([state.tcp_pose_base for state in self._recent_states])
        return poses[int(np.argmin(np.abs(stamps - stamp_ns)))]

    def _is_primary(self, estimate: Estimate) -> bool:
        """The daemon publishes one Estimate per estimator; the scene shows the primary one (it alone
        carries the contact point and the normal), named by the status key."""
        primary = self.latest_status.estimator_name if self.latest_status is not None else ""
        if primary:
            return estimate.estimator == primary
        return bool(np.isfinite(estimate.normal_world).any())

    def reference_normal(self, now_s: float) -> np.ndarray | None:
        reference = _fresh(self.latest_reference, now_s, REFERENCE_MAX_AGE_S)
        return None if reference is None else reference.normal_world

    def simulator(self, now_s: float) -> SimStatus | None:
        """The simulator's newest SimStatus, or None when none arrived in ``SIM_STATUS_MAX_AGE_S``."""
        return _fresh(self.latest_sim, now_s, SIM_STATUS_MAX_AGE_S)

    def malformed(self) -> int:
        return sum(s.malformed for s in self.subscriptions)

    def close(self) -> None:
        for subscription in self.subscriptions:
            subscription.close()


def scene_frame(estimate: Estimate | None, tcp_pose: np.ndarray | None, reference_normal: np.ndarray | None) -> SceneFrame:
    """What to draw from the newest messages: the last sample of the newest estimate block.

    Arrows and trail sit at the contact point when in contact, else at the estimated tip; the
    reference normal only in contact.
    """
    if tcp_pose is not None:
        # a copy: decoded message arrays are read-only views, which scipy's Rotation refuses
        tcp, rotation = tcp_pose[:3], Rotation.from_rotvec(np.array(tcp_pose[3:])).as_matrix()
    else:
        tcp, rotation = np.zeros(3), np.eye(3)
    if estimate is None:
        return SceneFrame(tcp_position_m=tcp, R_world_tcp=rotation)
    in_contact = bool(estimate.in_contact[-1])
    contact = estimate.contact_point_world[-1]
    anchor = contact if in_contact and np.all(np.isfinite(contact)) else estimate.tip_position_world[-1]
    return SceneFrame(
        tcp_position_m=tcp,
        R_world_tcp=rotation,
        q=estimate.q[-1],
        contact_point_m=anchor if np.all(np.isfinite(anchor)) else None,
        in_contact=in_contact,
        estimated_normal=estimate.normal_world[-1],
        reference_normal=reference_normal if in_contact else None,
        contact_force_N=estimate.tip_force_world[-1],
    )


class ViewerApp:
    """Serves the viewer page and keeps it live. Use as a context manager, or start()/stop().

    bus: an open :class:`Bus` to share (e.g. in-process with the daemon; the caller keeps it and
    closes it); None opens one from the config, closed by :meth:`stop`.
    """

    def __init__(self, config: ViewerConfig, bus: Bus | None = None, zenoh_config_file: str | Path | None = None,
                 access: AccessGuard | None = None):
        self.config = config
        self.access = AccessGuard() if access is None else access
        self._owns_bus = bus is None
        self._bus = Bus(bus_config(config, zenoh_config_file)) if bus is None else bus
        self.stats = ViewerStats()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()  # guards _pending_robot, _pending_daemon_config and _robots
        self._pending_robot: str | None = None
        # (mount, surface mesh) from the daemon's config reply, for the loop thread to apply
        self._pending_daemon_config: tuple[ToolMount, tuple[np.ndarray, np.ndarray] | None] | None = None
        self._robots: tuple[str, ...] = ()
        self._pending_display: dict[str, bool] = {}
        self._trail_clear = threading.Event()
        self.server: viser.ViserServer | None = None
        self._feed: _RobotFeed | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> Self:
        config = self.config
        try:
            self.server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
            self.access.install(self.server, config.host)
            self.scene = ToolScene(self.server, config.scene, config.mount, config.surface)
            self.panels = Panels(self.server, config, PanelActions(
                command=self._command, select_robot=self._select_robot, clear_trail=self._trail_clear.set,
                show=self.show))
            self._feed = _RobotFeed(self._bus, config.robot_id, config.plot_history_s)
        except BaseException:
            self.stop()
            raise
        for target, name in ((self._loop, "viewer-loop"), (self._discover, "viewer-discovery")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the threads, undeclare the subscriptions, close an owned bus, stop the server."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout_s)
        self._threads.clear()
        if self._feed is not None:
            self._feed.close()
            self._feed = None
        if self._owns_bus:
            self._bus.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def wait(self) -> None:
        """Block until :meth:`stop` (from another thread) or KeyboardInterrupt."""
        while not self._stop.wait(0.2):
            pass

    @property
    def port(self) -> int:
        """The port actually served (Viser moves up from a busy one; port 0 picks a free one)."""
        assert self.server is not None, "ViewerApp not started"
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The read-only URL (anyone who can reach the port may watch)."""
        return f"http://{self.config.host}:{self.port}"

    @property
    def operator_url(self) -> str:
        """The URL with the access token: its page may tare, reset, set gains and re-arm."""
        return self.access.url(self.url)

    @property
    def robot_id(self) -> str:
        return self._feed.robot_id if self._feed is not None else self.config.robot_id

    # -- GUI actions (run on Viser's callback threads) --------------------------------------------
    def _select_robot(self, robot_id: str) -> None:
        with self._lock:
            self._pending_robot = robot_id

    def show(self, item: str, shown: bool) -> None:
        """Show or hide a display item (flexserve.viewer.config.DISPLAY_ITEM_NAMES); applied by the
        loop thread at its next tick, as a click on the item's toggle is."""
        with self._lock:
            self._pending_display[item] = shown

    def _command(self, name: str, payload: dict[str, float] | None, client_id: int | None) -> tuple[bool, str]:
        """Send a command for an operator client; PermissionError for a read-only one."""
        if not self.access.is_operator(client_id):
            raise PermissionError("this page is read-only: open the URL with ?token=… that the viewer printed at start")
        robot_id = self.robot_id
        try:
            message = None if payload is None else Gains(robot_id=robot_id, stamp_ns=time.time_ns(), **payload)
            reply = self._bus.command(robot_id, name, message)
        except (SchemaError, TimeoutError, RuntimeError, zenoh.ZError) as error:
            return False, str(error)
        return reply.ok, reply.message

    # -- threads -------------------------------------------------------------------------------
    def _discover(self) -> None:
        """Liveliness look-ups for the robot picker; the daemon's gains, tool mount and reference
        surface once it answers (the surface mesh is computed here, off the update loop)."""
        config_of: str | None = None
        while not self._stop.is_set():
            try:
                robots = tuple(self._bus.live_robots(timeout_s=1.0))
            except zenoh.ZError:
                robots = ()
            with self._lock:
                self._robots = robots
            robot_id = self.robot_id
            if config_of != robot_id and robot_id in robots:
                try:
                    snapshot = self._bus.get_config(robot_id, timeout_s=1.0).config
                except (SchemaError, TimeoutError, RuntimeError, zenoh.ZError):
                    snapshot = None  # no config queryable (yet): fallback gains, the viewer's own mount
                if snapshot is not None:
                    self.panels.set_gains(find_gains(snapshot))
                    mount = find_mount(snapshot) or self.config.mount
                    mesh = surface_mesh(find_surface(snapshot, self.config.surface) or self.config.surface)
                    with self._lock:
                        self._pending_daemon_config = (mount, mesh)
                    config_of = robot_id
            self._stop.wait(DISCOVERY_PERIOD_S)

    def _loop(self) -> None:
        period = 1.0 / self.config.update_rate_hz
        plot_every = max(1, round(self.config.update_rate_hz / PLOT_RATE_HZ))
        next_tick = time.monotonic()
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self._tick(plot=self.stats.ticks % plot_every == 0)
            except Exception as error:  # noqa: BLE001 - a bad message or GUI race must not stop the viewer
                self.stats.tick_errors += 1
                self.stats.last_error = f"{type(error).__name__}: {error}"
            self.stats.ticks += 1
            self.stats.last_tick_s = time.monotonic() - started
            self.stats.max_tick_s = max(self.stats.max_tick_s, self.stats.last_tick_s)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < 0:  # late: skip the missed ticks rather than run a backlog
                self.stats.late_ticks += 1
                next_tick = time.monotonic()
            else:
                self._stop.wait(delay)

    def _apply_pending(self) -> None:
        """On the loop thread: mount and surface from the daemon's config, a robot chosen in the GUI."""
        with self._lock:
            robot_id, self._pending_robot = self._pending_robot, None
            daemon_config, self._pending_daemon_config = self._pending_daemon_config, None
            display, self._pending_display = self._pending_display, {}
        for item, shown in display.items():
            self.scene.set_shown(item, shown)
        if daemon_config is not None:
            mount, mesh = daemon_config
            self.scene.set_mount(mount)
            self.scene.show_surface(mesh)
        if robot_id is None or self._feed is None or robot_id == self._feed.robot_id:
            return
        self._feed.close()
        self._feed = _RobotFeed(self._bus, robot_id, self.config.plot_history_s)
        self.scene.clear_trail()

    def _tick(self, plot: bool) -> None:
        self._apply_pending()
        feed = self._feed
        server = self.server
        if feed is None or server is None:
            return
        now_s = time.time_ns() / 1e9
        self.stats.wrench_samples_lost += feed.drain(now_s)
        if self._trail_clear.is_set():
            self._trail_clear.clear()
            self.scene.clear_trail()
        with self._lock:
            robots = self._robots
        estimate = feed.latest_estimate
        # after the drain: an estimate published while it ran is newer than the tick's start
        age_s = None if estimate is None else (time.time_ns() - estimate.stamp_ns) / 1e9
        with server.atomic():
            self._draw(feed, server, robots, estimate, age_s, now_s, plot)
        server.flush()  # send the tick now rather than at the end of Viser's 1/60 s window

    def _draw(self, feed: _RobotFeed, server: viser.ViserServer, robots: tuple[str, ...], estimate: Estimate | None,
              age_s: float | None, now_s: float, plot: bool) -> None:
        """One tick's scene and GUI updates (inside server.atomic())."""
        panels = self.panels
        panels.show_robots(robots)
        panels.show_connection(
            self._connection_state(feed.robot_id, robots, age_s, len(server.get_clients())),
            None if estimate is None else int(estimate.sample_stamp_ns[-1]),
            age_s,
        )
        for status in feed.new_statuses:
            panels.add_status(status)
        panels.show_status()
        panels.show_health(*viewer_health(feed.latest_status, age_s, STALE_AFTER_S, feed.simulator(now_s)))
        if panels.pause.value:
            return
        reference = feed.reference_normal(now_s)
        pose = feed.pose_at(None if estimate is None else int(estimate.sample_stamp_ns[-1]))
        frame = scene_frame(estimate, pose, reference)
        self.scene.draw(frame, float(panels.exaggeration.value), time.monotonic())
        if panels.follow.value:
            self.scene.follow(server.get_clients, frame)
        panels.show_readouts(None if estimate is None else Readouts.from_estimate(estimate, reference))
        if plot:
            panels.show_plots(feed.wrench_history, feed.estimate_history, feed.error_history, now_s)
        self.stats.draws += 1

    def _connection_state(self, robot_id: str, robots: tuple[str, ...], age_s: float | None, n_clients: int) -> str:
        alive = "daemon alive" if robot_id in robots else "no liveliness token"
        malformed = self._feed.malformed() if self._feed is not None else 0
        extra = f"; {malformed} malformed" if malformed else ""
        extra += f"; {self.stats.wrench_samples_lost} wrench samples lost" if self.stats.wrench_samples_lost else ""
        extra += f"; {self.stats.tick_errors} errors, last: {self.stats.last_error}" if self.stats.tick_errors else ""
        refused = self.access.counters
        extra += f"; {refused.foreign_origins} foreign-origin connections refused" if refused.foreign_origins else ""
        extra += "; controls read-only (access hook unavailable)" if not self.access.hooked else ""
        if age_s is None:
            return f"waiting for data ({alive}{extra})"
        if age_s > STALE_AFTER_S:
            return f"STALE: no estimate for {age_s:.1f} s ({alive}{extra})"
        return f"live ({alive}; {n_clients} browser{'s' if n_clients != 1 else ''}{extra})"


def run_viewer(config: ViewerConfig, zenoh_config_file: str | Path | None = None,
               on_started: Callable[[ViewerApp], None] | None = None, access: AccessGuard | None = None) -> int:
    """Serve until Ctrl-C; ``on_started`` gets the running app (e.g. to print its URL)."""
    with ViewerApp(config, zenoh_config_file=zenoh_config_file, access=access) as app:
        if on_started is not None:
            on_started(app)
        try:
            app.wait()
        except KeyboardInterrupt:
            pass
    return 0
