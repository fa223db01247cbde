"""Block-mean decimation: exact long-run rate, right means, alignment of flags and times across blocks."""

from fractions import Fraction

import numpy as np
import pytest

from flexserve.estimation.decimation import Decimator

pytestmark = pytest.mark.unit


def reference_windows(n_samples: int, input_rate: int, output_rate: int) -> list[tuple[int, int]]:
    """Window k = [floor(k r), floor((k+1) r)) with r an exact fraction, by plain integer loop."""
    r = Fraction(input_rate, output_rate)
    windows, k = [], 0
    while int((k + 1) * r) <= n_samples:
        windows.append((int(k * r), int((k + 1) * r)))
        k += 1
    return windows


def feed_in_random_blocks(decimator, values, flags=None, times=None, seed=0, max_block=70):
    rng = np.random.default_rng(seed)
    out = []
    start = 0
    while start < values.shape[0]:
        stop = min(values.shape[0], start + int(rng.integers(1, max_block + 1)))
        out.append(
            decimator.process(
                values[start:stop],
                None if flags is None else flags[start:stop],
                None if times is None else times[start:stop],
            )
        )
        start = stop
    return out


def test_long_run_rate_is_exact_at_7812_to_500_hz():
    decimator = Decimator(7812.0, 500.0)
    n = 7812 * 20  # 20 s
    blocks = feed_in_random_blocks(decimator, np.zeros((n, 1)))
    counts = np.concatenate([b.counts for b in blocks])
    assert counts.shape[0] == 500 * 20
    assert set(np.unique(counts)) == {15, 16}
    assert counts.sum() == n  # 7812·20 samples close exactly 10000 windows, nothing pending
    assert decimator.samples_per_output == pytest.approx(15.624, abs=1e-12)
    # Phase does not drift: every second of input yields exactly 500 windows.
    assert np.all(np.diff(np.searchsorted(np.cumsum(counts), np.arange(1, 21) * 7812, side="right")) == 500)


@pytest.mark.parametrize("input_rate, output_rate", [(7812, 500), (7000, 500), (1000, 500), (7812, 7812), (2500, 1000)])
def test_window_means_match_an_independent_loop(input_rate, output_rate):
    rng = np.random.default_rng(input_rate)
    n = 3 * input_rate + 7  # ends inside a window: the partial one must stay pending
    values = rng.normal(size=(n, 3)) * [1.0, 100.0, 1e-3] + [0.0, 500.0, 0.0]
    blocks = feed_in_random_blocks(Decimator(float(input_rate), float(output_rate)), values, seed=1)
    means = np.concatenate([b.values for b in blocks])
    expected = np.array([values[a:b].mean(axis=0) for a, b in reference_windows(n, input_rate, output_rate)])
    assert means.shape == expected.shape
    np.testing.assert_allclose(means, expected, rtol=1e-13, atol=1e-12)


def test_result_does_not_depend_on_block_boundaries():
    values = np.random.default_rng(3).normal(size=(5000, 6))
    whole = Decimator(7812.0).process(values).values
    pieces = np.concatenate([b.values for b in feed_in_random_blocks(Decimator(7812.0), values, seed=4, max_block=5)])
    np.testing.assert_allclose(pieces, whole, rtol=0, atol=1e-14)


def test_a_reader_that_waits_for_each_window_gets_what_any_blocking_gives():
    """Blocks of exactly samples_to_close() (the daemon's reads: the one-window path), now and then
    broken up, against random blocks: the same means, OR-ed flags and int64 mean times."""
    rng = np.random.default_rng(5)
    n = 7812 * 3
    values, flags = rng.normal(size=(n, 4)), rng.integers(0, 16, n)
    times = 1_800_000_000_000_000_000 + np.cumsum(rng.integers(100_000, 150_000, n))
    reader, out, start = Decimator(7812.0), [], 0
    while start < n:
        size = reader.samples_to_close()
        if rng.random() < 0.1:  # a read that came back early
            size = int(rng.integers(1, size + 1))
        out.append(reader.process(values[start:start + size], flags[start:start + size], times[start:start + size]))
        start += size
    expected = feed_in_random_blocks(Decimator(7812.0), values, flags, times, seed=6)
    for field in ("values", "flags", "times", "counts"):
        got, want = (np.concatenate([getattr(b, field) for b in blocks]) for blocks in (out, expected))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14 if field == "values" else 0)


def test_flags_are_or_ed_and_int64_ns_times_averaged_without_overflow():
    n = 7812 * 2
    t0_ns = 1_800_000_000_000_000_000  # 2027 in ns since the epoch: sums of 16 such overflow int64
    times = t0_ns + np.round(np.arange(n) * (1e9 / 7812)).astype(np.int64)
    flags = np.zeros(n, dtype=np.uint32)
    flags[[100, 101, 5000]] = [1 << 16, 1 << 17, 1 << 3]
    blocks = feed_in_random_blocks(Decimator(7812.0), np.zeros((n, 1)), flags, times, seed=5)
    out_flags = np.concatenate([b.flags for b in blocks])
    out_times = np.concatenate([b.times for b in blocks])
    windows = reference_windows(n, 7812, 500)
    expected_flags = np.array([np.bitwise_or.reduce(flags[a:b]) for a, b in windows])
    np.testing.assert_array_equal(out_flags, expected_flags)
    assert out_flags[6] == (1 << 16) | (1 << 17)  # samples 100, 101 fall in window 6 = [93, 109)
    assert out_times.dtype == np.int64
    expected_times = np.array([t0_ns + round(float(np.mean(times[a:b] - t0_ns))) for a, b in windows])
    assert np.max(np.abs(out_times - expected_times)) <= 1
    # Window times advance by exactly 2 ms on average.
    assert (out_times[-1] - out_times[0]) / (len(out_times) - 1) == pytest.approx(2e6, rel=1e-3)


def test_float_times_are_averaged():
    times = np.arange(32) / 7812.0 + 1000.0
    block = Decimator(7812.0).process(np.zeros((32, 1)), times=times)
    np.testing.assert_allclose(block.times, [times[:15].mean(), times[15:31].mean()], rtol=0, atol=1e-12)


def test_empty_and_partial_blocks_return_no_windows():
    decimator = Decimator(7812.0)
    assert decimator.process(np.zeros((0, 2))).n_windows == 0
    assert decimator.process(np.ones((10, 2))).n_windows == 0
    block = decimator.process(np.full((10, 2), 3.0))
    np.testing.assert_allclose(block.values, [[(10 * 1.0 + 5 * 3.0) / 15] * 2])
    decimator.reset()
    np.testing.assert_allclose(decimator.process(np.full((15, 2), 2.0)).values, [[2.0, 2.0]])


def test_bad_input_raises_naming_the_argument():
    with pytest.raises(ValueError, match="output_rate_hz"):
        Decimator(500.0, 7812.0)
    with pytest.raises(ValueError, match="input_rate_hz"):
        Decimator(float("nan"))
    decimator = Decimator(7812.0)
    with pytest.raises(ValueError, match="values"):
        decimator.process(np.zeros(5))
    decimator.process(np.zeros((5, 2)), flags=np.zeros(5, dtype=np.uint32))
    with pytest.raises(ValueError, match="columns"):
        decimator.process(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="flags"):
        decimator.process(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="flags"):
        decimator.process(np.zeros((5, 2)), flags=np.zeros(5))
