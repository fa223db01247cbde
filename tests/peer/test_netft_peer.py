"""The simulated Axia80 read by the third-party ``netft`` client (PyPI ``netft`` 2.0.1, import ``NetFT``).

``netft`` hard-codes port 49152 and has no timeouts, so every scenario gets its own 127.0.0.x address
and the peer runs in a child process with a hard time limit (docs/protocols.md §4.3).
"""

import json
import socket
import subprocess
import sys
import time

import pytest

from flexserve.sim.netft_server import ConstantWrenchSource, SimulatedAxia80, SimulatedAxia80Config

pytestmark = pytest.mark.live

pytest.importorskip("NetFT")

WRENCH = (1.5, -2.5, 3.25, 0.125, -0.0625, 0.001)
WRENCH_COUNTS = [1_500_000, -2_500_000, 3_250_000, 125_000, -62_500, 1_000]

PEER = r"""
import json, socket, sys, time
import NetFT
ip, scenario, timeout_s = sys.argv[1], sys.argv[2], float(sys.argv[3])
sensor = NetFT.Sensor(ip)
sensor.sock.settimeout(timeout_s)
out = {}
if scenario == "one":
    out["measurement"] = sensor.getMeasurement()
elif scenario == "stream":
    # netft leaves SO_RCVBUF at the default (~270 datagrams on Linux): on a loaded 2-core machine a
    # descheduled peer would drop datagrams, which says nothing about the device. Enlarge it and count
    # what is still queued at the end of the window as received within it.
    sensor.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 23)
    sensor.startStreaming(handler=False)
    first = sensor.receive()
    t_first = time.monotonic()
    n = 1
    while time.monotonic() - t_first < 3.0:
        sensor.receive()
        n += 1
    t_end = time.monotonic()
    sensor.sock.setblocking(False)
    while True:
        try:
            sensor.sock.recv(1024)
            n += 1
        except BlockingIOError:
            break
    sensor.sock.settimeout(timeout_s)
    out.update(first=first, count=n, window_s=t_end - t_first)
    sensor.stopStreaming()          # sleeps 0.1 s, then sends 0x0000
    sensor.sock.settimeout(0.1)
    drain_until = time.monotonic() + 2.0
    while time.monotonic() < drain_until:   # what was sent before the stop, until 0.1 s of quiet
        try:
            sensor.sock.recv(1024)
        except socket.timeout:
            break
    sensor.sock.setblocking(False)
    time.sleep(0.2)
    late = 0
    while True:
        try:
            sensor.sock.recv(1024)
            late += 1
        except BlockingIOError:
            break
    out["after_stop"] = late
elif scenario == "tare":
    out["mean"] = sensor.tare(10)
    out["measurement"] = sensor.getMeasurement()
elif scenario == "during_stream":
    sensor.startStreaming(handler=False)
    for _ in range(50):
        sensor.receive()
    sensor.getMeasurement()         # count 1 replaces the infinite stream (newest command wins)
elif scenario == "timeout":
    try:
        out["measurement"] = sensor.getMeasurement()
    except socket.timeout:
        out["timeout"] = True
print(json.dumps(out))
"""


def run_peer(ip, scenario, limit_s=8.0):
    done = subprocess.run(
        [sys.executable, "-c", PEER, ip, scenario, "2.0"], capture_output=True, text=True, timeout=limit_s, check=False
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def axia80(ip, rate_hz=7812.0):
    config = SimulatedAxia80Config(host=ip, port=49152, http_port=None, rate_hz=rate_hz)
    return SimulatedAxia80(ConstantWrenchSource(WRENCH), config)


def test_one_measurement_equals_the_counts_sent():  # A1
    with axia80("127.0.0.21"):
        out = run_peer("127.0.0.21", "one")
    assert out["measurement"] == WRENCH_COUNTS


def test_streaming_at_7812_hz_for_3_s_and_stop_stops():  # A2, A3
    with axia80("127.0.0.22") as dev:
        out = run_peer("127.0.0.22", "stream")
        stats = dev.stats()
    assert out["first"] == WRENCH_COUNTS
    assert 3.0 <= out["window_s"] < 3.5
    expected = 7812 * out["window_s"] + 1
    assert abs(out["count"] / expected - 1) < 0.01, (out["count"], expected)
    assert out["after_stop"] == 0 and not stats.streaming


def test_tare_asks_for_ten_and_zeroes():  # A4
    with axia80("127.0.0.23") as dev:
        out = run_peer("127.0.0.23", "tare")
        log = dev.requests_log()
    assert out["mean"] == pytest.approx(WRENCH_COUNTS) and out["measurement"] == [0.0] * 6
    assert [(r.command, r.sample_count) for r in log] == [(2, 10), (2, 1)]


def test_a_single_request_ends_an_infinite_stream():  # A5
    with axia80("127.0.0.24", rate_hz=1000.0) as dev:
        run_peer("127.0.0.24", "during_stream")
        time.sleep(0.05)
        stats, log = dev.stats(), dev.requests_log()
    assert [(r.command, r.sample_count) for r in log] == [(2, 0), (2, 1)]
    assert not stats.streaming


def test_negative_control_reply_from_the_wrong_port_is_not_seen():  # A6: shows A1 means something
    device = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    device.bind(("127.0.0.25", 49152))
    device.settimeout(2.0)
    wrong = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    wrong.bind(("127.0.0.25", 0))
    try:
        peer = subprocess.Popen(
            [sys.executable, "-c", PEER, "127.0.0.25", "timeout", "0.5"], stdout=subprocess.PIPE, text=True
        )
        try:
            _, client = device.recvfrom(64)
            wrong.sendto(bytes(36), client)  # a valid-length record, but not from port 49152
            stdout, _ = peer.communicate(timeout=6.0)
        finally:
            peer.kill()
            peer.wait(timeout=2.0)
    finally:
        device.close()
        wrong.close()
    assert json.loads(stdout) == {"timeout": True}
