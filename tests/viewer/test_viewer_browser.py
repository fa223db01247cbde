"""The viewer in a real browser: headless Debian Chromium driven by playwright.

In this process: a synthetic daemon (schema-correct messages over Zenoh on a free loopback port,
tests/viewer/synthetic_daemon.py), a second one for the robot picker, and the viewer on a free port
connected to both. The page (opened with the operator token) must load, render the scene (pixel
check on a screenshot), show live values that agree with the published physics and change over
time, and its buttons must reach the daemon's queryables; a page opened without the token is
read-only, and a page of another origin cannot open the viewer's websocket at all. Screenshots go
to artifacts/.
"""

from __future__ import annotations

import datetime
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np
import pytest
from browser_support import ARTIFACTS, CHROMIUM, free_port, launch_chromium, read_field, read_fields
from PIL import Image
from synthetic_daemon import (
    CIRCLE_RADIUS_M,
    FRICTION,
    INITIAL_NORMAL_TILT_RAD,
    MOUNT,
    NORMAL_LOAD_N,
    SyntheticDaemon,
    SyntheticRates,
)

from flexserve.model import BeamModel
from flexserve.viewer.app import ViewerApp
from flexserve.viewer.config import SceneConfig, ViewerConfig
from flexserve.viewer.panels import PLOT_PANEL_PX

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} not installed (apt-get install chromium chromium-driver)")]

ROBOT, OTHER_ROBOT = "ur5e", "ur5e-b"
VIEWPORT = (1024, 700)  # small enough to keep software (SwiftShader) rendering cheap
PANEL_LEFT_PX = VIEWPORT[0] - 410  # the GUI panel covers the canvas right of this
PLOTS_TOP_PX = VIEWPORT[1] - PLOT_PANEL_PX[1] - 20  # the plots' panel covers the canvas below this


def wait_until(predicate: Callable[[], object], timeout_s: float, what: str) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Iterator[dict]:
    from playwright import sync_api  # a test dependency: imported here so that a missing Chromium skips first
    ports = (free_port(), free_port())
    with SyntheticDaemon(ROBOT, f"tcp/127.0.0.1:{ports[0]}") as daemon, \
         SyntheticDaemon(OTHER_ROBOT, f"tcp/127.0.0.1:{ports[1]}", SyntheticRates(estimate_hz=20.0, robot_hz=20.0, wrench_hz=10.0)) as other:
        config = ViewerConfig(port=0, robot_id=ROBOT, zenoh_connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports),
                              scene=replace(SceneConfig(), exaggeration=5.0))
        with ViewerApp(config) as viewer, sync_api.sync_playwright() as playwright:
            context = launch_chromium(playwright, tmp_path_factory.mktemp("chromium-profile"), *VIEWPORT)
            try:
                page = context.pages[0] if context.pages else context.new_page()
                page.set_default_timeout(20_000)
                opened = time.monotonic()
                page.goto(viewer.operator_url)
                page.wait_for_selector("canvas")
                wait_until(lambda: read_field(page, "Sample time") not in (None, "—"), 20.0, "the first live sample in the GUI")
                yield {"daemon": daemon, "other": other, "viewer": viewer, "page": page, "playwright": playwright,
                       "profiles": tmp_path_factory, "live_after_s": time.monotonic() - opened}
            finally:
                context.close()


def _screenshot(page, name: str) -> np.ndarray:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path), caret="initial", timeout=20_000)
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def test_page_serves_on_the_actual_port_on_loopback(rig) -> None:
    viewer = rig["viewer"]
    assert viewer.port > 0 and viewer.url == f"http://127.0.0.1:{viewer.port}"
    assert rig["page"].title() != ""


def _scene_pixels(image: np.ndarray) -> dict[str, float]:
    """Fractions/counts of pixels in the canvas region (below the SwiftShader notice, left of the
    GUI panel): anything not background, and the colours of the nozzle and the three arrows."""
    scene = image[170:PLOTS_TOP_PX, :PANEL_LEFT_PX]
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    return {
        "non_background": float(np.any(np.abs(scene - 255) > 30, axis=-1).mean()),
        "nozzle": int(((r > 150) & (g > 70) & (g < 200) & (b < 90) & (r - g > 40)).sum()),  # (235, 150, 30), shaded
        "estimated_normal": int(((r > 140) & (g < 80) & (b < 80)).sum()),  # (220, 30, 30)
        "reference_normal": int(((b - r > 70) & (b > 180) & (b - g > 30)).sum()),  # (30, 80, 230), lit paler
        "force": int(((g > 110) & (r < 90) & (b < 110)).sum()),  # (20, 160, 60)
        # (170, 200, 225) under the lights: a pale blue-grey, blue above red; a fraction of the canvas
        "surface": float(((b - r > 12) & (b - r < 90) & (g > r) & (r > 110) & (b > 170) & (b < 250)).mean()),
    }


def _scene_drawn(pixels: dict[str, float]) -> bool:
    return pixels["non_background"] > 0.01 and pixels["nozzle"] > 200 and min(
        pixels["estimated_normal"], pixels["reference_normal"], pixels["force"]) > 50


def test_webgl_canvas_shows_the_nozzle_and_arrows(rig) -> None:
    page = rig["page"]
    # the follow-the-tool camera moves in and the lighting settles: allow a few seconds
    time.sleep(1.0)
    deadline = time.monotonic() + 10.0
    while True:
        pixels = _scene_pixels(_screenshot(page, "viewer_scene.png"))
        if _scene_drawn(pixels) or time.monotonic() > deadline:
            break
        time.sleep(0.3)
    assert pixels["non_background"] > 0.01, f"canvas looks blank: {pixels}"
    assert _scene_drawn(pixels), f"nozzle or arrows missing from the canvas: {pixels}"


def _shown_stamp_ns(text: str) -> int:
    """Epoch ns of a GUI clock text HH:MM:SS.mmm (UTC, today)."""
    shown = datetime.datetime.strptime(text, "%H:%M:%S.%f").time()
    today = datetime.datetime.now(datetime.UTC).date()
    return int(datetime.datetime.combine(today, shown, tzinfo=datetime.UTC).timestamp() * 1e9)


def test_gui_shows_live_values_that_follow_the_published_physics(rig) -> None:
    page, daemon = rig["page"], rig["daemon"]
    labels = ["Sample time", "State", "|F| [N]", "Tip force [N]", "Axial force p [N]", "Tip deflection [mm]", "Contact"]
    first = read_fields(page, labels)
    time.sleep(0.5)
    shown = read_fields(page, labels)
    assert first["Sample time"] != shown["Sample time"], "the sample time readout did not change in 0.5 s"
    assert first["Tip force [N]"] != shown["Tip force [N]"], "the tip-force readout did not change in 0.5 s"
    stamp_ns = _shown_stamp_ns(shown["Sample time"])
    lag_s = (time.time_ns() - stamp_ns) / 1e9
    assert 0.0 <= lag_s < 2.0, f"sample time {shown['Sample time']} is {lag_s:.3f} s behind now"
    assert shown["State"].startswith("live (daemon alive")
    assert shown["Contact"] == "in contact"
    # the published physics at the shown sample time (ms resolution: ~1 mN of motion)
    truth = daemon.tool_state((stamp_ns - daemon.start_ns) / 1e9)
    force = truth["force_nozzle"]
    assert math.isclose(float(shown["|F| [N]"]), NORMAL_LOAD_N * math.hypot(1.0, FRICTION), abs_tol=2e-3)
    assert math.isclose(float(shown["Tip force [N]"]), math.hypot(force[1], force[2]), abs_tol=3e-3)
    assert math.isclose(float(shown["Axial force p [N]"]), -force[0], abs_tol=3e-3)
    deflection_mm = 1e3 * BeamModel().tip_compliance(-force[0]) * math.hypot(force[1], force[2])
    assert math.isclose(float(shown["Tip deflection [mm]"]), deflection_mm, rel_tol=5e-3)
    # the daemon's config queryable set the gain inputs and the tool mount (synthetic_daemon.CONFIG)
    assert [read_field(page, label) for label in ("γ1", "γ2", "β [1/s]")] == ["30", "20", "4"]
    np.testing.assert_allclose(rig["viewer"].scene.nozzle.position, MOUNT.r_tcp_nozzle_m)
    surface = rig["viewer"].scene.surface  # the daemon's reference plane z = 0, under the contact circle
    assert surface is not None and np.all(surface.vertices[:, 2] == 0.0)
    assert surface.vertices[:, :2].min() < -CIRCLE_RADIUS_M and surface.vertices[:, :2].max() > CIRCLE_RADIUS_M
    assert rig["viewer"].stats.wrench_samples_lost == 0 and rig["viewer"].stats.tick_errors == 0


def test_live_plots_show_the_recent_window(rig) -> None:
    page, viewer = rig["page"], rig["viewer"]
    assert page.locator(".uplot").count() == 6
    wait_until(lambda: len(viewer.panels.tip_force_plot.handle.data[0]) > 50, 5.0, "plot data")
    time_s, f_y, f_z = viewer.panels.tip_force_plot.handle.data
    contact_time, magnitude, p = viewer.panels.contact_plot.handle.data
    window = float(read_field(page, "Window [s]"))
    assert -window <= time_s.min() < time_s.max() <= 0.5  # seconds before now
    assert len(time_s) <= 300  # decimated to what a panel can show
    # p = N (cos of the tilt ... ) stays within the published range: between N cos(tilt) - mu N and N + mu N
    assert np.all((p > 1.5) & (p < NORMAL_LOAD_N * (1 + FRICTION)))
    if np.array_equal(time_s, contact_time):  # the same plot tick
        np.testing.assert_allclose(np.hypot(f_y, f_z) ** 2 + p**2, (NORMAL_LOAD_N * math.hypot(1.0, FRICTION)) ** 2, rtol=1e-9)
    np.testing.assert_allclose(magnitude, NORMAL_LOAD_N * math.hypot(1.0, FRICTION), rtol=1e-9)
    # axis labels with units; the torque in N·mm so that its ticks are plain numbers, not 0.00x
    titles = [page.locator(".uplot").nth(k).locator(".u-title").inner_text() for k in range(6)]
    assert titles[:2] == ["Sensor force [N]", "Sensor torque [N·mm]"] and "Tip deflection [µm]" in titles
    page.locator(".uplot").nth(2).scroll_into_view_if_needed()
    _screenshot(page, "viewer_plots.png")
    wrench_time, fx, fy, fz = viewer.panels.force_plot.handle.data
    assert len(wrench_time) > 10 and np.allclose(np.sqrt(fx**2 + fy**2 + fz**2), NORMAL_LOAD_N * math.hypot(1.0, FRICTION))


def test_reset_button_reaches_the_daemon_and_its_status_shows_it(rig) -> None:
    page, daemon = rig["page"], rig["daemon"]
    before = daemon.command_calls["reset"]
    page.get_by_role("button", name="Reset normal").click()
    wait_until(lambda: daemon.command_calls["reset"] == before + 1, 5.0, "cmd/reset to be called once")
    wait_until(lambda: read_field(page, "Last command") == f"reset: ok — reset #{before + 1}", 5.0, "the reply in the GUI")
    wait_until(lambda: page.get_by_text(f"normal estimator resets: {before + 1}").count() == 1, 5.0,
               "the daemon's status note in the GUI")
    # the restarted estimate starts tilted again: the angular-error readout jumps towards 28.6 deg
    error_deg = float(wait_until(lambda: read_field(page, "Normal error [deg]"), 2.0, "the error readout"))
    assert 10.0 < error_deg <= math.degrees(INITIAL_NORMAL_TILT_RAD) + 0.1
    _screenshot(page, "viewer_after_reset.png")


def test_tare_and_gains_buttons_call_their_queryables(rig) -> None:
    page, daemon = rig["page"], rig["daemon"]
    before = dict(daemon.command_calls)
    page.get_by_role("button", name="Tare").click()
    wait_until(lambda: daemon.command_calls["tare"] == before["tare"] + 1, 5.0, "cmd/tare")
    page.get_by_role("button", name="Apply gains").click()
    wait_until(lambda: daemon.command_calls["gains"] == before["gains"] + 1, 5.0, "cmd/gains")
    gains = daemon.last_gains
    assert (gains.gamma1, gains.gamma2, gains.beta, gains.robot_id) == (30.0, 20.0, 4.0, ROBOT)


def test_pause_freezes_the_scene(rig) -> None:
    page, viewer = rig["page"], rig["viewer"]
    checkbox = page.get_by_label("Pause")
    checkbox.check()
    wait_until(lambda: viewer.panels.pause.value, 3.0, "the pause checkbox to reach the server")
    draws = viewer.stats.draws
    time.sleep(0.4)
    assert viewer.stats.draws == draws
    checkbox.uncheck()
    wait_until(lambda: viewer.stats.draws > draws + 3, 3.0, "drawing to resume")


def test_robot_picker_lists_daemons_by_liveliness_and_switches(rig) -> None:
    page, viewer = rig["page"], rig["viewer"]
    wait_until(lambda: OTHER_ROBOT in viewer.panels.robot.options, 6.0, "the second daemon in the picker")
    picker = page.locator('div.mantine-Flex-root:has(label:text-is("Robot")) input').first
    for robot in (OTHER_ROBOT, ROBOT):
        picker.click()
        page.get_by_role("option", name=robot, exact=True).click()
        wait_until(lambda robot=robot: viewer.robot_id == robot, 3.0, f"the viewer to switch to {robot}")
        wait_until(lambda robot=robot: read_field(page, "Robot") == robot, 3.0, "the dropdown to show it")
        wait_until(lambda: (read_field(page, "State") or "").startswith("live (daemon alive"), 5.0, f"live data of {robot}")
    assert rig["other"].published_estimates > 0


def test_health_banner_controller_state_and_rearm(rig) -> None:
    page, daemon, viewer = rig["page"], rig["daemon"], rig["viewer"]
    wait_until(lambda: page.get_by_text("live data, no fault flagged").count() == 1, 5.0, "the green banner")
    assert read_field(page, "Controller").startswith("off")  # the synthetic daemon has no controller
    before = daemon.command_calls["control"]
    page.get_by_role("button", name="Re-arm control").click()
    wait_until(lambda: daemon.command_calls["control"] == before + 1, 5.0, "cmd/control")
    assert viewer.access.counters.foreign_origins == 0


def test_the_display_list_names_every_item_and_hides_one(rig) -> None:
    page, viewer = rig["page"], rig["viewer"]
    from flexserve.viewer.scene import DISPLAY_ITEMS
    for _name, label, _rgb in DISPLAY_ITEMS:
        assert page.get_by_label(label).count() == 1, f"no toggle for {label!r}"
    toggle = page.get_by_label("Estimated normal (red)")
    toggle.scroll_into_view_if_needed()
    toggle.uncheck()
    wait_until(lambda: not viewer.scene.estimated_normal.visible, 3.0, "the estimated normal to be hidden")
    time.sleep(0.5)  # drawn without it for a few ticks
    assert not viewer.scene.estimated_normal.visible and viewer.scene.reference_normal.visible
    _screenshot(page, "viewer_normal_hidden.png")
    toggle.check()
    wait_until(lambda: viewer.scene.estimated_normal.visible, 3.0, "the estimated normal to come back")
    # the reference surface and the frames are off at start, and the legend says so; one click shows them
    surface = page.get_by_label("Reference surface (light blue)")
    assert not surface.is_checked() and not viewer.scene.surface.visible
    assert page.get_by_text("off at start: tick it below").count() == 2
    assert not page.get_by_label("Frames: world, TCP").is_checked() and not viewer.scene.world.show_axes
    surface.scroll_into_view_if_needed()
    surface.check()
    wait_until(lambda: viewer.scene.surface.visible, 3.0, "the surface to be shown")
    time.sleep(1.0)  # drawn for a few ticks
    pixels = _scene_pixels(_screenshot(page, "viewer_surface_shown.png"))
    assert pixels["surface"] > 0.2, f"the surface toggle showed no surface: {pixels}"
    surface.uncheck()
    wait_until(lambda: not viewer.scene.surface.visible, 3.0, "the surface to be hidden again")
    # the rig draws with exaggeration 5: the drawn tip says so
    assert viewer.scene.exaggerated_tip.visible and "×5" in viewer.scene.exaggerated_tip.text


def test_a_page_without_the_token_is_read_only(rig) -> None:
    daemon, viewer = rig["daemon"], rig["viewer"]
    context = launch_chromium(rig["playwright"], rig["profiles"].mktemp("read-only-profile"), *VIEWPORT)
    try:
        page = context.pages[0] if context.pages else context.new_page()
        page.set_default_timeout(20_000)
        page.goto(viewer.url)
        wait_until(lambda: read_field(page, "Sample time") not in (None, "—"), 20.0, "live data on the read-only page")
        before, refused = dict(daemon.command_calls), viewer.access.counters.refused_actions
        page.get_by_role("button", name="Tare").click(no_wait_after=True)
        wait_until(lambda: page.get_by_text("Read-only page").count() >= 1, 5.0, "the refusal shown to this page")
        _screenshot(page, "viewer_read_only.png")
        assert viewer.access.counters.refused_actions == refused + 1
        time.sleep(0.3)
        assert daemon.command_calls == before
    finally:
        context.close()


_FOREIGN_PAGE = """<!doctype html><title>evil</title><script>
window.result = "pending";
const socket = new WebSocket("ws://127.0.0.1:%d", ["viser-v%s"]);
socket.onopen = () => { window.result = "open"; };
socket.onclose = (event) => { if (window.result === "pending") window.result = "refused " + event.code; };
</script>"""


def test_a_page_of_another_origin_cannot_open_the_websocket(rig) -> None:
    import http.server
    import threading

    import viser

    viewer, page = rig["viewer"], rig["page"]
    body = (_FOREIGN_PAGE % (viewer.port, viser.__version__)).encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *_args) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    before = viewer.access.counters.foreign_origins
    foreign = page.context.new_page()
    try:
        foreign.goto(f"http://127.0.0.1:{server.server_address[1]}/")
        result = wait_until(lambda: foreign.evaluate("window.result") != "pending" and foreign.evaluate("window.result"),
                            10.0, "the foreign page's websocket to settle")
        assert result.startswith("refused"), result
        assert viewer.access.counters.foreign_origins == before + 1
        assert viewer.access.counters.last_foreign_origin == f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        foreign.close()
        server.shutdown()
        server.server_close()
