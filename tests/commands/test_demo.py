"""`flexserve demo` as a user meets it in the terminal: one clear line for every user error, the
start-up's own noise filtered, the URL with the access token only once live."""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from flexserve import demo
from flexserve.daemon.config import DEFAULT_CONFIG, load_config


def cli(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.unit
@pytest.mark.parametrize(("line", "noise"), [
    ("rtde 127.0.0.1:30004: [Errno 111] Connection refused", True),
    ("rtde 127.0.0.1:30004: no data package for 0.25 s", True),
    ("flexserve run: configuration error: x", False),
    ("Traceback (most recent call last):", False)])
def test_only_the_start_orders_own_noise_is_held_back(line: str, noise: bool) -> None:
    assert bool(demo.STARTUP_NOISE.search(line)) is noise


@pytest.mark.unit
def test_the_viewers_banner_and_urls_are_never_passed_on() -> None:
    for line in ("╭──────── viser ────────╮", "│   HTTP      │ http://127.0.0.1:8080   │",
                 "flexserve view: watching robot 'ur5e'", "  operator (may tare, reset, set gains, re-arm): http://x",
                 "(viser) Server stopped"):
        assert demo.ALWAYS_DROPPED.search(line), line
    assert not demo.ALWAYS_DROPPED.search("flexserve sim: 0.4 s behind real time")


@pytest.mark.unit
def test_the_zenoh_port_of_the_shipped_config_is_checked() -> None:
    assert demo.zenoh_listen_ports(load_config(DEFAULT_CONFIG).zenoh_config_path()) == [7447]


@pytest.mark.unit
def test_a_wrong_key_in_demo_config_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[robot]\nidd = "x"\n')
    assert demo.run(cli("--config", str(bad))) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "idd" in err and "allowed: id" in err and "Traceback" not in err


@pytest.mark.live
def test_a_busy_port_is_named_before_anything_starts(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        assert demo.run(cli("--port", str(port))) == 1
    err = capsys.readouterr().err
    assert f"viewer port {port}" in err and err.count("\n") == 1


@pytest.mark.live
def test_the_command_gives_no_traceback_for_a_bad_config(tmp_path: Path) -> None:
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\x00\xff[[[")
    done = subprocess.run([sys.executable, "-m", "flexserve", "demo", "--config", str(bad)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr and done.stderr.startswith("flexserve demo: ")
