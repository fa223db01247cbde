"""The register protocol (bytes through the real RTDE input recipe), the executor (start edge, ramps,
watchdog, re-arm), its limits under any register stream, and the URScript program's agreement with both."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexserve.control.registers import (
    RegisterLayout,
    RegisterWriter,
    decode_registers,
    encode_registers,
    next_counter,
)
from flexserve.devices.rtde_protocol import INPUT_VARIABLES, Recipe
from flexserve.sim.register_executor import ExecutorConfig, RegisterExecutor

pytestmark = pytest.mark.unit

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "urscript" / "flexserve_speedl.script"
TWIST = np.array([0.01, -0.02, 0.005, 0.1, 0.0, -0.05])


def test_names_and_wire_bytes_through_the_input_recipe() -> None:
    layout = RegisterLayout()
    assert layout.input_variables == (
        *(f"input_double_register_{i}" for i in range(24, 30)), "input_int_register_24", "input_int_register_25",
    )
    recipe = Recipe.from_table(3, layout.input_variables, INPUT_VARIABLES)
    assert recipe.types == ("DOUBLE",) * 6 + ("INT32",) * 2
    values = encode_registers(TWIST, 41, True)
    payload = recipe.pack(values)
    assert payload == struct.pack(">B6d2i", 3, *TWIST, 41, 1)  # big-endian, recipe id first
    decoded = decode_registers(recipe.unpack(payload))
    np.testing.assert_array_equal(decoded.twist, TWIST)
    assert decoded.counter == 41 and decoded.enable


def test_encode_refuses_bad_values_and_the_counter_wraps() -> None:
    with pytest.raises(ValueError, match="twist"):
        encode_registers(np.array([np.nan, 0, 0, 0, 0, 0]), 1, True)
    with pytest.raises(ValueError, match="counter"):
        encode_registers(TWIST, 2**31, True)
    assert next_counter(2**31 - 1) == 0
    assert decode_registers({}).enable is False  # power-on registers: stand still
    assert np.isnan(decode_registers({"input_double_register_24": "x"}).twist[0])


def test_writer_advances_the_counter_and_starts_disabled() -> None:
    writer = RegisterWriter(first_counter=2**31 - 1)
    first, second = writer.registers(TWIST, True), writer.registers(TWIST, True)
    assert (first["input_int_register_24"], second["input_int_register_24"]) == (0, 1)
    assert (first["input_int_register_25"], second["input_int_register_25"]) == (0, 1)


def run(executor: RegisterExecutor, writer: RegisterWriter | None, cycles: int, twist=TWIST, enable=True, registers=None):
    """Tick ``cycles`` times; the writer (None: nobody writes) sends one command per cycle."""
    registers = {} if registers is None else registers
    outputs = []
    for _ in range(cycles):
        if writer is not None:
            registers.update(writer.registers(np.asarray(twist, float), enable))
        outputs.append(executor.tick(registers))
    return outputs, registers


def test_a_stale_enable_never_starts() -> None:
    executor = RegisterExecutor()
    stale = encode_registers(TWIST, 7, True)  # left by an earlier client
    outputs = [executor.tick(stale) for _ in range(5)]
    stale["input_int_register_24"] = 8  # even a changing counter needs enable seen at 0 first
    outputs.append(executor.tick(stale))
    assert not any(o.running for o in outputs) and np.all(outputs[-1].twist == 0)


def test_ramps_with_the_acceleration_limit_and_clips_the_speed() -> None:
    config = ExecutorConfig()
    executor = RegisterExecutor(config)
    fast = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 1.0])  # beyond both speed limits
    outputs, _ = run(executor, RegisterWriter(), 200, twist=fast)
    speeds = np.array([o.twist[0] for o in outputs])
    assert not outputs[0].running and outputs[1].running  # the first command carries enable = 0
    np.testing.assert_allclose(np.diff(speeds[1:30]), config.acceleration_m_s2 / config.rate_hz)
    assert speeds[-1] == pytest.approx(config.max_speed_m_s)
    assert outputs[-1].twist[5] == pytest.approx(config.max_angular_speed_rad_s)


def test_watchdog_trips_decelerates_and_stays_latched_until_re_armed() -> None:
    config = ExecutorConfig(watchdog_cycles=50)
    executor = RegisterExecutor(config)
    writer = RegisterWriter()
    _, registers = run(executor, writer, 100)  # running at TWIST
    np.testing.assert_allclose(executor.twist, TWIST)
    silent, _ = run(executor, None, 80, registers=registers)  # the daemon stops writing
    running = [o.running for o in silent]
    assert all(running[:50]) and not any(running[50:])
    assert "watchdog" in silent[50].reason and executor.trips == 1
    linear = np.array([np.linalg.norm(o.twist[:3]) for o in silent])
    np.testing.assert_allclose(np.diff(linear[49:52]), -config.stop_deceleration_m_s2 / config.rate_hz, rtol=1e-9)
    assert np.all(silent[-1].twist == 0)
    resumed, _ = run(executor, writer, 20, registers=registers)  # counter moves again, enable still 1
    assert not any(o.running for o in resumed) and np.all(resumed[-1].twist == 0)
    rearmed, _ = run(executor, RegisterWriter(first_counter=writer.counter), 5, registers=registers)  # 0 then 1
    assert rearmed[-1].running


def test_disable_stops_and_a_new_edge_restarts() -> None:
    executor = RegisterExecutor()
    writer = RegisterWriter()
    _, registers = run(executor, writer, 50)
    stopping, _ = run(executor, writer, 50, enable=False, registers=registers)
    assert stopping[0].reason == "disabled" and np.all(stopping[-1].twist == 0)
    again, _ = run(executor, writer, 3, registers=registers)
    assert again[0].running


def test_non_finite_register_trips() -> None:
    executor = RegisterExecutor()
    _, registers = run(executor, RegisterWriter(), 10)
    registers["input_double_register_26"] = float("nan")
    registers["input_int_register_24"] += 1
    output = executor.tick(registers)
    assert not output.running and "non-finite" in output.reason and np.all(np.isfinite(output.twist))


@settings(max_examples=40, deadline=None)
@given(stream=st.lists(st.tuples(
    st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), st.booleans(), st.sampled_from([0, 1, 1, 1, 2]),
), min_size=5, max_size=150))
def test_executed_twist_never_leaves_the_limits(stream) -> None:
    config = ExecutorConfig()
    executor = RegisterExecutor(config)
    registers: dict = {}
    counter, previous = 0, np.zeros(6)
    dt = 1.0 / config.rate_hz
    step_v = max(config.acceleration_m_s2, config.stop_deceleration_m_s2) * dt
    step_w = max(config.angular_acceleration_rad_s2, config.stop_angular_deceleration_rad_s2) * dt
    for twist, write, enable in stream:
        if write:
            counter = next_counter(counter)
            registers.update(encode_registers(np.array(twist), counter, enable == 1))
            registers["input_int_register_25"] = enable
        twist_out = executor.tick(registers).twist
        assert np.linalg.norm(twist_out[:3]) <= config.max_speed_m_s * (1 + 1e-9)
        assert np.linalg.norm(twist_out[3:]) <= config.max_angular_speed_rad_s * (1 + 1e-9)
        assert np.linalg.norm(twist_out[:3] - previous[:3]) <= step_v * (1 + 1e-9)
        assert np.linalg.norm(twist_out[3:] - previous[3:]) <= step_w * (1 + 1e-9)
        previous = twist_out


# --- the URScript program ----------------------------------------------------------------------------


def _constant(text: str, name: str) -> float:
    match = re.search(rf"^\s*{name}\s*=\s*([0-9.]+)", text, re.MULTILINE)
    assert match, f"{name} not set in the script"
    return float(match.group(1))


def test_urscript_uses_the_same_registers_and_limits() -> None:
    text = SCRIPT.read_text()
    layout, config = RegisterLayout(), ExecutorConfig()
    assert _constant(text, "TWIST_REGISTER") == layout.double_offset
    assert _constant(text, "COUNTER_REGISTER") == layout.int_offset
    assert _constant(text, "ENABLE_REGISTER") == layout.int_offset + 1
    for name, value in [("MAX_SPEED", config.max_speed_m_s), ("MAX_ANGULAR_SPEED", config.max_angular_speed_rad_s),
                        ("ACCEL", config.acceleration_m_s2), ("ANGULAR_ACCEL", config.angular_acceleration_rad_s2),
                        ("STOP_DECEL", config.stop_deceleration_m_s2),
                        ("STOP_ANGULAR_DECEL", config.stop_angular_deceleration_rad_s2),
                        ("WATCHDOG_CYCLES", config.watchdog_cycles), ("CYCLE", 1.0 / config.rate_hz)]:
        assert _constant(text, name) == pytest.approx(value), name
    for call in ("read_input_float_register(", "read_input_integer_register(", "speedl(", "stopl(", "sync()"):
        assert call in text


def test_urscript_blocks_are_balanced() -> None:
    """Every def / while / if opens a block that one `end` closes (elif / else continue it)."""
    depth = 0
    code = [line.split("#", 1)[0].strip() for line in SCRIPT.read_text().splitlines()]
    for line in code:
        if re.match(r"^(def|while|if|thread)\b.*:$", line):
            depth += 1
        elif line == "end":
            depth -= 1
            assert depth >= 0
    assert depth == 0
    assert code[-1] == "flexserve_speedl()"  # the program calls its main function
