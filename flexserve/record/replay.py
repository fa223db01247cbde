"""``flexserve replay IN.mcap``: rerun the estimators on a recording, or republish it on Zenoh.

``--estimate`` feeds the recorded raw F/T batches and robot states through
:class:`~flexserve.core.step.EstimationStep` (the daemon's own per-block code, no
sockets), as fast as the CPU allows, prints the estimator's figures (and its errors against the
plant's truth when the file holds :class:`~flexserve.record.truth.PlantTruth`) and writes the
estimates to a new MCAP (``--out``, default ``IN.estimates.mcap``). The configuration is the one
stored in the recording unless ``--config`` gives another: that is how other settings are tried.

Replay restores the order in which the daemon did its work (:mod:`.inputs`) and then

* ``--block-s 0``: processes every recorded batch on its own: the daemon's exact sequence of
  calls, hence the very estimates it published (tests/record/test_roundtrip_live.py);
* ``--block-s B`` (default 0.5 s): merges consecutive batches up to B of samples into one pipeline
  call, after adding the robot states received up to the last of them. Python's per-call overhead
  goes (the point of replaying at > 50x real time); estimates differ from the live ones only where
  the daemon had to extrapolate the pose past its newest robot state. A tare takes the same
  batches as live (it ends at the first batch that completes its duration), merged into one call.
  Output messages are split back along the recorded batches, stamped with their ``stamp_ns``, so
  the file looks like a live recording.

``--publish [--rate X]`` republishes every recorded message on its key at the recorded pace (X
times faster), with a liveliness token and the recorded ``config`` queryable, so the viewer shows a
past experiment as if it were live.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flexserve.bus.client import STREAM_KEYS, Bus
from flexserve.bus.schema import ConfigSnapshot, Estimate, ReferenceNormal, SchemaError, encode_json_rows
from flexserve.config_loader import ConfigError, shipped_file
from flexserve.daemon.config import DaemonConfig, load_config
from flexserve.daemon.design_cache import DesignCache
from flexserve.record.configs import config_from_snapshot, config_snapshot
from flexserve.bus import messages
from flexserve.core.step import EstimationStep, StepOutput
from flexserve.devices.rdt import is_saturated
from flexserve.record.figures import ReplayFigures
from flexserve.record.inputs import DecodedWindow, decoded_windows
from flexserve.record.mcap_io import Recording, RecordingError, RecordingWriter
from flexserve.record.progress import ProgressLine, bar

DEFAULT_BLOCK_S = 0.5
DEFAULT_ZENOH = shipped_file("zenoh-peer.json5")


def _batch_rows(sample_ns: np.ndarray, bounds: list[tuple[int, int]]) -> list[tuple[int, int, int]]:
    """The rows of an estimate that belong to each recorded batch, as (start, stop, stamp_ns) ranges:
    ``bounds`` gives (last sample ns, stamp ns) per batch; sample times increase, so each batch's
    rows are contiguous (batches without an estimate row get no range)."""
    ends = np.array([end for end, _ in bounds], dtype=np.int64)
    owner = np.minimum(np.searchsorted(ends, sample_ns, side="left"), len(bounds) - 1)
    cuts = np.flatnonzero(np.diff(owner)) + 1
    starts, stops = np.concatenate([[0], cuts]).tolist(), np.concatenate([cuts, [len(owner)]]).tolist()
    return [(start, stop, bounds[int(owner[start])][1]) for start, stop in zip(starts, stops) if stop > start]


@dataclass(frozen=True)
class _Batches:
    """Consecutive non-empty recorded WrenchBatches, as columns (views into a window's decoded arrays):
    per batch its ``stamp_ns`` and last sample time, per sample the rest."""

    stamp_ns: np.ndarray
    last_sample_ns: np.ndarray
    sample_ns: np.ndarray
    wrench: np.ndarray
    status: np.ndarray
    ft_sequence: np.ndarray
    rdt_sequence: np.ndarray


@dataclass
class EstimateReplay:
    """Runs a recording through the daemon's step; ``figures`` fill as it goes."""

    config: DaemonConfig
    block_s: float = DEFAULT_BLOCK_S

    def __post_init__(self) -> None:
        if not self.block_s >= 0:
            raise ValueError(f"block_s = {self.block_s!r}: must be >= 0 (0 = as recorded)")
        self.step = EstimationStep(self.config.step_config(), DesignCache())
        self.figures = ReplayFigures(self.config.estimation.estimators[0], self.step.surface)
        self._batches: list[_Batches] = []
        self._robot: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (sample ns, pose, speed) runs

    def _check_robot(self, recording: Recording, robot_ids: np.ndarray) -> None:
        others = set(robot_ids.tolist()) - {self.config.robot.id}
        if others:
            raise RecordingError(f"{recording.path}: holds robot {min(others)!r}, the configuration is for {self.config.robot.id!r}")

    def run(self, recording: Recording, writer: RecordingWriter | None = None, progress: ProgressLine | None = None) -> ReplayFigures:
        """Replay ``recording`` (estimates to ``writer`` if given); the figures it produced.

        The UIO's designs are made when first needed (each is a function of its axial-force grid
        point only, so the estimates equal the daemon's, which makes them all before streaming)."""
        span_s = 0.0 if recording.end_ns is None else (recording.end_ns - recording.start_ns) * 1e-9
        for window in decoded_windows(recording):
            self._consume(recording, window, writer)
            if progress is not None and span_s > 0:
                done = (window.log_end_ns - recording.start_ns) * 1e-9 / span_s
                progress.update(f"replay {bar(done)} {self.figures.recorded_s:.1f} s of samples, {self.figures.estimates} estimates")
        self._flush(writer)
        return self.figures

    def _consume(self, recording: Recording, window: DecodedWindow, writer: RecordingWriter | None) -> None:
        """Queue the window's batches (and the robot states before each) and run the pipeline
        whenever the queue is full: the daemon's order, found with numpy a block at a time rather
        than message by message (per batch while a tare runs, or with ``block_s`` 0)."""
        robot, wrench, counts = window.robot, window.wrench, window.counts
        self._check_robot(recording, robot["robot_id"])
        self._check_robot(recording, wrench["robot_id"])
        for truth in window.truth:
            self.figures.add_truth(truth)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        robot_rows = np.concatenate([[0], np.cumsum(window.robot_counts)])
        robot_before = np.flatnonzero(window.is_wrench) - np.arange(len(counts))  # robot messages before each batch
        nonempty = counts > 0  # an empty batch (the daemon publishes none, but a file may hold one) is skipped
        last_ns = np.where(nonempty, wrench["sample_stamp_ns"][np.maximum(offsets[1:] - 1, 0)], 0)
        robot_queued = 0  # robot messages of this window queued so far
        w = 0
        while w < len(counts):
            if not nonempty[w]:
                w += 1
                continue
            if self.block_s == 0 or self.step.taring:
                end = w  # one batch at a time: _full decides after each
            else:
                first_ns = int(self._batches[0].sample_ns[0]) if self._batches else int(wrench["sample_stamp_ns"][offsets[w]])
                due = np.flatnonzero(nonempty[w:] & (last_ns[w:] - first_ns >= self.block_s * 1e9))
                end = w + int(due[0]) if len(due) else len(counts) - 1
            keep = np.flatnonzero(nonempty[w : end + 1]) + w  # the group's batches (w is one)
            last = int(keep[-1])  # the robot states before it go with the group
            if robot_before[last] > robot_queued:
                self._queue_robot(robot, slice(robot_rows[robot_queued], robot_rows[robot_before[last]]))
                robot_queued = int(robot_before[last])
            rows = slice(offsets[w], offsets[end + 1])
            self._batches.append(_Batches(wrench["stamp_ns"][keep], last_ns[keep], wrench["sample_stamp_ns"][rows],
                                          wrench["wrench_sensor"][rows], wrench["status"][rows], wrench["ft_sequence"][rows],
                                          wrench["rdt_sequence"][rows]))
            if self._full():
                self._flush(writer)
            w = end + 1
        if len(window.robot_counts) > robot_queued:
            self._queue_robot(robot, slice(robot_rows[robot_queued], robot_rows[-1]))

    def _queue_robot(self, robot: dict[str, np.ndarray], rows: slice) -> None:
        self._robot.append((robot["sample_stamp_ns"][rows], robot["tcp_pose_base"][rows], robot["tcp_speed_base"][rows]))

    def messages(self, out: StepOutput, stamp_ns: int) -> tuple[list[Estimate], ReferenceNormal | None]:
        """The bus messages of one step, as the daemon builds them."""
        return messages.step_messages(self.config.robot.id, stamp_ns, out, self.step, self.config.mount)

    def _full(self) -> bool:
        """Time to run the pipeline on the batches queued: ``block_s`` of samples, or during a tare
        the samples it still needs (the daemon's tare ends at the same batch either way)."""
        if self.block_s == 0:
            return True
        if self.step.taring:
            queued = sum(len(b.sample_ns) for b in self._batches)
            return queued >= self.step.tare_remaining_s * self.config.estimation.sensor_rate_hz - 1e-6
        return int(self._batches[-1].last_sample_ns[-1]) - int(self._batches[0].sample_ns[0]) >= self.block_s * 1e9

    def _flush(self, writer: RecordingWriter | None) -> None:
        if self._robot:
            runs, self._robot = self._robot, []
            self.step.add_robot_states(*(np.concatenate(parts) for parts in zip(*runs)))
            self.figures.robot_states += sum(len(run[0]) for run in runs)
        if not self._batches:
            return
        batches, self._batches = self._batches, []
        sample_ns = np.concatenate([b.sample_ns for b in batches])
        self.figures.add_samples(sample_ns, np.concatenate([b.rdt_sequence for b in batches]))
        status = np.concatenate([b.status for b in batches])
        out = self.step.process(sample_ns, np.concatenate([b.wrench for b in batches]), status, is_saturated(status),
                                np.concatenate([b.ft_sequence for b in batches]))
        if out.tare is not None:
            self.figures.notes.append(out.tare.note)
        stamps = np.concatenate([b.stamp_ns for b in batches])
        estimates, reference = self.messages(out, int(stamps[-1]))
        self.figures.add_estimates(estimates)
        if writer is not None:
            bounds = list(zip(np.concatenate([b.last_sample_ns for b in batches]).tolist(), stamps.tolist()))
            for msg in estimates:  # one message per recorded batch, as the daemon published them
                rows = _batch_rows(msg.sample_stamp_ns, bounds)
                stamps_ns = [stamp_ns for _start, _stop, stamp_ns in rows]
                writer.write_payloads(Estimate, encode_json_rows(msg, rows), stamps_ns, stamps_ns)
            if reference is not None:
                writer.write(reference, reference.stamp_ns)


def publish_recording(recording: Recording, bus: Bus, rate: float, stop: threading.Event, progress: ProgressLine | None = None) -> int:
    """Republish every stream message at the recorded pace times ``rate``; returns how many."""
    robot_id = recording.robot_id
    publishers = {cls: bus.publisher(robot_id, cls) for cls in STREAM_KEYS if cls in recording.message_types}
    snapshot = recording.config_json()
    if snapshot is not None:
        bus.serve(robot_id, "config", lambda _payload: ConfigSnapshot(robot_id=robot_id, stamp_ns=time.time_ns(), config=snapshot))
    bus.declare_alive(robot_id)
    start_wall = time.monotonic()
    start_log = None
    sent = 0
    for item in recording.messages(set(publishers)):
        if stop.is_set():
            break
        start_log = item.log_time_ns if start_log is None else start_log
        due = start_wall + (item.log_time_ns - start_log) * 1e-9 / rate
        delay = due - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        publishers[item.message_type].put(item.decode())
        sent += 1
        if progress is not None:
            progress.update(f"publishing {(item.log_time_ns - start_log) * 1e-9:.1f} s of recording, {sent} messages")
    return sent


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="MCAP file written by flexserve record")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--estimate", action="store_true", help="rerun the estimators offline, as fast as possible")
    mode.add_argument("--publish", action="store_true", help="republish on Zenoh at the recorded pace")
    parser.add_argument("--config", type=Path, help="daemon configuration to estimate with (default: the recording's)")
    parser.add_argument("--out", type=Path, help="MCAP of the new estimates (default: IN.estimates.mcap)")
    parser.add_argument("--block-s", type=float, default=DEFAULT_BLOCK_S,
                        help="samples per pipeline call [s]; 0 = the recorded batches, exactly as the daemon ran (default %(default)s)")
    parser.add_argument("--rate", type=float, default=1.0, help="--publish: speed factor (default 1 = recorded pace)")
    parser.add_argument("--zenoh-config", type=Path, default=DEFAULT_ZENOH, help="--publish: Zenoh JSON5 config (default %(default)s)")


def _config(args: argparse.Namespace, recording: Recording) -> DaemonConfig:
    if args.config is not None:
        return load_config(args.config)
    snapshot = recording.config_json()
    if snapshot is None:
        raise ConfigError(f"{recording.path} holds no daemon configuration: give --config")
    return config_from_snapshot(snapshot, f"{recording.path} (config metadata)")


def run(args: argparse.Namespace) -> int:
    try:
        recording = Recording(args.recording)
        if recording.truncated:
            print(f"flexserve replay: note: {recording.describe()}", file=sys.stderr)
        if args.publish:
            return _run_publish(args, recording)
        config = _config(args, recording)
        out = args.out if args.out is not None else args.recording.with_suffix(".estimates.mcap")
        replay = EstimateReplay(config, args.block_s)
        progress = ProgressLine()
        started = time.perf_counter()
        with RecordingWriter(out, robot_id=config.robot.id, source=f"flexserve replay --estimate {args.recording.name}") as writer:
            writer.write_config(ConfigSnapshot(robot_id=config.robot.id, stamp_ns=time.time_ns(), config=config_snapshot(config)))
            figures = replay.run(recording, writer, progress)
            writer.close({"estimates": figures.estimates, "valid": figures.valid, "replayed_from": args.recording.name})
        progress.close()
    except (RecordingError, ConfigError, SchemaError, ValueError) as error:
        print(f"flexserve replay: {error}", file=sys.stderr)
        return 2
    print(figures.report(time.perf_counter() - started))
    print(f"estimates written to {out}")
    return 0


def _run_publish(args: argparse.Namespace, recording: Recording) -> int:
    if not args.rate > 0:
        raise ValueError(f"--rate {args.rate!r}: must be > 0")
    from flexserve.daemon.cli import install_stop_signals

    stop = threading.Event()
    install_stop_signals(stop)
    progress = ProgressLine()
    with Bus(args.zenoh_config) as bus:
        sent = publish_recording(recording, bus, args.rate, stop, progress)
    progress.close()
    print(f"flexserve replay: published {sent} messages of robot {recording.robot_id!r}")
    return 0
