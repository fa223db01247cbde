"""flexserve's NetFT client against the simulated Axia80 (each fault), a raw fake device, and fuzzing."""

import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexserve.devices.netft import (
    NetFTCalibrationError,
    NetFTClient,
    NetFTClientConfig,
    RecordIntake,
)
from flexserve.devices.rdt import Calibration, RdtCommand
from flexserve.sim.netft_server import (
    Axia80Faults,
    ConstantWrenchSource,
    SimulatedAxia80,
    SimulatedAxia80Config,
    SinusoidWrenchSource,
)

pytestmark = pytest.mark.live

WRENCH = (1.5, -2.5, 3.25, 0.125, -0.0625, 0.001)
RECORD = struct.Struct(">IIIiiiiii")


def device(source=None, **config):
    config.setdefault("port", 0)
    return SimulatedAxia80(source or ConstantWrenchSource(WRENCH), SimulatedAxia80Config(**config))


def client_for(dev, **config):
    host, port = dev.address
    config.setdefault("silence_timeout_s", 0.1)
    return NetFTClient(NetFTClientConfig(host=host, port=port, http_port=dev.http_port, **config))


def collect(client, duration_s):
    """Concatenate every block read during duration_s into one dict of arrays."""
    parts = []
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        block = client.read_block(timeout_s=0.01)
        if len(block):
            parts.append(block)
    fields = ("receive_time_ns", "rdt_sequence", "ft_sequence", "status", "wrench_sensor")
    return {f: np.concatenate([getattr(b, f) for b in parts]) if parts else np.empty(0) for f in fields}


def wait_for(predicate, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def test_streaming_delivers_the_source_samples_in_SI():
    source = SinusoidWrenchSource((1, 2, 3, 0.1, 0.2, 0.3), (0.5, 0.5, 0.5, 0.05, 0.05, 0.05), 7.0, 7812.0)
    reference = SinusoidWrenchSource((1, 2, 3, 0.1, 0.2, 0.3), (0.5, 0.5, 0.5, 0.05, 0.05, 0.05), 7.0, 7812.0)
    with device(source) as dev, client_for(dev) as ft:
        got = collect(ft, 0.4)
        health = ft.health()
    n = len(got["rdt_sequence"])
    assert n > 2000
    np.testing.assert_array_equal(got["rdt_sequence"], np.arange(1, n + 1))
    assert np.all(np.diff(got["receive_time_ns"]) >= 0)
    # ft_sequence is the source's sample index: the wrench equals the closed form to the count (1 uN, 1 uN m)
    k = got["ft_sequence"].astype(np.int64)
    np.testing.assert_allclose(got["wrench_sensor"], reference.wrench_at(k), rtol=0, atol=0.5e-6 + 1e-12)
    assert health.connected and health.streams == 1 and health.delivered == n  # pending records are accounted when taken
    assert (health.lost, health.out_of_order, health.duplicate, health.malformed, health.overflow) == (0,) * 5
    assert health.settings.rdt_rate_hz == 7812.0 and health.settings.calibration == Calibration.axia80()


def test_calibration_read_over_http_is_applied():
    cal = Calibration(1000.0, 2000.0, "lbf", "lbf-in")
    with device(calibration=cal) as dev, client_for(dev) as ft:
        assert ft.settings.calibration == cal
        block = ft.read_block(timeout_s=1.0)
    assert len(block) > 0
    # quantised to 1/1000 lbf and 1/2000 lbf in
    np.testing.assert_allclose(block.wrench_sensor, np.tile(WRENCH, (len(block), 1)),
                               rtol=0, atol=2.3e-3)
    np.testing.assert_allclose(block.torque_sensor_Nm, np.tile(WRENCH[3:], (len(block), 1)), rtol=0, atol=2.9e-5)
    np.testing.assert_allclose(block.force_sensor_N[0], WRENCH[:3], atol=2.3e-3)


def test_missing_web_server_is_a_clear_error():
    with device(http_port=None) as dev:
        host, port = dev.address
        config = NetFTClientConfig(host=host, port=port, http_port=port, http_timeout_s=0.5)  # nothing on TCP
        with pytest.raises(NetFTCalibrationError, match="netftapi2.xml.*netftcalapi.xml"):
            NetFTClient(config).start()


@pytest.mark.parametrize(
    ("faults", "client_counter", "server_counter"),
    [
        (Axia80Faults(seed=11, drop_probability=0.05), "lost", "dropped"),
        (Axia80Faults(seed=12, duplicate_probability=0.05), "duplicate", "duplicated"),
        (Axia80Faults(seed=13, reorder_probability=0.05), "out_of_order", "reordered"),
        (Axia80Faults(seed=14, wrong_length_probability=0.05), "malformed", "wrong_length"),
    ],
)
def test_each_datagram_fault_is_counted_exactly(faults, client_counter, server_counter):
    with device(rate_hz=2000.0, faults=faults) as dev, client_for(dev) as ft:
        got = collect(ft, 0.3)
        dev.set_faults(Axia80Faults())  # a clean tail makes every earlier gap visible
        tail = collect(ft, 0.1)
        stats = dev.stats()
        injected = getattr(stats, server_counter)
        # bounded wait: on a loaded machine the reader may still be working through its socket buffer
        wait_for(lambda: getattr(ft.health(), client_counter) >= injected, 2.0)
        tail_rest = ft.read_block()
        health = ft.health()
    assert injected > 10
    assert getattr(health, client_counter) == injected
    others = {"lost", "duplicate", "out_of_order", "malformed"} - {client_counter}
    assert all(getattr(health, name) == 0 for name in others), health
    rdt = np.concatenate([got["rdt_sequence"], tail["rdt_sequence"], tail_rest.rdt_sequence]).astype(np.int64)
    assert np.all(np.diff(rdt) >= 1)  # delivered strictly in order: late and duplicate records are not handed out
    assert int(rdt[-1]) - len(rdt) == health.lost + health.out_of_order  # late ones are not handed out


def test_status_bits_are_decoded_and_counted():
    with device(faults=Axia80Faults(status_bits=0xC0000000)) as dev, client_for(dev) as ft:
        got = collect(ft, 0.1)
        health = ft.health()
    assert set(got["status"].tolist()) == {0xC0000000}
    assert health.saturated == health.status_nonzero == health.delivered
    assert health.last_status == 0xC0000000


def test_stalled_ft_sequence_is_counted():
    with device(rate_hz=1000.0) as dev, client_for(dev) as ft:
        collect(ft, 0.05)
        dev.set_faults(Axia80Faults(stall_ft_sequence=True))
        collect(ft, 0.1)
        dev.set_faults(Axia80Faults())
        collect(ft, 0.05)
        stalled = dev.stats().ft_stalled_records
        wait_for(lambda: (ft.read_block(0.0), ft.health().ft_stalls >= stalled)[1], 2.0)  # counted when taken
        health = ft.health()
    assert stalled > 50 and health.ft_stalls == stalled


def test_reconnects_after_silence():
    with device(rate_hz=2000.0) as dev, client_for(dev) as ft:
        before = collect(ft, 0.1)
        dev.set_faults(Axia80Faults(silent=True))
        assert wait_for(lambda: not ft.health().connected, 1.0)
        time.sleep(0.4)
        before_tail = ft.read_block()
        during = ft.health()
        dev.set_faults(Axia80Faults())
        after = collect(ft, 0.15)
        health = ft.health()
    assert during.start_commands_sent >= 3  # re-sent with backoff (0.1 s, then 0.2 s ...), ignored while silent
    assert health.connected and len(after["rdt_sequence"]) > 100
    assert health.duplicate == health.out_of_order == health.malformed == 0
    last_before = int(np.concatenate([before["rdt_sequence"], before_tail.rdt_sequence])[-1])
    seq = after["rdt_sequence"].astype(np.int64)
    restarts = np.flatnonzero(np.diff(seq) != 1) + 1  # where a start command restarted the stream
    assert len(restarts) <= 1 and all(seq[i] == 1 for i in restarts)
    # The sensor streamed into the void during the silence (one counted gap), unless a start sent
    # just before the silence ended restarted it at once; a start sent just after can also restart it
    # a few records later, which is a new stream that loses nothing.
    void = 0 if seq[0] == 1 else int(seq[0]) - last_before - 1
    assert seq[0] == 1 or void > 0.4 * 2000
    assert health.streams == 1 + (seq[0] == 1) + len(restarts) and health.lost == void


def test_reconnects_after_a_device_restart():
    first = device(rate_hz=2000.0).start()
    try:
        ft = client_for(first).start()
        try:
            assert len(collect(ft, 0.1)["rdt_sequence"]) > 100
            port = first.address[1]
            first.close()
            assert wait_for(lambda: not ft.health().connected, 1.0)
            ft.read_block()  # the old stream's last records
            time.sleep(0.25)  # the client re-sends start into nothing: ICMP port unreachable
            with device(rate_hz=2000.0, port=port) as second:
                assert wait_for(lambda: ft.health().connected, 3.0)
                got = collect(ft, 0.1)
                health = ft.health()
                assert second.stats().requests >= 1
        finally:
            ft.close()
    finally:
        first.close()
    assert health.streams == 2 and health.receive_errors >= 1
    np.testing.assert_array_equal(got["rdt_sequence"], np.arange(1, len(got["rdt_sequence"]) + 1))
    assert health.lost == health.duplicate == 0


def test_close_stops_the_stream():
    with device(rate_hz=1000.0) as dev:
        with client_for(dev) as ft:
            assert len(ft.read_block(timeout_s=1.0)) > 0
            assert dev.stats().streaming
        assert wait_for(lambda: not dev.stats().streaming, 0.5)
        sent = dev.stats().records_sent
        time.sleep(0.05)
        assert dev.stats().records_sent == sent
        assert [r.command for r in dev.requests_log()] == [RdtCommand.START_REALTIME, RdtCommand.STOP]
    assert not any(t.name.startswith("netft-reader") for t in threading.enumerate())


def test_set_bias_zeroes_later_readings():
    with device() as dev, client_for(dev) as ft:
        before = ft.read_block(timeout_s=1.0)
        ft.set_bias()
        assert wait_for(lambda: any(r.command == 0x42 for r in dev.requests_log()), 1.0)
        after = collect(ft, 0.1)["wrench_sensor"]
    np.testing.assert_allclose(before.wrench_sensor, np.tile(WRENCH, (len(before), 1)), atol=1e-6)
    zero = np.all(after == 0.0, axis=1)
    first_zero = int(np.argmax(zero))
    assert zero.any() and zero[first_zero:].all()  # from the bias on, every reading is the offset removed


def test_buffered_mode_ten_records_per_datagram():
    with device(buffer_size=10) as dev, client_for(dev, start_command=RdtCommand.START_BUFFERED) as ft:
        got = collect(ft, 0.2)
        health = ft.health()
    n = len(got["rdt_sequence"])
    np.testing.assert_array_equal(got["rdt_sequence"], np.arange(1, n + 1))
    assert health.records == 10 * health.datagrams and health.malformed == 0
    assert len(np.unique(got["receive_time_ns"][:100])) <= 10  # one receive time per datagram


def test_full_buffer_counts_overflow_and_keeps_the_oldest():
    with device() as dev, client_for(dev, max_pending_records=50) as ft:
        assert wait_for(lambda: ft.health().overflow > 100, 2.0)
        block = ft.read_block()
        health = ft.health()
    assert len(block) == 50
    np.testing.assert_array_equal(block.rdt_sequence, np.arange(1, 51))
    # records that came after the read are staged (pending) by health(), which reads the socket first
    assert health.overflow > 100 and health.delivered + health.overflow + health.pending == health.records


def test_read_block_times_out_empty_and_blocks_are_read_only():
    with device() as dev, client_for(dev) as ft:
        first = ft.read_block(timeout_s=1.0)
        with pytest.raises(ValueError):
            first.wrench_sensor[0, 0] = 1.0
    mute = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a "sensor" that never answers
    mute.bind(("127.0.0.1", 0))
    config = NetFTClientConfig(host="127.0.0.1", port=mute.getsockname()[1], calibration=Calibration.axia80())
    try:
        with NetFTClient(config) as ft:
            t0 = time.monotonic()
            empty = ft.read_block(timeout_s=0.05)
            waited = time.monotonic() - t0
            health = ft.health()
    finally:
        mute.close()
    assert len(empty) == 0 and empty.wrench_sensor.shape == (0, 6) and waited >= 0.05
    assert not health.connected and health.last_receive_age_s is None


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"port": 0}, "port"),
        ({"http_port": 70000}, "http_port"),
        ({"start_command": RdtCommand.STOP}, "start_command"),
        ({"silence_timeout_s": 0.0}, "silence_timeout_s"),
        ({"silence_timeout_s": 1.0, "max_backoff_s": 0.5}, "max_backoff_s"),
        ({"max_pending_records": 0}, "max_pending_records"),
    ],
)
def test_config_errors_name_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        NetFTClientConfig(**kwargs)


# ---------------------------------------------------------------- a raw fake device and fuzzing


def record(rdt, ft=0, status=0, counts=(0,) * 6):
    return RECORD.pack(rdt, ft, status, *counts)


GARBAGE = [b"", b"x", bytes.fromhex("12 34 00 02 00 00 00 00"), record(1)[:35], record(1) + b"\0",
           record(1) * 41, bytes(65000)]


class FakeDevice:
    """A plain UDP socket playing the sensor: learns the client from its start command, sends raw bytes."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.client_address = None

    def accept_start(self):
        data, self.client_address = self.sock.recvfrom(64)
        return data

    def send(self, datagram):
        self.sock.sendto(datagram, self.client_address)

    def close(self):
        self.sock.close()


def fake_client(fake):
    config = NetFTClientConfig(host="127.0.0.1", port=fake.sock.getsockname()[1], calibration=Calibration.axia80(),
                               silence_timeout_s=1.0)
    return NetFTClient(config)


def test_garbage_datagrams_are_counted_and_the_reader_survives():
    fake = FakeDevice()
    try:
        with fake_client(fake) as ft:
            assert fake.accept_start() == bytes.fromhex("12 34 00 02 00 00 00 00")
            for datagram in GARBAGE:
                fake.send(datagram)
            fake.send(record(1, ft=5, counts=(1_000_000, 0, 0, 0, 0, -1)))
            block = ft.read_block(timeout_s=1.0)
            assert wait_for(lambda: ft.health().datagrams == len(GARBAGE) + 1, 1.0)
            health = ft.health()
            assert health.is_open and health.drain_errors == 0
    finally:
        fake.close()
    assert health.malformed == len(GARBAGE) and health.delivered == 1
    assert block.rdt_sequence.tolist() == [1] and block.wrench_sensor[0].tolist() == [1.0, 0, 0, 0, 0, -1e-6]


def test_intake_new_stream_window_opens_at_the_first_record_after_a_start():
    intake = RecordIntake(Calibration.axia80(), capacity=1000)
    for seq in range(1, 101):
        intake.accept(record(seq, ft=seq), receive_time_ns=seq)
    intake.expect_new_stream(grace_ns=1_000)
    intake.accept(record(1, ft=500), receive_time_ns=10_000_000)  # the sensor answered much later
    intake.take()  # accounting happens per block, in arrival order
    assert intake.tracker.streams == 2 and intake.tracker.duplicate == 0
    intake.expect_new_stream(grace_ns=1_000)  # re-sent, but the stream just continues ...
    intake.accept(record(2, ft=501), receive_time_ns=20_000_000)
    intake.accept(record(3, ft=502), receive_time_ns=20_002_000)  # ... past the grace: window closed
    intake.accept(record(2, ft=501), receive_time_ns=20_003_000)
    intake.take()
    t = intake.tracker
    assert (t.streams, t.duplicate, t.lost, intake.delivered) == (2, 1, 0, 103)


def test_a_stream_that_resumed_from_the_void_then_restarts_counts_the_void_once():
    """A silent sensor kept counting; the first records after the silence continue that stream (a
    gap), then the start sent just before restarts it at 1: a second stream that loses nothing."""
    intake = RecordIntake(Calibration.axia80(), capacity=1000)
    for seq in range(1, 201):
        intake.accept(record(seq, ft=seq), receive_time_ns=seq)
    intake.take()
    intake.expect_new_stream(grace_ns=50_000_000)
    for i, seq in enumerate(range(1210, 1215)):
        intake.accept(record(seq, ft=seq), receive_time_ns=10_000_000 + i)
    for i, seq in enumerate(range(1, 6)):
        intake.accept(record(seq, ft=2000 + seq), receive_time_ns=11_000_000 + i)
    block = intake.take()
    t = intake.tracker
    assert block.rdt_sequence.tolist() == [1210, 1211, 1212, 1213, 1214, 1, 2, 3, 4, 5]
    assert (t.streams, t.lost, t.duplicate, t.out_of_order) == (2, 1209 - 200, 0, 0)


def test_a_start_sent_after_the_last_staged_record_applies_to_the_next_block():
    intake = RecordIntake(Calibration.axia80(), capacity=1000)
    for seq in range(1, 101):
        intake.accept(record(seq, ft=seq), receive_time_ns=seq)
    intake.expect_new_stream(grace_ns=1_000)  # the restart goes out after the last staged record ...
    intake.take()
    intake.accept(record(1, ft=500), receive_time_ns=10_000_000)  # ... and the sensor answers later
    intake.take()
    assert intake.tracker.streams == 2 and intake.tracker.duplicate == 0 and intake.delivered == 101

datagrams = st.lists(
    st.one_of(
        st.binary(max_size=80),
        st.builds(lambda k, seq: b"".join(record(seq + i, ft=seq + i) for i in range(k)),
                  st.integers(1, 3), st.integers(0, 2**32 - 4)),
        st.sampled_from(GARBAGE),
    ),
    max_size=30,
)


@settings(max_examples=300, deadline=None)
@given(datagrams)
def test_fuzz_intake_counts_every_datagram_and_never_raises(batch):
    intake = RecordIntake(Calibration.axia80(), capacity=20)
    for i, datagram in enumerate(batch):
        intake.accept(datagram, receive_time_ns=i)
    block = intake.take()
    bad = sum(1 for d in batch if len(d) % 36 or not 1 <= len(d) // 36 <= 40)
    assert intake.datagrams == len(batch) and intake.malformed == bad
    assert intake.records == sum(len(d) // 36 for d in batch if len(d) % 36 == 0 and 1 <= len(d) // 36 <= 40)
    t = intake.tracker
    held = int(t._suspect is not None)  # a far-off record waiting for its successor's verdict
    assert (intake.delivered + intake.overflow + t.duplicate + t.out_of_order + t.bogus + t.resyncs + held
            + intake.implausible == intake.records)
    assert len(block) == intake.delivered and intake.pending == 0


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.binary(max_size=100), st.sampled_from(GARBAGE)), min_size=1, max_size=12))
def test_fuzz_over_the_socket(batch):
    fake = FakeDevice()
    try:
        with fake_client(fake) as ft:
            fake.accept_start()
            for datagram in batch:
                fake.send(datagram)
            assert wait_for(lambda: ft.health().datagrams == len(batch), 1.0)
            health = ft.health()
            assert health.is_open and health.drain_errors == 0
    finally:
        fake.close()
    assert health.malformed == sum(1 for d in batch if len(d) % 36 or not 1 <= len(d) // 36 <= 40)
