"""The rig's physics plant in a process of its own, paced on the monotonic clock.

The plant costs about half a core at 7812 Hz. In the process of the simulated devices it shared
one GIL with the Axia80's sender and the UR controller's server, and whichever thread waited for
it fell behind real time. Here the plant steps in a child process (a ``forkserver`` child: no
threads of the parent are forked along) and sends each block over a pipe; the parent's receiver
thread queues it for the devices. ``time.monotonic()`` is one clock for every process of the host,
so both sides agree on when plant sample k is due.

Messages, child -> parent: one flat message per block, the block's arrays and its
:class:`~flexserve.sim.block_wire.PlantProgress` in the layout of :mod:`flexserve.sim.block_wire`
(written into one reused buffer and sent as bytes: pickling the block's dataclasses was a large
share of the child's time), and a failure message once if the plant raises. Parent -> child
(rare, pickled): ``("inputs", {register: value})`` (the ``twist`` scenario's input registers,
executed once per block by the robot-side
:class:`~flexserve.sim.register_executor.RegisterExecutor`, as a UR runs its speedl program) and
``("stop",)``.
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import select
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from flexserve.control.registers import RegisterLayout
from flexserve.priority import lower_nice
from flexserve.sim import block_wire
from flexserve.sim.block_wire import PlantProgress
from flexserve.sim.plant import Plant, PlantBlock
from flexserve.sim.register_executor import ExecutorConfig, RegisterExecutor
from flexserve.sim.scenarios import CommandedTwist

log = logging.getLogger(__name__)

START_TIMEOUT_S = 60.0  # the first block: the forkserver's first start imports numpy and scipy
_CONTEXT = multiprocessing.get_context("forkserver")
_CONTEXT.set_forkserver_preload(["flexserve.sim.plant_process"])


@dataclass(frozen=True)
class PlantSchedule:
    """What the child needs besides the plant: block length, lead and the robot-side executor."""

    block_samples: int
    lead_blocks: int
    rate_hz: float
    executor: ExecutorConfig
    layout: RegisterLayout
    nice_increment: int = 0  # the child lowers its nice value by this much where allowed


def _apply_messages(connection: multiprocessing.connection.Connection, registers: dict[str, Any], timeout_s: float) -> bool:
    """Apply every queued input message to ``registers``, waiting up to ``timeout_s`` for the first;
    False once the parent says stop. (``select`` on the pipe: ``Connection.poll`` builds a selector
    on every call, twice per block.)"""
    while select.select((connection,), (), (), timeout_s)[0]:
        message = connection.recv()
        if message[0] == "stop":
            return False
        registers.update(message[1])
        timeout_s = 0.0
    return True


def _run_plant(connection: multiprocessing.connection.Connection, plant: Plant, schedule: PlantSchedule) -> None:
    """The child: step the plant ``lead_blocks`` blocks ahead of real time until told to stop.

    Block [s+1, s+B] is made when sample s - (lead_blocks - 1) B is due; the first at once, which
    sets plant time 0 (so the process's start-up does not put the plant behind).
    """
    lower_nice(schedule.nice_increment)  # where allowed: keeps real time beside busy neighbours
    executor = RegisterExecutor(schedule.executor, schedule.layout)
    encoder = block_wire.BlockEncoder(schedule.block_samples, plant.model.n_dof)
    registers: dict[str, Any] = {}
    lead = (schedule.lead_blocks - 1) * schedule.block_samples
    t0: float | None = None  # when plant time 0 was: set by the first block
    try:
        while True:
            if t0 is not None:
                delay = t0 + (plant.samples - lead) / schedule.rate_hz - time.monotonic()
                if delay > 0:  # not due yet: take inputs meanwhile
                    if not _apply_messages(connection, registers, delay):
                        return
                    continue
            if not _apply_messages(connection, registers, 0.0):  # inputs written since the last block
                return
            if t0 is None:
                t0 = time.monotonic()
            if isinstance(plant.scenario, CommandedTwist):
                executed = executor.tick(registers)
                plant.scenario.command(executed.twist[:3], executed.twist[3:])
            block = plant.step(schedule.block_samples)
            due_s = t0 + (plant.samples - schedule.block_samples + 1) / schedule.rate_hz
            progress = PlantProgress(t0, plant.samples, plant.time_s, time.monotonic() - due_s, plant.axial_clip_count,
                                     plant.unconverged_blocks, executor.trips)
            connection.send_bytes(encoder.encode(block, progress))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):  # the parent went away or Ctrl-C: just end
        return
    except BaseException:  # noqa: BLE001 - the parent surfaces it on close
        try:
            connection.send_bytes(block_wire.encode_failure(traceback.format_exc()))
        except OSError:
            pass


class PlantProcess:
    """The parent's handle: starts the child, hands every block to ``on_block``, forwards inputs.

    ``on_block(block, progress)`` runs in the receiver thread. ``failure`` holds the child's
    traceback text if the plant raised.
    """

    def __init__(self, plant: Plant, schedule: PlantSchedule, on_block: Callable[[PlantBlock, PlantProgress], None]) -> None:
        self._on_block = on_block
        self._connection, child = _CONTEXT.Pipe(duplex=True)
        self._send_lock = threading.Lock()
        self._first = threading.Event()
        self.failure: str | None = None
        self._process = _CONTEXT.Process(target=_run_plant, args=(child, plant, schedule), name="sim-plant", daemon=True)
        self._process.start()
        child.close()
        self._receiver = threading.Thread(target=self._receive, name="sim-plant-receiver", daemon=True)
        self._receiver.start()

    def wait_first_block(self) -> None:
        """Block until the first block has been handed over (RuntimeError if the plant failed)."""
        if not self._first.wait(START_TIMEOUT_S) or self.failure is not None:
            self.close()
            raise RuntimeError(f"simulated rig: the plant process did not deliver its first block: {self.failure or 'timeout'}")

    def send_inputs(self, values: dict[str, Any]) -> None:
        """Forward input register values to the robot-side executor in the child."""
        with self._send_lock:
            try:
                self._connection.send(("inputs", values))
            except (OSError, ValueError):  # closed or the child is gone: nothing left to command
                pass

    def close(self) -> None:
        """Stop the child and the receiver thread. Idempotent."""
        with self._send_lock:
            try:
                self._connection.send(("stop",))
            except (OSError, ValueError):
                pass
        self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=2.0)
        self._receiver.join(timeout=2.0)
        self._connection.close()

    def _receive(self) -> None:
        while True:
            try:
                message = block_wire.decode(self._connection.recv_bytes())
            except (EOFError, OSError):
                break
            except ValueError as error:  # not our layout: a version mismatch, never expected
                message = f"unreadable block message: {error}"
            if isinstance(message, str):
                self.failure = message
                log.error("simulated rig: the plant process failed:\n%s", message)
                break
            self._on_block(*message)
            self._first.set()
        self._first.set()
