"""The simulated Axia80 seen through plain sockets and struct (independent of flexserve's RDT codec)."""

import socket
import struct
import threading
import time
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from flexserve.devices.rdt import Calibration
from flexserve.sim.netft_server import (
    Axia80Faults,
    ConstantWrenchSource,
    SimulatedAxia80,
    SimulatedAxia80Config,
    SinusoidWrenchSource,
)

pytestmark = pytest.mark.live

RECORD = struct.Struct(">IIIiiiiii")
START_INFINITE = bytes.fromhex("12 34 00 02 00 00 00 00")
STOP = bytes.fromhex("12 34 00 00 00 00 00 00")
BIAS = bytes.fromhex("12 34 00 42 00 00 00 00")
WRENCH = (1.5, -2.5, 3.25, 0.125, -0.0625, 0.001)
WRENCH_COUNTS = [1_500_000, -2_500_000, 3_250_000, 125_000, -62_500, 1_000]


def start_request(count, command=2):
    return struct.pack(">HHI", 0x1234, command, count)


def device(source=None, **config):
    config.setdefault("port", 0)
    return SimulatedAxia80(source or ConstantWrenchSource(WRENCH), SimulatedAxia80Config(**config))


@pytest.fixture
def peer():
    """A plain UDP socket on loopback, closed after the test."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    yield sock
    sock.close()


def receive(sock, until_quiet_s=0.1, limit_s=3.0, device=None, requests=0):
    """Every datagram until none arrives for until_quiet_s (or limit_s passes): [(bytes, address, t_ns)].

    With ``device``: also keep waiting while it has seen fewer than ``requests`` requests or still
    streams, so a stall of this shared machine cannot end a count-limited read early.
    """
    out = []
    deadline = time.monotonic() + limit_s
    sock.settimeout(until_quiet_s)
    while time.monotonic() < deadline:
        try:
            data, address = sock.recvfrom(4096)
        except TimeoutError:
            if device is not None and (device.stats().requests < requests or device.stats().streaming):
                continue
            break
        out.append((data, address, time.monotonic_ns()))
    return out


def records_of(datagrams):
    return [RECORD.unpack_from(d, off) for d, _, _ in datagrams if len(d) % 36 == 0 for off in range(0, len(d), 36)]


def test_one_record_from_the_bound_port_with_the_counts_sent(peer):
    with device() as dev:
        peer.sendto(start_request(1), dev.address)
        got = receive(peer, device=dev, requests=1)
        bound = dev.address
    assert len(got) == 1
    data, address, _ = got[0]
    assert address == bound  # replies come from the bound socket (connected clients need it)
    rdt, ft, status, *counts = RECORD.unpack(data)
    assert (rdt, status, counts) == (1, 0, WRENCH_COUNTS)


def test_count_n_exactly_then_new_request_restarts_rdt_but_not_ft(peer):
    with device() as dev:
        peer.sendto(start_request(10), dev.address)
        first = records_of(receive(peer, device=dev, requests=1))
        peer.sendto(start_request(5), dev.address)
        second = records_of(receive(peer, device=dev, requests=2))
        assert not dev.stats().streaming
    assert [r[0] for r in first] == list(range(1, 11))
    assert [r[0] for r in second] == list(range(1, 6))
    ft = [r[1] for r in first + second]
    assert np.all(np.diff(ft[:10]) == 1) and np.all(np.diff(ft[10:]) == 1)  # internal rate == output rate
    assert ft[10] > ft[9]  # ft_sequence never resets


def test_ft_sequence_steps_at_the_internal_rate(peer):
    with device(rate_hz=1000.0, internal_rate_hz=7812.0) as dev:
        peer.sendto(start_request(50), dev.address)
        ft = np.array([r[1] for r in records_of(receive(peer, device=dev, requests=1))])
    assert len(ft) == 50
    assert set(np.diff(ft).tolist()) <= {7, 8}
    assert abs((ft[-1] - ft[0]) / 49 - 7.812) < 0.03


def test_newest_command_owns_the_stream_and_any_stop_stops_it(peer):
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    try:
        with device(rate_hz=1000.0) as dev:
            peer.sendto(START_INFINITE, dev.address)
            assert len(receive(peer, until_quiet_s=1.0, limit_s=0.1)) > 0
            other.sendto(START_INFINITE, dev.address)
            time.sleep(0.02)
            receive(peer, until_quiet_s=0.05)  # drain what was in flight
            assert receive(peer, until_quiet_s=0.1) == []  # the stream moved
            assert dev.stats().stream_owner == other.getsockname()
            from_other = records_of(receive(other, until_quiet_s=1.0, limit_s=0.1))
            assert from_other[0][0] == 1 and len(from_other) > 0
            peer.sendto(STOP, dev.address)  # a stop from anyone stops everyone
            time.sleep(0.02)
            receive(other, until_quiet_s=0.05)
            assert receive(other, until_quiet_s=0.1) == []
            assert not dev.stats().streaming
    finally:
        other.close()


def test_buffered_and_single_block_packing(peer):
    with device(buffer_size=10) as dev:
        peer.sendto(start_request(25, command=3), dev.address)
        buffered = receive(peer, device=dev, requests=1)
        peer.sendto(start_request(4, command=1), dev.address)
        single = receive(peer, device=dev, requests=2)
    assert [len(d) for d, _, _ in buffered] == [360, 360, 180]  # the rest goes out when the count is reached
    assert [r[0] for r in records_of(buffered)] == list(range(1, 26))
    assert [len(d) for d, _, _ in single] == [36] * 4  # 0x0001 ignores the buffer size


def test_software_bias_subtracts_the_current_reading(peer):
    with device() as dev:
        deadline = time.monotonic() + 2.0
        while dev.stats().samples == 0 and time.monotonic() < deadline:  # a reading to latch
            time.sleep(0.005)
        peer.sendto(BIAS, dev.address)
        peer.sendto(start_request(3), dev.address)
        got = records_of(receive(peer, device=dev, requests=2))
        assert dev.requests_log()[0].command == 0x42
    assert [list(r[3:]) for r in got] == [[0] * 6] * 3


def test_malformed_and_unknown_requests_are_ignored_and_counted(peer):
    with device() as dev:
        for bad in (
            bytes.fromhex("12 35 00 02 00 00 00 01"),  # header
            bytes.fromhex("12 34 00 02 00 00 01"),  # length 7
            bytes.fromhex("12 34 00 02 00 00 00 01 00"),  # length 9
            bytes.fromhex("12 34 00 41 00 00 00 01"),  # Net F/T "reset threshold latch": not an Axia command
        ):
            peer.sendto(bad, dev.address)
        assert receive(peer) == []
        stats = dev.stats()
        assert (stats.ignored_requests, stats.requests, dev.requests_log()) == (4, 0, ())


def test_status_bits_from_the_source_and_forced_by_faults(peer):
    source = ConstantWrenchSource(WRENCH, status=0x40000000)
    with device(source, faults=Axia80Faults(status_bits=0x80000000)) as dev:
        peer.sendto(start_request(5), dev.address)
        got = records_of(receive(peer, device=dev, requests=1))
    assert [r[2] for r in got] == [0xC0000000] * 5


def test_quantisation_with_another_calibration(peer):
    with device(calibration=Calibration(1000.0, 2000.0, "lbf", "lbf-in")) as dev:
        peer.sendto(start_request(1), dev.address)
        (rec,) = records_of(receive(peer, device=dev, requests=1))
    expected = [round(1.5 / 4.4482216152605 * 1000), round(-2.5 / 4.4482216152605 * 1000),
                round(3.25 / 4.4482216152605 * 1000), round(0.125 / 0.1129848290276167 * 2000),
                round(-0.0625 / 0.1129848290276167 * 2000), round(0.001 / 0.1129848290276167 * 2000)]
    assert list(rec[3:]) == expected


def test_sinusoid_source_samples_are_the_closed_form(peer):
    source = SinusoidWrenchSource((1, 2, 3, 0.1, 0.2, 0.3), (0.5,) * 6, 10.0, 7812.0)
    reference = SinusoidWrenchSource((1, 2, 3, 0.1, 0.2, 0.3), (0.5,) * 6, 10.0, 7812.0)
    with device(source) as dev:
        time.sleep(0.02)
        peer.sendto(start_request(200), dev.address)
        got = np.array(records_of(receive(peer, device=dev, requests=1)))
    k = got[:, 1].astype(np.int64)  # ft_sequence = sample index (internal rate == output rate, ft0 = 0)
    np.testing.assert_allclose(got[:, 3:] * 1e-6, reference.wrench_at(k), rtol=0, atol=0.5e-6 + 1e-12)


SO_TIMESTAMPNS = 35  # Linux: the kernel stamps each datagram on arrival (not exposed by the socket module)


def test_pacing_average_rate_within_half_a_percent(peer):
    # Kernel arrival stamps say when the device sent (loopback), not when this test got to read.
    peer.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    n = 7812  # 1 s at 7812 Hz
    with device(rate_hz=7812.0) as dev:
        peer.sendto(start_request(n), dev.address)
        peer.settimeout(5.0)
        stamps, rdt, ft = [], [], []
        while len(rdt) < n:
            data, ancillary, _, _ = peer.recvmsg(64, socket.CMSG_SPACE(16))
            ((_, _, stamp),) = ancillary
            seconds, nanoseconds = struct.unpack("qq", stamp[:16])
            stamps.append(seconds + nanoseconds * 1e-9)
            rdt.append(RECORD.unpack(data)[0])
            ft.append(RECORD.unpack(data)[1])
    assert rdt == list(range(1, n + 1))  # no loss on loopback
    # ft_sequence is the sample index, so lag_i = t_i - ft_i / 7812 is how late sample i went out. A
    # scheduler stall on this shared machine only makes samples late; a wrong average rate tilts the
    # least-late envelope. Compare the least-late sample of the first and of the last third.
    t = np.array(stamps)
    lag = t - np.array(ft) / 7812.0
    third = n // 3
    early, late = np.argmin(lag[:third]), 2 * third + np.argmin(lag[2 * third :])
    rate_ratio = 1.0 - (lag[late] - lag[early]) / (t[late] - t[early])
    assert abs(rate_ratio - 1.0) < 0.005, rate_ratio
    assert (t[-1] - t[0]) > 0.99 * (n - 1) / 7812.0  # and no faster than real time overall


def test_web_pages_carry_cpf_cpt_and_rdt_settings():
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with device(buffer_size=4, rate_hz=1000.0) as dev:
        base = f"http://127.0.0.1:{dev.http_port}"
        with opener.open(base + "/netftapi2.xml?index=0", timeout=2) as r:
            api = {e.tag: e.text for e in ET.fromstring(r.read())}
        with opener.open(base + "/netftcalapi.xml", timeout=2) as r:
            cal = {e.tag: e.text for e in ET.fromstring(r.read())}
        with pytest.raises(urllib.error.HTTPError) as missing:
            opener.open(base + "/index.html", timeout=2)
        missing.value.close()
    assert (api["cfgcpf"], api["cfgcpt"], api["scfgfu"], api["scfgtu"]) == ("1000000", "1000000", "N", "Nm")
    assert (api["comrdtrate"], api["comrdtbsiz"]) == ("1000", "4")
    assert (cal["calcpf"], cal["calcpt"], cal["scalfu"], cal["scaltu"]) == ("1000000", "1000000", "N", "Nm")
    assert missing.value.code == 404


# ------------------------------------------------------------------------------------ faults

def faulty_run(peer, faults, count=600):
    with device(faults=faults) as dev:
        peer.sendto(start_request(count), dev.address)
        got = receive(peer, device=dev, requests=1)
        return got, dev.stats()


def test_fault_drop_is_seeded_and_counted(peer):
    faults = Axia80Faults(seed=7, drop_probability=0.1)
    got, stats = faulty_run(peer, faults)
    again, _ = faulty_run(peer, faults)
    seen = [r[0] for r in records_of(got)]
    assert seen == [r[0] for r in records_of(again)]  # same seed, same losses
    assert 30 < stats.dropped < 90 and len(seen) == 600 - stats.dropped
    assert seen == sorted(seen) and stats.records_sent == len(seen)


def test_fault_duplicate_and_reorder_counted(peer):
    got, stats = faulty_run(peer, Axia80Faults(seed=1, duplicate_probability=0.05, reorder_probability=0.05))
    seen = [r[0] for r in records_of(got)]
    assert sorted(set(seen)) == list(range(1, 601))
    assert len(seen) - 600 == stats.duplicated > 0
    swaps = sum(1 for a, b in zip(seen, seen[1:]) if b < a and a != b)
    assert swaps == stats.reordered > 0


def test_fault_wrong_length_datagrams_counted(peer):
    got, stats = faulty_run(peer, Axia80Faults(seed=3, wrong_length_probability=0.05))
    lengths = [len(d) for d, _, _ in got]
    wrong = [n for n in lengths if n != 36]
    assert len(wrong) == stats.wrong_length > 0
    assert all(1 <= n <= 71 for n in wrong)
    assert lengths.count(36) == 600  # the records themselves all arrive


def test_fault_stall_ft_sequence(peer):
    got, stats = faulty_run(peer, Axia80Faults(stall_ft_sequence=True), count=20)
    ft = [r[1] for r in records_of(got)]
    assert len(set(ft)) == 1 and stats.ft_stalled_records == 19


def test_fault_silence_sends_nothing_and_ignores_commands(peer):
    with device(rate_hz=1000.0) as dev:
        peer.sendto(START_INFINITE, dev.address)
        assert len(receive(peer, until_quiet_s=1.0, limit_s=0.05)) > 0
        dev.set_faults(Axia80Faults(silent=True))
        receive(peer, until_quiet_s=0.05)
        peer.sendto(STOP, dev.address)  # ignored: the stream keeps running inside
        assert receive(peer, until_quiet_s=0.15) == []
        dev.set_faults(Axia80Faults())
        resumed = records_of(receive(peer, until_quiet_s=1.0, limit_s=0.05))
        assert dev.stats().ignored_requests == 1
    assert resumed and resumed[0][0] > 150  # rdt_sequence ran on during the silence


# ---------------------------------------------------------------------------------- lifecycle

def test_close_ends_threads_and_frees_the_port():
    before = set(threading.enumerate())
    dev = device().start()
    port = dev.address[1]
    dev.close()
    assert set(threading.enumerate()) <= before
    again = device(port=port).start()  # a restart on the same port works at once
    again.close()


def test_no_web_server_when_http_port_is_none():
    with device(http_port=None) as dev:
        assert dev.http_port is None


def test_a_broken_source_surfaces_on_close(peer):
    class Broken:
        def next_wrenches(self, n):
            return np.zeros((n, 5)), np.zeros(n, np.uint32)

    dev = device(Broken()).start()
    deadline = time.monotonic() + 2.0
    while dev.failure is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert isinstance(dev.failure, ValueError) and "next_wrenches" in str(dev.failure)
    with pytest.raises(RuntimeError, match="device thread failed"):
        dev.close()


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"rate_hz": 8000.0}, "rate_hz"),
        ({"rate_hz": 1000.0, "internal_rate_hz": 500.0}, "internal_rate_hz"),
        ({"buffer_size": 41}, "buffer_size"),
        ({"port": 70000}, "port"),
        ({"tick_s": 0.1}, "tick_s"),
    ],
)
def test_config_errors_name_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        SimulatedAxia80Config(**kwargs)


def test_fault_errors_name_the_field():
    with pytest.raises(ValueError, match="drop_probability"):
        Axia80Faults(drop_probability=1.5)
    with pytest.raises(ValueError, match="sum"):
        Axia80Faults(drop_probability=0.6, duplicate_probability=0.6)
