"""RTDE v2 codec: golden bytes written by hand from docs/protocols.md §2, and framing fuzz."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexserve.devices.rtde_protocol import (
    FLEXSERVE_OUTPUTS,
    INPUT_VARIABLES,
    OUTPUT_VARIABLES,
    UR_RTDE_DEFAULT_OUTPUTS_5_23,
    ControllerVersion,
    MessageLevel,
    Package,
    PackageFramer,
    PackageType,
    Recipe,
    RTDEFramingError,
    RTDEFrequencyError,
    RTDEMalformedPackage,
    RTDEVariableNotFound,
    TextMessage,
    decode_accepted,
    decode_controller_version,
    decode_protocol_version_request,
    decode_setup_inputs_request,
    decode_setup_outputs_request,
    decode_setup_reply,
    decode_text_message,
    encode_accepted,
    encode_controller_version,
    encode_controller_version_request,
    encode_pause_request,
    encode_protocol_version_request,
    encode_setup_inputs_request,
    encode_setup_outputs_request,
    encode_setup_reply,
    encode_start_request,
    encode_text_message,
    lookup_types,
)

pytestmark = pytest.mark.unit

h = bytes.fromhex

# --- golden vectors (docs/protocols.md §2.2, the ur-rtde capture; sizes counted by hand) -------------

V_REQUEST = h("0005 56 0002")
V_REPLY_OK = h("0004 56 01")
V_REPLY_REJECTED = h("0004 56 00")
v_REQUEST = h("0003 76")
v_REPLY_5_23 = h("0013 76 00000005 00000017 00000000 00000000")
O_REQUEST_500 = h("0024 4f 407f400000000000") + b"timestamp,actual_TCP_pose"
O_REQUEST_125 = h("0024 4f 405f400000000000") + b"timestamp,actual_TCP_pose"
O_REPLY = h("0013 4f 01") + b"DOUBLE,VECTOR6D"
O_REPLY_NOT_FOUND = h("0014 4f 00") + b"DOUBLE,NOT_FOUND"  # 3 + 1 + 16 = 20
I_REQUEST = h("001a 49") + b"input_double_register_0"  # 3 + 23 = 26
I_REPLY = h("000a 49 02") + b"DOUBLE"
I_REPLY_IN_USE = h("000a 49 00") + b"IN_USE"
S_REQUEST, S_REPLY_OK, S_REPLY_REFUSED = h("0003 53"), h("0004 53 01"), h("0004 53 00")
P_REQUEST, P_REPLY_OK = h("0003 50"), h("0004 50 01")
M_WARNING = h("000c 4d 02 6869 04 52544445 02")  # "hi", source "RTDE", level 2 (WARNING)
# U for recipe 1 = (timestamp, actual_TCP_pose): 1.5 s, pose (1, 2, 3, -1, 0.5, 0)
U_POSE = h(
    "003c 55 01 3ff8000000000000"
    "3ff0000000000000 4000000000000000 4008000000000000 bff0000000000000 3fe0000000000000 0000000000000000"
)
# U with one field of every remaining type, recipe id 7
EVERY_TYPE = (
    ("flag", "BOOL"),
    ("byte", "UINT8"),
    ("word", "UINT32"),
    ("bits", "UINT64"),
    ("mode", "INT32"),
    ("acc", "VECTOR3D"),
    ("modes", "VECTOR6INT32"),
    ("counts", "VECTOR6UINT32"),
)
U_EVERY_TYPE = h(
    "005e 55 07"  # 3 + 1 + (1 + 1 + 4 + 8 + 4 + 24 + 24 + 24) = 94
    "01 c8 deadbeef 0000010000000005 fffffffe"
    "3ff0000000000000 c000000000000000 3fd0000000000000"
    "ffffffff 00000000 00000001 00000002 00000003 80000000"
    "00000000 00000001 00000002 00000003 00000004 ffffffff"
)
EVERY_TYPE_VALUES = {
    "flag": True,
    "byte": 200,
    "word": 0xDEADBEEF,
    "bits": 2**40 + 5,
    "mode": -2,
    "acc": (1.0, -2.0, 0.25),
    "modes": (-1, 0, 1, 2, 3, -(2**31)),
    "counts": (0, 1, 2, 3, 4, 2**32 - 1),
}


def test_golden_handshake_requests():
    assert encode_protocol_version_request() == V_REQUEST
    assert encode_controller_version_request() == v_REQUEST
    assert encode_setup_outputs_request(500.0, ["timestamp", "actual_TCP_pose"]) == O_REQUEST_500
    assert encode_setup_outputs_request(125.0, ["timestamp", "actual_TCP_pose"]) == O_REQUEST_125
    assert encode_setup_inputs_request(["input_double_register_0"]) == I_REQUEST
    assert encode_start_request() == S_REQUEST
    assert encode_pause_request() == P_REQUEST


def test_golden_replies_encode():
    assert encode_accepted(PackageType.REQUEST_PROTOCOL_VERSION, True) == V_REPLY_OK
    assert encode_accepted(PackageType.REQUEST_PROTOCOL_VERSION, False) == V_REPLY_REJECTED
    assert encode_controller_version(ControllerVersion(5, 23, 0, 0)) == v_REPLY_5_23
    outputs = PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS
    assert encode_setup_reply(outputs, 1, ["DOUBLE", "VECTOR6D"]) == O_REPLY
    assert encode_setup_reply(outputs, 0, ["DOUBLE", "NOT_FOUND"]) == O_REPLY_NOT_FOUND
    assert encode_setup_reply(PackageType.CONTROL_PACKAGE_SETUP_INPUTS, 2, ["DOUBLE"]) == I_REPLY
    assert encode_setup_reply(PackageType.CONTROL_PACKAGE_SETUP_INPUTS, 0, ["IN_USE"]) == I_REPLY_IN_USE
    assert encode_accepted(PackageType.CONTROL_PACKAGE_START, True) == S_REPLY_OK
    assert encode_accepted(PackageType.CONTROL_PACKAGE_START, False) == S_REPLY_REFUSED
    assert encode_accepted(PackageType.CONTROL_PACKAGE_PAUSE, True) == P_REPLY_OK
    assert encode_text_message(TextMessage("hi", "RTDE", MessageLevel.WARNING)) == M_WARNING


def _one(raw: bytes) -> Package:
    (package,) = PackageFramer().feed(raw)
    assert len(raw) == struct.unpack(">H", raw[:2])[0]  # the golden size field counts the header
    return package


def test_golden_decode_every_control_package():
    assert decode_protocol_version_request(_one(V_REQUEST).payload) == 2
    assert decode_accepted(_one(V_REPLY_OK).payload, ord("V")) is True
    assert decode_accepted(_one(V_REPLY_REJECTED).payload, ord("V")) is False
    assert decode_controller_version(_one(v_REPLY_5_23).payload) == ControllerVersion(5, 23, 0, 0)
    assert decode_setup_outputs_request(_one(O_REQUEST_125).payload) == (125.0, ("timestamp", "actual_TCP_pose"))
    assert decode_setup_reply(_one(O_REPLY).payload, ord("O")) == (1, ("DOUBLE", "VECTOR6D"))
    assert decode_setup_reply(_one(O_REPLY_NOT_FOUND).payload, ord("O")) == (0, ("DOUBLE", "NOT_FOUND"))
    assert decode_setup_inputs_request(_one(I_REQUEST).payload) == ("input_double_register_0",)
    assert decode_setup_reply(_one(I_REPLY_IN_USE).payload, ord("I")) == (0, ("IN_USE",))
    assert decode_accepted(_one(S_REPLY_REFUSED).payload, ord("S")) is False
    assert decode_accepted(_one(P_REPLY_OK).payload, ord("P")) is True
    assert decode_text_message(_one(M_WARNING).payload) == TextMessage("hi", "RTDE", MessageLevel.WARNING)
    assert [_one(raw).type for raw in (S_REQUEST, P_REQUEST, v_REQUEST)] == [ord("S"), ord("P"), ord("v")]


def test_ur_rtde_trailing_comma_is_accepted():
    payload = h("407f400000000000") + b"timestamp,actual_TCP_pose,"
    assert decode_setup_outputs_request(payload) == (500.0, ("timestamp", "actual_TCP_pose"))


def test_golden_data_package_pose():
    recipe = Recipe(1, ("timestamp", "actual_TCP_pose"), ("DOUBLE", "VECTOR6D"))
    values = {"timestamp": 1.5, "actual_TCP_pose": (1.0, 2.0, 3.0, -1.0, 0.5, 0.0)}
    assert recipe.encode_data_package(values) == U_POSE
    assert recipe.unpack(_one(U_POSE).payload) == values
    block = recipe.unpack_block([_one(U_POSE).payload] * 2)
    np.testing.assert_array_equal(block["actual_TCP_pose"], [values["actual_TCP_pose"]] * 2)
    assert block["actual_TCP_pose"].dtype == np.float64 and block["actual_TCP_pose"].dtype.isnative


def test_golden_data_package_every_type():
    names, types = zip(*EVERY_TYPE, strict=True)
    recipe = Recipe(7, names, types)
    assert recipe.encode_data_package(EVERY_TYPE_VALUES) == U_EVERY_TYPE
    assert recipe.unpack(_one(U_EVERY_TYPE).payload) == EVERY_TYPE_VALUES
    block = recipe.unpack_block([_one(U_EVERY_TYPE).payload])
    assert block["bits"][0] == 2**40 + 5 and block["mode"][0] == -2 and block["flag"][0]
    np.testing.assert_array_equal(block["modes"][0], EVERY_TYPE_VALUES["modes"])
    np.testing.assert_array_equal(block["counts"][0], EVERY_TYPE_VALUES["counts"])
    assert recipe.offset("bits") == 1 + 1 + 1 + 4


def test_variable_table_types_that_shift_everything_when_wrong():
    """The types ur-rtde decodes with (docs/protocols.md §2.4, §2.9, §5)."""
    expected = {
        "timestamp": "DOUBLE",
        "actual_TCP_pose": "VECTOR6D",
        "actual_digital_input_bits": "UINT64",
        "actual_digital_output_bits": "UINT64",
        "runtime_state": "UINT32",
        "robot_status_bits": "UINT32",
        "safety_status_bits": "UINT32",
        "robot_mode": "INT32",
        "safety_mode": "INT32",
        "joint_mode": "VECTOR6INT32",
        "actual_tool_accelerometer": "VECTOR3D",
        "payload_cog": "VECTOR3D",
        "payload": "DOUBLE",
        "output_int_register_2": "INT32",
        "output_double_register_19": "DOUBLE",
    }
    assert {n: OUTPUT_VARIABLES[n] for n in expected} == expected
    assert INPUT_VARIABLES["input_double_register_47"] == "DOUBLE"
    assert INPUT_VARIABLES["input_int_register_0"] == "INT32"
    assert INPUT_VARIABLES["input_bit_registers0_to_31"] == "UINT32"
    assert "input_double_register_48" not in INPUT_VARIABLES
    assert lookup_types(["timestamp", "bogus", "robot_mode"], OUTPUT_VARIABLES, ["robot_mode"]) == (
        "DOUBLE",
        "NOT_FOUND",
        "NOT_FOUND",
    )


def test_recipe_sizes_match_the_measured_peer_packages():
    assert Recipe.from_table(1, FLEXSERVE_OUTPUTS, OUTPUT_VARIABLES).payload_size + 3 == 312
    assert len(UR_RTDE_DEFAULT_OUTPUTS_5_23) == 59
    assert Recipe.from_table(1, UR_RTDE_DEFAULT_OUTPUTS_5_23, OUTPUT_VARIABLES).payload_size + 3 == 1228
    assert len("".join(n + "," for n in UR_RTDE_DEFAULT_OUTPUTS_5_23)) == 1130


def test_recipe_from_table_names_unknown_variables():
    with pytest.raises(RTDEVariableNotFound) as error:
        Recipe.from_table(1, ["timestamp", "no_such_thing", "actual_TCP_speed", "nope"], OUTPUT_VARIABLES)
    assert error.value.names == ("no_such_thing", "nope")
    assert "no_such_thing" in str(error.value)


@pytest.mark.parametrize("frequency", [0.0, 0.5, 500.000001, 501.0, 1000.0, math.nan, -1.0])
def test_frequency_outside_1_to_500_is_refused(frequency):
    with pytest.raises(RTDEFrequencyError, match="frequency"):
        encode_setup_outputs_request(frequency, ["timestamp"])


@pytest.mark.parametrize(
    ("decode", "payload", "field"),
    [
        (lambda p: decode_accepted(p, ord("V")), b"", "accepted"),
        (lambda p: decode_accepted(p, ord("S")), b"\x01\x01", "accepted"),
        (decode_controller_version, b"\x00" * 12, "major/minor"),
        (decode_protocol_version_request, b"\x02", "protocol_version"),
        (decode_setup_outputs_request, b"\x40\x7f", "output_frequency"),
        (lambda p: decode_setup_reply(p, ord("O")), b"", "recipe_id"),
        (decode_text_message, h("05 6869"), "M message"),
        (decode_text_message, h("02 6869 00 09"), "M level"),
        (decode_text_message, h("02 6869 00 02 ff"), "M message"),
    ],
)
def test_malformed_payloads_name_the_field(decode, payload, field):
    with pytest.raises(RTDEMalformedPackage, match=field):
        decode(payload)


def test_data_payload_checks():
    recipe = Recipe(1, ("timestamp", "actual_TCP_pose"), ("DOUBLE", "VECTOR6D"))
    payload = _one(U_POSE).payload
    with pytest.raises(RTDEMalformedPackage, match="56 bytes, expected 57"):
        recipe.unpack(payload[:-1])
    with pytest.raises(RTDEMalformedPackage, match="recipe_id"):
        recipe.unpack(b"\x02" + payload[1:])
    with pytest.raises(ValueError, match="actual_TCP_pose"):
        recipe.pack({"timestamp": 0.0})
    with pytest.raises(RTDEMalformedPackage, match="unknown type"):
        Recipe(1, ("x",), ("NOT_FOUND",))


# --- framing --------------------------------------------------------------------------------------

GOLDEN_STREAM = [V_REPLY_OK, v_REPLY_5_23, O_REPLY, S_REPLY_OK, U_POSE, U_POSE, M_WARNING, U_EVERY_TYPE, P_REPLY_OK]


def test_framer_one_byte_fragments_and_whole_stream():
    stream = b"".join(GOLDEN_STREAM)
    expected = [_one(raw) for raw in GOLDEN_STREAM]
    framer = PackageFramer()
    one_by_one = [p for i in range(len(stream)) for p in framer.feed(stream[i : i + 1])]
    assert one_by_one == expected and framer.pending_bytes == 0
    assert PackageFramer().feed(stream) == expected


def test_framer_rejects_bad_headers_and_stays_failed():
    for raw in (h("0002 55"), h("0000 55"), h("0005 58 0000"), h("4000 55") + b"\0" * 10):
        framer = PackageFramer(max_package_size=4096)
        with pytest.raises(RTDEFramingError, match="bad package header"):
            framer.feed(V_REPLY_OK + raw)
        with pytest.raises(RTDEFramingError):
            framer.feed(V_REPLY_OK)


def test_framing_error_keeps_the_packages_before_the_bad_header():
    with pytest.raises(RTDEFramingError) as error:
        PackageFramer().feed(V_REPLY_OK + U_POSE + h("0001 55"))
    assert error.value.packages == (_one(V_REPLY_OK), _one(U_POSE))


_PACKAGE_TYPE_VALUES = [int(t) for t in PackageType]
packages = st.lists(
    st.builds(Package, st.sampled_from(_PACKAGE_TYPE_VALUES), st.binary(max_size=300)), min_size=1, max_size=12
)


def _wire(items: list[Package]) -> bytes:
    return b"".join(struct.pack(">HB", 3 + len(p.payload), p.type) + p.payload for p in items)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items=packages, cuts=st.lists(st.integers(min_value=0, max_value=4000), max_size=20))
def test_fuzz_any_fragmentation_gives_back_the_packages(items, cuts):
    stream = _wire(items)
    points = sorted({c % (len(stream) + 1) for c in cuts} | {0, len(stream)})
    framer = PackageFramer()
    out = [p for a, b in zip(points, points[1:], strict=False) for p in framer.feed(stream[a:b])]
    assert out == items
    assert framer.pending_bytes == 0


@settings(max_examples=100, deadline=None)
@given(items=packages, cut=st.integers(min_value=1))
def test_fuzz_truncated_last_package_stays_pending(items, cut):
    last = _wire(items[-1:])
    keep = cut % len(last)  # 0 .. len-1 bytes of the last package arrive
    framer = PackageFramer()
    assert framer.feed(_wire(items[:-1]) + last[:keep]) == items[:-1]
    assert framer.pending_bytes == keep


@settings(max_examples=100, deadline=None)
@given(items=packages, size=st.integers(min_value=1025, max_value=0xFFFF))
def test_fuzz_oversized_package_is_rejected(items, size):
    framer = PackageFramer(max_package_size=1024)
    small = [p for p in items if len(p.payload) <= 1021]
    with pytest.raises(RTDEFramingError, match=f"size={size}"):
        framer.feed(_wire(small) + struct.pack(">HB", size, ord("U")) + b"\0" * 8)


@settings(max_examples=200, deadline=None)
@given(garbage=st.binary(min_size=1, max_size=600), chunk=st.integers(min_value=1, max_value=64))
def test_fuzz_garbage_never_raises_anything_but_framing_errors(garbage, chunk):
    framer = PackageFramer(max_package_size=512)
    out: list[Package] = []
    try:
        for i in range(0, len(garbage), chunk):
            out += framer.feed(garbage[i : i + chunk])
    except RTDEFramingError:
        pass
    consumed = sum(3 + len(p.payload) for p in out)
    assert garbage[:consumed] == _wire(out)  # whatever was accepted is a valid prefix
    assert all(p.type in _PACKAGE_TYPE_VALUES and len(p.payload) <= 509 for p in out)


_TYPE_VALUES = {
    "BOOL": st.booleans(),
    "UINT8": st.integers(0, 255),
    "UINT32": st.integers(0, 2**32 - 1),
    "UINT64": st.integers(0, 2**64 - 1),
    "INT32": st.integers(-(2**31), 2**31 - 1),
    "DOUBLE": st.floats(allow_nan=False),
    "VECTOR3D": st.tuples(*[st.floats(allow_nan=False)] * 3),
    "VECTOR6D": st.tuples(*[st.floats(allow_nan=False)] * 6),
    "VECTOR6INT32": st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 6),
    "VECTOR6UINT32": st.tuples(*[st.integers(0, 2**32 - 1)] * 6),
}


@st.composite
def recipes_and_values(draw):
    types = draw(st.lists(st.sampled_from(sorted(_TYPE_VALUES)), min_size=1, max_size=8))
    names = tuple(f"v{i}" for i in range(len(types)))
    values = {n: draw(_TYPE_VALUES[t]) for n, t in zip(names, types, strict=True)}
    return Recipe(draw(st.integers(1, 255)), names, tuple(types)), values


@settings(max_examples=100, deadline=None)
@given(recipe_values=recipes_and_values())
def test_fuzz_recipe_roundtrip_scalar_and_block(recipe_values):
    recipe, values = recipe_values
    (package,) = PackageFramer().feed(recipe.encode_data_package(values))
    assert recipe.unpack(package.payload) == values
    block = recipe.unpack_block([package.payload, package.payload])
    for name, value in values.items():
        np.testing.assert_array_equal(block[name][1], np.asarray(value))
