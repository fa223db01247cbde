"""NetFT RDT codec against byte vectors written out from the spec (docs/protocols.md §1.2-1.6), not from our encoder."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexserve.devices.rdt import (
    Calibration,
    RdtCommand,
    RdtFormatError,
    RdtSequenceTracker,
    RdtStatus,
    SequenceVerdict,
    decode_records,
    decode_status,
    encode_records,
    is_saturated,
    pack_request,
    parse_netftapi2,
    parse_netftcalapi,
    parse_request,
    record_count,
    status_names,
)

pytestmark = pytest.mark.unit

# ------------------------------------------------------------------------------------- requests

# docs/protocols.md §1.2 (taken with strace from the netft client and ATI's demo)
GOLDEN_REQUESTS = [
    ("12 34 00 02 00 00 00 00", RdtCommand.START_REALTIME, 0),
    ("12 34 00 02 00 00 00 01", RdtCommand.START_REALTIME, 1),
    ("12 34 00 02 00 00 00 0a", RdtCommand.START_REALTIME, 10),
    ("12 34 00 00 00 00 00 00", RdtCommand.STOP, 0),
    ("12 34 00 42 00 00 00 00", RdtCommand.SET_SOFTWARE_BIAS, 0),
    ("12 34 00 03 00 00 03 e8", RdtCommand.START_BUFFERED, 1000),
    ("12 34 00 01 00 00 00 05", RdtCommand.START_SINGLE_BLOCK, 5),
    # count 70000 = 0x00011170: the ROS driver bug (count>>8, count, ...) would give 11 70 11 70
    ("12 34 00 02 00 01 11 70", RdtCommand.START_REALTIME, 70000),
]


@pytest.mark.parametrize(("hex_bytes", "command", "count"), GOLDEN_REQUESTS)
def test_request_golden_bytes(hex_bytes, command, count):
    wire = bytes.fromhex(hex_bytes)
    assert pack_request(command, count) == wire
    parsed = parse_request(wire)
    assert (parsed.command, parsed.sample_count) == (command, count)


@pytest.mark.parametrize(
    ("wire", "field"),
    [
        (bytes.fromhex("12 35 00 02 00 00 00 00"), "command_header"),
        (bytes.fromhex("34 12 00 02 00 00 00 00"), "command_header"),
        (bytes.fromhex("12 34 00 02 00 00 00"), "request length"),
        (bytes.fromhex("12 34 00 02 00 00 00 00 00"), "request length"),
        (b"", "request length"),
    ],
)
def test_request_rejects_bad_header_and_length_by_field(wire, field):
    with pytest.raises(RdtFormatError, match=field):
        parse_request(wire)


def test_request_rejects_out_of_range_fields():
    with pytest.raises(RdtFormatError, match="sample_count"):
        pack_request(RdtCommand.START_REALTIME, 1 << 32)
    with pytest.raises(RdtFormatError, match="command"):
        pack_request(0x10000)


# -------------------------------------------------------------------------------------- records

# rdt 1, ft 123456, status 0, Fx 1 500 000, Fy -2 500 000, Fz 0, Tx 20 000 000, Ty -1, Tz int32 max
RECORD_A = bytes.fromhex(
    "00 00 00 01  00 01 e2 40  00 00 00 00  00 16 e3 60  ff d9 da 60  00 00 00 00  01 31 2d 00  ff ff ff ff  7f ff ff ff"
)
# rdt 2**32-1, ft 2**32-2, status 0xC0000000 (F/T out of range + summary), Fx int32 min,
# Fy 500 000 000, Fz -900 000 000, Tx 1, Ty 0, Tz -20 000 000
RECORD_B = bytes.fromhex(
    "ff ff ff ff  ff ff ff fe  c0 00 00 00  80 00 00 00  1d cd 65 00  ca 5b 17 00  00 00 00 01  00 00 00 00  fe ce d3 00"
)


def test_record_golden_decode_and_si():
    records = decode_records(RECORD_A + RECORD_B)
    assert len(records) == 2
    assert records.rdt_sequence.tolist() == [1, 0xFFFFFFFF]
    assert records.ft_sequence.tolist() == [123456, 0xFFFFFFFE]
    assert records.status.tolist() == [0, 0xC0000000]
    assert records.counts.tolist() == [
        [1_500_000, -2_500_000, 0, 20_000_000, -1, 2_147_483_647],
        [-2_147_483_648, 500_000_000, -900_000_000, 1, 0, -20_000_000],
    ]
    wrench = Calibration.axia80().counts_to_si(records.counts)
    np.testing.assert_allclose(wrench[0], [1.5, -2.5, 0.0, 20.0, -1e-6, 2147.483647], rtol=0, atol=1e-12)
    np.testing.assert_allclose(wrench[1], [-2147.483648, 500.0, -900.0, 1e-6, 0.0, -20.0], rtol=0, atol=1e-12)


def test_record_golden_encode():
    out = encode_records(
        [1, 0xFFFFFFFF],
        [123456, 0xFFFFFFFE],
        [0, 0xC0000000],
        np.array(
            [
                [1_500_000, -2_500_000, 0, 20_000_000, -1, 2_147_483_647],
                [-2_147_483_648, 500_000_000, -900_000_000, 1, 0, -20_000_000],
            ]
        ),
    )
    assert out == RECORD_A + RECORD_B


def test_encode_wraps_sequences_and_rejects_counts_outside_int32():
    out = encode_records([1 << 32], [(1 << 32) + 5], [0], np.zeros((1, 6), dtype=np.int64))
    assert out[:8] == bytes.fromhex("00 00 00 00 00 00 00 05")
    with pytest.raises(RdtFormatError, match="counts"):
        encode_records([1], [1], [0], np.full((1, 6), 1 << 31))


def test_buffered_datagram_of_ten_records():
    # 0x0003 with buffer size 10: 360 bytes, records back to back (§1.4); Fz = -(i+1) * 1000 counts
    hex_records = "".join(
        f"{i + 1:08x}{7812 + i:08x}{0:08x}{i * 1000:08x}{0:08x}{(-(i + 1) * 1000) & 0xFFFFFFFF:08x}"
        f"{0:08x}{0:08x}{i:08x}"
        for i in range(10)
    )
    datagram = bytes.fromhex(hex_records)
    assert len(datagram) == 360 and record_count(len(datagram)) == 10
    records = decode_records(datagram)
    assert records.rdt_sequence.tolist() == list(range(1, 11))
    assert records.ft_sequence.tolist() == list(range(7812, 7822))
    assert records.counts[:, 2].tolist() == [-(i + 1) * 1000 for i in range(10)]
    assert records.counts[:, 5].tolist() == list(range(10))


@pytest.mark.parametrize("length", [0, 1, 8, 35, 37, 71, 72 + 1, 36 * 41])
def test_record_count_rejects_lengths(length):
    with pytest.raises(RdtFormatError, match="record datagram length"):
        record_count(length)


# --------------------------------------------------------------------------------------- status

# docs/protocols.md §1.6 "Bit Pattern Examples"
STATUS_TABLE = [
    (0x00000000, ()),
    (0x80000001, ("GAGE_TEMPERATURE", "ANY_ERROR")),
    (0x80000002, ("SUPPLY_VOLTAGE", "ANY_ERROR")),
    (0x80000004, ("BROKEN_GAGE", "ANY_ERROR")),
    (0x80000008, ("BUSY", "ANY_ERROR")),
    (0x80000020, ("COMMON_ERROR", "ANY_ERROR")),
    (0x80000080, ("CALIBRATION_NOT_ACCESSIBLE", "ANY_ERROR")),
    (0x00010000, ("MONITOR_CONDITION_LATCHED",)),
    (0x88000000, ("GAGE_OUT_OF_RANGE", "ANY_ERROR")),
    (0x10000000, ("SIMULATED_ERROR",)),
    (0xA0000000, ("CALIBRATION_CHECKSUM", "ANY_ERROR")),
    (0xC0000000, ("FT_OUT_OF_RANGE", "ANY_ERROR")),
]


@pytest.mark.parametrize(("word", "names"), STATUS_TABLE)
def test_status_bit_patterns(word, names):
    assert status_names(word) == names
    assert int(decode_status(word)) == word


def test_status_reserved_bits_kept_and_saturation_vectorised():
    assert int(decode_status(0x00000010)) == 0x10  # reserved bit 4 survives decoding
    assert status_names(0x00000010) == ()
    saturated = is_saturated(np.array([0, 0xC0000000, 0x88000000, 0x80010000, 0x40000000, 0x08000000], np.uint32))
    assert saturated.tolist() == [False, True, True, False, True, True]
    assert RdtStatus.FT_OUT_OF_RANGE == 1 << 30 and RdtStatus.GAGE_OUT_OF_RANGE == 1 << 27
    with pytest.raises(RdtFormatError, match="status"):
        decode_status(1 << 32)


# ---------------------------------------------------------------------------- sequence tracking


def _observe(tracker, sequences):
    return [tracker.observe(s) for s in sequences]


def test_sequence_in_order_and_first_record_gap():
    t = RdtSequenceTracker()
    assert _observe(t, [3, 4, 5])[0] is SequenceVerdict.NEW_STREAM
    assert (t.lost, t.out_of_order, t.duplicate, t.streams) == (2, 0, 0, 1)  # records 1, 2 never came


def test_sequence_gap_late_duplicate():
    t = RdtSequenceTracker()
    verdicts = _observe(t, [1, 2, 5, 3, 3, 6, 2])
    V = SequenceVerdict
    assert verdicts == [V.NEW_STREAM, V.IN_ORDER, V.GAP, V.LATE, V.DUPLICATE, V.IN_ORDER, V.DUPLICATE]
    assert (t.lost, t.out_of_order, t.duplicate) == (1, 1, 2)  # 4 still missing


def test_sequence_wraps_at_2_pow_32():
    t = RdtSequenceTracker()
    assert _observe(t, [0xFFFFFFFE, 0xFFFFFFFF, 0, 1])[1:] == [SequenceVerdict.IN_ORDER] * 3
    assert t.lost == 0  # a first record more than 2**31 into a stream is not taken as 2**32-3 losses
    t = RdtSequenceTracker()
    V = SequenceVerdict
    assert _observe(t, [0xFFFFFFFE, 0xFFFFFFFF, 1, 0, 2]) == [V.NEW_STREAM, V.IN_ORDER, V.GAP, V.LATE, V.IN_ORDER]
    assert (t.lost, t.out_of_order, t.duplicate) == (0, 1, 0)


def test_sequence_new_stream_only_after_a_start_command():
    t = RdtSequenceTracker()
    _observe(t, range(1, 11))
    assert t.observe(1) is SequenceVerdict.DUPLICATE  # no start sent: a replayed record
    t.expect_new_stream()
    assert t.observe(8) is SequenceVerdict.NEW_STREAM  # restarted stream whose 1..7 were lost
    assert _observe(t, [9, 10]) == [SequenceVerdict.IN_ORDER] * 2
    assert (t.streams, t.lost, t.duplicate) == (2, 7, 1)


def test_sequence_reorder_window_is_bounded():
    t = RdtSequenceTracker(reorder_window=4)
    _observe(t, [1, 12])  # 2..11 missing, only 8..11 remembered
    assert t.observe(10) is SequenceVerdict.LATE
    assert t.observe(3) is SequenceVerdict.DUPLICATE  # too old to tell: not counted as found
    assert (t.lost, t.out_of_order, t.duplicate) == (9, 1, 1)


# ---------------------------------------------------------------------------------- calibration

MINIMAL_NETFTAPI2 = (
    "<netft><prodname>..</prodname><cfgcpf>1000000</cfgcpf><cfgcpt>1000000</cfgcpt>"
    "<scfgfu>N</scfgfu><scfgtu>N-m</scfgtu></netft>"
)


def test_netftapi2_minimal_body_from_protocols_md():
    settings_ = parse_netftapi2(MINIMAL_NETFTAPI2)
    assert settings_.calibration == Calibration(1e6, 1e6, "N", "N-m")
    np.testing.assert_array_equal(settings_.calibration.si_per_count(), [1e-6] * 6)
    assert settings_.rdt_rate_hz is None and settings_.product_name == ".."


def test_netftapi2_any_root_and_optional_tags():
    xml = (
        '<?xml version="1.0"?><netFTApi><cfgcpf>1000</cfgcpf><cfgcpt>2000</cfgcpt><scfgfu>lbf</scfgfu>'
        "<scfgtu>lbf-in</scfgtu><comrdtrate>1000</comrdtrate><comrdtbsiz>10</comrdtbsiz></netFTApi>"
    )
    s = parse_netftapi2(xml.encode())
    assert (s.rdt_rate_hz, s.rdt_buffer_size) == (1000.0, 10)
    # 1 lbf = 4.4482216152605 N (exact by definition), 1 lbf in = 0.1129848290276167 N m
    np.testing.assert_allclose(
        s.calibration.counts_to_si(np.array([[1000, 0, -2000, 2000, 0, 0]])),
        [[4.4482216152605, 0, -8.896443230521, 0.1129848290276167, 0, 0]],
        rtol=1e-15,
    )


@pytest.mark.parametrize(
    ("xml", "field"),
    [
        ("<netft><cfgcpf>1000000</cfgcpf><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu></netft>", "cfgcpt"),
        ("<netft><cfgcpf>x</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu></netft>", "cfgcpf"),
        ("<netft><cfgcpf>0</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu></netft>", "counts_per_force"),
        ("<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>furlong</scfgfu><scfgtu>Nm</scfgtu></netft>", "force_unit"),
        ("<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu></netft>", "scfgtu"),
        ("<netft><cfgcpf>1", "not well-formed"),
    ],
)
def test_netftapi2_errors_name_the_tag(xml, field):
    with pytest.raises(RdtFormatError, match=field):
        parse_netftapi2(xml)


def test_netftcalapi():
    xml = (
        "<netftCalibration><calsn>FT1234</calsn><calcpf>1000000</calcpf><calcpt>500000</calcpt>"
        "<calfu>2</calfu><scalfu>N</scalfu><caltu>3</caltu><scaltu>Nm</scaltu></netftCalibration>"
    )
    assert parse_netftcalapi(xml) == Calibration(1e6, 5e5, "N", "Nm")
    with pytest.raises(RdtFormatError, match="calcpt"):
        parse_netftcalapi("<netftCalibration><calcpf>1</calcpf><scalfu>N</scalfu><scaltu>Nm</scaltu></netftCalibration>")


def test_si_to_counts_rounds_to_nearest():
    cal = Calibration.axia80()
    counts = cal.si_to_counts(np.array([[1.5, -2.5, 0.0000004, 0.0000006, -0.0000006, 20.0]]))
    assert counts.tolist() == [[1_500_000, -2_500_000, 0, 1, -1, 20_000_000]]


# ------------------------------------------------------------------------------------- fuzzing


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_decode_records_round_trips_or_rejects(data):
    try:
        records = decode_records(data)
    except RdtFormatError:
        assert len(data) % 36
        return
    assert len(records) == len(data) // 36
    assert encode_records(records.rdt_sequence, records.ft_sequence, records.status, records.counts) == data


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=16))
def test_fuzz_parse_request_round_trips_or_rejects(data):
    try:
        request = parse_request(data)
    except RdtFormatError:
        assert len(data) != 8 or data[:2] != b"\x12\x34"
        return
    assert pack_request(request.command, request.sample_count) == data
