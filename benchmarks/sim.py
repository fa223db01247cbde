"""Benchmark: ``flexserve sim`` in real time, read by a plain UDP client (RDT) and a plain RTDE reader.

The simulator runs as a child process (``python -m flexserve sim``) on free loopback ports. After a
warm-up, for ``--seconds`` this process streams RDT records over a bare UDP socket and RTDE data
packages (the daemon's 500 Hz output recipe) over a bare TCP socket, both decoded with ``struct``
only, and samples the child's CPU time from ``/proc/<pid>/stat``. Printed:

* records/s received and the configured rate, rdt_sequence gaps (lost datagrams), the share of
  datagrams that arrived more than 1 ms after the previous one (the sender's bursts are <= 1 ms);
* RTDE packages/s and timestamp steps other than one 2 ms cycle;
* CPU of the simulator as a share of one core over the window: its process tree (the devices'
  process and the plant's process below it) and each thread of the devices' process by name;
* the simulator's own exit summary (padded samples, late blocks, unconverged contact solves).

    python benchmarks/sim.py [--scenario membrane] [--seconds 20] [--warm-up 4] [--rate 7812]
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from proc import descendants, thread_cpu_s, tree_cpu_s

RDT_RECORD = struct.Struct(">IIIiiiiii")  # rdt_sequence, ft_sequence, status, Fx..Tz counts
RDT_START_STREAM = struct.pack(">HHI", 0x1234, 0x0002, 0)
RDT_STOP = struct.pack(">HHI", 0x1234, 0x0000, 0)
RTDE_HEADER = struct.Struct(">HB")
TARGET_CORE_SHARE = 0.35  # plant + simulated Axia80 + simulated UR controller together (issue 11)
RTDE_OUTPUTS = (
    "timestamp,actual_TCP_pose,actual_TCP_speed,actual_q,actual_qd,actual_TCP_force,"
    "target_TCP_pose,robot_mode,safety_mode,runtime_state"
)


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class RdtReader:
    """Streams RDT over a bare UDP socket; keeps per-datagram arrival times and sequences."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.address = address
        self.arrivals: list[int] = []
        self.rdt: list[int] = []
        self.ft: list[int] = []
        self.recording = False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.sock.sendto(RDT_START_STREAM, self.address)
        buffer = bytearray(2048)
        while not self.stop.is_set():
            try:
                size = self.sock.recv_into(buffer)
            except TimeoutError:
                continue
            now = time.monotonic_ns()
            if self.recording and size == RDT_RECORD.size:
                rdt, ft = RDT_RECORD.unpack_from(buffer)[:2]
                self.arrivals.append(now)
                self.rdt.append(rdt)
                self.ft.append(ft)
        self.sock.sendto(RDT_STOP, self.address)
        self.sock.close()


class RtdeReader:
    """Negotiates protocol 2, sets up the daemon's output recipe at 500 Hz and counts ``U`` packages."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.timestamps: list[float] = []
        self.recording = False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _send(sock: socket.socket, kind: bytes, payload: bytes = b"") -> None:
        sock.sendall(RTDE_HEADER.pack(3 + len(payload), kind[0]) + payload)

    @staticmethod
    def _packages(sock: socket.socket, pending: bytearray) -> list[tuple[int, bytes]]:
        data = sock.recv(65536)
        if not data:
            raise ConnectionError("RTDE server closed the connection")
        pending += data
        out = []
        while len(pending) >= 3:
            size, kind = RTDE_HEADER.unpack_from(pending)
            if len(pending) < size:
                break
            out.append((kind, bytes(pending[3:size])))
            del pending[:size]
        return out

    def _run(self) -> None:
        with socket.create_connection(self.address, timeout=2.0) as sock:
            pending = bytearray()
            self._send(sock, b"V", struct.pack(">H", 2))
            self._send(sock, b"O", struct.pack(">d", 500.0) + RTDE_OUTPUTS.encode())
            self._send(sock, b"S")
            sock.settimeout(0.2)
            while not self.stop.is_set():
                try:
                    packages = self._packages(sock, pending)
                except TimeoutError:
                    continue
                for kind, payload in packages:
                    if kind == ord("U") and self.recording:
                        self.timestamps.append(struct.unpack_from(">d", payload, 1)[0])


def _role(pid: int, root: int) -> str:
    """devices (the sim command), forkserver (its child) or plant (the forkserver's child)."""
    if pid == root:
        return "devices"
    parent = int(Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[1])
    return "forkserver" if parent == root else "plant"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="membrane")
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window [s]")
    parser.add_argument("--warm-up", type=float, default=4.0, help="before the window [s] (the slides touch down at ~3 s)")
    parser.add_argument("--rate", type=float, default=7812.0, help="RDT rate [Hz]")
    args = parser.parse_args()

    ft_port, rtde_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    command = [
        sys.executable, "-m", "flexserve", "sim", "--scenario", args.scenario, "--no-http",
        "--ft-port", str(ft_port), "--rtde-port", str(rtde_port), "--ft-rate", f"{args.rate:g}",
        "--duration", f"{args.warm_up + args.seconds + 1.0:g}",
    ]  # fmt: skip
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert child.stdout is not None
    lines: list[str] = []
    while not any(line.startswith("Ctrl-C") for line in lines):  # the devices listen
        line = child.stdout.readline()
        if not line:
            raise SystemExit("flexserve sim exited early:\n" + "".join(lines))
        lines.append(line)
    rdt, rtde = RdtReader(("127.0.0.1", ft_port)), RtdeReader(("127.0.0.1", rtde_port))
    rdt.thread.start()
    rtde.thread.start()
    time.sleep(args.warm_up)
    tree = descendants(child.pid)
    roles = {pid: _role(pid, child.pid) for pid in tree}
    cpu0, threads0, wall0 = tree_cpu_s(tree), thread_cpu_s(child.pid), time.monotonic()
    rdt.recording = rtde.recording = True
    time.sleep(args.seconds)
    rdt.recording = rtde.recording = False
    cpu1, threads1, wall1 = tree_cpu_s(tree), thread_cpu_s(child.pid), time.monotonic()
    for reader in (rdt, rtde):
        reader.stop.set()
        reader.thread.join(timeout=2.0)
    lines += child.stdout.readlines()
    child.wait(timeout=10.0)

    window = wall1 - wall0
    arrivals = np.asarray(rdt.arrivals, dtype=np.int64)
    sequence = np.asarray(rdt.rdt, dtype=np.int64)
    gaps = np.diff(arrivals) * 1e-6 if len(arrivals) > 1 else np.zeros(1)
    lost = int(np.sum(np.clip(np.diff(sequence) - 1, 0, None))) if len(sequence) > 1 else 0
    steps = np.round(np.diff(np.asarray(rtde.timestamps)) / 0.002).astype(int) if len(rtde.timestamps) > 1 else np.ones(1)
    print(f"flexserve sim --scenario {args.scenario}, RDT {args.rate:g} Hz + RTDE 500 Hz, {window:.1f} s window")
    print(f"  RDT   {len(arrivals) / window:8.0f} records/s of {args.rate:g}; {lost} lost (rdt_sequence gaps); "
          f"arrival gaps > 1 ms: {np.mean(gaps > 1.0):.2%} of datagrams, p99 {np.percentile(gaps, 99):.2f} ms, "
          f"max {gaps.max():.1f} ms")  # fmt: skip
    print(f"  RTDE  {len(rtde.timestamps) / window:8.1f} packages/s of 500; {int(np.sum(steps != 1))} steps other than one cycle")
    print(f"  CPU of the simulator: {(sum(cpu1.values()) - sum(cpu0.values())) / window:.1%} of one core over the window "
          f"(target for the membrane: <= {TARGET_CORE_SHARE:.0%}, with 0 padded samples and 0 late blocks)")
    print("    " + ", ".join(f"{roles[pid]} {(cpu1.get(pid, 0.0) - cpu0.get(pid, 0.0)) / window:.1%}" for pid in tree))
    shares = [(threads1[tid] - threads0.get(tid, 0.0)) / window for tid in sorted(threads1)]
    print("    devices' process by thread, in start order (main, plant receiver, Axia80, [web page,] RTDE): "
          + ", ".join(f"{x:.1%}" for x in shares))
    print("  simulator's output:")
    for line in lines:
        if not line.startswith(("  Axia80", "  UR RTDE", "Ctrl-C")):
            print("    " + line.rstrip())
    print(f"  load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
