"""flexserve replay: the recorded inputs through the daemon's pipeline offline, and back onto Zenoh."""

from __future__ import annotations

import argparse
import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np

from flexserve.devices.rdt import is_saturated
import pytest

from flexserve.bus.client import Bus
from flexserve.bus.schema import Estimate, RobotState, WrenchBatch, decode
from flexserve.bus import messages
from flexserve.daemon.config import DaemonConfig, load_config
from flexserve.core.pipeline import EstimationPipeline, RobotBlock, SensorBlock
from flexserve.core.timesync import PoseInterpolator
from flexserve.record import replay as replay_cli
from flexserve.record.configs import config_from_snapshot
from flexserve.record.mcap_io import Recording
from flexserve.record.replay import EstimateReplay, publish_recording
from flexserve.record.simulate import write_plant_recording
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.scenarios import make_scenario
from flexserve.sim.sensor import SensorNoise
from flexserve.testing import free_port

pytestmark = pytest.mark.live

DURATION_S = 1.2


def plane_config(tare_s: float) -> DaemonConfig:
    default = load_config()
    estimation = dataclasses.replace(default.estimation, estimators=("quasistatic",), holder_mass_kg=0.2,
                                     holder_com_sensor_m=(0.0, 0.0, 0.04), tare_at_start_s=tare_s)
    return dataclasses.replace(default, estimation=estimation, reference=dataclasses.replace(default.reference, surface="plane"))


@pytest.fixture(scope="module")
def plane_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """1.2 s of the plane slide (touching after 0.6 s) with the plant's truth; an unbiased sensor, so
    no start-up tare is needed (the holder's weight is compensated from its configured mass)."""
    path = tmp_path_factory.mktemp("replay") / "plane.mcap"
    scenario = dataclasses.replace(make_scenario("plane"), approach_s=0.6)
    plant = Plant(scenario, PlantConfig(noise=SensorNoise(bias=(0.0,) * 6, seed=3)))
    write_plant_recording(path, plant, DURATION_S, plane_config(tare_s=0.0))
    return path


def reference_estimates(recording: Recording, config: DaemonConfig) -> list[Estimate]:
    """The daemon's per-block calls written out by hand from its parts (no replay code): for each
    recorded F/T batch, the robot states received before it go into the pose buffer, then the
    pipeline runs on the batch and its output becomes Estimate messages."""
    pipeline = EstimationPipeline(config.pipeline_config())
    poses = PoseInterpolator(max_extrapolation_s=config.estimation.robot_stale_after_s)
    inputs = sorted((m.decode() for m in recording.messages({WrenchBatch, RobotState})),
                    key=lambda m: (m.stamp_ns, isinstance(m, WrenchBatch)))
    out = []
    for msg in inputs:
        if isinstance(msg, RobotState):
            poses.add(msg.sample_stamp_ns, msg.tcp_pose_base, msg.tcp_speed_base)
            continue
        pose = poses.interpolate(msg.sample_stamp_ns)
        result = pipeline.process(SensorBlock(msg.sample_stamp_ns * 1e-9, msg.wrench_sensor, msg.status, is_saturated(msg.status)),
                                  RobotBlock.from_samples(pose))
        if result.n_samples:
            window_ns = np.rint(result.time_s * 1e9).astype(np.int64)
            nearest = np.clip(np.searchsorted(msg.sample_stamp_ns, window_ns), 0, len(window_ns) and len(msg.sample_stamp_ns) - 1)
            out += messages.estimates(config.robot.id, msg.stamp_ns, result, window_ns, msg.ft_sequence[nearest], pipeline.models, config.mount)
    return out


def estimates_in(path: Path) -> list[Estimate]:
    return [m.decode() for m in Recording(path).messages({Estimate})]


def test_replay_as_recorded_gives_the_daemons_estimates_exactly(plane_recording: Path, tmp_path: Path) -> None:
    config = plane_config(tare_s=0.0)
    out = tmp_path / "estimates.mcap"
    assert replay_cli.run(argparse.Namespace(recording=plane_recording, estimate=True, publish=False, config=None, out=out,
                                             block_s=0.0, rate=1.0, zenoh_config=None)) == 0
    replayed = estimates_in(out)
    expected = reference_estimates(Recording(plane_recording), config)
    assert len(replayed) == len(expected) > 100
    assert all(a == b for a, b in zip(replayed, expected))  # every field, bit for bit (stamps included)
    assert {e.estimator for e in replayed} == {"quasistatic"}
    # the configuration went along: the output file says what produced it
    stored = config_from_snapshot(Recording(out).config_json(), "out")
    assert stored.estimation.estimators == ("quasistatic",) and stored.reference.surface == "plane"


def test_merged_blocks_match_the_recorded_ones_up_to_pose_extrapolation(plane_recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = plane_config(tare_s=0.0)
    exact = EstimateReplay(config, block_s=0.0)
    exact_figures = exact.run(Recording(plane_recording))
    fast = EstimateReplay(config, block_s=0.1)
    fast_figures = fast.run(Recording(plane_recording))
    assert fast_figures.estimates == exact_figures.estimates > 250
    assert fast_figures.ft_samples == exact_figures.ft_samples == int(DURATION_S * 7812)
    assert fast_figures.gaps.missing == 0 and fast_figures.valid == fast_figures.estimates
    # the plant's truth is in the file: the errors are the estimator's, and the same either way
    exact_force = np.sqrt(np.mean(np.concatenate(exact_figures.force_error_N) ** 2))
    fast_force = np.sqrt(np.mean(np.concatenate(fast_figures.force_error_N) ** 2))
    assert exact_force < 0.05  # N: the quasi-static estimator on a slow slide with 0.02 N sensor noise
    assert fast_force == pytest.approx(exact_force, rel=0.05)
    assert np.concatenate(fast_figures.point_error_m).size > 100
    report = fast_figures.report(wall_s=1.0)
    assert "tip force error vs plant truth" in report and "normal error vs the configured reference surface" in report


def test_cli_estimate_with_another_config_prints_the_figures(plane_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "other.toml"
    other.write_text('[robot]\nid = "ur5e"\n[estimation]\nestimators = ["quasistatic"]\ntare_at_start_s = 0.2\n'
                     'contact_force_threshold_N = 5.0\n[reference]\nsurface = "none"\n')
    out = tmp_path / "other.mcap"
    assert replay_cli.run(argparse.Namespace(recording=plane_recording, estimate=True, publish=False, config=other, out=out,
                                             block_s=0.1, rate=1.0, zenoh_config=None)) == 0
    text = capsys.readouterr().out
    assert "estimator 'quasistatic'" in text and "tared over" in text and "x real time" in text
    assert "in contact 0.0%" in text  # the 2 N press stays under the 5 N threshold of this configuration
    assert "reference surface" not in text
    estimates = estimates_in(out)
    assert estimates and not any(e.in_contact.any() for e in estimates)
    assert all(len(e.valid) <= 2 for e in estimates)  # split back along the recorded batches, as live
    # a wrong configuration is an error naming the key, not a traceback
    other.write_text("[estimation]\nestimators = [\"magic\"]\n")
    assert replay_cli.run(argparse.Namespace(recording=plane_recording, estimate=True, publish=False, config=other, out=out,
                                             block_s=0.1, rate=1.0, zenoh_config=None)) == 2
    assert "estimators" in capsys.readouterr().err


def test_publish_replays_every_message_on_its_key_with_the_recorded_config(plane_recording: Path) -> None:
    port = free_port()
    recording = Recording(plane_recording)
    wanted = [m.decode() for m in recording.messages({WrenchBatch})]
    stop = threading.Event()
    sent: list[int] = []
    with Bus({"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}) as source, \
         Bus({"connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}) as viewer:
        wrench = viewer.subscribe("ur5e", WrenchBatch, capacity=len(wanted) + 10)
        robot = viewer.subscribe("ur5e", RobotState, capacity=4096)
        time.sleep(0.5)  # the subscriptions reach the publisher's session
        thread = threading.Thread(target=lambda: sent.append(publish_recording(recording, source, 10.0, stop)))
        thread.start()
        try:
            deadline = time.monotonic() + 15.0
            got: list[WrenchBatch] = []
            while len(got) < len(wanted) and time.monotonic() < deadline:
                got += wrench.drain()
                time.sleep(0.01)
            config = viewer.get_config("ur5e", timeout_s=2.0)
            live = viewer.live_robots(timeout_s=1.0)
            robot_states = robot.drain()
        finally:
            stop.set()
            thread.join(timeout=10.0)
        assert not thread.is_alive()
    assert [int(b.rdt_sequence[0]) for b in got] == [int(b.rdt_sequence[0]) for b in wanted]
    assert all(a == b for a, b in zip(got, wanted))
    assert len(robot_states) > 0 and live == ["ur5e"]
    assert json.dumps(config.config, sort_keys=True) == json.dumps(recording.config_json(), sort_keys=True)
    assert sent and sent[0] > len(wanted)
    assert decode(b'{"message_type":"Gains","schema_version":"2.0","robot_id":"ur5e","stamp_ns":1,"gamma1":1,"gamma2":1,"beta":1}')
