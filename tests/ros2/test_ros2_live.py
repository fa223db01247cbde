"""ROS 2 over Zenoh on loopback: services answered as rmw_zenoh does, and the daemon end to end seen by a
plain Zenoh subscriber that knows only rmw_zenoh's formats (liveliness tokens, keys, attachments, CDR)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from rmw_formats import parse_token
from rosbags.typesys import Stores, get_typestore

from flexserve.core.step import EstimationStep, StepConfig
from flexserve.ros2 import keys, types
from flexserve.ros2.config import Ros2Config
from flexserve.ros2.node import Ros2Node
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.rig import RigConfig, SimulatedRig
from flexserve.sim.scenarios import make_scenario
from flexserve.testing import free_port, wait_for, write_loopback_daemon_config

pytestmark = pytest.mark.live
ROS = get_typestore(Stores.ROS2_KILTED)
TRIGGER_REQUEST = b"\x00\x01\x00\x00\x00"  # CDR of an empty std_srvs/srv/Trigger request
CLIENT_GID = bytes(range(100, 116))
STREAMING_STEP_NS = 10_000_000  # stamp steps up to this belong to an unbroken stretch of estimates


def _pair() -> tuple[zenoh.Session, zenoh.Session]:
    port = free_port()
    server = zenoh.open(zenoh.Config.from_json5(
        f'{{mode: "peer", listen: {{endpoints: ["tcp/127.0.0.1:{port}"]}}, scouting: {{multicast: {{enabled: false}}}}}}'))
    client = zenoh.open(zenoh.Config.from_json5(
        f'{{mode: "peer", connect: {{endpoints: ["tcp/127.0.0.1:{port}"]}}, scouting: {{multicast: {{enabled: false}}}}}}'))
    return server, client


def _call(client: zenoh.Session, key: str, attachment: bytes | None, payload: bytes = TRIGGER_REQUEST) -> zenoh.Reply:
    replies = list(client.get(key, payload=payload, attachment=attachment, timeout=3.0))
    assert len(replies) == 1, f"{key}: {len(replies)} replies"
    return replies[0]


def test_trigger_services_run_the_daemon_callback_and_echo_the_request_id() -> None:
    server, client = _pair()
    calls: list[str] = []
    node = Ros2Node(server, Ros2Config(enabled=True), "ur5e", EstimationStep(StepConfig()),
                    lambda name: (calls.append(name) or True, f"{name} done"))
    try:
        key = node.services["reset_normal"]
        assert key == f"0/flexserve/ur5e/reset_normal/std_srvs::srv::dds_::Trigger_/{types.service_type_hash()}"
        wait_for(lambda: list(client.liveliness().get(f"@ros2_lv/0/**/SS/**", timeout=1.0)), 10.0, "the service tokens")
        # the token can reach the client before the queryable's declaration does (a busy machine):
        # until the server answers, a get finds no one to ask, and the callback is not called
        wait_for(lambda: list(client.get(key, payload=TRIGGER_REQUEST, attachment=keys.attachment(41, time.time_ns(), CLIENT_GID),
                                         timeout=1.0)), 10.0, "the service to answer")
        calls.clear()
        reply = _call(client, key, keys.attachment(42, time.time_ns(), CLIENT_GID))
        data = reply.ok.payload.to_bytes()
        assert data[:4] == b"\x00\x01\x00\x00" and data[4] == 1  # CDR LE header, success = true
        assert data[12:-1].decode() == "reset_normal done"
        sequence, _stamp, gid = keys.parse_attachment(reply.ok.attachment.to_bytes())
        assert (sequence, gid) == (42, CLIENT_GID) and calls == ["reset_normal"]
        bad = _call(client, key, None)
        assert bad.err is not None and b"attachment" in bad.err.payload.to_bytes()
        assert node.malformed_requests == 1 and calls == ["reset_normal"]
    finally:
        node.close()
        client.close()
        server.close()


@dataclasses.dataclass
class Ros2Daemon:
    """`flexserve run` with [ros2] enabled (domain 7) against a simulated rig, and a bare Zenoh session beside it."""

    session: zenoh.Session
    tokens: list[str]


def _ros2_tokens(session: zenoh.Session) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/7/**", timeout=1.0) if r.ok is not None]


@pytest.fixture(scope="module")
def ros2_daemon(tmp_path_factory):
    loopback = write_loopback_daemon_config(tmp_path_factory.mktemp("ros2"))
    with loopback.config_file.open("a") as f:
        f.write("[ros2]\nenabled = true\ndomain_id = 7\n")
    daemon = subprocess.Popen([sys.executable, "-m", "flexserve", "run", "--config", str(loopback.config_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = zenoh.open(zenoh.Config.from_json5(
        f'{{mode: "peer", connect: {{endpoints: ["tcp/127.0.0.1:{loopback.ports["zenoh"]}"]}}, scouting: {{multicast: {{enabled: false}}}}}}'))
    rig = None
    try:
        # the node declares its services last: with both seen, every token is there
        tokens = wait_for(lambda: (t := _ros2_tokens(session)) and sum("/SS/" in x for x in t) == 2 and t, 60.0,
                          "the ROS 2 node's liveliness tokens")
        scenario = dataclasses.replace(make_scenario("plane"), approach_s=3.0)
        config = RigConfig(scenario="plane", ft_port=loopback.ports["ft"], http_port=loopback.ports["http"], rtde_port=loopback.ports["rtde"])
        rig = SimulatedRig(config, plant=Plant(scenario, PlantConfig(noise=config.plant_config().noise))).start()
        yield Ros2Daemon(session, tokens)
    finally:
        daemon.terminate()
        try:
            daemon.wait(timeout=15)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
        session.close()
        if rig is not None:
            rig.close()


def test_a_plain_zenoh_subscriber_discovers_the_node_and_decodes_wrenches_and_tf(ros2_daemon: Ros2Daemon) -> None:
    entries = [parse_token(t) for t in ros2_daemon.tokens]
    nodes = [e for e in entries if e["kind"] == "NN"]
    assert [(e["namespace"], e["node"]) for e in nodes] == [("/flexserve", "ur5e")]
    publishers = {e["topic"]: e for e in entries if e["kind"] == "MP"}
    assert {"/flexserve/ur5e/wrench/sensor", "/flexserve/ur5e/wrench/tip", "/tf", "/tf_static", "/diagnostics"} <= set(publishers)
    assert {e["topic"] for e in entries if e["kind"] == "SS"} == {"/flexserve/ur5e/tare", "/flexserve/ur5e/reset_normal"}

    def key(topic: str) -> str:  # design.md: <domain_id>/<fully qualified name>/<type name>/<type hash>
        e = publishers[topic]
        return f"{e['domain']}/{topic.strip('/')}/{e['type']}/{e['hash']}"

    assert publishers["/flexserve/ur5e/wrench/sensor"]["type"] == "geometry_msgs::msg::dds_::WrenchStamped_"
    wrench = ros2_daemon.session.declare_subscriber(key("/flexserve/ur5e/wrench/sensor"), zenoh.handlers.FifoChannel(20000))
    tf = ros2_daemon.session.declare_subscriber(key("/tf"), zenoh.handlers.FifoChannel(20000))
    samples, transforms = [], []
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and len(samples) < 2000:
        sample = wrench.handler.try_recv()
        while (other := tf.handler.try_recv()) is not None:
            transforms.append(other)
        if sample is None:
            time.sleep(0.005)
            continue
        samples.append(sample)
    assert len(samples) >= 2000, f"only {len(samples)} WrenchStamped in 30 s"
    decoded = [ROS.deserialize_cdr(s.payload.to_bytes(), "geometry_msgs/msg/WrenchStamped") for s in samples]
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in decoded])
    # per second of data while the rig streamed: on a loaded 2-core machine the simulated plant falls behind the
    # wall clock and the daemon has stretches without estimates, which no ROS 2 publisher can fill
    steps = np.diff(stamps)
    streaming = steps[steps <= STREAMING_STEP_NS]
    rate = len(streaming) / (streaming.sum() * 1e-9)
    attachments = [keys_parse(s.attachment.to_bytes()) for s in samples]
    sequences = np.array([a[0] for a in attachments])
    assert (np.diff(sequences) == 1).all(), f"{sequences[-1] - sequences[0] + 1 - len(sequences)} samples lost by sequence number"
    assert rate >= 495 and len(streaming) >= len(steps) // 4, (
        f"{rate:.1f} WrenchStamped per second of data over {len(streaming)} of {len(steps)} steps")
    assert {m.header.frame_id for m in decoded} == {"flexserve_ft_sensor"}
    assert len({a[2] for a in attachments}) == 1
    token = next(t for t in ros2_daemon.tokens if "%wrench%sensor/" in t)
    try:
        import xxhash  # rmw_zenoh's GID: XXH3-128 of the liveliness token, low 64 bits first
    except ImportError:
        pass
    else:
        digest = xxhash.xxh3_128(token.encode()).intdigest()
        assert attachments[0][2] == (digest & (2**64 - 1)).to_bytes(8, "little") + (digest >> 64).to_bytes(8, "little")
    assert transforms, "no /tf samples"
    message = ROS.deserialize_cdr(transforms[-1].payload.to_bytes(), "tf2_msgs/msg/TFMessage")
    assert [(t.header.frame_id, t.child_frame_id) for t in message.transforms] == [
        ("base", "flexserve_tcp"), ("flexserve_nozzle_root", "flexserve_nozzle_tip")]


def keys_parse(data: bytes) -> tuple[int, int, bytes]:
    """design.md: int64 sequence number, int64 source timestamp, then the GID with its length (16) first."""
    assert len(data) == 33 and data[16] == 16
    return int.from_bytes(data[:8], "little", signed=True), int.from_bytes(data[8:16], "little", signed=True), data[17:]


def test_the_daemons_reset_normal_service_runs_its_reset_command(ros2_daemon: Ros2Daemon) -> None:
    service = next(parse_token(t) for t in ros2_daemon.tokens if "/SS/" in t and "reset_normal" in t)
    key = f"{service['domain']}/{service['topic'].strip('/')}/{service['type']}/{service['hash']}"
    reply = _call(ros2_daemon.session, key, keys_attachment(9))
    data = reply.ok.payload.to_bytes()
    assert data[4] == 1, data  # success
    assert b"normal estimator reset" in data
    assert keys_parse(reply.ok.attachment.to_bytes())[0] == 9


def keys_attachment(sequence: int) -> bytes:
    """design.md's request attachment: sequence number, source timestamp, GID length 16 and the client GID."""
    return sequence.to_bytes(8, "little", signed=True) + time.time_ns().to_bytes(8, "little", signed=True) + bytes([16]) + CLIENT_GID
