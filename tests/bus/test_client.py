"""Two Zenoh sessions in this process, peer to peer on tcp/127.0.0.1:<free port>, scouting off."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from flexserve.bus import keys
from flexserve.bus.client import Bus, command_request, zenoh_config
from flexserve.bus.schema import (
    CommandReply,
    ConfigSnapshot,
    Estimate,
    Gains,
    Status,
    WrenchBatch,
    decode,
)
from flexserve.testing import free_port

WAIT_S = 3.0


def wait_until(condition, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


@pytest.fixture
def buses():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = Bus({"listen": {"endpoints": [endpoint]}})
    try:
        viewer = Bus({"connect": {"endpoints": [endpoint]}})
        try:
            yield daemon, viewer
        finally:
            viewer.close()
    finally:
        daemon.close()


def wrench_batch(n: int, first: int) -> WrenchBatch:
    seq = np.arange(first, first + n)
    return WrenchBatch(
        robot_id="ur5e",
        stamp_ns=time.time_ns(),
        host_receive_ns=seq * 128_000,
        sample_stamp_ns=seq * 128_000,
        wrench_sensor=np.outer(seq, np.ones(6)),
        rdt_sequence=seq,
        ft_sequence=seq,
        status=np.zeros(n),
    )


@pytest.mark.unit
def test_keys_are_single_chunks_under_the_robot_prefix():
    robot = keys.RobotKeys("ur5e-1")
    assert (robot.wrench_raw, robot.estimate, robot.alive) == (
        "flexserve/ur5e-1/wrench/raw",
        "flexserve/ur5e-1/estimate",
        "flexserve/ur5e-1/alive",
    )
    assert robot.command("gains") == "flexserve/ur5e-1/@cmd/gains" and robot.config == "flexserve/ur5e-1/config"
    assert zenoh.KeyExpr(keys.ALIVE_WILDCARD).intersects(zenoh.KeyExpr(robot.alive))
    assert not zenoh.KeyExpr(keys.ALIVE_WILDCARD).intersects(zenoh.KeyExpr(robot.status))
    assert zenoh.KeyExpr(keys.robot_wildcard("ur5e-1")).includes(zenoh.KeyExpr(robot.config))
    for name in keys.COMMANDS:  # a verbatim chunk: only the exact key (or one naming @cmd) reaches a command
        command = zenoh.KeyExpr(robot.command(name))
        for wildcard in (keys.robot_wildcard("ur5e-1"), "flexserve/**", "**", "flexserve/*/*/*"):
            assert not zenoh.KeyExpr(wildcard).intersects(command), (wildcard, name)
        assert zenoh.KeyExpr(keys.COMMAND_WILDCARD).includes(command)
    assert keys.robot_id_from_key(robot.reference_normal) == "ur5e-1"
    for bad in ("", "a/b", "ur*", "$x", "-lead", "x" * 65, 5):
        with pytest.raises(ValueError, match="robot_id"):
            keys.RobotKeys(bad)
    with pytest.raises(ValueError, match="not under"):
        keys.robot_id_from_key("other/ur5e/alive")


@pytest.mark.unit
def test_config_fills_only_unset_trap_keys():
    config = zenoh_config({"connect": {"endpoints": ["tcp/127.0.0.1:7447"]}})
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen/endpoints")) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    explicit = zenoh_config(
        '{mode: "client", listen: {endpoints: ["tcp/127.0.0.1:7448"]}, scouting: {multicast: {enabled: true}}}'
    )
    assert json.loads(explicit.get_json("mode")) == "client"
    assert json.loads(explicit.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(explicit.get_json("scouting/multicast/enabled")) is True
    with pytest.raises(ValueError, match="zenoh config"):
        zenoh_config({"mode": "sideways"})


@pytest.mark.live
def test_publish_subscribe_fifo_and_newest_wins(buses):
    daemon, viewer = buses
    recorder = viewer.subscribe("ur5e", WrenchBatch)
    newest = viewer.subscribe("ur5e", WrenchBatch, newest_only=True)
    newest_three = viewer.subscribe("ur5e", WrenchBatch, newest_only=True, capacity=3)
    other_robot = viewer.subscribe("ur3", WrenchBatch)
    publisher = daemon.publisher("ur5e", WrenchBatch)
    assert wait_until(lambda: publisher.matching)
    sent = [wrench_batch(16, 16 * k) for k in range(20)]
    for msg in sent:
        publisher.put(msg)
    received = []
    deadline = time.monotonic() + WAIT_S
    while len(received) < len(sent) and time.monotonic() < deadline:
        received += recorder.drain()
        time.sleep(0.01)
    assert received == sent
    assert newest.recv(timeout_s=WAIT_S) == sent[-1]
    assert newest.try_recv() is None
    assert newest_three.drain() == sent[-3:]
    assert other_robot.try_recv() is None and recorder.malformed == 0
    with pytest.raises(ValueError, match="robot_id 'ur5e'"):
        publisher.put(dataclasses.replace(sent[0], robot_id="ur3"))


@pytest.mark.live
def test_wildcard_subscription_and_malformed_payloads_are_counted(buses):
    daemon, viewer = buses
    every = viewer.subscribe(None, Status)
    status = daemon.publisher("ur5e", Status)
    assert wait_until(lambda: status.matching)
    daemon.session.put(keys.RobotKeys("ur3").status, b"\x00not a message")
    daemon.session.put(keys.RobotKeys("ur3").status, b'{"message_type": "Status", "schema_version": "9.0"}')
    status.put(Status(robot_id="ur5e", stamp_ns=time.time_ns(), rdt_lost=4))
    msg = every.recv(timeout_s=WAIT_S)
    assert msg is not None and msg.robot_id == "ur5e" and msg.rdt_lost == 4
    assert every.malformed == 2 and "9.0" in every.last_error and every.received == 1


@pytest.mark.live
def test_liveliness_discovery(buses):
    daemon, viewer = buses
    assert viewer.live_robots(timeout_s=0.5) == []
    token = daemon.declare_alive("ur5e")
    daemon.declare_alive("bench-2")
    assert wait_until(lambda: viewer.live_robots(timeout_s=0.5) == ["bench-2", "ur5e"])
    token.undeclare()
    assert wait_until(lambda: viewer.live_robots(timeout_s=0.5) == ["bench-2"])


@pytest.mark.live
def test_command_queryables(buses):
    daemon, viewer = buses
    resets, gains_seen = [], []

    def reset(payload):
        resets.append(payload)
        return CommandReply(robot_id="ur5e", stamp_ns=time.time_ns(), ok=True, message="normal estimator reset")

    def gains(payload):
        applied = decode(payload, Gains)  # SchemaError -> ok=False reply, by Bus.serve
        gains_seen.append(applied)
        return CommandReply(robot_id="ur5e", stamp_ns=time.time_ns(), ok=True, message=f"beta = {applied.beta}")

    daemon.serve_command("ur5e", "reset", reset)
    daemon.serve_command("ur5e", "gains", gains)
    daemon.serve(
        "ur5e", keys.CONFIG, lambda _: ConfigSnapshot(robot_id="ur5e", stamp_ns=time.time_ns(), config={"rate_hz": 500})
    )
    assert wait_until(lambda: _answers(viewer))
    reply = viewer.command("ur5e", "reset", timeout_s=WAIT_S)
    assert reply.ok and reply.message == "normal estimator reset"
    assert resets[-1] == command_request("reset")  # never an empty query

    good = Gains(robot_id="ur5e", stamp_ns=time.time_ns(), gamma1=25.0, gamma2=25.0, beta=5.0)
    assert viewer.command("ur5e", "gains", good, timeout_s=WAIT_S).message == "beta = 5.0"
    assert gains_seen == [good]
    bad = viewer.session.get(
        keys.RobotKeys("ur5e").command("gains"),
        payload=b'{"message_type": "Gains", "schema_version": "2.0", '
        b'"robot_id": "ur5e", "stamp_ns": 1, "gamma1": 1, "gamma2": 1, "beta": -2}',
        timeout=WAIT_S,
    )
    refused = decode(next(iter(bad)).ok.payload.to_bytes(), CommandReply)
    assert not refused.ok and "Gains.beta" in refused.message and len(gains_seen) == 1

    assert viewer.get_config("ur5e", timeout_s=WAIT_S).config == {"rate_hz": 500}
    daemon.serve_command("ur5e", "tare", lambda _: 1 / 0)  # a bug in a handler still gets an answer
    daemon.serve("bench-2", keys.CONFIG, lambda _: {}["missing"])
    assert wait_until(lambda: _answers(viewer, "tare"))
    failed = viewer.command("ur5e", "tare", timeout_s=WAIT_S)
    assert not failed.ok and failed.message.startswith("ZeroDivisionError")
    with pytest.raises(RuntimeError, match="flexserve/bench-2/config: refused: KeyError"):
        viewer.get_config("bench-2", timeout_s=WAIT_S)
    started = time.monotonic()
    with pytest.raises(TimeoutError, match="flexserve/ur3/@cmd/tare"):
        viewer.command("ur3", "tare", timeout_s=0.3)
    assert time.monotonic() - started < WAIT_S
    with pytest.raises(ValueError, match="command"):
        viewer.command("ur5e", "explode")


@pytest.mark.live
def test_commands_need_their_exact_key_and_a_payload(buses):
    """Issue 12 item 5: no wildcard query and no empty query runs a command (loopback, no access control)."""
    daemon, viewer = buses
    calls = []

    def tare(payload):
        calls.append(payload)
        return CommandReply(robot_id="ur5e", stamp_ns=time.time_ns(), ok=True, message="tared")

    daemon.serve_command("ur5e", "tare", tare)
    daemon.serve("ur5e", keys.CONFIG, lambda _: ConfigSnapshot(robot_id="ur5e", stamp_ns=1, config={}))
    assert wait_until(lambda: _answers(viewer, "tare"))
    calls.clear()
    for selector in ("flexserve/**", "flexserve/ur5e/**", "**"):
        replies = viewer.session.get(selector, payload=command_request("tare"), timeout=0.5)
        assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == ["flexserve/ur5e/config"], selector
    refusals = {}
    for selector, payload in (("flexserve/ur5e/@cmd/*", command_request("tare")), ("flexserve/*/@cmd/tare", b"x"),
                              ("flexserve/ur5e/@cmd/tare", None), ("flexserve/ur5e/@cmd/tare", b"")):
        (reply,) = viewer.session.get(selector, payload=payload, timeout=WAIT_S)
        refusals[selector, payload] = decode(reply.ok.payload.to_bytes(), CommandReply)
    assert calls == [] and not any(r.ok for r in refusals.values())
    assert "exact key" in refusals["flexserve/ur5e/@cmd/*", command_request("tare")].message
    assert "explicit payload" in refusals["flexserve/ur5e/@cmd/tare", None].message
    assert "explicit payload" in refusals["flexserve/ur5e/@cmd/tare", b""].message
    assert viewer.command("ur5e", "tare", timeout_s=WAIT_S).ok and calls == [command_request("tare")]
    for suffix in ("cmd/tare", "@cmd/tare"):
        with pytest.raises(ValueError, match="serve_command"):
            daemon.serve("ur5e", suffix, tare)
    with pytest.raises(ValueError, match="command = 'explode'"):
        daemon.serve_command("ur5e", "explode", tare)


def _answers(bus: Bus, command: str = "reset") -> bool:
    try:
        bus.command("ur5e", command, timeout_s=0.3)
        return True
    except TimeoutError:
        return False


@pytest.mark.live
def test_iteration_ends_when_the_bus_closes():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Bus({"listen": {"endpoints": [endpoint]}}) as daemon, Bus({"connect": {"endpoints": [endpoint]}}) as viewer:
        subscription = viewer.subscribe("ur5e", Estimate)
        seen = []
        reader = threading.Thread(target=lambda: seen.extend(subscription))
        reader.start()
        subscription.close()
        reader.join(WAIT_S)
        assert not reader.is_alive() and seen == []
        assert daemon.live_robots(timeout_s=0.2) == []


@pytest.mark.live
def test_process_with_callback_queryable_exits_promptly():
    """A declared callback queryable hangs interpreter exit unless the session closes (zenoh-python)."""
    script = f"""
import time
from flexserve.bus.client import Bus
from flexserve.bus.schema import CommandReply, Status
from flexserve.testing import free_port
with Bus({{"listen": {{"endpoints": ["tcp/127.0.0.1:{free_port()}"]}}}}) as bus:
    bus.serve_command("ur5e", "tare", lambda p: CommandReply(robot_id="ur5e", stamp_ns=time.time_ns(), ok=True))
    bus.subscribe("ur5e", Status)
    bus.declare_alive("ur5e")
print("done")
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30, check=False)
    assert result.returncode == 0 and result.stdout.strip() == "done", result.stderr
