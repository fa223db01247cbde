"""Side by side with the peers, same simulated devices, same run: records/s and CPU of each client.

* F/T at 7812 Hz: flexserve's NetFTClient against the ``NetFT`` package (PyPI ``netft``) reading the
  simulated Axia80 (``SimulatedAxia80``) on 127.0.0.2 (NetFT hard-codes port 49152).
* Robot at 500 Hz: flexserve's RTDEClient against ur-rtde's ``RTDEReceiveInterface`` reading the
  simulated UR controller, the same recipe (timestamp, actual_TCP_pose, actual_TCP_speed).

Each client runs alone in a child process for ``--seconds`` (after a 1 s warm-up), consuming what
arrives as an application would (flexserve: a block per 500 Hz estimation window, as the daemon does; NetFT: ``receive()`` per datagram;
ur-rtde: polling its getters every 2 ms), and reports its own CPU (getrusage, all threads) over
the window. The devices run in this process.

    python benchmarks/peers.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from flexserve.sim.netft_server import ConstantWrenchSource, SimulatedAxia80, SimulatedAxia80Config
from flexserve.sim.rtde_server import SimulatedURConfig, SimulatedURController, StaticRobotSource

HOST = "127.0.0.2"
RECIPE = ("timestamp", "actual_TCP_pose", "actual_TCP_speed")

CLIENT = r"""
import json, resource, sys, time
kind, host, port, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
recipe = sys.argv[5].split(",")

def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

count = 0
if kind == "flexserve-netft":
    from flexserve.devices.netft import NetFTClient, NetFTClientConfig
    from flexserve.devices.rdt import Calibration
    client = NetFTClient(NetFTClientConfig(host=host, port=port, calibration=Calibration.axia80())).start()
    read = lambda: len(client.read_block(0.01, min_records=16))  # once per 500 Hz window, as the daemon reads
elif kind == "NetFT":
    import NetFT, socket
    sensor = NetFT.Sensor(host)
    sensor.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 23)
    sensor.startStreaming(handler=False)
    def read():
        sensor.receive()
        return 1
elif kind == "flexserve-rtde":
    from flexserve.devices.rtde import RTDEClient, RTDEClientConfig
    client = RTDEClient(RTDEClientConfig(host=host, port=port, variables=tuple(recipe[1:]))).start()
    client.wait_streaming(5.0)
    def read():
        time.sleep(0.002)
        return len(client.drain())
elif kind == "ur-rtde":
    import rtde_receive
    r = rtde_receive.RTDEReceiveInterface(host, 500.0, recipe)
    last = [None]
    def read():
        time.sleep(0.002)
        stamp = r.getTimestamp()
        r.getActualTCPPose(); r.getActualTCPSpeed()
        new = stamp != last[0]
        last[0] = stamp
        return int(new)
warm_until = time.monotonic() + 1.0
while time.monotonic() < warm_until:
    read()
t0, c0 = time.monotonic(), cpu()
while time.monotonic() - t0 < seconds:
    count += read()
elapsed, used = time.monotonic() - t0, cpu() - c0
print(json.dumps({"records_per_s": count / elapsed, "cpu_pct": 100 * used / elapsed}))
"""


def run_client(kind: str, port: int, seconds: float) -> dict:
    result = subprocess.run([sys.executable, "-c", CLIENT, kind, HOST, str(port), str(seconds), ",".join(RECIPE)],
                            capture_output=True, text=True, timeout=seconds + 60)
    if result.returncode != 0:
        return {"error": result.stderr.strip().splitlines()[-1] if result.stderr.strip() else f"exit {result.returncode}"}
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}; {args.seconds:g} s per client")
    with SimulatedAxia80(ConstantWrenchSource((1.0, -2.0, 3.0, 0.1, 0.2, 0.3)), SimulatedAxia80Config(host=HOST, http_port=None)) as ft:
        for kind in ("flexserve-netft", "NetFT"):
            r = run_client(kind, ft.address[1], args.seconds)
            print(f"F/T 7812 Hz  {kind:16s} " + (f"{r['records_per_s']:7.0f} records/s, CPU {r['cpu_pct']:5.1f} % of one core" if "error" not in r else r["error"]))
    source = StaticRobotSource((0.45, 0.0, 0.2, 3.14159, 0.0, 0.0))
    with SimulatedURController(source, SimulatedURConfig(host=HOST)) as ur:  # port 30004: ur-rtde knows no other
        for kind in ("flexserve-rtde", "ur-rtde"):
            r = run_client(kind, ur.address[1], args.seconds)
            print(f"robot 500 Hz {kind:16s} " + (f"{r['records_per_s']:7.0f} packages/s, CPU {r['cpu_pct']:5.1f} % of one core" if "error" not in r else r["error"]))


if __name__ == "__main__":
    main()
