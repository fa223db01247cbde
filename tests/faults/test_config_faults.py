"""Issue: every user error in a configuration file is one line naming the key and the allowed range.

Each bad file is loaded as `flexserve run` loads it (in this process, fast); a few go through the
real command to show the user sees one line and no traceback.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from flexserve.config_loader import ConfigError
from flexserve.daemon.config import load_config
from flexserve.testing import free_port

BAD = {  # name: (file content, what the one line must name)
    "binary": (b"\x00\xff\xfe garbage \x80", "not UTF-8"),
    "5000-deep array": (("x = " + "[" * 5000 + "]" * 5000).encode(), "nested too deeply"),
    "unknown key": (b"[robot]\nidd = 1\n", "unknown key(s) idd"),
    "zenoh file missing": (b'[zenoh]\nconfig_file = "nope.json5"\n', "[zenoh] config_file = 'nope.json5'"),
    "zenoh file garbage": (b'[zenoh]\nconfig_file = "garbage.json5"\n', "[zenoh] config_file = 'garbage.json5'"),
    "zenoh file a folder": (b'[zenoh]\nconfig_file = "folder"\n', "[zenoh] config_file = 'folder'"),
    "control force over": (b"[control]\nenabled = true\nnormal_force_N = 1000.0\n", "normal_force_N = 1000.0: must be below"),
    "control speed over": (b"[control]\nenabled = true\nspeed_m_s = 50.0\n", "speed_m_s = 50.0: exceeds"),
    "waypoint 1e9 m": (b"[control]\nenabled = true\npath_m = [[1e9, 0, 0], [1e9, 0.1, 0]]\n", "within [-1.5, 1.5] m"),
    "tare 1e300 s": (b"[estimation]\ntare_at_start_s = 1e300\n", "tare_at_start_s = 1e+300: must be in [0, 60]"),
    "stale 1e9 s": (b"[estimation]\nrobot_stale_after_s = 1e9\n", "robot_stale_after_s = 1000000000.0: must be in"),
    "uio grid 0": (b'[estimation]\nuio_p_grid_step_N = 0.0\n', "uio_p_grid_step_N = 0.0: must be in [0.01, 10]"),
    "nan rate": (b"[estimation]\nsensor_rate_hz = nan\n", "sample_rate_hz = nan"),
    "port a string": (b'[ft_sensor]\nport = "x"\n', "ft_sensor.port = 'x': expected an integer"),
    "port out of range": (b"[ft_sensor]\nport = 70000\n", "port"),
    "elements 1e5": (b"[beam]\nn_elements = 100000\n", "n_elements = 100000: must be an integer in [1, 200]"),
    "negative length": (b"[beam]\nlength_m = -1\n", "length_m = -1.0"),
    "status rate 1e9": (b"[publish]\nstatus_rate_hz = 1e9\n", "status_rate_hz = 1000000000.0: must be in [0.1, 50]"),
    "holder mass inf": (b"[estimation]\nholder_mass_kg = inf\n", "holder_mass_kg = inf"),
    "threshold 0": (b"[estimation]\ncontact_force_threshold_N = 0\n", "contact_force_threshold_N = 0.0"),
    "estimator unknown": (b'[estimation]\nestimators = ["magic"]\n', "estimators"),
    "robot id with slash": (b'[robot]\nid = "a/b"\n', "id"),
    "a folder as config": (None, "is a folder"),
}


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    (tmp_path / "garbage.json5").write_text("{{{ not json")
    (tmp_path / "folder").mkdir()
    return tmp_path


@pytest.mark.unit
@pytest.mark.parametrize("name", list(BAD))
def test_a_bad_file_is_one_line_naming_the_key(folder, name):
    content, named = BAD[name]
    path = folder / "flexserve.toml"
    if content is None:
        path = folder / "folder"
    else:
        path.write_bytes(content)
    with pytest.raises(ConfigError) as error:
        load_config(path)
    text = str(error.value)
    assert "\n" not in text and named in text, text


@pytest.mark.live
def test_the_command_prints_one_line_and_no_traceback(folder):
    bad = folder / "bad.toml"
    bad.write_bytes(BAD["tare 1e300 s"][0])
    unusable = folder / "unusable.json5"  # parses, but its endpoint cannot be bound
    unusable.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/999.999.1.1:7447"]}}))
    port = free_port()
    endpoint = folder / "zenoh.json5"
    endpoint.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                    "scouting": {"multicast": {"enabled": False}}}))
    busy = folder / "busy.toml"
    busy.write_text(f'[zenoh]\nconfig_file = "unusable.json5"\n')
    for config in (bad, busy):
        result = subprocess.run([sys.executable, "-m", "flexserve", "run", "--config", str(config)],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, result.stderr
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr
