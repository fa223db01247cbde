"""Benchmark: our RTDE client reading our simulated UR controller at 500 Hz.

The simulated controller runs in a child process (so its CPU is not billed to the client); the
client runs here and drains blocks every 10 ms like the daemon would. Prints the sustained rate,
loss (controller-`timestamp` gaps), host inter-arrival jitter and CPU (% of one core) of the
client process and of the controller process, for the thread reader (`flexserve.devices.rtde`)
and, for comparison, a minimal asyncio reader using the same codec.

    /work/venv/bin/python benchmarks/devices_rtde.py [--seconds 10] [--recipe flexserve|default]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import struct
import subprocess
import sys
import time
from collections import deque

import numpy as np

from flexserve.devices.rtde import RTDEClient, RTDEClientConfig
from flexserve.devices.rtde_protocol import (
    FLEXSERVE_OUTPUTS,
    UR_RTDE_DEFAULT_OUTPUTS_5_23,
    PackageFramer,
    PackageType,
    Recipe,
    decode_setup_reply,
    encode_controller_version_request,
    encode_protocol_version_request,
    encode_setup_outputs_request,
    encode_start_request,
)

SERVER = r"""
import json, sys, time
from flexserve.sim.rtde_server import SimulatedURConfig, SimulatedURController, StaticRobotSource
with SimulatedURController(StaticRobotSource(tcp_velocity_m_s=(0.01, 0.0, 0.0)), SimulatedURConfig(port=0)) as srv:
    print(srv.address[1], flush=True)
    cpu0, t0 = time.process_time(), time.monotonic()
    sys.stdin.readline()
    cpu, wall = time.process_time() - cpu0, time.monotonic() - t0
    s = srv.stats()
print(json.dumps({"cpu_percent": 100 * cpu / wall, "sent": s.data_packages_sent,
                  "skipped_cycles": s.cycles_skipped, "skipped_packages": s.data_packages_skipped}), flush=True)
"""


def _figures(name: str, timestamps: np.ndarray, received_ns: np.ndarray, cpu_s: float, wall_s: float) -> dict:
    steps = np.diff(timestamps)
    missed = int(np.sum(np.maximum(np.round(steps / 0.002) - 1, 0)))
    arrival_ms = np.diff(received_ns) / 1e6
    return {
        "reader": name,
        "packages": len(timestamps),
        "rate_hz": len(timestamps) / wall_s,
        "distinct_timestamps": len(np.unique(timestamps)),
        "gaps": int(np.sum(steps > 0.003)),
        "missed": missed,
        "loss_percent": 100 * missed / max(1, missed + len(timestamps)),
        "arrival_p50_ms": float(np.percentile(arrival_ms, 50)),
        "arrival_p99_ms": float(np.percentile(arrival_ms, 99)),
        "arrival_max_ms": float(arrival_ms.max()),
        "cpu_percent": 100 * cpu_s / wall_s,
    }


def run_thread_reader(port: int, names: tuple[str, ...], seconds: float) -> dict:
    with RTDEClient(RTDEClientConfig(port=port, variables=names, buffer_samples=100_000)) as client:
        if not client.wait_streaming(3.0):
            raise RuntimeError(f"no stream: {client.status()}")
        client.drain()
        timestamps, received = [], []
        cpu0, t0 = time.process_time(), time.monotonic()
        while time.monotonic() - t0 < seconds:
            time.sleep(0.01)
            block = client.drain()
            timestamps.append(block.timestamp_s)
            received.append(block.host_monotonic_ns)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - t0
        status = client.status()
    figures = _figures("thread", np.concatenate(timestamps), np.concatenate(received), cpu, wall)
    figures["client_counted_gaps"] = status.timestamp_gaps
    figures["client_counted_missed"] = status.missed_samples
    return figures


async def _asyncio_reader(port: int, names: tuple[str, ...], seconds: float) -> dict:
    """The same per-package work as the thread reader, on an asyncio stream."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    framer = PackageFramer()
    pending: deque = deque()

    async def reply(request: bytes, kind: int) -> bytes:
        writer.write(request)
        while True:
            if not pending:
                pending.extend(framer.feed(await reader.read(65536)))
                continue
            package = pending.popleft()
            if package.type == kind:
                return package.payload

    await reply(encode_protocol_version_request(), PackageType.REQUEST_PROTOCOL_VERSION)
    await reply(encode_controller_version_request(), PackageType.GET_URCONTROL_VERSION)
    recipe_id, types = decode_setup_reply(
        await reply(encode_setup_outputs_request(500.0, names), PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS), ord("O")
    )
    recipe = Recipe(recipe_id, names, types)
    await reply(encode_start_request(), PackageType.CONTROL_PACKAGE_START)
    offset, unpack_ts = recipe.offset("timestamp"), struct.Struct(">d").unpack_from
    rows: deque = deque()
    stop = asyncio.Event()

    async def read_loop() -> None:
        while not stop.is_set():
            data = await reader.read(65536)
            received_ns = time.monotonic_ns()
            for package in framer.feed(data):
                if package.type == PackageType.DATA_PACKAGE:
                    recipe.check_payload(package.payload)
                    unpack_ts(package.payload, offset)
                    rows.append((received_ns, package.payload))

    task = asyncio.create_task(read_loop())
    timestamps, received = [], []
    cpu0, t0 = time.process_time(), time.monotonic()
    while time.monotonic() - t0 < seconds:
        await asyncio.sleep(0.01)
        batch = [rows.popleft() for _ in range(len(rows))]
        if batch:
            block = recipe.unpack_block([payload for _, payload in batch])
            timestamps.append(block["timestamp"])
            received.append(np.array([t for t, _ in batch], dtype=np.int64))
    cpu, wall = time.process_time() - cpu0, time.monotonic() - t0
    stop.set()
    task.cancel()
    writer.close()
    return _figures("asyncio", np.concatenate(timestamps), np.concatenate(received), cpu, wall)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window per reader [s]")
    parser.add_argument(
        "--recipe",
        choices=("flexserve", "default"),
        default="flexserve",
        help="flexserve 10-variable recipe (312 B) or ur-rtde's default 59 variables (1228 B)",
    )
    parser.add_argument("--reader", choices=("thread", "asyncio", "both"), default="both")
    args = parser.parse_args()
    names = FLEXSERVE_OUTPUTS if args.recipe == "flexserve" else UR_RTDE_DEFAULT_OUTPUTS_5_23
    readers = ("thread", "asyncio") if args.reader == "both" else (args.reader,)
    for name in readers:
        server = subprocess.Popen(
            [sys.executable, "-c", SERVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        try:
            port = int(server.stdout.readline())
            if name == "thread":
                figures = run_thread_reader(port, names, args.seconds)
            else:
                figures = asyncio.run(_asyncio_reader(port, names, args.seconds))
            server.stdin.write("\n")
            server.stdin.flush()
            figures["server"] = json.loads(server.stdout.readline())
        finally:
            if server.poll() is None:
                try:
                    server.wait(5.0)
                except subprocess.TimeoutExpired:
                    server.kill()
        print(f"recipe={args.recipe} ({len(names)} variables) window={args.seconds:g} s")
        print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
