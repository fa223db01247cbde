"""Fake devices for the tests: a raw UDP "sensor" and a scripted RTDE "controller" on 127.0.0.1.

They send whatever bytes a test gives them, so a test can reproduce exactly what a broken or hostile
device puts on the wire.
"""

from __future__ import annotations

import socket
import struct
import threading

from flexserve.devices.netft import NetFTClient, NetFTClientConfig
from flexserve.devices.rdt import Calibration
from flexserve.devices.rtde_protocol import PackageFramer

RECORD = struct.Struct(">IIIiiiiii")


def record(rdt: int, ft: int = 0, status: int = 0, counts=(0,) * 6) -> bytes:
    """One 36-byte RDT record."""
    return RECORD.pack(rdt % 2**32, ft % 2**32, status, *counts)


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


POSE = (0.52, 0.11, 0.27, 2.9, -0.3, 0.05)  # the TCP pose the scripted controller reports
h = bytes.fromhex


def u_package(recipe_id: int, timestamp: float, pose=POSE) -> bytes:
    """A ``U`` for the recipe (timestamp, actual_TCP_pose), built by hand: 3 + 1 + 56 bytes."""
    return struct.pack(">HBB7d", 60, ord("U"), recipe_id, timestamp, *pose)


class ScriptedController:
    """Answers the RTDE handshake with fixed bytes (output types ``types``), then sends ``script`` on
    the first connection and a clean 500 Hz stream on later ones."""

    def __init__(self, script: list[bytes], types: bytes = b"DOUBLE,VECTOR6D") -> None:
        self.replies = {
            ord("V"): h("0004 56 01"),
            ord("v"): h("0013 76 00000005 00000017 00000000 00000000"),
            ord("O"): struct.pack(">HB", 4 + len(types), ord("O")) + b"\x01" + types,
            ord("S"): h("0004 53 01"),
            ord("P"): h("0004 50 01"),
        }
        self.script = script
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
                self._talk(sock, first=self.connections == 1)

    def _talk(self, sock: socket.socket, first: bool) -> None:
        framer, timestamp = PackageFramer(), 5.0
        sock.settimeout(0.002)
        streaming = False
        while not self.stop.is_set():
            try:
                data = sock.recv(4096)
                if not data:
                    return
                for package in framer.feed(data):
                    sock.sendall(self.replies[package.type])
                    if package.type == ord("S"):
                        streaming = True
                        if first:
                            sock.sendall(b"".join(self.script))
                            sock.settimeout(1.0)  # the script may end in garbage: wait for the client to go
            except TimeoutError:
                pass
            except OSError:
                return
            if streaming and not first:
                timestamp += 0.002
                try:
                    sock.sendall(u_package(1, timestamp))
                except OSError:
                    return

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.listener.close()
