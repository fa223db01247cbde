"""Viewer benchmark: first frame, updates per second delivered to headless browsers, publish -> browser lag.

A synthetic daemon (tests/viewer/synthetic_daemon.py) runs in its own process at the daemon's real
rates (estimates 100 blocks/s x 5 samples, robot state 500 Hz, raw wrench 7812 Hz in 16-sample
blocks, status 5 Hz); the viewer runs in this process; one (``--browsers``) Debian Chromium process (playwright)
open the page (the operator URL, as a user does). The first browser's page is timed from ``goto`` to
its first drawn 3D frame (the first draw whose pixels show the scene, stamped by the page) and to its first live
readout; it is opened once the viewer has live data, as ``flexserve demo`` hands out its URL. Inside each page a MutationObserver on the "Sample time" readout records the browser
clock (epoch ms) at every change together with the shown sample time, which the synthetic daemon
stamps at publish; so per browser:

* updates/s = distinct readout values per second of the measurement window;
* lag = browser clock at the DOM update - sample time = daemon publish -> Zenoh -> viewer tick ->
  websocket -> React commit (same host, same clock; the readout has ms resolution).

Where the browser's time goes, per delivered update: CPU of each Chromium process type (the
renderer runs the page's JS, the GPU process runs software WebGL) and, from the DevTools
Performance domain, the renderer main thread's task, script, layout and style time. The page applies
Viser's queued messages once per rendered frame, so with the canvas shown updates/s is the frame
rate, and the cost of one frame is what to cut. Without a GPU the software compositor reads every
frame of the canvas back, so the main thread's task time beyond its script is mostly waiting for
the GPU process to finish drawing that frame.

The first 3D frame is the first draw of the page whose pixels show the scene (not background)
where the canvas is the topmost element: the GUI panels floating over the canvas never count as
scene. The page stamps it with its own clock as the draw finishes; polling it from here, or taking
screenshots until one shows the scene (which this benchmark did before), would add the poll's own
delay, and a screenshot under a saturated CPU takes up to a second of the browser's time itself.
One screenshot afterwards checks that the scene is what the page shows.

``--render-costs`` bisects the scene instead (no figures above): it draws the page's frame again
and again, each display item shown and hidden in turn, and prints what each item
costs per drawn frame: the GPU process's CPU time (software WebGL runs there) and the wall time of
a draw that waits for its pixels. The draws are timed inside the page through three.js's developer
tools hook (``__THREE_DEVTOOLS__``), the same renderer the page uses.

Targets: first frame within 5 s; >= 20 updates/s with the 3D canvas in one software-WebGL browser
(>= 30 with the canvas hidden), lag p99 <= 100 ms. Needs /usr/bin/chromium and playwright.

    .venv/bin/python benchmarks/viewer.py [--seconds 10] [--rate 30] [--browsers 1] [--environment-map]
                                          [--fixed-dpr 0.5] [--hide-canvas] [--hidden surface,ghost]
                                          [--render-costs]
"""

from __future__ import annotations

import argparse
import datetime
import io
import multiprocessing
import os
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "viewer"))

from browser_support import CHROMIUM, free_port, launch_chromium, read_field
from proc import cpu_s, descendants
from synthetic_daemon import SyntheticDaemon, SyntheticRates

from flexserve.viewer.app import ViewerApp
from flexserve.viewer.config import DISPLAY_ITEM_NAMES, SceneConfig, ViewerConfig

ROBOT = "ur5e"
DAEMON_RATES = SyntheticRates(estimate_hz=100.0, samples_per_estimate=5, robot_hz=500.0, wrench_hz=7812.5 / 16,
                              samples_per_wrench=16, status_hz=5.0)

#: installs the observer; the page keeps (browser epoch ms, shown text) for every change
_OBSERVE_JS = """() => {
  for (const element of document.querySelectorAll('label')) {
    if (element.innerText.trim() !== 'Sample time') continue;
    const input = element.closest('.mantine-Flex-root').querySelector('input');
    window.__updates = [];
    new MutationObserver(() => {
      window.__updates.push([performance.timeOrigin + performance.now(), input.value]);
    }).observe(input, {attributes: true, attributeFilter: ['value']});
    return true;
  }
  return false;
}"""


def _process_cpu_s() -> dict[int, tuple[str, float]]:
    """(name, user + system CPU seconds) of every process descending from this one (Linux /proc);
    a Chromium child is named by its ``--type`` (renderer, gpu-process, utility, ...)."""
    own = {}
    for pid, cmdline in descendants(os.getpid()).items():
        try:
            cpu = cpu_s(pid)
        except OSError:  # gone meanwhile
            continue
        name = Path(cmdline.split(" ", 1)[0]).name
        if "chrom" in name:  # zygote children rewrite their command line into one space-separated string
            kind = re.search(r"--type=([a-z-]+)", cmdline)
            name = f"chromium {kind.group(1) if kind else 'browser'}"
        if pid != os.getpid():
            own[pid] = (name, cpu)
    return own


def _cpu_share(before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]], wall_s: float,
               match) -> float:
    """CPU of the matching processes over the window, in % of one core."""
    used = sum(cpu - before.get(pid, (name, 0.0))[1] for pid, (name, cpu) in after.items() if match(pid, name))
    return 100.0 * used / wall_s


#: DevTools Performance metrics of the renderer main thread [s], reported per update
RENDERER_METRICS = ("TaskDuration", "ScriptDuration", "LayoutDuration", "RecalcStyleDuration")


def _renderer_metrics(cdp) -> dict[str, float]:
    return {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"] if m["name"] in RENDERER_METRICS}


def _run_daemon(endpoint: str, stop: multiprocessing.synchronize.Event) -> None:
    with SyntheticDaemon(ROBOT, endpoint, DAEMON_RATES):
        stop.wait()


def _sample_ms(text: str, day: datetime.date) -> float:
    shown = datetime.datetime.strptime(text, "%H:%M:%S.%f").time()
    return datetime.datetime.combine(day, shown, tzinfo=datetime.UTC).timestamp() * 1e3


def _figures(updates: list[list], seconds: float) -> tuple[float, np.ndarray]:
    day = datetime.datetime.now(datetime.UTC).date()
    changes, previous = [], None
    for browser_ms, text in updates:
        if text != previous and text not in ("", "—"):
            changes.append((browser_ms, _sample_ms(text, day)))
        previous = text
    lag = np.array([b - s for b, s in changes])
    return len(changes) / seconds, lag


#: CSS pixels (x, y) of a grid over the 3D canvas where the canvas itself is the topmost element
#: (the hook of _RENDERER_HOOK_JS, installed in every page, defines it)
_CANVAS_PIXELS_JS = "() => window.__flexserveCanvasGrid()"


def _wait_viewer_live(viewer: ViewerApp, started_s: float) -> float:
    """Seconds from ``started_s`` until the viewer shows a first estimate. The pages are opened only
    then, as ``flexserve demo`` prints its URL only then: the first frame is the page's own time,
    not the synthetic daemon process's start-up."""
    deadline = started_s + 30.0
    while viewer.panels.sample_time.handle.value == "—":
        if time.monotonic() > deadline:
            raise TimeoutError("no live data at the viewer within 30 s of the synthetic daemon's start")
        time.sleep(0.05)
    return time.monotonic() - started_s


def _first_frame_s(page, opened_epoch_s: float) -> float | None:
    """Seconds from ``goto`` to the page's first draw with scene pixels, as the page stamped it.

    The page's own clock stamps the draw (:data:`_RENDERER_HOOK_JS`), so this process polling late
    does not delay the figure. One screenshot afterwards checks that the scene is what is shown."""
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        drawn_ms = page.evaluate("() => window.__flexserveFirstFrameMs")
        if drawn_ms is not None:
            if not _screenshot_shows_scene(page):
                print("warning: the first frame was drawn, but a screenshot taken after it shows no scene pixels")
            return drawn_ms / 1e3 - opened_epoch_s
        time.sleep(0.1)
    return None


def _screenshot_shows_scene(page) -> bool:
    points = np.array(page.evaluate(_CANVAS_PIXELS_JS), dtype=int).reshape(-1, 2)
    image = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)
    shown = image[np.clip(points[:, 1], 0, image.shape[0] - 1), np.clip(points[:, 0], 0, image.shape[1] - 1)]
    return bool(len(shown)) and np.any(np.abs(shown - 255) > BACKGROUND_TOLERANCE, axis=-1).mean() > SCENE_SHARE


#: share of the uncovered canvas grid points that must show the scene (not the white background)
SCENE_SHARE = 0.01
#: a colour channel further than this from the background's 255 is scene
BACKGROUND_TOLERANCE = 30
#: installed before the page's scripts: three.js announces each renderer to this hook. The wrapper
#: remembers the scene and camera of the page's own draws (for --render-costs) and, until it has
#: found one, reads back each draw to the canvas: the first whose pixels show the scene (on more
#: than SCENE_SHARE of the grid over the canvas where no GUI panel covers it, the one
#: _CANVAS_PIXELS_JS reads) is stamped in epoch ms. Reading back blocks until the draw is finished, so
#: the stamp is when the frame exists, and the search itself only ever makes the page slower.
_RENDERER_HOOK_JS = """
window.__THREE_DEVTOOLS__ = new EventTarget();
window.__flexserveRenderer = null;
window.__flexserveFirstFrameMs = null;
window.__flexserveCanvasGrid = (canvas = document.querySelector('canvas[data-engine]')) => {
  const box = canvas.getBoundingClientRect(), points = [];
  for (let y = box.top + 16; y < box.bottom; y += 32)
    for (let x = box.left + 16; x < box.right; x += 32)
      if (document.elementFromPoint(x, y) === canvas) points.push([Math.floor(x), Math.floor(y)]);
  return points;
};
const __flexserveGrid = {points: [], at: -Infinity};
function __flexserveShowsScene(renderer) {
  const gl = renderer.getContext(), canvas = gl.canvas, box = canvas.getBoundingClientRect();
  if (renderer.getRenderTarget() !== null || box.width === 0 || box.height === 0) return false;
  const now = performance.now();
  if (now - __flexserveGrid.at > 250) {  // panels may move: the uncovered grid, four times a second
    __flexserveGrid.points = window.__flexserveCanvasGrid(canvas);
    __flexserveGrid.at = now;
  }
  const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight, pixels = new Uint8Array(w * h * 4);
  gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
  let shown = 0;
  for (const [x, y] of __flexserveGrid.points) {
    const bx = Math.min(w - 1, Math.floor((x - box.left) * w / box.width));
    const by = Math.max(0, h - 1 - Math.floor((y - box.top) * h / box.height));  // WebGL rows run bottom-up
    const i = 4 * (by * w + bx), over = 255 - pixels[i + 3];  // premultiplied alpha over the white page
    const scene = (channel) => Math.abs(channel + over - 255) > BACKGROUND_TOLERANCE;
    if (scene(pixels[i]) || scene(pixels[i + 1]) || scene(pixels[i + 2])) shown++;
  }
  return __flexserveGrid.points.length > 0 && shown > SCENE_SHARE * __flexserveGrid.points.length;
}
window.__THREE_DEVTOOLS__.addEventListener('observe', (event) => {
  const renderer = event.detail;
  if (!renderer || !renderer.isWebGLRenderer || window.__flexserveRenderer) return;
  window.__flexserveRenderer = renderer;
  const render = renderer.render.bind(renderer);
  renderer.render = (scene, camera) => {
    renderer.__scene = scene; renderer.__camera = camera; render(scene, camera);
    if (window.__flexserveFirstFrameMs === null && __flexserveShowsScene(renderer))
      window.__flexserveFirstFrameMs = performance.timeOrigin + performance.now();
  };
});
""".replace("SCENE_SHARE", repr(SCENE_SHARE)).replace("BACKGROUND_TOLERANCE", repr(BACKGROUND_TOLERANCE))
#: draws the page's scene n times, each waiting for its pixels (a 1-pixel read); the fastest draw
#: [ms], the draw calls and the drawing buffer's size
_TIMED_DRAWS_JS = """(n) => {
  const renderer = window.__flexserveRenderer, gl = renderer.getContext(), pixel = new Uint8Array(4);
  let fastest = Infinity;
  for (let i = 0; i < n; i++) {
    const start = performance.now();
    renderer.render(renderer.__scene, renderer.__camera);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
    fastest = Math.min(fastest, performance.now() - start);
  }
  return [fastest, renderer.info.render.calls, gl.drawingBufferWidth, gl.drawingBufferHeight];
}"""
#: draws per timing and hide/show rounds per item in --render-costs
COST_DRAWS, COST_ROUNDS = 10, 2
#: canvas pixels per CSS pixel in --render-costs unless --fixed-dpr says otherwise: where Viser's
#: adaptive resolution settles in a software-WebGL browser, held fixed so that A and B draw alike
RENDER_COSTS_DPR = 0.75


def _gpu_process_cpu_s() -> float:
    return sum(cpu for name, cpu in _process_cpu_s().values() if name == "chromium gpu-process")


def _timed_draws(page) -> tuple[float, float, int, str]:
    """(GPU-process CPU per draw [ms], fastest draw [ms], draw calls, drawing buffer size)."""
    cpu0 = _gpu_process_cpu_s()
    fastest_ms, calls, width, height = page.evaluate(_TIMED_DRAWS_JS, COST_DRAWS)
    return 1e3 * (_gpu_process_cpu_s() - cpu0) / COST_DRAWS, fastest_ms, calls, f"{width}x{height}"


def _render_costs(viewer: ViewerApp, page) -> None:
    """Per display item: what hiding it saves per drawn frame (median over rounds). The page stays
    live (its items are drawn by the ticks); a timed batch of draws blocks the page's main thread,
    so no frame of its own falls inside it."""
    for name in DISPLAY_ITEM_NAMES:  # everything shown: each item's cost is then what hiding it saves
        viewer.show(name, True)
    time.sleep(1.0)
    _timed_draws(page)  # warm-up: an item hidden at start compiles its shader at its first draw
    cpu_ms, wall_ms, calls, size = _timed_draws(page)
    print(f"whole scene: GPU process {cpu_ms:.1f} ms CPU per draw, fastest draw {wall_ms:.1f} ms, {calls} draw calls, "
          f"drawing buffer {size} px; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for name in DISPLAY_ITEM_NAMES:
        saved_cpu, saved_wall = [], []
        for _round in range(COST_ROUNDS):  # shown and hidden in turn: a load that drifts cancels out
            shown = _timed_draws(page)
            viewer.show(name, False)
            time.sleep(0.3)  # the next ticks apply it
            hidden = _timed_draws(page)
            viewer.show(name, True)
            time.sleep(0.3)
            saved_cpu.append(shown[0] - hidden[0])
            saved_wall.append(shown[1] - hidden[1])
        print(f"{name:>17}: {np.median(saved_cpu):5.1f} ms GPU-process CPU, {np.median(saved_wall):5.1f} ms fastest draw, "
              f"{shown[2] - hidden[2]} draw calls per frame")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window [s]")
    parser.add_argument("--rate", type=float, default=30.0, help="viewer update_rate_hz")
    parser.add_argument("--browsers", type=int, default=1)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=800)
    parser.add_argument("--environment-map", action="store_true", help="viewer.scene.environment_map = true (off by default)")
    parser.add_argument("--fixed-dpr", type=float, default=None,
                        help="open the page with Viser's ?fixedDpr= (canvas pixels per CSS pixel; default: adaptive)")
    parser.add_argument("--hide-canvas", action="store_true",
                        help="hide the 3D canvas (no WebGL rendering): delivery to the GUI without software rendering")
    parser.add_argument("--hidden", default=None, help="comma-separated display items off at start, instead of the "
                        f"default's {','.join(SceneConfig().hidden_items)} ('' = all shown); any of {','.join(DISPLAY_ITEM_NAMES)}")
    parser.add_argument("--render-costs", action="store_true",
                        help="instead of the figures: each display item's cost per drawn frame (paused page)")
    args = parser.parse_args()
    hidden = SceneConfig().hidden_items if args.hidden is None else tuple(n for n in args.hidden.split(",") if n)
    if args.render_costs and args.fixed_dpr is None:  # Viser's adaptive DPR would change the canvas mid-bisect
        args.fixed_dpr = RENDER_COSTS_DPR
    if not CHROMIUM.exists():
        print(f"{CHROMIUM} not found: apt-get install chromium chromium-driver", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started_s = time.monotonic()
    stop = multiprocessing.get_context("spawn").Event()
    daemon = multiprocessing.get_context("spawn").Process(target=_run_daemon, args=(endpoint, stop), daemon=True)
    daemon.start()
    first_frame_s: float | None = None
    config = ViewerConfig(port=0, robot_id=ROBOT, update_rate_hz=args.rate, zenoh_connect=(endpoint,),
                          scene=SceneConfig(environment_map=args.environment_map, hidden_items=hidden))
    try:
        with ViewerApp(config) as viewer, sync_playwright() as playwright, tempfile.TemporaryDirectory() as profiles:
            contexts, pages = [], []
            viewer_live_s = _wait_viewer_live(viewer, started_s)
            try:
                for index in range(args.browsers):
                    context = launch_chromium(playwright, Path(profiles) / f"b{index}", args.width, args.height)
                    contexts.append(context)
                    page = context.pages[0] if context.pages else context.new_page()
                    page.set_default_timeout(30_000)
                    page.add_init_script(_RENDERER_HOOK_JS)
                    opened, opened_epoch_s = time.monotonic(), time.time()
                    suffix = "" if args.fixed_dpr is None else f"&fixedDpr={args.fixed_dpr:g}"
                    page.goto(viewer.operator_url + suffix)
                    if index == 0 and not args.hide_canvas:
                        first_frame_s = _first_frame_s(page, opened_epoch_s)
                    if args.hide_canvas:  # hide react-three-fiber's canvas root: out of view, Viser stops rendering
                        page.wait_for_selector("canvas[data-engine]")  # three.js's WebGL canvas
                        page.evaluate("() => { document.querySelector('canvas[data-engine]').parentElement"
                                      ".parentElement.style.display = 'none'; }")
                    pages.append(page)
                deadline = time.monotonic() + 30.0
                while any(read_field(p, "Sample time") in (None, "—") for p in pages):
                    if time.monotonic() > deadline:
                        raise TimeoutError("no live data in the browsers within 30 s")
                    time.sleep(0.1)
                first_live_s = time.monotonic() - opened
                time.sleep(2.0)  # warm-up: scene built, plots filled
                if args.render_costs:
                    _render_costs(viewer, pages[0])
                    return 0
                for page in pages:
                    assert page.evaluate(_OBSERVE_JS), "Sample time readout not found"
                cdp = contexts[0].new_cdp_session(pages[0])
                cdp.send("Performance.enable")
                ticks0, late0 = viewer.stats.ticks, viewer.stats.late_ticks
                metrics0 = _renderer_metrics(cdp)
                cpu0, children0, wall0 = resource.getrusage(resource.RUSAGE_SELF), _process_cpu_s(), time.monotonic()
                time.sleep(args.seconds)
                cpu1, children1 = resource.getrusage(resource.RUSAGE_SELF), _process_cpu_s()
                metrics1 = _renderer_metrics(cdp)
                wall = time.monotonic() - wall0
                ticks, late = viewer.stats.ticks - ticks0, viewer.stats.late_ticks - late0
                results = [page.evaluate("() => window.__updates") for page in pages]
                clients = len(viewer.server.get_clients())
                max_tick_ms = 1e3 * viewer.stats.max_tick_s
            finally:
                for context in contexts:
                    context.close()
    finally:
        stop.set()
        daemon.join(10.0)
        if daemon.is_alive():
            daemon.terminate()
            daemon.join(5.0)

    cpu_s = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    browsers_cpu = _cpu_share(children0, children1, wall, lambda pid, name: "chrom" in name)
    daemon_cpu = _cpu_share(children0, children1, wall, lambda pid, name: pid == daemon.pid)
    print(f"CPU over the window: {args.browsers} Chromium {browsers_cpu:.0f} %, synthetic daemon {daemon_cpu:.0f} % "
          f"(of one core; {os.cpu_count()} cores)")
    updates = max(1, len(_figures(results[0], wall)[1]))  # browser 1's: the per-update denominators
    kinds = sorted({name for name, _cpu in children1.values() if name.startswith("chromium")})
    per_kind = ", ".join(  # CPU share [% of a core] x wall [s] x 10 = CPU [ms]
        f"{kind.removeprefix('chromium ')} "
        f"{10 * wall * _cpu_share(children0, children1, wall, lambda _pid, name, k=kind: name == k) / updates:.0f}"
        for kind in kinds)
    thread = ", ".join(f"{name.removesuffix('Duration').lower()} {1e3 * (metrics1[name] - metrics0[name]) / updates:.0f}"
                       for name in RENDERER_METRICS if name in metrics0 and name in metrics1)
    print(f"browser CPU per update [ms] (all {args.browsers} browsers over browser 1's updates): {per_kind}; "
          f"browser 1 renderer main thread: {thread}")
    print(f"viewer: {args.rate:g} Hz configured, {ticks / wall:.1f} ticks/s, {late} late ticks, "
          f"max tick {max_tick_ms:.1f} ms, CPU {100 * cpu_s / wall:.0f} % of one core "
          f"(viewer + playwright client), {clients} browser clients, {args.width}x{args.height} px"
          f"{', 3D canvas hidden' if args.hide_canvas else ''}"
          f"{', environment map' if args.environment_map else ''}"
          f", hidden at start: {','.join(hidden) or 'none'}"
          f"{f', fixedDpr {args.fixed_dpr:g}' if args.fixed_dpr is not None else ''}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    ok = True
    if not args.hide_canvas:
        shown = "not within 30 s" if first_frame_s is None else f"{first_frame_s:.1f} s"
        print(f"first 3D frame after {shown} (target <= 5 s), first live readout after {first_live_s:.1f} s; "
              f"the page was opened once the viewer had live data, {viewer_live_s:.1f} s after the synthetic daemon's start")
        ok &= first_frame_s is not None and first_frame_s <= 5.0
    target_rate = (30.0 if args.hide_canvas else 20.0) * min(1.0, args.rate / 30.0)
    for index, updates in enumerate(results):
        rate, lag = _figures(updates, wall)
        if len(lag) == 0:
            print(f"browser {index + 1}: no updates")
            ok = False
            continue
        p50, p95, p99 = np.percentile(lag, [50, 95, 99])
        print(f"browser {index + 1}: {rate:.1f} updates/s; publish -> browser lag p50 {p50:.1f} ms, "
              f"p95 {p95:.1f} ms, p99 {p99:.1f} ms, max {lag.max():.1f} ms ({len(lag)} updates)")
        ok &= rate >= target_rate * 0.95 and p99 <= 100.0
    print(f"targets (first frame <= 5 s, >= {target_rate:g} updates/s, lag p99 <= 100 ms): {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
