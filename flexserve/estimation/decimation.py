"""Block-mean decimation from the sensor rate (up to 7812 Hz) to the estimation rate (500 Hz).

Why a mean: the tool is quasi-static far below its first mode (73 Hz for the paper's nozzle), so
averaging the ~15.6 sensor samples of one 2 ms estimation period cuts white sensor noise by ~4 at no
cost in bandwidth that matters (docs/model.md §5: 2.4 % → 0.9 % RMS tip-deflection error).

Non-integer ratios keep the long-run output rate exact with a fractional accumulator: output window k
spans input samples [floor(k·r), floor((k+1)·r)) with r = f_in / f_out held as an exact fraction, so
at 7812 → 500 Hz the windows hold 15 or 16 samples and exactly 500 windows close per 7812 samples.
A window may straddle two calls: its first samples are carried over to the next :meth:`Decimator.process`.

Side channels stay aligned with the values: status flags are OR-ed over the window (a fault in any
sample marks the window) and sample times are averaged (the time the window mean belongs to). Any
further float channel (e.g. the axial force p) goes in as an extra column of ``values``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

_RATE_DENOMINATOR_LIMIT = 1_000_000


@dataclass(frozen=True)
class DecimatedBlock:
    """Windows completed by one :meth:`Decimator.process` call (k may be 0).

    values  (k, m)  window means of the value columns
    counts  (k,)    input samples per window (floor(r) or ceil(r))
    flags   (k,)    bitwise OR of the status flags over each window, or None if none were given
    times   (k,)    mean sample time of each window (same dtype as given), or None
    """

    values: np.ndarray
    counts: np.ndarray
    flags: np.ndarray | None
    times: np.ndarray | None

    @property
    def n_windows(self) -> int:
        return int(self.counts.shape[0])


def _as_fraction(name: str, rate_hz: float) -> Fraction:
    if not (isinstance(rate_hz, (int, float)) and np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"Decimator.{name} = {rate_hz!r}: must be a finite rate > 0 [Hz]")
    return Fraction(rate_hz).limit_denominator(_RATE_DENOMINATOR_LIMIT)


def _window_means_of_times(times: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Window means of sample times, relative to the first time so int64 ns never overflow."""
    reference = times[0]
    offsets = times - reference
    sums = np.add.reduceat(offsets, starts)
    if np.issubdtype(times.dtype, np.integer):
        return reference + (sums + counts // 2) // counts  # rounded integer mean
    return reference + sums / counts


class Decimator:
    """Streaming block mean with an exact long-run rate; holds only the current partial window."""

    def __init__(self, input_rate_hz: float, output_rate_hz: float = 500.0) -> None:
        ratio = _as_fraction("input_rate_hz", input_rate_hz) / _as_fraction("output_rate_hz", output_rate_hz)
        if ratio < 1:
            raise ValueError(
                f"Decimator: output_rate_hz = {output_rate_hz!r} exceeds input_rate_hz = {input_rate_hz!r}; "
                "decimation cannot raise the rate"
            )
        self.input_rate_hz = float(input_rate_hz)
        self.output_rate_hz = float(output_rate_hz)
        self._num, self._den = ratio.numerator, ratio.denominator
        self.reset()

    @property
    def samples_per_output(self) -> float:
        """r = f_in / f_out, the mean window length [input samples]."""
        return self._num / self._den

    def samples_to_close(self) -> int:
        """Input samples still needed to close the open window (>= 1): a reader that waits for this
        many runs once per output, right when the output is ready."""
        pending = 0 if self._pending_values is None else self._pending_values.shape[0]
        return max(1, self._open_window_length() - pending)

    def _open_window_length(self) -> int:
        """Input samples of the open window: floor((phase + 1) r) - floor(phase r)."""
        return ((self._phase + 1) * self._num) // self._den - (self._phase * self._num) // self._den

    def _one_window(self, values: np.ndarray, flags: np.ndarray | None, times: np.ndarray | None) -> DecimatedBlock:
        """:meth:`process` of exactly the open window's samples with nothing carried over: what a
        reader that waits for :meth:`samples_to_close` feeds on every call, without the general
        path's joins, window search and carried copies (same sums, in the same order)."""
        n = values.shape[0]
        counts = np.array([n], dtype=np.int64)
        flags = None if flags is None else np.asarray(flags)
        times = None if times is None else np.asarray(times)
        out_flags = None if flags is None else np.bitwise_or.reduce(flags, keepdims=True)
        out_times = None if times is None else _window_means_of_times(times, [0], counts)
        self._phase = (self._phase + 1) % self._den
        self._pending_values = values[:0]
        self._pending_flags = None if flags is None else flags[:0]
        self._pending_times = None if times is None else times[:0]
        return DecimatedBlock(values=np.add.reduce(values, axis=0, keepdims=True) / n, counts=counts, flags=out_flags, times=out_times)

    def reset(self) -> None:
        """Drop the partial window (e.g. after a gap in the sensor stream); the next sample opens a window."""
        self._phase = 0  # index of the open window modulo the period den
        self._pending_values: np.ndarray | None = None
        self._pending_flags: np.ndarray | None = None
        self._pending_times: np.ndarray | None = None

    def _join(self, name: str, pending: np.ndarray | None, new: np.ndarray | None) -> np.ndarray | None:
        window_open = self._pending_values is not None and self._pending_values.shape[0] > 0
        if window_open and (new is None) != (pending is None):
            raise ValueError(f"Decimator.process: '{name}' given in one call but not the next within a window")
        if new is None:
            return None
        return new if pending is None or not window_open else np.concatenate([pending, new])

    def process(
        self, values: np.ndarray, flags: np.ndarray | None = None, times: np.ndarray | None = None
    ) -> DecimatedBlock:
        """Feed n input samples (values (n, m), optional flags (n,) integer, times (n,)); return closed windows."""
        values = np.asarray(values, dtype=float)
        if values.ndim != 2:
            raise ValueError(f"Decimator.process: values has shape {values.shape}, expected (n, m)")
        n = values.shape[0]
        for name, side in (("flags", flags), ("times", times)):
            if side is not None and np.shape(side) != (n,):
                raise ValueError(f"Decimator.process: {name} has shape {np.shape(side)}, expected ({n},)")
        if flags is not None and not np.issubdtype(np.asarray(flags).dtype, np.integer):
            raise ValueError("Decimator.process: flags must be an integer array (bit flags)")
        pending = self._pending_values
        if pending is not None and pending.shape[1] != values.shape[1]:
            raise ValueError(f"Decimator.process: values has {values.shape[1]} columns, earlier calls {pending.shape[1]}")
        if (pending is None or not pending.shape[0]) and n == self._open_window_length():
            return self._one_window(values, flags, times)
        flag_buffer = self._join("flags", self._pending_flags, None if flags is None else np.asarray(flags))
        time_buffer = self._join("times", self._pending_times, None if times is None else np.asarray(times))
        buffer = self._join("values", pending, values)

        # Window j (counted from the open one) ends at floor((phase + j + 1) r) - floor(phase r); a
        # block closes a few windows, so their ends are Python integers
        total = buffer.shape[0]
        base = (self._phase * self._num) // self._den
        ends, window = [], self._phase + 1
        while (end := (window * self._num) // self._den - base) <= total:
            ends.append(end)
            window += 1
        k = len(ends)
        starts = [0, *ends[:-1]]
        counts = np.array([end - start for start, end in zip(starts, ends)], dtype=np.int64)  # int64 also when none closed
        closed = ends[-1] if k else 0

        if k:
            means = np.add.reduceat(buffer[:closed], starts, axis=0) / counts[:, None]
            out_flags = None if flag_buffer is None else np.bitwise_or.reduceat(flag_buffer[:closed], starts)
            out_times = None if time_buffer is None else _window_means_of_times(time_buffer[:closed], starts, counts)
        else:
            means = np.empty((0, buffer.shape[1]))
            out_flags = None if flag_buffer is None else flag_buffer[:0]
            out_times = None if time_buffer is None else time_buffer[:0]

        self._phase = (self._phase + k) % self._den
        self._pending_values = buffer[closed:].copy()
        self._pending_flags = None if flag_buffer is None else flag_buffer[closed:].copy()
        self._pending_times = None if time_buffer is None else time_buffer[closed:].copy()
        return DecimatedBlock(values=means, counts=counts, flags=out_flags, times=out_times)


@dataclass(frozen=True)
class DecimatedFields:
    """Window means of named arrays (each (k, ...)) by name, and the packed block they came from
    (its counts, flags and times)."""

    means: dict[str, np.ndarray]
    block: DecimatedBlock


class FieldDecimator:
    """A :class:`Decimator` over named arrays of any trailing shape: one block mean for all of them.

    The layout (name → trailing shape) is fixed by the first call; each call packs the fields into
    one (n, m) array, decimates it once and unpacks the window means by name, so callers never
    index columns.
    """

    def __init__(self, input_rate_hz: float, output_rate_hz: float = 500.0) -> None:
        self.decimator = Decimator(input_rate_hz, output_rate_hz)
        self._layout: tuple[tuple[str, tuple[int, ...]], ...] | None = None  # (name, trailing shape) per field
        self._bounds: list[tuple[int, int]] = []  # each field's columns in the packed array

    @property
    def samples_per_output(self) -> float:
        return self.decimator.samples_per_output

    def reset(self) -> None:
        self.decimator.reset()

    def process(self, fields: dict[str, np.ndarray], flags: np.ndarray | None = None,
                times: np.ndarray | None = None) -> DecimatedFields:
        """Feed n samples of every field (arrays (n, ...), float or bool); return the closed windows' means."""
        arrays = [np.asarray(value) for value in fields.values()]
        shapes = tuple((name, array.shape[1:]) for name, array in zip(fields, arrays))
        if self._layout is None:
            widths = [math.prod(shape) for _, shape in shapes]
            self._layout, self._bounds = shapes, list(itertools.pairwise(itertools.accumulate(widths, initial=0)))
        elif shapes != self._layout:
            raise ValueError(f"FieldDecimator.process: fields {list(shapes)}, earlier calls {list(self._layout)}")
        n = arrays[0].shape[0]
        packed = np.concatenate([array.reshape(n, -1) for array in arrays], axis=1, dtype=float)
        block = self.decimator.process(packed, flags=flags, times=times)
        k = block.n_windows
        means = {name: block.values[:, a:b].reshape((k, *shape)) for (name, shape), (a, b) in zip(self._layout, self._bounds)}
        return DecimatedFields(means, block)
