"""Record a live daemon, replay the recording: the estimates are the daemon's own, field for field.

Simulated rig (this process) → ``flexserve run`` (a subprocess) → Zenoh → ``flexserve record``
(a subprocess, stopped with SIGTERM) → MCAP → replay with ``--block-s 0``. The recorder is
subscribed before the rig starts, so the file holds the daemon's whole stream from its first F/T
block (including the start-up tare). Everything on 127.0.0.1, free ports, bounded waits; the
fixture ends the daemon, the recorder and the rig.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from flexserve.bus.client import Bus
from flexserve.bus.schema import Estimate, WrenchBatch
from flexserve.record.configs import config_from_snapshot
from flexserve.record.mcap_io import Recording
from flexserve.record.replay import EstimateReplay
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.rig import RigConfig, SimulatedRig
from flexserve.sim.scenarios import make_scenario
from flexserve.testing import wait_for, write_loopback_daemon_config

pytestmark = pytest.mark.live

ROBOT = "ur5e"
STREAM_S = 2.5
RECORD = ("import argparse, sys; from flexserve.record import record as r; p = argparse.ArgumentParser(); "
          "r.add_arguments(p); sys.exit(r.run(p.parse_args(sys.argv[1:])))")


def fields_but_stamp(msg: Estimate) -> dict:
    return {s.name: getattr(msg, s.name) for s in msg.SPECS if s.name != "stamp_ns"}


def same(a: Estimate, b: Estimate) -> bool:
    x, y = fields_but_stamp(a), fields_but_stamp(b)
    return all(np.array_equal(x[k], y[k], equal_nan=np.asarray(x[k]).dtype.kind == "f") if isinstance(x[k], np.ndarray) else x[k] == y[k]
               for k in x)


def test_a_recorded_live_run_replays_to_the_estimates_the_daemon_published(tmp_path: Path) -> None:
    loopback = write_loopback_daemon_config(tmp_path)
    ports, config_file = loopback.ports, loopback.config_file
    client_zenoh = tmp_path / "client.json5"
    client_zenoh.write_text(json.dumps(loopback.zenoh_client))
    out = tmp_path / "live.mcap"
    daemon = subprocess.Popen([sys.executable, "-m", "flexserve", "run", "--config", str(config_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recorder = None
    rig = None
    bus = Bus(json.loads(client_zenoh.read_text()))
    try:
        wait_for(lambda: ROBOT in bus.live_robots(timeout_s=0.5), 40.0, "the daemon's liveliness token")
        recorder = subprocess.Popen([sys.executable, "-c", RECORD, str(out), "--robot", ROBOT, "--zenoh-config", str(client_zenoh),
                                     "--no-sample-view", "--flush-s", "0.2"], stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(recorder.stderr), daemon=True)
        reader.start()
        wait_for(lambda: any("->" in line for line in lines), 30.0, "the recorder to subscribe")
        time.sleep(1.0)  # its subscriptions reach the daemon's session
        live = bus.subscribe(ROBOT, Estimate, capacity=4096)
        scenario = dataclasses.replace(make_scenario("plane"), approach_s=1.5)  # the daemon tares in the air
        rig_config = RigConfig(scenario="plane", ft_port=ports["ft"], http_port=ports["http"], rtde_port=ports["rtde"])
        rig = SimulatedRig(rig_config, plant=Plant(scenario, PlantConfig(noise=rig_config.plant_config().noise))).start()
        wait_for(lambda: live.recv(0.1) is not None, 30.0, "the daemon's first estimate")
        time.sleep(STREAM_S)
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(timeout=20.0) == 0, "".join(lines[-30:])
        reader.join(timeout=5.0)
    finally:
        for process in (recorder, daemon):
            if process is not None and process.poll() is None:
                process.terminate()
                try:
                    process.wait(timeout=15.0)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(timeout=5.0)
        if recorder is not None and recorder.stderr is not None:
            recorder.stderr.close()
        bus.close()
        if rig is not None:
            rig.close()
    assert "drops 0" in lines[-1], lines[-1]

    recording = Recording(out)
    assert not recording.truncated  # closed by SIGTERM: a complete file
    assert recording.metadata["flexserve.summary"]["drops"] == "0"
    first = next(iter(recording.messages({WrenchBatch}))).decode()
    assert first.rdt_sequence[0] == 1  # the daemon's stream from its first record on
    recorded = [m.decode() for m in recording.messages({Estimate})]
    assert sum(len(e.valid) for e in recorded) > 300  # 500 Hz estimates for more than 0.6 s, after the tare

    config = config_from_snapshot(recording.config_json(), "live.mcap")
    replay = EstimateReplay(config, block_s=0.0)
    replayed: list[Estimate] = []
    replay.messages = _collecting(replay.messages, replayed)
    figures = replay.run(recording)
    assert any(note.startswith("tared over") for note in figures.notes)  # the start-up tare, as the daemon did it
    # every estimate the daemon published (and the recorder got) has its identical twin in the replay,
    # unless the recording stops before its inputs: the daemon puts an iteration's estimate, then its
    # raw batch, then the robot states it used, so SIGTERM may leave the last iteration's estimate
    # without its samples, or with them but without its robot states: the last batch is not compared
    last_batch = list(recording.messages({WrenchBatch}))[-1].decode()
    recorded = [e for e in recorded if int(e.sample_stamp_ns[-1]) < int(last_batch.sample_stamp_ns[0])]
    by_window = {int(e.sample_stamp_ns[0]): e for e in replayed}
    twins = [by_window.get(int(e.sample_stamp_ns[0])) for e in recorded]
    mismatched = [i for i, (a, b) in enumerate(zip(recorded, twins)) if b is None or not same(a, b)]
    assert not mismatched, (f"{len(mismatched)} of {len(recorded)} estimates differ, first at {mismatched[0]}: "
                            f"{recorded[mismatched[0]]} vs {twins[mismatched[0]]}")
    # the daemon publishes estimates with CongestionControl.DROP, so a loaded host may lose a few
    # on the way; the replay has them all, and at most one block more at the end
    assert len(recorded) <= len(replayed) <= 1.02 * len(recorded) + 2


def _collecting(messages, sink: list):
    """Wrap EstimateReplay.messages to keep what it returns (the replay's estimates, unsplit)."""

    def wrapped(step, stamp_ns):
        estimates, reference = messages(step, stamp_ns)
        sink.extend(estimates)
        return estimates, reference

    return wrapped
