"""Issue 12 items 5 (command keys) and 6 (authentication): the deploy layout through a real router.

A router opened with the shipped deploy/zenoh-router.json5 and deploy/zenoh-access-control.json5
(as `flexserve router` opens it), a daemon-like Bus with deploy/zenoh-daemon.json5, certificates
made by :mod:`flexserve.bus.auth` as install.sh makes them; only the endpoints are moved to free
127.0.0.1 ports and the /etc/flexserve paths to a temporary folder (install.sh's --confdir does the
same). An anonymous client (plain TCP, no certificate) may subscribe and read config, and nothing
else; an operator (the install's operator certificate, mTLS) may call commands.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from flexserve.bus import keys
from flexserve.bus.auth import PkiSettings, ensure_pki
from flexserve.bus.client import Bus, MessagePublisher, Subscription, command_request
from flexserve.bus.router import RouterSettings, router_config
from flexserve.bus.schema import CommandReply, ConfigSnapshot, Status
from flexserve.testing import free_port, wait_for

pytestmark = [
    pytest.mark.live,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed (the PKI is made with it)"),
]

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
SHIPPED_CONFDIR = "/etc/flexserve/"
ROBOT = "acl-test"
WAIT_S = 5.0
DENIED_WAIT_S = 0.8  # how long a denied query or message is given to (not) arrive


def deploy_file(name: str, confdir: Path) -> Path:
    """A shipped deploy Zenoh file copied into ``confdir`` with its paths there (install.sh --confdir)."""
    path = confdir / name
    path.write_text((DEPLOY / name).read_text().replace(SHIPPED_CONFDIR, f"{confdir}/"))
    return path


def deploy_config(name: str, confdir: Path, **endpoints: list[str]) -> zenoh.Config:
    """:func:`deploy_file` loaded, with the given ``listen`` / ``connect`` endpoints."""
    config = zenoh.Config.from_file(str(deploy_file(name, confdir)))
    for section, values in endpoints.items():
        config.insert_json5(f"{section}/endpoints", json.dumps(values))
    return config


def put_until_received(publisher: MessagePublisher, subscription: Subscription, rdt_lost: int) -> Status | None:
    """Put a Status until ``subscription`` gets one (a new route through the router settles late)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        publisher.put(Status(robot_id=ROBOT, stamp_ns=time.time_ns(), rdt_lost=rdt_lost))
        if (got := subscription.recv(timeout_s=0.2)) is not None:
            return got
    return None


@dataclass
class Deployment:
    daemon: Bus
    anonymous: Bus
    operator: Bus
    confdir: Path
    daemon_endpoint: str
    calls: list[bytes] = field(default_factory=list)


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    confdir = tmp_path_factory.mktemp("etc-flexserve")
    ensure_pki(PkiSettings(directory=confdir / "pki", addresses=("127.0.0.1",)))
    daemon_ep = f"tls/127.0.0.1:{free_port()}"
    router_tcp, router_tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        router = zenoh.open(router_config(RouterSettings(  # as `flexserve router` opens it
            config_file=deploy_file("zenoh-router.json5", confdir), listen=(router_tcp, router_tls), connect=(daemon_ep,),
            access_control_file=DEPLOY / "zenoh-access-control.json5")))
        stack.callback(router.close)
        daemon = stack.enter_context(Bus(deploy_config("zenoh-daemon.json5", confdir, listen=[daemon_ep])))
        wait_for(lambda: list(router.info.peers_zid()), WAIT_S, "the router's TLS link to the daemon")
        anonymous = stack.enter_context(Bus({"mode": "client", "connect": {"endpoints": [router_tcp]}}))
        operator = stack.enter_context(Bus(deploy_config("zenoh-operator.json5", confdir, connect=[router_tls])))
        deployment = Deployment(daemon, anonymous, operator, confdir, daemon_ep)

        def tare(payload: bytes) -> CommandReply:
            deployment.calls.append(payload)
            return CommandReply(robot_id=ROBOT, stamp_ns=time.time_ns(), ok=True, message="tared")

        daemon.serve_command(ROBOT, "tare", tare)
        daemon.serve(ROBOT, keys.CONFIG, lambda _p: ConfigSnapshot(robot_id=ROBOT, stamp_ns=1, config={"rate_hz": 500}))
        daemon.declare_alive(ROBOT)
        wait_for(lambda: operator.live_robots(timeout_s=0.5) == [ROBOT], WAIT_S, "the daemon's token at the operator")
        yield deployment


def test_anonymous_subscribes_and_reads_config(deployment: Deployment) -> None:
    status = deployment.anonymous.subscribe(ROBOT, Status)
    publisher = deployment.daemon.publisher(ROBOT, Status)
    wait_for(lambda: publisher.matching, WAIT_S, "the anonymous subscriber's declaration at the daemon")
    got = put_until_received(publisher, status, rdt_lost=7)
    assert got is not None and got.rdt_lost == 7
    assert deployment.anonymous.get_config(ROBOT, timeout_s=WAIT_S).config == {"rate_hz": 500}
    assert deployment.anonymous.live_robots(timeout_s=1.0) == [ROBOT]


def test_anonymous_cannot_run_a_command(deployment: Deployment) -> None:
    before = len(deployment.calls)
    with pytest.raises(TimeoutError, match="@cmd/tare"):
        deployment.anonymous.command(ROBOT, "tare", timeout_s=DENIED_WAIT_S)
    key = keys.RobotKeys(ROBOT).command("tare")
    replies = list(deployment.anonymous.session.get(key, payload=command_request("tare"), timeout=DENIED_WAIT_S))
    assert [r for r in replies if r.ok is not None] == []  # dropped at the router
    assert len(deployment.calls) == before


def test_anonymous_cannot_publish_or_declare_a_token(deployment: Deployment) -> None:
    watchers = [bus.subscribe(ROBOT, Status) for bus in (deployment.daemon, deployment.operator)]
    time.sleep(0.3)  # the watchers' declarations reach the router
    spoof = Status(robot_id=ROBOT, stamp_ns=time.time_ns(), rdt_lost=666)
    publisher = deployment.anonymous.publisher(ROBOT, Status)
    for _ in range(3):
        publisher.put(spoof)
        deployment.anonymous.session.put(keys.RobotKeys(ROBOT).status, b"\x00spoofed")
    token = deployment.anonymous.declare_alive("fake-robot")
    time.sleep(DENIED_WAIT_S)
    genuine = deployment.operator.publisher(ROBOT, Status)  # proves the watchers were listening all along
    received: list[list[Status]] = [[], []]
    deadline = time.monotonic() + WAIT_S
    while not all(received) and time.monotonic() < deadline:
        genuine.put(Status(robot_id=ROBOT, stamp_ns=time.time_ns(), rdt_lost=1))
        time.sleep(0.1)
        for got, watcher in zip(received, watchers):
            got += watcher.drain()
    assert all(received) and {m.rdt_lost for got in received for m in got} == {1}  # nothing spoofed arrived
    assert [w.malformed for w in watchers] == [0, 0]
    assert deployment.operator.live_robots(timeout_s=1.0) == [ROBOT]
    token.undeclare()


def test_operator_runs_a_command_and_may_publish(deployment: Deployment) -> None:
    before = len(deployment.calls)
    reply = deployment.operator.command(ROBOT, "tare", timeout_s=WAIT_S)
    assert reply.ok and reply.message == "tared"
    assert deployment.calls[before:] == [command_request("tare")]
    watcher = deployment.anonymous.subscribe(ROBOT, Status)
    publisher = deployment.operator.publisher(ROBOT, Status)
    token = deployment.operator.declare_alive("bench-2")
    got = put_until_received(publisher, watcher, rdt_lost=3)
    assert got is not None and got.rdt_lost == 3
    wait_for(lambda: deployment.anonymous.live_robots(timeout_s=0.5) == sorted([ROBOT, "bench-2"]), WAIT_S,
             "the operator's token at an anonymous observer")
    token.undeclare()


def test_wildcard_query_runs_no_command(deployment: Deployment) -> None:
    before = len(deployment.calls)
    answered = {}
    for selector in ("flexserve/**", f"flexserve/{ROBOT}/**", "flexserve/*/*/*", "flexserve/*/*"):
        replies = deployment.operator.session.get(selector, payload=command_request("tare"), timeout=DENIED_WAIT_S)
        answered[selector] = [str(r.ok.key_expr) for r in replies if r.ok is not None]
    config = [keys.RobotKeys(ROBOT).config]
    assert answered == {"flexserve/**": config, f"flexserve/{ROBOT}/**": config, "flexserve/*/*/*": [],
                        "flexserve/*/*": config}  # the queries reached the daemon, its commands did not see them
    assert len(deployment.calls) == before


def test_daemon_endpoint_refuses_sessions_without_a_certificate(deployment: Deployment) -> None:
    no_certificate = {
        "mode": "client", "connect": {"endpoints": [deployment.daemon_endpoint]},
        "transport": {"link": {"tls": {"root_ca_certificate": str(deployment.confdir / "pki" / "ca.pem")}}},
    }
    with pytest.raises(zenoh.ZError):
        Bus(no_certificate).close()
    stranger = PkiSettings(directory=deployment.confdir / "other-install")
    ensure_pki(stranger)  # a certificate from another install's CA is no better
    other = {**no_certificate, "transport": {"link": {"tls": {
        "root_ca_certificate": str(deployment.confdir / "pki" / "ca.pem"),
        "connect_certificate": str(stranger.certificate("operator")),
        "connect_private_key": str(stranger.key("operator")),
    }}}}
    with pytest.raises(zenoh.ZError):
        Bus(other).close()
