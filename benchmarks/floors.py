"""What the I/O alone costs in Python on this machine: the floor under the daemon's and simulator's CPU.

Each figure is a bare loop doing only the I/O a target requires, in its own process, measured over
``--seconds`` (CPU of that process, all threads, as a share of one core):

* **UDP send, 7812 datagrams/s** of 36 bytes (one RDT record each), sent in bursts of at most 1 ms
  as the simulated Axia80 does: the simulated sensor's floor.
* **UDP receive, the same stream**, read as flexserve's client does (sleep for a 2 ms window, then
  ``recvmsg_into`` every queued datagram with its kernel time stamp), with no accounting at all:
  the F/T client's floor.
* **TCP send, 500 packages/s** of 120 bytes (an RTDE data package's size): the simulated UR
  controller's floor.
* **Zenoh put, 500/s on 1, 2 and 3 keys** (600-byte payloads) to a subscriber in another process,
  through flexserve's own bus configuration (peer mode, loopback): the publisher's floor for the
  estimate, the raw wrench batch and the robot batch, one put each per 2 ms window.

The daemon's floor is the receive figure plus the 3-key put figure; the simulator's is the UDP and
TCP send figures. Compare them with ``benchmarks/pipeline.py`` and ``benchmarks/sim.py`` from the
same idle machine.

    python benchmarks/floors.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

from proc import cpu_s

LOOPBACK = "127.0.0.1"

UDP_SENDER = r"""
import socket, sys, time
port, seconds = int(sys.argv[1]), float(sys.argv[2])
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
payload, period_ns = bytes(36), round(1e9 / 7812.0)
t0 = next_ns = time.monotonic_ns()
end = t0 + int(seconds * 1e9)
while next_ns < end:
    now = time.monotonic_ns()
    while next_ns <= now:  # everything due: a burst of at most 1 ms
        sock.sendto(payload, ("127.0.0.1", port))
        next_ns += period_ns
    time.sleep(max(0.0, min(0.001, (next_ns - time.monotonic_ns()) / 1e9)))
"""

UDP_RECEIVER = r"""
import socket, struct, sys, time
seconds = float(sys.argv[1])
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
sock.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS
sock.bind(("127.0.0.1", 0))
sock.setblocking(False)
print(sock.getsockname()[1], flush=True)
buffer, space, stamp = bytearray(1 << 20), socket.CMSG_SPACE(16), struct.Struct("@qq")
view = memoryview(buffer)
count, end = 0, time.monotonic() + seconds + 2.0
while time.monotonic() < end:
    time.sleep(0.002)
    offset = 0
    while True:
        try:
            n, ancillary, _f, _a = sock.recvmsg_into([view[offset:offset + 65536]], space)
        except BlockingIOError:
            break
        stamp.unpack_from(ancillary[0][2])
        offset = (offset + n) % (1 << 19)
        count += 1
print(count, flush=True)
"""

TCP_SENDER = r"""
import socket, sys, time
port, seconds = int(sys.argv[1]), float(sys.argv[2])
sock = socket.create_connection(("127.0.0.1", port))
sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
payload = bytes(120)
next_s = time.monotonic()
end = next_s + seconds
while next_s < end:
    sock.sendall(payload)
    next_s += 0.002
    time.sleep(max(0.0, next_s - time.monotonic()))
"""

ZENOH_PUT = r"""
import sys, time, zenoh
from flexserve.bus.client import zenoh_config
keys, seconds, endpoint = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
session = zenoh.open(zenoh_config({"mode": "peer", "listen": {"endpoints": [endpoint]}}))
publishers = [session.declare_publisher(f"floors/key{i}") for i in range(keys)]
payload = bytes(600)
print("up", flush=True)
time.sleep(1.0)  # the subscriber connects
next_s = time.monotonic()
end = next_s + seconds
while next_s < end:
    for publisher in publishers:
        publisher.put(payload)
    next_s += 0.002
    time.sleep(max(0.0, next_s - time.monotonic()))
session.close()
"""

ZENOH_SUB = r"""
import sys, time, zenoh
from flexserve.bus.client import zenoh_config
seconds, endpoint = float(sys.argv[1]), sys.argv[2]
session = zenoh.open(zenoh_config({"mode": "peer", "connect": {"endpoints": [endpoint]}}))
count = [0]
subscriber = session.declare_subscriber("floors/**", lambda sample: count.__setitem__(0, count[0] + 1))
time.sleep(seconds)
print(count[0], flush=True)
session.close()
"""


def _python(code: str, *args: object, stdout: int | None = subprocess.PIPE) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdout=stdout, text=True,
                            cwd=os.path.dirname(os.path.abspath(__file__)))


def _share(process: subprocess.Popen, seconds: float, settle_s: float = 0.5) -> float:
    """CPU of a running process over ``seconds`` after ``settle_s``, as a fraction of one core."""
    time.sleep(settle_s)
    c0, t0 = cpu_s(process.pid), time.monotonic()
    time.sleep(seconds)
    return (cpu_s(process.pid) - c0) / (time.monotonic() - t0)


def udp(seconds: float) -> dict:
    receiver = _python(UDP_RECEIVER, seconds + 1.0)
    port = int(receiver.stdout.readline())
    sender = _python(UDP_SENDER, port, seconds + 1.0, stdout=None)
    time.sleep(0.5)
    c_send0, c_recv0, t0 = cpu_s(sender.pid), cpu_s(receiver.pid), time.monotonic()
    time.sleep(seconds)
    wall = time.monotonic() - t0
    result = {"send": (cpu_s(sender.pid) - c_send0) / wall, "receive": (cpu_s(receiver.pid) - c_recv0) / wall}
    sender.wait(timeout=30)
    result["received_per_s"] = int(receiver.stdout.readline()) / (seconds + 1.0)
    receiver.wait(timeout=30)
    return result


def tcp(seconds: float) -> float:
    server = socket.create_server((LOOPBACK, 0))
    sender = _python(TCP_SENDER, server.getsockname()[1], seconds + 1.0, stdout=None)
    connection, _ = server.accept()
    connection.setblocking(False)
    share = 0.0
    try:
        time.sleep(0.5)
        c0, t0 = cpu_s(sender.pid), time.monotonic()
        while time.monotonic() - t0 < seconds:
            time.sleep(0.01)
            try:
                while connection.recv(1 << 16):
                    pass
            except BlockingIOError:
                pass
        share = (cpu_s(sender.pid) - c0) / (time.monotonic() - t0)
    finally:
        sender.kill()
        connection.close()
        server.close()
    return share


def zenoh_puts(keys: int, seconds: float) -> dict:
    probe = socket.socket()
    probe.bind((LOOPBACK, 0))
    endpoint = f"tcp/{LOOPBACK}:{probe.getsockname()[1]}"
    probe.close()
    publisher = _python(ZENOH_PUT, keys, seconds + 1.0, endpoint)
    publisher.stdout.readline()
    subscriber = _python(ZENOH_SUB, seconds + 1.5, endpoint)
    share = _share(publisher, seconds, settle_s=1.2)
    publisher.wait(timeout=30)
    received = int(subscriber.stdout.readline())
    subscriber.wait(timeout=30)
    return {"publisher": share, "received_per_s": received / (seconds + 1.0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}; {args.seconds:g} s per figure")
    u = udp(args.seconds)
    print(f"UDP send 7812/s (36 B, <= 1 ms bursts):    {100 * u['send']:5.1f} % of one core")
    print(f"UDP receive, same stream (2 ms drains):    {100 * u['receive']:5.1f} % "
          f"({u['received_per_s']:.0f} datagrams/s)")
    t = tcp(args.seconds)
    print(f"TCP send 500/s (120 B):                    {100 * t:5.1f} %")
    puts = {}
    for keys in (1, 2, 3):
        puts[keys] = zenoh_puts(keys, args.seconds)
        print(f"Zenoh put 500/s on {keys} key(s) (600 B):      {100 * puts[keys]['publisher']:5.1f} % "
              f"(subscriber got {puts[keys]['received_per_s']:.0f}/s)")
    print(f"daemon floor (UDP receive + 3-key puts):   {100 * (u['receive'] + puts[3]['publisher']):5.1f} %")
    print(f"simulator floor (UDP send + TCP send):     {100 * (u['send'] + t):5.1f} %")
    print(json.dumps({"udp_send": u["send"], "udp_receive": u["receive"], "tcp_send": t,
                      "zenoh_put": {k: v["publisher"] for k, v in puts.items()}}))


if __name__ == "__main__":
    main()
