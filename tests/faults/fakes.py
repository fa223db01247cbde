"""Fake devices for the fault tests: a raw UDP "sensor" and a scripted RTDE "controller" on 127.0.0.1.

They send whatever bytes a test gives them, so a test can reproduce exactly what a broken or hostile
device puts on the wire.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

from flexserve.devices.netft import NetFTClient, NetFTClientConfig
from flexserve.devices.rdt import Calibration
from flexserve.devices.rtde_protocol import PackageFramer

RECORD = struct.Struct(">IIIiiiiii")


def record(rdt: int, ft: int = 0, status: int = 0, counts=(0,) * 6) -> bytes:
    """One 36-byte RDT record."""
    return RECORD.pack(rdt % 2**32, ft % 2**32, status, *counts)


def wait_for(predicate, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


class FakeSensor:
    """A plain UDP socket playing the Axia80: learns the client from its start command, sends raw bytes."""

    def __init__(self, host: str = "127.0.0.1") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(2.0)
        self.client_address = None

    def accept_start(self) -> bytes:
        data, self.client_address = self.sock.recvfrom(64)
        return data

    def send(self, datagram: bytes) -> None:
        self.sock.sendto(datagram, self.client_address)

    def client(self, **config) -> NetFTClient:
        host, port = self.sock.getsockname()
        config.setdefault("silence_timeout_s", 1.0)
        return NetFTClient(NetFTClientConfig(host=host, port=port, calibration=Calibration.axia80(), **config))

    def close(self) -> None:
        self.sock.close()


def u_package(recipe_id: int, timestamp: float, pose=(0.5, 0.1, 0.3, 3.0, 0.0, 0.0)) -> bytes:
    """A ``U`` for the recipe (timestamp, actual_TCP_pose): 3 + 1 + 56 bytes."""
    return struct.pack(">HBB7d", 60, ord("U"), recipe_id, timestamp, *pose)


def package(kind: str, payload: bytes) -> bytes:
    return struct.pack(">HB", 3 + len(payload), ord(kind)) + payload


class ScriptedController:
    """Answers the RTDE handshake (output types ``types``), then streams ``stream(i)`` packages at ~500 Hz."""

    def __init__(self, stream, types: bytes = b"DOUBLE,VECTOR6D") -> None:
        self.replies = {
            ord("V"): package("V", b"\x01"),
            ord("v"): package("v", struct.pack(">IIII", 5, 23, 0, 0)),
            ord("O"): package("O", b"\x01" + types),
            ord("S"): package("S", b"\x01"),
            ord("P"): package("P", b"\x01"),
        }
        self.stream = stream
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.05)
        self.stop = threading.Event()
        self.connections = 0
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return self.listener.getsockname()[:2]

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                sock, _ = self.listener.accept()
            except TimeoutError:
                continue
            with sock:
                self.connections += 1
                self._talk(sock)

    def _talk(self, sock: socket.socket) -> None:
        framer, streaming, i = PackageFramer(), False, 0
        sock.settimeout(0.002)
        while not self.stop.is_set():
            try:
                data = sock.recv(4096)
                if not data:
                    return
                for p in framer.feed(data):
                    sock.sendall(self.replies[p.type])
                    streaming = streaming or p.type == ord("S")
            except TimeoutError:
                pass
            except OSError:
                return
            if streaming:
                try:
                    sock.sendall(self.stream(i))
                except OSError:
                    return
                i += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.listener.close()
