"""Issue: install as a robot PC does. `pip install .` (not editable) into a fresh virtual environment,
then `flexserve run` and `flexserve view` from another working directory find their shipped defaults."""

from __future__ import annotations

import json
import signal
import site
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

import pytest

from flexserve.testing import free_port

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.unit
def test_every_package_folder_is_listed_in_pyproject():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {"flexserve"} | {f"flexserve.{p.name}" for p in (REPO / "flexserve").iterdir()
                               if p.is_dir() and (p / "__init__.py").exists()}
    assert folders | {"flexserve.web_config"} == listed


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv with flexserve installed from source as a wheel; its dependencies come from this
    environment (a .pth file): only the build backend comes from the package registry."""
    target = tmp_path_factory.mktemp("robot-pc") / "venv"
    venv.create(target, with_pip=True)
    python = target / "bin" / "python"
    site_dir = Path(subprocess.check_output([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], text=True).strip())
    (site_dir / "dev-dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run([python, "-m", "pip", "install", "--no-deps", "--no-input", "-q", str(REPO)],
                   check=True, timeout=300, capture_output=True)
    return target


def _start_then_stop(command: list[str], cwd: Path, expect: str) -> str:
    process = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in process.stdout:
            lines.append(line)
            if expect in line:
                break
        process.send_signal(signal.SIGTERM)
        process.wait(15)
    finally:
        process.kill()
    return "".join(lines)


@pytest.mark.live
def test_a_regular_install_finds_its_defaults_from_any_folder(installed, tmp_path):
    python = installed / "bin" / "python"
    location = subprocess.check_output([python, "-c", "import flexserve, flexserve.config_loader as c; "
                                        "print(flexserve.__file__); print(c.shipped_file('flexserve.toml'))"],
                                       cwd=tmp_path, text=True).split()
    assert str(REPO) not in location[0] and Path(location[1]).is_file()  # the installed copy, not the checkout
    # the shipped defaults for everything but the Zenoh port (the default 7447 may be taken on a busy host)
    zenoh_file = tmp_path / "zenoh.json5"
    zenoh_file.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{free_port()}"]}}))
    (tmp_path / "flexserve.toml").write_text('[zenoh]\nconfig_file = "zenoh.json5"\n')
    out = _start_then_stop([str(installed / "bin" / "flexserve"), "run", "--config", "flexserve.toml"], tmp_path,
                           "flexserve run: robot")
    assert "flexserve run: robot 'ur5e'" in out and "Traceback" not in out, out
    out = _start_then_stop([str(installed / "bin" / "flexserve"), "view", "--port", "0"], tmp_path, "http://")
    assert "Traceback" not in out, out
