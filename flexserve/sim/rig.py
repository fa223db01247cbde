"""The simulated rig: one physics plant in real time feeding the simulated Axia80 and UR controller.

The plant runs in a process of its own (:mod:`flexserve.sim.plant_process`: it would otherwise
share one GIL with both devices' threads) and produces blocks of ~4 ms of samples (32 at 7812 Hz:
the block-implicit contact solve costs about half as much per sample as with 2 ms blocks), paced
on the monotonic clock by absolute sample times (sample k is due at t0 + k / rate, no per-sample
sleeps, no drift), ``lead_blocks`` blocks ahead of real time (two: a block whose contact solve
needs several Newton steps, at a stick-slip transition, then still comes before its samples are
due). How far the plant is behind real time, if at all, is in :meth:`SimulatedRig.stats` (``behind_s``, ``max_behind_s``,
late blocks and padded samples). The rig is the :class:`~flexserve.sim.netft_server.WrenchSource` of the NetFT server (the
next n readings in order from a bounded queue, stream sample k = plant sample k0 + k: a bounded
wait and padding if the plant is behind, overflow dropped, each counted) and the
:class:`~flexserve.sim.rtde_server.RobotStateSource` of the RTDE server (the TCP state of the plant
sample nearest to *now*, so pose and wrench agree in time). Input registers written over RTDE are
kept; the ``twist`` scenario reads its commanded twist from them.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Self

import numpy as np

from flexserve.control.registers import RegisterLayout
from flexserve.priority import NICE_INCREMENT
from flexserve.sim.block_wire import PlantProgress
from flexserve.sim.netft_server import (
    MAX_RDT_RATE_HZ,
    Axia80Faults,
    SimulatedAxia80,
    SimulatedAxia80Config,
)
from flexserve.sim.plant import Plant, PlantBlock, PlantConfig
from flexserve.sim.plant_process import PlantProcess, PlantSchedule
from flexserve.sim.register_executor import ExecutorConfig
from flexserve.sim.rtde_server import (
    RTDEFaults,
    SimulatedURConfig,
    SimulatedURController,
)
from flexserve.sim.sensor import SensorNoise

log = logging.getLogger(__name__)

NOISE_LEVELS = ("axia80", "datasheet", "none")
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
#: A UR5e pose with the tool pointing down (base, shoulder, elbow, wrist 1-3) [rad].
NOMINAL_JOINTS_RAD = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)


def sensor_noise(level: str, seed: int) -> SensorNoise:
    """The F/T noise preset by name: Axia80 figures, the M20 datasheet resolution, or none at all."""
    if level == "axia80":
        return SensorNoise(seed=seed)
    if level == "datasheet":
        return SensorNoise.datasheet_m20(seed=seed)
    if level == "none":
        return replace(SensorNoise.noise_free(), seed=seed)
    raise ValueError(f"noise = {level!r}: choose one of {NOISE_LEVELS}")


@dataclass(frozen=True)
class RigConfig:
    """Where the simulated devices listen and how the plant runs. Ports 0 = any free port (tests).

    http_port None: no calibration web page. block_s: plant block length; lead_blocks: how many
    blocks ahead of real time the plant runs (the twist scenario executes a register command that
    much later); queue_s: F/T queue bound; wait_s: longest wait for a late plant.
    plant_nice_increment: the plant process lowers its nice value by this much where it may (root or
    CAP_SYS_NICE), so that it keeps real time beside busy neighbours; elsewhere it runs as started.
    twist_register_offset: the ``twist`` scenario executes the command path of
    :mod:`flexserve.control.registers`: (vx, vy, vz, wx, wy, wz) [m/s, rad/s, base frame] in
    input_double_register_{offset..offset+5}, the watchdog counter and the enable flag in
    input_int_register_{offset, offset+1}; like a UR running deploy/urscript/flexserve_speedl.script.
    """

    scenario: str = "membrane"
    host: str = "127.0.0.1"
    ft_port: int = 49152
    http_port: int | None = 8081
    rtde_port: int = 30004
    ft_rate_hz: float = MAX_RDT_RATE_HZ
    seed: int = 0
    noise: str = "axia80"
    block_s: float = 0.004
    lead_blocks: int = 2
    queue_s: float = 0.25
    wait_s: float = 0.05
    history_s: float = 2.0
    twist_register_offset: int = 24
    plant_nice_increment: int = NICE_INCREMENT
    axia80_faults: Axia80Faults = field(default_factory=Axia80Faults)
    rtde_faults: RTDEFaults = field(default_factory=RTDEFaults)
    plant: PlantConfig | None = None  # None: PlantConfig() at ft_rate_hz with the named noise

    def __post_init__(self) -> None:
        if not 0 < self.ft_rate_hz <= MAX_RDT_RATE_HZ:
            raise ValueError(f"RigConfig.ft_rate_hz = {self.ft_rate_hz!r}: must be in (0, {MAX_RDT_RATE_HZ}]")
        if self.noise not in NOISE_LEVELS:
            raise ValueError(f"RigConfig.noise = {self.noise!r}: choose one of {NOISE_LEVELS}")
        for name in ("block_s", "queue_s", "wait_s", "history_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RigConfig.{name} = {getattr(self, name)!r}: must be > 0")
        if not (isinstance(self.lead_blocks, int) and 1 <= self.lead_blocks <= 16):
            raise ValueError(f"RigConfig.lead_blocks = {self.lead_blocks!r}: must be an integer 1..16")
        if isinstance(self.plant_nice_increment, bool) or not (isinstance(self.plant_nice_increment, int) and 0 <= self.plant_nice_increment <= 19):
            raise ValueError(f"RigConfig.plant_nice_increment = {self.plant_nice_increment!r}: must be an integer 0..19")
        if not 0 <= self.twist_register_offset <= 42:
            raise ValueError(f"RigConfig.twist_register_offset = {self.twist_register_offset!r}: must be 0..42")

    def plant_config(self) -> PlantConfig:
        if self.plant is not None:
            return replace(self.plant, sample_rate_hz=self.ft_rate_hz)
        return PlantConfig(sample_rate_hz=self.ft_rate_hz, noise=sensor_noise(self.noise, self.seed))


@dataclass(frozen=True)
class RigStats:
    """Counters of the rig (samples are sensor samples)."""

    produced: int  # samples the plant made
    delivered: int  # samples handed to the NetFT server
    dropped: int  # oldest samples dropped because the server fell behind
    skipped: int  # plant samples not served: before the stream's start, or late ones padded for
    padded: int  # readings repeated because the plant was late beyond the bounded wait
    late_blocks: int  # blocks finished after their first sample was due
    behind_s: float  # how far the newest plant sample is behind real time now (<= 0: ahead) [s]
    max_behind_s: float  # the most it has been behind (0: never) [s]
    axial_clips: int  # samples whose axial force was clipped below buckling
    unconverged_blocks: int  # samples whose contact solve exhausted its evaluation budget
    watchdog_trips: int  # the twist executor stopped the robot (counter stalled or a non-finite value)
    plant_time_s: float


class _SampleQueue:
    """Bounded FIFO of (wrench (m, 6), status (m,)) chunks with the index of each chunk's first sample."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._chunks: collections.deque[tuple[int, np.ndarray, np.ndarray]] = collections.deque()
        self.size = 0

    def push(self, first_index: int, wrench: np.ndarray, status: np.ndarray) -> int:
        """Append; returns how many of the oldest samples were dropped to stay within capacity."""
        self._chunks.append((first_index, wrench, status))
        self.size += len(status)
        return self.drop_until(self._chunks[0][0] + max(0, self.size - self.capacity))

    @property
    def head_index(self) -> int:
        """Index of the oldest queued sample (only meaningful when size > 0)."""
        return self._chunks[0][0]

    def drop_until(self, index: int) -> int:
        """Drop every sample with an index below ``index``; returns how many."""
        dropped = 0
        while self._chunks and self._chunks[0][0] < index:
            first, wrench, status = self._chunks.popleft()
            cut = min(index - first, len(status))
            if cut < len(status):
                self._chunks.appendleft((first + cut, wrench[cut:], status[cut:]))
            dropped += cut
            self.size -= cut
        return dropped

    def pop(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to n of the oldest samples."""
        wrenches, statuses = [], []
        while n > 0 and self._chunks:
            first, wrench, status = self._chunks.popleft()
            take = min(n, len(status))
            if take < len(status):
                self._chunks.appendleft((first + take, wrench[take:], status[take:]))
            wrenches.append(wrench[:take])
            statuses.append(status[:take])
            n -= take
            self.size -= take
        if not wrenches:
            return np.empty((0, 6)), np.empty(0, dtype=np.uint32)
        return np.concatenate(wrenches), np.concatenate(statuses)


class SimulatedRig:
    """Plant process + simulated Axia80 + simulated UR controller. ``with SimulatedRig(config) as rig:``.

    ``plant`` (or the one made from ``config``) is pickled into the plant process at start: the
    rig's own copy stays at time 0 (its scenario and configuration are what callers read).
    """

    def __init__(self, config: RigConfig | None = None, plant: Plant | None = None) -> None:
        self.config = config if config is not None else RigConfig()
        self.plant = plant if plant is not None else Plant(self.config.scenario, self.config.plant_config())
        rate = self.plant.config.sample_rate_hz
        if not math.isclose(rate, self.config.ft_rate_hz):
            raise ValueError(
                f"SimulatedRig: plant rate {rate} Hz differs from RigConfig.ft_rate_hz {self.config.ft_rate_hz}"
            )
        self._rate = rate
        self._block = max(1, round(rate * self.config.block_s))
        self._cond = threading.Condition()
        self._queue = _SampleQueue(max(self._block, round(rate * self.config.queue_s)))
        self._history: collections.deque[PlantBlock] = collections.deque(
            maxlen=max(2, math.ceil(self.config.history_s * rate / self._block))
        )
        self._inputs: dict[str, Any] = {}
        self._counts = collections.Counter[str]()
        self._next_index: int | None = None  # plant index of the stream's next sample
        self._last_reading: tuple[np.ndarray, np.uint32] | None = None  # what padding repeats
        self._stop = threading.Event()
        self._process: PlantProcess | None = None
        self._progress = PlantProgress(0.0, 0, 0.0, 0.0, 0, 0, 0)  # the plant process's, after its last block
        self._max_behind_s = 0.0
        self.ft_server: SimulatedAxia80 | None = None
        self.rtde_server: SimulatedURController | None = None

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self, servers: bool = True) -> Self:
        """Start the plant process and (unless ``servers`` is False) both simulated devices.

        Returns once the first block exists, so that the devices have something to serve.
        """
        if self._process is not None:
            raise RuntimeError("SimulatedRig already started")
        # the controller side of the command path: what flexserve_speedl.script does on a real UR,
        # one cycle per plant block, with the watchdog scaled to ~0.1 s
        offset = self.config.twist_register_offset
        cycle_hz = self._rate / self._block
        schedule = PlantSchedule(self._block, self.config.lead_blocks, self._rate,
                                 ExecutorConfig(rate_hz=cycle_hz, watchdog_cycles=max(2, round(0.1 * cycle_hz))),
                                 RegisterLayout(double_offset=offset, int_offset=offset), self.config.plant_nice_increment)
        self._process = PlantProcess(self.plant, schedule, self._receive_block)
        with self._cond:
            written = dict(self._inputs)
        if written:  # registers written before the start
            self._process.send_inputs(written)
        self._process.wait_first_block()
        if servers:
            try:
                self._start_servers()
            except BaseException:
                self.close()
                raise
        return self

    def _start_servers(self) -> None:
        cfg = self.config
        ft_config = SimulatedAxia80Config(
            host=cfg.host,
            port=cfg.ft_port,
            http_port=cfg.http_port,
            rate_hz=cfg.ft_rate_hz,
            internal_rate_hz=max(cfg.ft_rate_hz, MAX_RDT_RATE_HZ),
            faults=cfg.axia80_faults,
        )
        self.ft_server = SimulatedAxia80(self, ft_config).start()
        self.rtde_server = SimulatedURController(
            self, SimulatedURConfig(host=cfg.host, port=cfg.rtde_port), cfg.rtde_faults
        ).start()

    def close(self) -> None:
        """Stop the servers (they call into the rig), then the plant process. Idempotent.

        RuntimeError (with the plant's traceback) if the plant raised while it ran."""
        for name in ("rtde_server", "ft_server"):
            server = getattr(self, name)
            if server is not None:
                setattr(self, name, None)
                server.close()
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        process, self._process = self._process, None
        if process is not None:
            process.close()
            if process.failure is not None:
                raise RuntimeError(f"simulated rig: the plant failed:\n{process.failure}")

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- where the devices are ---------------------------------------------------------------------
    @property
    def ft_address(self) -> tuple[str, int]:
        if self.ft_server is None:
            raise RuntimeError("SimulatedRig: devices not started")
        return self.ft_server.address

    @property
    def http_port(self) -> int | None:
        return None if self.ft_server is None else self.ft_server.http_port

    @property
    def rtde_address(self) -> tuple[str, int]:
        if self.rtde_server is None:
            raise RuntimeError("SimulatedRig: devices not started")
        return self.rtde_server.address

    @property
    def block_samples(self) -> int:
        return self._block

    def stats(self) -> RigStats:
        with self._cond:
            c, p = self._counts, self._progress
            return RigStats(
                produced=p.samples,
                delivered=c["delivered"],
                dropped=c["dropped"],
                skipped=c["skipped"],
                padded=c["padded"],
                late_blocks=c["late_blocks"],
                behind_s=self.plant_time_now_s() - p.time_s,
                max_behind_s=self._max_behind_s,
                axial_clips=p.axial_clips,
                unconverged_blocks=p.unconverged_blocks,
                watchdog_trips=p.watchdog_trips,
                plant_time_s=p.time_s,
            )

    def truth(self, seconds: float | None = None) -> PlantBlock:
        """The plant's truth over the last ``seconds`` (None: ``history_s``), for tests and the viewer's reference.

        Whole blocks (the window is rounded up to one); short windows are cheap to poll.
        """
        with self._cond:
            count = len(self._history) if seconds is None else max(1, math.ceil(seconds / self.config.block_s))
            blocks = list(itertools.islice(reversed(self._history), count))
        return PlantBlock.concatenate(blocks[::-1])

    def plant_time_now_s(self) -> float:
        """The plant time that corresponds to the present moment."""
        return time.monotonic() - self._progress.t0_monotonic_s

    # -- the plant process's blocks (its receiver thread) -------------------------------------------
    def _receive_block(self, block: PlantBlock, progress: PlantProgress) -> None:
        first = progress.samples - len(block) + 1
        with self._cond:
            if self._last_reading is None:
                self._last_reading = (block.wrench_sensor[0].copy(), np.uint32(block.status[0]))
            self._counts["dropped"] += self._queue.push(first, block.wrench_sensor, block.status)
            self._history.append(block)
            self._progress = progress
            if progress.late_s > 0:
                self._counts["late_blocks"] += 1
                self._max_behind_s = max(self._max_behind_s, progress.late_s)
            self._cond.notify_all()

    # -- WrenchSource (the NetFT server's thread) ----------------------------------------------------
    def next_wrenches(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The next n readings (n, 6) [N, N m] and status words (n,), in sample order.

        Sample k of the stream is always plant sample k0 + k, with k0 set by the first call so that
        it ends at *now* (the server starts after the plant): the content runs on the server's own
        sample clock (ft_sequence) and on the wall clock, in time with the RTDE pose. A late plant
        is waited for at most ``wait_s``; a sample still missing is padded with the last reading and
        skipped when it arrives (both counted). Samples lost to queue overflow are padded too.
        """
        deadline = time.monotonic() + self.config.wait_s
        with self._cond:
            if self._next_index is None:
                self._next_index = math.floor(self.plant_time_now_s() * self._rate) - n + 1
            start, end = self._next_index, self._next_index + n
            while True:
                self._counts["skipped"] += self._queue.drop_until(start)
                covered = self._queue.head_index + self._queue.size if self._queue.size else start
                remaining = deadline - time.monotonic()
                if covered >= end or self._stop.is_set() or remaining <= 0:
                    break
                self._cond.wait(remaining)
            lead = min(n, self._queue.head_index - start) if self._queue.size else 0  # lost to overflow
            wrench, status = self._queue.pop(n - lead)
            self._counts["delivered"] += len(status)
            self._next_index = end
            if len(status) < n:
                self._counts["padded"] += n - len(status)
                last_wrench = wrench[-1] if len(status) and not lead else self._last_reading[0]
                last_status = status[-1] if len(status) and not lead else self._last_reading[1]
                tail = n - lead - len(status)
                wrench = np.concatenate(
                    [np.tile(self._last_reading[0], (lead, 1)), wrench, np.tile(last_wrench, (tail, 1))]
                )
                status = np.concatenate(
                    [np.full(lead, self._last_reading[1], np.uint32), status, np.full(tail, last_status, np.uint32)]
                )
            self._last_reading = (wrench[-1].copy(), np.uint32(status[-1]))
        return wrench, status

    # -- RobotStateSource (the RTDE server's thread) -------------------------------------------------
    def robot_state(self) -> Mapping[str, Any]:
        """The TCP state of the plant sample nearest to now, by RTDE output name."""
        index = round(self.plant_time_now_s() * self._rate)
        with self._cond:
            block = self._history[-1]
            for candidate in reversed(self._history):
                block = candidate
                if candidate.time_s[0] * self._rate <= index + 0.5:
                    break
        i = min(max(index - round(block.time_s[0] * self._rate), 0), len(block) - 1)
        # external wrench on the tool about the TCP, base axes (UR's sign convention unverified):
        # (f, r x f) with r = tip - TCP; plain floats, one sample (np.cross costs ~20 us a call)
        fx, fy, fz = block.tip_force_world_N[i].tolist()
        position = block.tcp_position_m[i].tolist()
        rx, ry, rz = (block.tip_world_m[i] - block.tcp_position_m[i]).tolist()
        return {
            "actual_TCP_pose": (*position, *block.tcp_rotvec[i].tolist()),
            "actual_TCP_speed": (*block.tcp_velocity_m_s[i].tolist(), *block.tcp_angular_velocity_rad_s[i].tolist()),
            "actual_TCP_force": (fx, fy, fz, ry * fz - rz * fy, rz * fx - rx * fz, rx * fy - ry * fx),
            "actual_q": (math.atan2(position[1], position[0]), *NOMINAL_JOINTS_RAD[1:]),
            "actual_qd": (0.0,) * 6,
            "robot_mode": ROBOT_MODE_RUNNING,
            "safety_mode": SAFETY_MODE_NORMAL,
        }

    def apply_inputs(self, values: Mapping[str, Any]) -> None:
        with self._cond:
            self._inputs.update(values)
        process = self._process
        if process is not None:
            process.send_inputs(dict(values))

    @property
    def inputs(self) -> dict[str, Any]:
        """Latest value of every input register written so far."""
        with self._cond:
            return dict(self._inputs)
