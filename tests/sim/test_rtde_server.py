"""Simulated UR controller: wire behaviour checked with raw sockets and hand-written bytes."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from flexserve.devices.rtde import RTDEConnection
from flexserve.devices.rtde_protocol import (
    UR_RTDE_DEFAULT_OUTPUTS_5_23,
    ControllerVersion,
    Package,
    PackageFramer,
    PackageType,
    Recipe,
    RTDEInputInUse,
    RTDERecipeRefused,
    RTDEVariableNotFound,
    TextMessage,
    encode_package,
)
from flexserve.sim.rtde_server import (
    RTDEFaults,
    SimulatedURConfig,
    SimulatedURController,
    StaticRobotSource,
)

pytestmark = pytest.mark.live

h = bytes.fromhex
# Catch up on every late cycle (never skip) so timestamp steps stay exact on a loaded machine.
CATCH_UP = 10_000
POSE = (0.41, -0.12, 0.33, 3.0, 0.1, -0.2)


@pytest.fixture
def source() -> StaticRobotSource:
    return StaticRobotSource(POSE)


@pytest.fixture
def server(source) -> Iterator[SimulatedURController]:
    with SimulatedURController(source, SimulatedURConfig(port=0, max_catch_up_cycles=CATCH_UP)) as srv:
        yield srv


class RawPeer:
    """A bare TCP peer: send bytes, collect framed packages with a deadline."""

    def __init__(self, address: tuple[str, int], receive_buffer: int | None = None) -> None:
        self.sock = socket.socket()
        if receive_buffer is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
        self.sock.settimeout(1.0)
        self.sock.connect(address)
        self.framer = PackageFramer()
        self.received = b""

    def exchange(self, data: bytes, n_packages: int = 1) -> list[Package]:
        self.sock.sendall(data)
        return self.packages(n_packages)

    def packages(self, n: int, timeout_s: float = 1.0) -> list[Package]:
        out: list[Package] = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < deadline:
            chunk = self.sock.recv(65536)
            if not chunk:
                break
            self.received += chunk
            out += self.framer.feed(chunk)
        return out

    def close(self) -> None:
        self.sock.close()


def _connection(srv: SimulatedURController) -> RTDEConnection:
    host, port = srv.address
    return RTDEConnection(host, port, reply_timeout_s=1.0)


def test_handshake_bytes_exactly_as_captured_from_ur_rtde(server):
    peer = RawPeer(server.address)
    try:
        peer.sock.sendall(h("0005 56 0002"))
        assert peer.packages(1) == [Package(ord("V"), b"\x01")]
        peer.sock.sendall(h("0003 76"))
        assert peer.packages(1) == [Package(ord("v"), h("00000005 00000017 00000000 00000000"))]
        peer.sock.sendall(h("0025 4f 407f400000000000") + b"timestamp,actual_TCP_pose,")  # trailing comma
        assert peer.packages(1) == [Package(ord("O"), b"\x01DOUBLE,VECTOR6D")]
        peer.sock.sendall(h("0003 53"))
        first, second, *_ = peer.packages(2)
        assert first == Package(ord("S"), b"\x01")  # the reply comes before any data
        assert second.type == ord("U") and len(second.payload) == 57 and second.payload[0] == 1
        (timestamp, *pose) = struct.unpack(">7d", second.payload[1:])
        assert pose == list(POSE)
        assert timestamp == pytest.approx(round(timestamp / 0.002) * 0.002, abs=1e-9)
        peer.sock.sendall(h("0003 50"))
        deadline = time.monotonic() + 1.0
        tail: list[Package] = []
        while Package(ord("P"), b"\x01") not in tail and time.monotonic() < deadline:
            tail += peer.packages(1)
        assert Package(ord("P"), b"\x01") in tail
        peer.sock.settimeout(0.1)
        with pytest.raises(TimeoutError):  # paused: nothing more
            peer.sock.recv(1)
    finally:
        peer.close()


def test_protocol_version_other_than_2_rejected(server):
    peer = RawPeer(server.address)
    try:
        assert peer.exchange(h("0005 56 0001")) == [Package(ord("V"), b"\x00")]
        assert peer.exchange(h("0005 56 0003")) == [Package(ord("V"), b"\x00")]
    finally:
        peer.close()


def test_every_ur_rtde_default_variable_has_its_exact_type(server):
    # Independent list from docs/protocols.md §2.9 / the UR type table, in ur-rtde's request order.
    v6, d = "VECTOR6D", "DOUBLE"
    expected = (
        [d] + [v6] * 14 + ["UINT64", v6, d, "INT32", "VECTOR6INT32", "INT32", "VECTOR3D"] + [d] * 6
        + [v6, "UINT64", "UINT32"] + [d] * 4 + ["UINT32", "UINT32", v6, v6, d, "VECTOR3D", v6]
        + ["INT32"] * 9 + [d] * 8
    )  # fmt: skip
    connection = _connection(server)
    try:
        recipe = connection.setup_outputs(UR_RTDE_DEFAULT_OUTPUTS_5_23, 500.0)
        assert list(recipe.types) == expected
        connection.start()
        (_, package), *_ = _first_data(connection)
        assert len(package.payload) + 3 == 1228
    finally:
        connection.close()


def _first_data(connection: RTDEConnection, timeout_s: float = 1.0) -> list[tuple[int, Package]]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        items = [(t, p) for t, p in connection.read(0.1) if p.type == PackageType.DATA_PACKAGE]
        if items:
            return items
    raise AssertionError("no data package")


def _collect(connection: RTDEConnection, recipe: Recipe, seconds: float) -> list[dict]:
    rows, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        rows += [recipe.unpack(p.payload) for _, p in connection.read(0.05) if p.type == PackageType.DATA_PACKAGE]
    return rows


def test_not_found_for_unknown_and_for_injected_names(server):
    server.set_faults(RTDEFaults(not_found=frozenset({"actual_TCP_force"})))
    connection = _connection(server)
    try:
        with pytest.raises(RTDEVariableNotFound) as error:
            connection.setup_outputs(["timestamp", "actual_TCP_force", "bogus_variable"], 500.0)
        assert error.value.names == ("actual_TCP_force", "bogus_variable")
        with pytest.raises(RTDEVariableNotFound):
            connection.setup_inputs(["input_double_register_48"])
        assert server.stats().output_requests[-1].recipe_id == 0
    finally:
        connection.close()


def test_frequency_above_500_refused_with_a_text_message_and_start_fails(server):
    peer = RawPeer(server.address)
    try:
        reply = peer.exchange(encode_package(ord("O"), struct.pack(">d", 1000.0) + b"timestamp"), 2)
        message, setup = reply
        assert message.type == ord("M")
        text = message.payload[1 : 1 + message.payload[0]].decode()
        assert "1000" in text and "500" in text
        assert setup == Package(ord("O"), b"\x00DOUBLE")  # recipe id 0: not created
        assert peer.exchange(h("0003 53")) == [Package(ord("S"), b"\x00")]
    finally:
        peer.close()
    assert [r.recipe_id for r in server.stats().output_requests] == [0]


def test_our_client_names_the_reason_of_a_refused_recipe():
    config = SimulatedURConfig(port=0, max_catch_up_cycles=CATCH_UP, max_frequency_hz=125.0)  # a CB3-like limit
    with SimulatedURController(StaticRobotSource(), config) as srv:
        connection = _connection(srv)
        try:
            with pytest.raises(RTDERecipeRefused, match="200 Hz outside"):
                connection.setup_outputs(["timestamp"], 200.0)
        finally:
            connection.close()


def test_timestamp_steps_and_pacing_without_drift(server):
    connection = _connection(server)
    try:
        recipe = connection.setup_outputs(["timestamp", "actual_TCP_pose"], 500.0)
        connection.start()
        t_host0 = time.monotonic()
        rows = _collect(connection, recipe, 1.2)
        t_host = time.monotonic() - t_host0
    finally:
        connection.close()
    timestamps = np.array([r["timestamp"] for r in rows])
    np.testing.assert_allclose(np.diff(timestamps), 0.002, atol=1e-9)  # no skipped or repeated cycle
    assert abs((timestamps[-1] - timestamps[0]) - t_host) < 0.1  # paced on the host clock
    assert all(r["actual_TCP_pose"] == POSE for r in rows)


def test_several_clients_each_with_its_own_recipe_and_rate(server):
    fast, slow, odd = _connection(server), _connection(server), _connection(server)
    try:
        recipes = [
            fast.setup_outputs(["timestamp"], 500.0),
            slow.setup_outputs(["timestamp", "robot_mode"], 125.0),
            odd.setup_outputs(["timestamp", "safety_mode"], 300.0),
        ]
        for c in (fast, slow, odd):
            c.start()
        results: dict[int, list[dict]] = {}
        threads = [
            threading.Thread(target=lambda i=i, c=c, r=r: results.__setitem__(i, _collect(c, r, 0.6)))
            for i, (c, r) in enumerate(zip((fast, slow, odd), recipes, strict=True))
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(3.0)
    finally:
        for c in (fast, slow, odd):
            c.close()
    steps = [np.diff([r["timestamp"] for r in results[i]]) for i in range(3)]
    np.testing.assert_allclose(steps[0], 0.002, atol=1e-9)
    np.testing.assert_allclose(steps[1], 0.008, atol=1e-9)
    assert set(np.round(steps[2] / 0.002).astype(int)) == {1, 2}  # 300 Hz: nearest 500 Hz cycles
    assert np.mean(steps[2]) == pytest.approx(1 / 300, rel=0.02)
    assert all(r["robot_mode"] == 7 for r in results[1]) and all(r["safety_mode"] == 1 for r in results[2])


def test_client_that_stops_reading_is_dropped_others_keep_streaming():
    config = SimulatedURConfig(
        port=0, max_catch_up_cycles=CATCH_UP, slow_reader_timeout_s=0.3, send_buffer_bytes=8192, max_queued_bytes=16384
    )
    with SimulatedURController(StaticRobotSource(), config) as srv:
        lazy = RawPeer(srv.address, receive_buffer=4096)
        reader = _connection(srv)
        try:
            names = ",".join(UR_RTDE_DEFAULT_OUTPUTS_5_23).encode()
            lazy.exchange(encode_package(ord("O"), struct.pack(">d", 500.0) + names))
            lazy.sock.sendall(h("0003 53"))  # start, then never read again
            recipe = reader.setup_outputs(["timestamp"], 500.0)
            reader.start()
            rows = _collect(reader, recipe, 1.0)
            stats = srv.stats()
            assert stats.slow_readers_dropped == 1 and stats.connections_open == 1
            assert stats.data_packages_skipped > 0  # while queued, only newer data was offered
            np.testing.assert_allclose(np.diff([r["timestamp"] for r in rows]), 0.002, atol=1e-9)
        finally:
            lazy.close()
            reader.close()


def test_input_recipe_in_use_until_the_owner_leaves(server, source):
    owner, other = _connection(server), _connection(server)
    try:
        recipe = owner.setup_inputs(["input_double_register_24", "input_int_register_3"])
        assert recipe.types == ("DOUBLE", "INT32")
        with pytest.raises(RTDEInputInUse) as error:
            other.setup_inputs(["input_int_register_3", "input_int_register_4"])
        assert error.value.names == ("input_int_register_3",)
        owner.send(recipe.encode_data_package({"input_double_register_24": 2.5, "input_int_register_3": -7}))
        readback = other.setup_outputs(["timestamp", "input_double_register_24", "input_int_register_3"], 500.0)
        other.start()
        deadline = time.monotonic() + 1.0
        row: dict = {}
        while row.get("input_int_register_3") != -7 and time.monotonic() < deadline:
            row = readback.unpack(_first_data(other)[-1][1].payload)
        assert row["input_double_register_24"] == 2.5 and row["input_int_register_3"] == -7
        assert source.inputs == {"input_double_register_24": 2.5, "input_int_register_3": -7}
        owner.close()
        deadline = time.monotonic() + 1.0
        while server.stats().connections_open > 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        third = _connection(server)
        try:
            assert third.setup_inputs(["input_int_register_3"]).recipe_id >= 1
        finally:
            third.close()
    finally:
        owner.close()
        other.close()


def test_faults_stall_close_and_protective_stop(server):
    connection = _connection(server)
    try:
        recipe = connection.setup_outputs(["timestamp", "safety_mode", "safety_status_bits"], 500.0)
        connection.start()
        server.set_faults(RTDEFaults(protective_stop_after_s=0.1, protective_stop_duration_s=0.2))
        rows = _collect(connection, recipe, 0.5)
        modes = [r["safety_mode"] for r in rows]
        assert modes[0] == 1 and modes[-1] == 1 and 3 in modes
        assert {r["safety_status_bits"] for r in rows if r["safety_mode"] == 3} == {0b100}
        last_before_stall = rows[-1]["timestamp"]
        server.set_faults(RTDEFaults(stall_after_s=0.0, stall_duration_s=0.3))
        t0 = time.monotonic()
        rows = _collect(connection, recipe, 0.5)
        jumps = np.diff([last_before_stall] + [r["timestamp"] for r in rows])
        assert jumps.max() > 0.2  # silence, then the controller clock has moved on
        server.set_faults(RTDEFaults(close_after_s=0.0))
        with pytest.raises(ConnectionError):
            while time.monotonic() - t0 < 2.0:
                connection.read(0.1)
    finally:
        connection.close()


def test_controller_version_and_client_messages_are_served():
    config = SimulatedURConfig(port=0, max_catch_up_cycles=CATCH_UP, controller_version=ControllerVersion(3, 15, 0, 0))
    with SimulatedURController(StaticRobotSource(), config) as srv:
        connection = _connection(srv)
        try:
            assert connection.negotiate_protocol_version()
            assert connection.get_controller_version() == ControllerVersion(3, 15, 0, 0)
            connection.send_message(TextMessage("hello", "test"))
            assert connection.pause()  # replies in order, so the message was handled first
            assert srv.stats().messages_received == (TextMessage("hello", "test"),)
        finally:
            connection.close()


def test_garbage_from_a_client_drops_only_that_client(server):
    peer = RawPeer(server.address)
    try:
        peer.sock.sendall(b"\xff\xff\xffnot rtde at all")
        assert peer.packages(1) == []  # closed by the server
        assert server.stats().malformed_received == 1
        assert _connection(server).negotiate_protocol_version()  # still serving
    finally:
        peer.close()


def test_static_source_moves_in_a_straight_line():
    now = [10.0]
    source = StaticRobotSource(POSE, tcp_velocity_m_s=(0.01, -0.02, 0.0), clock=lambda: now[0])
    now[0] = 12.0
    state = source.robot_state()
    np.testing.assert_allclose(state["actual_TCP_pose"], [0.43, -0.16, 0.33, 3.0, 0.1, -0.2])
    np.testing.assert_allclose(state["actual_TCP_speed"], [0.01, -0.02, 0, 0, 0, 0])


def test_close_ends_the_thread_and_the_port_can_be_reused():
    srv = SimulatedURController(StaticRobotSource(), SimulatedURConfig(port=0, max_catch_up_cycles=CATCH_UP)).start()
    address = srv.address
    connection = _connection(srv)
    srv.close()
    assert not any(t.name == "sim-rtde-server" and t.is_alive() for t in threading.enumerate())
    connection.close()
    with SimulatedURController(
        StaticRobotSource(), SimulatedURConfig(port=address[1], max_catch_up_cycles=CATCH_UP)
    ) as again:
        assert _connection(again).negotiate_protocol_version()


class FlakySource(StaticRobotSource):
    """Raises on every other call, and once gives a value that does not fit INT32."""

    calls = 0

    def robot_state(self):
        self.calls += 1
        if self.calls % 2:
            raise RuntimeError("plant exploded")
        state = dict(super().robot_state())
        if self.calls == 4:
            state["robot_mode"] = 2**40
        return state


def test_a_failing_source_is_counted_and_the_controller_keeps_serving():
    with SimulatedURController(FlakySource(), SimulatedURConfig(port=0, max_catch_up_cycles=CATCH_UP)) as srv:
        connection = _connection(srv)
        try:
            recipe = connection.setup_outputs(["timestamp", "robot_mode"], 500.0)
            connection.start()
            rows = _collect(connection, recipe, 0.3)
        finally:
            connection.close()
        stats = srv.stats()
    assert len(rows) >= 20 and stats.source_errors >= len(rows)  # every odd call raised
    assert all(r["robot_mode"] == 7 for r in rows)
    cycles = np.round(np.diff([r["timestamp"] for r in rows]) / 0.002)
    assert cycles[0] == 4 and set(cycles[1:]) == {2}  # odd calls raised; call 4 did not fit the wire type
