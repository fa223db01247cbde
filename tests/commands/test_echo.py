"""`flexserve echo KEY`: key expressions, one JSON line per message, bad input as one clear line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest

from flexserve import echo
from flexserve.bus.schema import Status, WrenchBatch, decode, encode
from flexserve.testing import free_port

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "viewer"))
from synthetic_daemon import SyntheticDaemon, SyntheticRates  # noqa: E402 - the viewer tests' stand-in daemon


def cli(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    echo.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.unit
@pytest.mark.parametrize(("key", "robot", "full"), [
    ("status", "ur5e", "flexserve/ur5e/status"), ("/wrench/raw/", "arm-2", "flexserve/arm-2/wrench/raw"),
    ("flexserve/*/estimate", "ignored", "flexserve/*/estimate"), ("flexserve/ur5e/**", "x", "flexserve/ur5e/**")])
def test_short_keys_get_the_robot_prefix(key: str, robot: str, full: str) -> None:
    assert echo.key_expression(key, robot) == full


@pytest.mark.unit
def test_a_payload_becomes_one_json_line_and_garbage_an_error_line() -> None:
    status = Status(robot_id="ur5e", stamp_ns=5, ft_rate_hz=7812.0, notes=("Tare done.",))
    line, ok = echo.json_line("flexserve/ur5e/status", encode(status))
    document = json.loads(line)
    assert ok and document["key"] == "flexserve/ur5e/status"
    assert document["message"]["message_type"] == "Status" and document["message"]["notes"] == ["Tare done."]
    line, ok = echo.json_line("flexserve/ur5e/status", b"\x00garbage")
    assert not ok and "error" in json.loads(line)


@pytest.mark.unit
@pytest.mark.parametrize("argv", [("",), ("status", "--robot", "bad/id"), ("status", "--count", "0"),
                                  ("flexserve/a//b",)])
def test_bad_arguments_are_one_line_and_exit_2(argv: tuple[str, ...], capsys: pytest.CaptureFixture[str]) -> None:
    assert echo.run(cli(*argv)) == 2
    err = capsys.readouterr().err
    assert err.startswith("flexserve echo: ") and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.live
def test_echo_prints_a_running_daemons_messages(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rates = SyntheticRates(estimate_hz=20.0, robot_hz=20.0, wrench_hz=20.0, status_hz=10.0)
    with SyntheticDaemon("ur5e", endpoint, rates):
        assert echo.run(cli("wrench/raw", "--connect", endpoint, "--count", "3", "--duration", "20")) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    for line in lines:
        document = json.loads(line)
        assert document["key"] == "flexserve/ur5e/wrench/raw"
        assert document["message"]["message_type"] == "WrenchBatch" and len(document["message"]["wrench_sensor"]) == 16
    # the JSON is the schema's own: it decodes back into the message
    assert isinstance(decode(json.dumps(json.loads(lines[0])["message"]).encode()), WrenchBatch)
