"""Benchmark: flexserve's NetFT client reading the simulated Axia80 at 7812 Hz.

The simulated sensor runs in a child process so that this process's CPU time is the client's alone.
The client is read as the daemon reads it: ``read_block(timeout, min_records)`` once per block of
``--block-ms``, which drains the socket in this thread (the client has no reader thread).
Prints: sustained receive rate, loss, CPU of the client process (as a fraction of one core) and per
datagram, the median cost of RecordIntake.accept for one datagram and of turning a block into
arrays, and - for comparison - the same intake driven by an asyncio DatagramProtocol (one callback
per datagram) over the same stream.

    python benchmarks/devices_netft.py [--seconds 10] [--rate 7812] [--block-ms 5] [--no-asyncio]
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import subprocess
import sys
import time
import timeit

import numpy as np

from flexserve.devices.netft import NetFTClient, NetFTClientConfig, RecordIntake
from flexserve.devices.rdt import Calibration, RdtCommand, encode_records, pack_request
from proc import cpu_s

DEVICE = r"""
import sys
from flexserve.sim.netft_server import SimulatedAxia80, SimulatedAxia80Config, SinusoidWrenchSource
rate = float(sys.argv[1])
source = SinusoidWrenchSource((1, 2, 3, .1, .2, .3), (.5,) * 6, 5.0, rate)
with SimulatedAxia80(source, SimulatedAxia80Config(port=0, rate_hz=rate)) as dev:
    print(dev.address[1], dev.http_port, flush=True)
    sys.stdin.read()
    s = dev.stats()
    print(s.records_sent, s.datagrams_sent, flush=True)
"""


def run_client(port: int, http_port: int, seconds: float, rate: float, block_ms: float) -> dict:
    config = NetFTClientConfig(host="127.0.0.1", port=port, http_port=http_port)
    block_sizes: list[int] = []
    per_block = max(1, int(rate * block_ms / 1000))
    with NetFTClient(config) as client:
        client.read_block(timeout_s=2.0)  # stream is up
        cpu0, wall0 = time.process_time(), time.monotonic()
        h0 = client.health()
        while time.monotonic() - wall0 < seconds:
            block_sizes.append(len(client.read_block(0.1, min_records=per_block)))
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        h1 = client.health()
    datagrams = h1.datagrams - h0.datagrams
    return {
        "wall_s": wall,
        "records": h1.records - h0.records,
        "datagrams": datagrams,
        "lost": h1.lost - h0.lost,
        "overflow": h1.overflow - h0.overflow,
        "malformed": h1.malformed - h0.malformed,
        "process_cpu": cpu / wall,
        "us_per_datagram": cpu / max(1, datagrams) * 1e6,
        "median_block": statistics.median(block_sizes),
        "rcvbuf": h1.receive_buffer_bytes,
    }


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, intake: RecordIntake) -> None:
        self.intake = intake

    def datagram_received(self, data: bytes, addr: object) -> None:
        self.intake.accept(data, time.monotonic_ns())


async def _asyncio_client(port: int, seconds: float, block_ms: float) -> dict:
    intake = RecordIntake(Calibration.axia80(), 1 << 17)
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # same SO_RCVBUF as the client
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, NetFTClientConfig().receive_buffer_bytes)
    sock.bind(("127.0.0.1", 0))
    sock.connect(("127.0.0.1", port))
    transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(intake), sock=sock)
    transport.sendto(pack_request(RdtCommand.START_REALTIME))
    await asyncio.sleep(0.2)
    r0, cpu0, wall0 = intake.records, time.process_time(), time.monotonic()
    lost0 = intake.tracker.lost
    while time.monotonic() - wall0 < seconds:
        await asyncio.sleep(block_ms / 1000)
        intake.take()
    wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
    transport.sendto(pack_request(RdtCommand.STOP))
    transport.close()
    records = intake.records - r0
    return {"wall_s": wall, "records": records, "lost": intake.tracker.lost - lost0, "process_cpu": cpu / wall,
            "us_per_datagram": cpu / max(1, records) * 1e6}


def micro_costs(rate: float, block_ms: float) -> tuple[float, float]:
    """Median cost [us] of RecordIntake.accept for one 36-byte datagram and of take() for one block."""
    intake = RecordIntake(Calibration.axia80(), 1 << 20)
    datagrams = [encode_records([k], [k], [0], np.array([[k, -k, 2 * k, 3, 4, 5]])) for k in range(1, 10001)]
    it = iter(range(10**9))

    def one() -> None:
        i = next(it)
        intake.accept(datagrams[i % 10000], i)

    accept = statistics.median(timeit.repeat(one, number=1000, repeat=7)) / 1000
    per_block = max(1, int(rate * block_ms / 1000))
    takes = []
    for _ in range(200):
        for i in range(per_block):
            intake.accept(datagrams[i], i)
        t = time.perf_counter()
        intake.take()
        takes.append(time.perf_counter() - t)
    return accept * 1e6, statistics.median(takes) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=7812.0)
    parser.add_argument("--block-ms", type=float, default=5.0)
    parser.add_argument("--no-asyncio", action="store_true", help="skip the asyncio comparison")
    args = parser.parse_args()

    accept_us, take_us = micro_costs(args.rate, args.block_ms)
    print(f"RecordIntake.accept, one 36-byte datagram: {accept_us:.2f} us (median); "
          f"take() of a {args.block_ms:g} ms block: {take_us:.1f} us")

    device = subprocess.Popen([sys.executable, "-c", DEVICE, str(args.rate)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        port, http_port = (int(v) for v in device.stdout.readline().split())
        dev_cpu0, dev_wall0 = cpu_s(device.pid), time.monotonic()
        r = run_client(port, http_port, args.seconds, args.rate, args.block_ms)
        dev_cpu = (cpu_s(device.pid) - dev_cpu0) / (time.monotonic() - dev_wall0)
        expected = args.rate * r["wall_s"]
        print(f"client, {r['wall_s']:.1f} s at {args.rate:g} Hz (SO_RCVBUF {r['rcvbuf']} B):")
        print(f"  received {r['records']} records = {r['records'] / r['wall_s']:.1f} rec/s "
              f"({100 * r['records'] / expected:.2f} % of rate x time)")
        print(f"  lost {r['lost']}, overflow {r['overflow']}, malformed {r['malformed']}")
        print(f"  CPU: client process {100 * r['process_cpu']:.1f} % of a core, "
              f"{r['us_per_datagram']:.1f} us per datagram (mean)")
        print(f"  blocks: median {r['median_block']:g} records per read_block (asked for {args.block_ms:g} ms)")
        print(f"  simulated device process: {100 * dev_cpu:.1f} % of a core")
        if not args.no_asyncio:
            a = asyncio.run(_asyncio_client(port, args.seconds, args.block_ms))
            print(f"asyncio DatagramProtocol, same intake, {a['wall_s']:.1f} s: {a['records'] / a['wall_s']:.1f} "
                  f"rec/s, lost {a['lost']}, CPU {100 * a['process_cpu']:.1f} % of a core, "
                  f"{a['us_per_datagram']:.1f} us per datagram")
    finally:
        device.stdin.close()
        try:
            tail = device.stdout.readline().split()
            if tail:
                print(f"device sent {tail[0]} records in {tail[1]} datagrams in total")
            device.wait(timeout=5)
        finally:
            device.kill()


if __name__ == "__main__":
    main()
