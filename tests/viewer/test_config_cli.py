"""viewer.toml loading (errors name the key) and `flexserve view` as a process (serves offline, exits on SIGTERM)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import pytest
from browser_support import free_port

from flexserve.config_loader import ConfigError
from flexserve.model import ToolMount
from flexserve.viewer.config import DEFAULT_CONFIG_PATH, SceneConfig, SurfaceConfig, ViewerConfig, load_viewer_config


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "viewer.toml"
    path.write_text(textwrap.dedent(text))
    return path


@pytest.mark.unit
def test_shipped_config_is_the_documented_default() -> None:
    config = load_viewer_config(DEFAULT_CONFIG_PATH)
    assert config == ViewerConfig()
    assert (config.host, config.port, config.robot_id, config.update_rate_hz) == ("127.0.0.1", 8080, "ur5e", 30.0)
    assert config.zenoh_connect == ("tcp/127.0.0.1:7447",)
    assert config.mount == ToolMount()  # the viewer draws the nozzle where the daemon's default mount puts it


@pytest.mark.unit
def test_surface_and_overrides_are_read(tmp_path: Path) -> None:
    config = load_viewer_config(_write(tmp_path, """
        [viewer]
        port = 9000
        [viewer.scene]
        exaggeration = 10
        [viewer.surface]
        kind = "plane"
        plane_normal = [0.0, 0.342, 0.940]
        [viewer.surface.membrane]
        scale_z_m = 0.01
    """))
    assert config.port == 9000 and config.scene == SceneConfig(exaggeration=10.0)
    assert config.surface.kind == "plane" and config.surface.membrane.scale_z_m == 0.01
    assert config.surface.build().unit_normal[1] == pytest.approx(0.342 / (0.342**2 + 0.94**2) ** 0.5)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[viewer]\nport = -1", r"viewer\.port = -1"),
        ("[viewer]\nrobot_id = 'a/b'", r"viewer\.robot_id = 'a/b'"),
        ("[viewer]\nupdate_rate_hz = 1000.0", r"viewer\.update_rate_hz = 1000\.0"),
        ("[viewer]\nzenoh_connect = 'tcp/127.0.0.1:7447'", r"viewer\.zenoh_connect = "),
        ("[viewer.scene]\nexagerration = 2", r"viewer\.scene: unknown key\(s\) exagerration"),
        ("[viewer.scene]\nexaggeration = 80.0", r"scene\.exaggeration = 80\.0"),
        ("[viewer.scene]\nhidden_items = ['surfaces']", r"scene\.hidden_items = \['surfaces'\]: unknown item\(s\) surfaces; allowed: nozzle,"),
        ("[viewer.surface]\nkind = 'sphere'", r"viewer\.surface\.kind = 'sphere'"),
        ("[viewer.surface]\nkind = 'plane'\nplane_normal = [0.0, 0.0, -1.0]", r"surface\.plane_normal"),
        ("[viewer.surface.membrane]\nscale_xy_m = 0.0", r"viewer\.surface\.membrane: .*scale_xy_m"),
        ("[viewer.mount]\ntcp_to_sensor_offset_m = [0.0, 0.0]", r"viewer\.mount\.tcp_to_sensor_offset_m"),
        ("[daemon]\nx = 1", r"unknown table\(s\) daemon"),
        ("[viewer\nport = 1", r"viewer config .*viewer\.toml"),
    ],
)
@pytest.mark.unit
def test_config_errors_name_the_key(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_viewer_config(_write(tmp_path, text))


@pytest.mark.unit
def test_items_hidden_at_start_are_marked_in_the_legend(tmp_path: Path) -> None:
    from flexserve.viewer.panels import legend_html

    config = load_viewer_config(_write(tmp_path, "[viewer.scene]\nhidden_items = ['ghost', 'frames']"))
    assert config.scene.hidden_items == ("ghost", "frames") and SceneConfig().hidden_items == ("surface", "frames")
    rows = legend_html(config.scene.hidden_items).split("</div><div>")
    marked = [row for row in rows if "off at start" in row]
    assert len(marked) == 2 and "undeformed" in marked[0] and "Frames" in marked[1]


@pytest.mark.unit
def test_surface_config_validates_on_construction() -> None:
    with pytest.raises(ConfigError, match="surface.half_size_m"):
        SurfaceConfig(half_size_m=-1.0)


@pytest.mark.live
def test_flexserve_view_serves_the_page_offline_and_stops_on_sigterm(tmp_path: Path) -> None:
    config = _write(tmp_path, f"""
        [viewer]
        port = 0
        zenoh_connect = ["tcp/127.0.0.1:{free_port()}"]
    """)
    program = ("import argparse, sys; from flexserve.viewer.cli import add_arguments, run; "
               "p = argparse.ArgumentParser(); add_arguments(p); sys.exit(run(p.parse_args(sys.argv[1:])))")
    command = [sys.executable, "-c", program, "--config", str(config), "--robot", "cell-2"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url, lines = None, []
        deadline = time.monotonic() + 30.0
        while url is None and time.monotonic() < deadline and process.poll() is None:
            line = process.stdout.readline()
            lines.append(line)
            found = re.search(r"read-only: +(http://127\.0\.0\.1:\d+)$", line.rstrip())
            url = found.group(1) if found else None
        assert url is not None, "".join(lines)
        text = "".join(lines)
        assert "watching robot 'cell-2'" in text and re.search(rf"operator .*: {url}/\?token=[\w-]{{20,}}", text)
        with urllib.request.urlopen(url, timeout=10.0) as response:
            page = response.read().decode()
        assert "<html" in page.lower()
        # self-contained: no script, stylesheet or font fetched from another host
        assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=15.0) == 128 + signal.SIGTERM
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=5.0)
        process.stdout.close()
