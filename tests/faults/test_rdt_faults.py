"""Issue: one far-off rdt_sequence (or a garbage datagram) must not stop all F/T data.

Before the fix a single record with a forward jump >= 1e6 made every good record after it a
"duplicate" (dropped) while the link still looked connected. Now a far-off record is held back and
judged by the next one: it costs at most itself.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexserve.devices.netft import RecordIntake
from flexserve.devices.rdt import (
    Calibration,
    RdtFormatError,
    RdtSequenceTracker,
    parse_netftapi2,
)
from flexserve.testing import wait_for
from tests.fakes import FakeSensor, record

GOOD = 10_000


def _intake() -> RecordIntake:
    return RecordIntake(Calibration.axia80(), capacity=4 * GOOD, max_force_N=2000.0, max_torque_Nm=100.0)


@pytest.mark.unit
@pytest.mark.parametrize("bogus", [10**6, 2**31 + 5, 2**32 - 10**6, 7])
def test_one_far_off_sequence_costs_at_most_itself(bogus):
    intake = _intake()
    for seq in range(1, 101):
        intake.accept(record(seq, ft=seq), seq)
    intake.accept(record(bogus, ft=1), 101)  # one corrupt record (7: a small step back, a duplicate)
    for seq in range(101, 101 + GOOD):
        intake.accept(record(seq, ft=seq), seq + 1)
    block = intake.take()
    assert len(block) == 100 + GOOD  # every good record delivered, the bogus one not
    assert intake.tracker.lost == 0
    np.testing.assert_array_equal(block.rdt_sequence, np.arange(1, 101 + GOOD))


@pytest.mark.unit
def test_a_real_jump_is_followed_after_one_record():
    """A sensor that restarted its count without being asked: the stream follows it, one record lost."""
    tracker = RdtSequenceTracker()
    keep = tracker.observe_block(np.r_[np.arange(1, 1001), np.arange(5_000_000, 5_001_000)])
    assert keep.sum() == 1999 and not keep[1000] and tracker.resyncs == 1


@pytest.mark.unit
def test_garbage_mixed_into_the_stream_is_dropped_and_the_stream_goes_on():
    rng = np.random.default_rng(7)
    intake = _intake()
    delivered = 0
    for seq in range(1, GOOD + 1):
        intake.accept(record(seq, ft=seq), seq)
        if seq % 97 == 0:  # a datagram of 36 random bytes: well-sized garbage
            intake.accept(rng.bytes(36), seq)
        if seq % 500 == 0:
            delivered += len(intake.take())
    delivered += len(intake.take())
    garbage = GOOD // 97
    assert delivered >= GOOD - garbage  # at most one good record per garbage record
    assert intake.tracker.bogus + intake.implausible + intake.tracker.duplicate >= garbage - intake.tracker.resyncs


@pytest.mark.unit
def test_absurd_readings_are_counted_and_dropped():
    intake = _intake()
    intake.accept(record(1, ft=1, counts=(0, 0, 2_000_000_001, 0, 0, 0)), 1)  # 2000.000001 N
    intake.accept(record(2, ft=2, counts=(1_000_000, 0, 0, 0, 0, 0)), 2)
    block = intake.take()
    assert intake.implausible == 1 and block.rdt_sequence.tolist() == [2]


sequences = st.lists(st.one_of(st.integers(0, 2**32 - 1), st.integers(1, 3000)), min_size=1, max_size=60)


@pytest.mark.fuzz
@settings(max_examples=10_000, deadline=None)
@given(sequences, st.integers(1, 60))
def test_fuzz_block_accounting_equals_record_by_record(seqs, cut):
    """The numpy fast path and the record-by-record rules agree on every sequence (>= 1e4 cases)."""
    one, blocks = RdtSequenceTracker(), RdtSequenceTracker()
    by_record = np.array([one.observe(s).name for s in seqs])
    keep = np.concatenate([blocks.observe_block(np.array(seqs[i:i + cut])) for i in range(0, len(seqs), cut)])
    from flexserve.devices.rdt import DELIVERED_VERDICTS
    expected = np.array([name in {v.name for v in DELIVERED_VERDICTS} for name in by_record])
    np.testing.assert_array_equal(keep, expected)
    assert (one.lost, one.duplicate, one.out_of_order, one.bogus, one.resyncs) == (
        blocks.lost, blocks.duplicate, blocks.out_of_order, blocks.bogus, blocks.resyncs)


@pytest.mark.fuzz
@settings(max_examples=10_000, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=200), max_size=8), st.integers(0, 3))
def test_fuzz_intake_never_raises_and_accounts_every_record(datagrams, takes):
    intake = RecordIntake(Calibration.axia80(), capacity=16, max_force_N=2000.0, max_torque_Nm=100.0)
    delivered = 0
    for i, d in enumerate(datagrams):
        intake.accept(d, i)
        if takes and i % takes == 0:
            delivered += len(intake.take())
    delivered += len(intake.take())
    t = intake.tracker
    held = int(t._suspect is not None)
    assert delivered == intake.delivered
    assert (intake.delivered + intake.overflow + t.duplicate + t.out_of_order + t.bogus + t.resyncs + held
            + intake.implausible == intake.records)


# a stream of 1-4 record datagrams, each record normal or with one fault: a sequence jump back or
# forward, a stalled or jumping ft_sequence, a status bit, an implausible reading
_FAULTS = st.sampled_from(["ok"] * 12 + ["gap", "back", "ft_stall", "ft_jump", "status", "implausible", "far"])


def _datagrams(faults: list[str], per_datagram: int) -> list[bytes]:
    from flexserve.devices.rdt import encode_records
    rdt, ft, out = 1, 100, []
    rows = []
    for fault in faults:
        seq = {"gap": rdt + 3, "back": max(1, rdt - 2), "far": rdt + 10**6}.get(fault, rdt)
        ft_value = {"ft_stall": ft - 1, "ft_jump": ft + 2**31}.get(fault, ft)
        status = 0x40000000 if fault == "status" else 0
        counts = [10**9 if fault == "implausible" else 1000 * (seq % 7)] + [5, -5, 1, 2, 3]
        rows.append((seq, ft_value, status, counts))
        rdt, ft = (seq + 1 if fault != "far" else rdt + 1), ft + 1
    for i in range(0, len(rows), per_datagram):
        chunk = rows[i:i + per_datagram]
        out.append(encode_records(*(np.array([r[k] for r in chunk]) for k in range(3)), np.array([r[3] for r in chunk])))
    return out


def _run_intake(datagrams: list[bytes], take_every: int, fast: bool) -> tuple[list[tuple], tuple]:
    intake = RecordIntake(Calibration.axia80(), capacity=4096, max_force_N=2000.0, max_torque_Nm=100.0)
    if not fast:
        intake._clean_block = lambda *args: None  # the full accounting only
    blocks = []
    for i, d in enumerate(datagrams):
        intake.accept(d, 1000 * i)
        if i % take_every == take_every - 1:
            blocks.append(intake.take())
    blocks.append(intake.take())
    t = intake.tracker
    delivered = [tuple(np.concatenate([getattr(b, f) for b in blocks]).tobytes() for f in
                       ("receive_time_ns", "rdt_sequence", "ft_sequence", "status", "wrench_sensor"))]
    counters = (intake.delivered, intake.implausible, intake.ft_stalls, intake.status_nonzero, intake.saturated,
                intake.last_status, intake.last_delivered_ns, t.lost, t.duplicate, t.out_of_order, t.bogus, t.resyncs)
    return delivered, counters


def _check_fast_path_agrees(faults: list[str], per_datagram: int, take_every: int) -> None:
    datagrams = _datagrams(faults, per_datagram)
    assert _run_intake(datagrams, take_every, fast=True) == _run_intake(datagrams, take_every, fast=False)


@pytest.mark.unit
@settings(max_examples=200, deadline=None)
@given(st.lists(_FAULTS, min_size=1, max_size=60), st.integers(1, 4), st.integers(1, 6))
def test_clean_block_fast_path_accounts_as_the_full_path(faults, per_datagram, take_every):
    """The intake's few-call path for clean blocks delivers and counts exactly what the full accounting does."""
    _check_fast_path_agrees(faults, per_datagram, take_every)


@pytest.mark.fuzz
@settings(max_examples=10_000, deadline=None)
@given(st.lists(_FAULTS, min_size=1, max_size=200), st.integers(1, 4), st.integers(1, 8))
def test_fuzz_clean_block_fast_path_accounts_as_the_full_path(faults, per_datagram, take_every):
    _check_fast_path_agrees(faults, per_datagram, take_every)


XML = ("<netft><cfgcpf>{cpf}</cfgcpf><cfgcpt>{cpt}</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu>"
       "<comrdtrate>{rate}</comrdtrate><comrdtbsiz>{size}</comrdtbsiz></netft>")
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**400, 10**400),
                    st.sampled_from(["nan", "inf", "-inf", "1e-300", "1e300", "", "x", "1000000"]))


@pytest.mark.fuzz
@settings(max_examples=10_000, deadline=None)
@given(numbers, numbers, numbers, numbers)
def test_fuzz_calibration_document_gives_a_plausible_calibration_or_a_named_error(cpf, cpt, rate, size):
    try:
        settings_ = parse_netftapi2(XML.format(cpf=cpf, cpt=cpt, rate=rate, size=size))
    except RdtFormatError as error:
        assert "netftapi2.xml" in str(error)
        return
    per_count = settings_.calibration.si_per_count()
    assert np.all(np.isfinite(per_count)) and np.all(per_count > 0)
    assert 1.0 <= settings_.calibration.counts_per_force <= 1e9 and 1.0 <= settings_.rdt_rate_hz <= 1e5


@pytest.mark.unit
def test_implausible_calibration_names_the_field():
    with pytest.raises(RdtFormatError, match=r"counts_per_torque.*plausible.*\[1, 1e\+09\]"):
        parse_netftapi2(XML.format(cpf=1e6, cpt=1e-300, rate=7812, size=1))
    with pytest.raises(RdtFormatError, match=r"<comrdtbsiz> is 'inf'"):
        parse_netftapi2(XML.format(cpf=1e6, cpt=1e6, rate=7812, size="inf"))


@pytest.mark.live
def test_over_the_socket_one_bogus_record_does_not_stop_the_stream():
    fake = FakeSensor()
    try:
        with fake.client() as ft:
            fake.accept_start()
            for seq in range(1, 51):
                fake.send(record(seq, ft=seq))
            fake.send(record(10**6 + 50, ft=51))
            for seq in range(51, 551):
                fake.send(record(seq, ft=seq))
            got = []
            wait_for(lambda: got.append(len(ft.read_block(0.01))) or sum(got) >= 550, 3.0, "550 records")
            health = ft.health()
            assert health.is_open and health.drain_errors == 0
    finally:
        fake.close()
    assert sum(got) == 550 and health.bogus == 1 and health.connected and health.lost == 0
