"""The bus schema: round trips, the documented binary layout byte for byte, versioning, bad input."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexserve.bus.schema import (
    SCHEMA_VERSION,
    CommandReply,
    ConfigSnapshot,
    Estimate,
    Gains,
    PlantTruth,
    ReferenceNormal,
    RobotState,
    SimStatus,
    SchemaError,
    Status,
    WrenchBatch,
    decode,
    encode,
    encode_json,
    encode_json_rows,
    message_types,
)

pytestmark = pytest.mark.unit

STAMP = 1_765_612_800_123_456_789  # 2025-12-13, beyond 2^53 on purpose


def wrench_batch(n: int, seed: int = 0, robot_id: str = "ur5e") -> WrenchBatch:
    rng = np.random.default_rng(seed)
    return WrenchBatch(
        robot_id=robot_id,
        stamp_ns=STAMP,
        host_receive_ns=STAMP - 1000 + np.arange(n) * 128_000,
        sample_stamp_ns=STAMP - 2000 + np.arange(n) * 128_000,
        wrench_sensor=rng.normal(size=(n, 6)),
        rdt_sequence=np.arange(1, n + 1),
        ft_sequence=(2**32 - 3 + np.arange(n)) % 2**32,
        status=np.where(np.arange(n) % 2, 0x40000000, 0),
    )


def estimate(n: int, n_elements: int = 2) -> Estimate:
    rng = np.random.default_rng(1)
    vec = lambda: rng.normal(size=(n, 3))
    contact = vec()
    contact[0] = np.nan  # not in contact on the first sample
    return Estimate(
        robot_id="ur5e",
        stamp_ns=STAMP,
        estimator="quasistatic",
        n_elements=n_elements,
        sample_stamp_ns=STAMP - np.arange(n)[::-1] * 2_000_000,
        ft_sequence=np.arange(n) * 16,
        q=rng.normal(size=(n, 2, 2 * n_elements)),
        tip_position_nozzle=vec(),
        tip_position_world=vec(),
        tip_force_nozzle=vec(),
        tip_force_world=vec(),
        axial_force_N=rng.normal(size=n),
        contact_point_world=contact,
        contact_velocity_world=vec(),
        normal_world=vec(),
        in_contact=np.arange(n) > 0,
        valid=np.arange(n) != 1,
        invalid_reason=["" if i != 1 else "saturated" for i in range(n)],
    )


def every_message() -> list:
    return [
        wrench_batch(16),
        RobotState(
            robot_id="ur5e",
            stamp_ns=STAMP,
            controller_timestamp_s=[1234.564, 1234.566],
            host_receive_ns=[STAMP - 2_050_000, STAMP - 50_000],
            sample_stamp_ns=[STAMP - 2_150_000, STAMP - 150_000],
            tcp_pose_base=[[0.4, -0.1, 0.3, 0.0, 3.1, 0.05], [0.4, -0.1, 0.30002, 0.0, 3.1, 0.05]],
            tcp_speed_base=[[0.01, 0, 0, 0, 0, 0.1], [0.01, 0, 0, 0, 0, 0.1]],
            robot_mode=[7, 7],
            safety_mode=[1, 1],
            runtime_state=[2, 2],
        ),
        estimate(5),
        ReferenceNormal(
            robot_id="ur5e", stamp_ns=STAMP, surface="plane", contact_point_world=[0.4, 0, 0.1], normal_world=[0, 0, 1]
        ),
        Status(
            robot_id="ur5e",
            stamp_ns=STAMP,
            ft_rate_hz=7812.4,
            rdt_lost=3,
            sensor_status_or=0x40000000,
            saturated=True,
            estimator_name="uio",
            notes=("robot stream stale", "tare pending"),
        ),
        Gains(robot_id="ur5e", stamp_ns=STAMP, gamma1=25.0, gamma2=1e4, beta=5.0),
        PlantTruth(robot_id="ur5e", stamp_ns=STAMP, sample_stamp_ns=np.arange(3) + STAMP, tip_force_nozzle_N=np.ones((3, 3)),
                   tip_force_world_N=np.ones((3, 3)), tip_world_m=np.zeros((3, 3)), contact_point_world_m=np.full((3, 3), np.nan),
                   normal_world=np.tile([0.0, 0.0, 1.0], (3, 1)), in_contact=np.array([True, False, True])),
        CommandReply(robot_id="ur5e", stamp_ns=STAMP, ok=False, message="not in contact"),
        SimStatus(robot_id="ur5e", stamp_ns=STAMP, realtime_ok=False, behind_s=0.0042, max_behind_s=0.011, late_blocks=3,
                  padded=17, ft_rate_hz=7790.5, scenario="membrane"),
        ConfigSnapshot(robot_id="ur5e", stamp_ns=STAMP, config={"robot": {"host": "127.0.0.1"}, "rate_hz": 500}),
    ]


@pytest.mark.parametrize("msg", every_message(), ids=lambda m: type(m).__name__)
def test_round_trip_every_message(msg):
    assert decode(encode(msg), type(msg)) == msg
    assert decode(encode_json(msg)) == msg  # JSON works for the binary message too (debugging)


def test_every_registered_message_is_exercised():
    assert {type(m).__name__ for m in every_message()} == set(message_types())


def test_json_layout_is_plain_json_with_nulls_for_nan():
    msg = estimate(2)
    document = json.loads(encode_json(msg))  # strict JSON: no NaN tokens
    assert document["message_type"] == "Estimate" and document["schema_version"] == SCHEMA_VERSION
    assert document["stamp_ns"] == STAMP  # exact integer, no float rounding
    assert document["contact_point_world"][0] == [None, None, None]
    assert document["q"] == msg.q.tolist() and len(document["q"][0][0]) == 4
    assert document["valid"] == [True, False] and document["invalid_reason"] == ["", "saturated"]
    status = json.loads(encode(Status(robot_id="r", stamp_ns=1)))
    assert status["ft_rate_hz"] is None and status["notes"] == [] and status["saturated"] is False
    assert math.isnan(decode(encode(Status(robot_id="r", stamp_ns=1))).ft_rate_hz)


def test_binary_golden_bytes():
    """n = 2, robot "r1": header and arrays written out from the layout in the module docstring."""
    msg = WrenchBatch(
        robot_id="r1",
        stamp_ns=0x0102030405060708,
        host_receive_ns=[10, -1],
        sample_stamp_ns=[7, 8],
        wrench_sensor=[[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [-0.5, 0, 0, 0, 0, 1e-3]],
        rdt_sequence=[1, 2],
        ft_sequence=[0xFFFFFFFF, 0],
        status=[0, 0xC0000000],
    )
    expected = (
        b"FXSB"
        + bytes([2, 0, 1, 2])  # magic, major 2, minor 0, type 1, len("r1")
        + bytes([2, 0, 0, 0])  # n = 2
        + bytes([32, 0, 0, 0])  # D = 24 + 2 rounded up to 8
        + bytes([8, 7, 6, 5, 4, 3, 2, 1])  # stamp_ns, little-endian
        + b"r1"
        + bytes(6)  # robot id + padding to D
        + bytes([10, 0, 0, 0, 0, 0, 0, 0])
        + b"\xff" * 8  # host_receive_ns
        + bytes([7, 0, 0, 0, 0, 0, 0, 0, 8, 0, 0, 0, 0, 0, 0, 0])  # sample_stamp_ns
        + struct.pack("<12d", 1, 2, 3, 4, 5, 6, -0.5, 0, 0, 0, 0, 1e-3)  # wrench_sensor
        + bytes([1, 0, 0, 0, 2, 0, 0, 0])  # rdt_sequence
        + b"\xff\xff\xff\xff"
        + bytes(4)  # ft_sequence
        + bytes(4)
        + bytes([0, 0, 0, 0xC0])  # status
    )
    assert encode(msg) == expected
    assert len(expected) == 32 + 76 * 2
    assert decode(expected) == msg


def test_binary_decoded_arrays_have_documented_dtypes():
    msg = decode(encode(wrench_batch(3)))
    assert msg.host_receive_ns.dtype == np.int64 and msg.ft_sequence.dtype == np.uint32
    assert msg.wrench_sensor.shape == (3, 6) and msg.wrench_sensor.dtype == np.float64
    assert msg.ft_sequence.tolist() == [2**32 - 3, 2**32 - 2, 2**32 - 1]


@given(
    n=st.integers(0, 300),
    seed=st.integers(0, 2**32 - 1),
    robot_id=st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}", fullmatch=True),
    stamp=st.integers(-(2**63), 2**63 - 1),
)
@settings(max_examples=40, deadline=None)
def test_binary_round_trip_random_sizes(n, seed, robot_id, stamp):
    rng = np.random.default_rng(seed)
    wrench = rng.normal(size=(n, 6)) * 10.0 ** rng.integers(-300, 300, size=(n, 6))
    wrench[rng.random((n, 6)) < 0.05] = np.nan
    msg = WrenchBatch(
        robot_id=robot_id,
        stamp_ns=stamp,
        host_receive_ns=rng.integers(-(2**63), 2**63 - 1, size=n, dtype=np.int64),
        sample_stamp_ns=rng.integers(-(2**63), 2**63 - 1, size=n, dtype=np.int64),
        wrench_sensor=wrench,
        rdt_sequence=rng.integers(0, 2**32, size=n, dtype=np.uint32),
        ft_sequence=rng.integers(0, 2**32, size=n, dtype=np.uint32),
        status=rng.integers(0, 2**32, size=n, dtype=np.uint32),
    )
    data = encode(msg)
    assert len(data) % 8 == 0 or n % 2  # arrays aligned: only the trailing u32 block may be odd
    assert len(data) == (-(-(24 + len(robot_id)) // 8) * 8) + 76 * n
    back = decode(data, WrenchBatch)
    assert back == msg
    assert np.array_equal(back.wrench_sensor.view(np.uint64), msg.wrench_sensor.view(np.uint64))  # bit exact


@given(st.binary(max_size=400))
@settings(max_examples=200, deadline=None)
def test_garbage_gives_schema_error_only(data):
    for payload in (data, b"FXSB" + data, b'{"message_type": "Status", ' + data):
        try:
            decode(payload)
        except SchemaError:
            pass


def test_newer_major_version_is_refused_naming_message_and_versions():
    document = json.loads(encode_json(estimate(1)))
    document["schema_version"] = "3.0"
    with pytest.raises(SchemaError, match=r"Estimate.*3\.0.*2\.0"):
        decode(json.dumps(document).encode())
    data = bytearray(encode(wrench_batch(2)))
    data[4] = 3
    with pytest.raises(SchemaError, match=r"WrenchBatch.*3\.0.*2\.0"):
        decode(bytes(data))


def test_newer_minor_version_ignores_unknown_fields_and_trailing_arrays():
    document = json.loads(encode(Gains(robot_id="r", stamp_ns=1, gamma1=1, gamma2=2, beta=3)))
    document.update(schema_version="2.7", gamma3=9.0)
    msg = decode(json.dumps(document).encode(), Gains)
    assert (msg.gamma1, msg.gamma2, msg.beta, msg.schema_version) == (1.0, 2.0, 3.0, "2.7")
    data = bytearray(encode(wrench_batch(2)))
    data[5] = 3  # minor 3 may append arrays
    assert decode(bytes(data) + bytes(16)).ft_sequence.tolist() == wrench_batch(2).ft_sequence.tolist()
    with pytest.raises(SchemaError, match="trailing"):  # same version: exact length
        decode(encode(wrench_batch(2)) + bytes(16))


def test_missing_fields():
    document = json.loads(encode_json(estimate(1)))
    del document["q"], document["valid"]
    with pytest.raises(SchemaError, match=r"Estimate.*'q'.*'valid'"):
        decode(json.dumps(document).encode())
    status = decode(
        b'{"message_type": "Status", "schema_version": "2.0", "robot_id": "r", "stamp_ns": 5, "rdt_lost": 2}'
    )
    assert status.rdt_lost == 2 and status.rtde_gaps == 0 and status.notes == ()
    with pytest.raises(SchemaError, match="schema_version"):
        decode(b'{"message_type": "Status", "robot_id": "r", "stamp_ns": 5}')


def test_binary_truncated_and_bad_header():
    data = encode(wrench_batch(4))
    with pytest.raises(SchemaError, match="ends inside status"):
        decode(data[:-1])
    with pytest.raises(SchemaError, match="header"):
        decode(data[:10])
    bad_type = bytearray(data)
    bad_type[6] = 99
    with pytest.raises(SchemaError, match="type id 99"):
        decode(bytes(bad_type))


def test_expected_type_and_unknown_message():
    with pytest.raises(SchemaError, match="expected a Estimate message, got Status"):
        decode(encode(Status(robot_id="r", stamp_ns=1)), Estimate)
    with pytest.raises(SchemaError, match="unknown message 'Wrench'"):
        decode(b'{"message_type": "Wrench", "schema_version": "1.0"}')


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gamma1": -1.0}, r"Gains\.gamma1"),
        ({"gamma2": math.nan}, r"Gains\.gamma2"),
        ({"beta": 0.0}, r"Gains\.beta"),
        ({"beta": math.inf}, r"Gains\.beta"),
        ({"gamma1": 1e6}, r"Gains\.gamma1 = 1000000.0: must be in \[0, 10000\]"),
        ({"beta": 1e308}, r"Gains\.beta.*\[0.001, 1000\]"),
        ({"gamma1": 0.0, "gamma2": 0.0}, r"Gains\.gamma1"),
        ({"beta": "fast"}, r"Gains\.beta.*number"),
    ],
)
def test_gains_validation_names_the_field(kwargs, match):
    values = {"gamma1": 25.0, "gamma2": 25.0, "beta": 5.0} | kwargs
    with pytest.raises(SchemaError, match=match):
        Gains(robot_id="r", stamp_ns=1, **values)


def test_construction_checks_shapes_types_and_robot_id():
    good = wrench_batch(3)
    fields = {
        name: getattr(good, name)
        for name in ("host_receive_ns", "sample_stamp_ns", "wrench_sensor", "rdt_sequence", "ft_sequence", "status")
    }
    with pytest.raises(SchemaError, match=r"WrenchBatch\.wrench_sensor.*\(3, 5\)"):
        WrenchBatch(robot_id="r", stamp_ns=1, **fields | {"wrench_sensor": np.zeros((3, 5))})
    with pytest.raises(SchemaError, match=r"WrenchBatch\.status.*n = 2"):
        WrenchBatch(robot_id="r", stamp_ns=1, **fields | {"status": [0, 0]})
    with pytest.raises(SchemaError, match=r"WrenchBatch\.robot_id"):
        WrenchBatch(robot_id="a/b", stamp_ns=1, **fields)
    with pytest.raises(SchemaError, match=r"Estimate\.q.*n_elements = 3"):
        Estimate(
            **{name: getattr(estimate(2), name) for name in (f.name for f in dataclasses.fields(Estimate))}
            | {"n_elements": 3}
        )
    with pytest.raises(SchemaError, match=r"RobotState\.robot_mode.*integer"):
        RobotState(
            robot_id="r",
            stamp_ns=1,
            controller_timestamp_s=[0.0],
            host_receive_ns=[0],
            sample_stamp_ns=[0],
            tcp_pose_base=np.zeros((1, 6)),
            tcp_speed_base=np.zeros((1, 6)),
            robot_mode=[7.5],
            safety_mode=[1],
            runtime_state=[0],
        )
    with pytest.raises(SchemaError, match=r"Status\.saturated.*boolean"):
        Status(robot_id="r", stamp_ns=1, saturated=1)


def test_messages_are_frozen():
    msg = Status(robot_id="r", stamp_ns=1)
    with pytest.raises(AttributeError):
        msg.rdt_lost = 5


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=3), inner, max_size=3),
    max_leaves=12,
)


@given(field=st.sampled_from(sorted(json.loads(encode_json(estimate(2))))), value=JSON_VALUES)
@settings(max_examples=150, deadline=None)
def test_any_wrong_json_field_gives_schema_error_only(field, value):
    document = json.loads(encode_json(estimate(2)))
    document[field] = value
    try:
        decoded = decode(json.dumps(document).encode())
    except SchemaError:
        return
    assert isinstance(decoded, Estimate)


def test_estimate_binary_layout_byte_by_byte():
    """The documented layout: header, robot id, the JSON section, then the arrays at D, in order."""
    msg = estimate(3, n_elements=2)
    data = encode(msg)
    magic, major, minor, type_id, robot_len, n, offset, stamp = struct.unpack_from("<4sBBBBIIq", data)
    assert (magic, type_id, robot_len, n, stamp) == (b"FXSB", 3, 4, 3, STAMP) and offset % 8 == 0
    (length,) = struct.unpack_from("<I", data, 24 + robot_len)
    section = json.loads(data[28 + robot_len : 28 + robot_len + length])
    assert section["dims"] == {"n_dof": 4} and section["fields"]["estimator"] == "quasistatic"
    assert section["fields"]["invalid_reason"] == list(msg.invalid_reason)
    np.testing.assert_array_equal(np.frombuffer(data, "<i8", 3, offset), msg.sample_stamp_ns)
    q_at = offset + 3 * 8 + 3 * 4
    np.testing.assert_array_equal(np.frombuffer(data, "<f8", 3 * 2 * 4, q_at).reshape(3, 2, 4), msg.q)
    assert decode(data) == msg and decode(encode(Estimate.trusted(**{f: getattr(msg, f) for f in msg.__dataclass_fields__}))) == msg


def _cut(msg, start: int, stop: int, stamp_ns: int):
    """``msg`` holding rows start:stop of every per-sample field, stamped ``stamp_ns``."""
    rows = {f: getattr(msg, f)[start:stop] for f in msg.__dataclass_fields__ if isinstance(getattr(msg, f), np.ndarray)}
    return dataclasses.replace(msg, stamp_ns=stamp_ns, **rows)


REASONS = st.sampled_from(["", "saturated", "robot stream stale", 'a "quoted", comma', "x\\\",", "],[", "%s %d 100%",
                           "ünïcødé ≈ \u2028", "\n\t\x00", "\ud83d\ude00"]) | st.text(max_size=6)


@given(
    n=st.integers(0, 40),
    n_elements=st.integers(1, 3),
    seed=st.integers(0, 2**32 - 1),
    reasons=st.lists(REASONS, min_size=40, max_size=40),
    estimator=st.sampled_from(["quasistatic", "uio", "50% \"x\""]),
    cuts=st.lists(st.tuples(st.integers(0, 40), st.integers(0, 40)), max_size=12),
    stamps=st.lists(st.integers(-(2**63), 2**63 - 1), min_size=12, max_size=12),
)
@settings(max_examples=200, deadline=None)
def test_json_rows_are_the_bytes_of_the_cut_messages(n, n_elements, seed, reasons, estimator, cuts, stamps):
    """encode_json_rows gives, part by part, exactly encode_json of the cut messages: NaN/inf as
    null, tiny and huge floats, strings holding quotes, commas, brackets, % and unicode, empty,
    one-row, many-row and overlapping parts."""
    rng = np.random.default_rng(seed)
    special = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 5e-324, 1e300, 0.1])

    def floats(*shape):
        values = rng.normal(size=(n, *shape)) * 10.0 ** rng.integers(-30, 30, size=(n, *shape))
        return np.where(rng.random(values.shape) < 0.2, rng.choice(special, values.shape), values)

    msg = Estimate.trusted(
        robot_id="ur5e", stamp_ns=STAMP, estimator=estimator, n_elements=n_elements,
        sample_stamp_ns=rng.integers(-(2**63), 2**63 - 1, size=n, dtype=np.int64),
        ft_sequence=rng.integers(0, 2**32, size=n, dtype=np.uint32), q=floats(2, 2 * n_elements),
        tip_position_nozzle=floats(3), tip_position_world=floats(3), tip_force_nozzle=floats(3), tip_force_world=floats(3),
        axial_force_N=floats(), contact_point_world=floats(3), contact_velocity_world=floats(3), normal_world=floats(3),
        in_contact=rng.random(n) < 0.5, valid=rng.random(n) < 0.5, invalid_reason=np.array(reasons[:n], dtype=str),
    )
    parts = [(min(a, b, n), min(max(a, b), n), stamp) for (a, b), stamp in zip(cuts, stamps)]
    if n:
        parts.append((0, n, STAMP))
    assert encode_json_rows(msg, parts) == [encode_json(_cut(msg, *part)) for part in parts]
