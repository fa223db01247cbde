"""The plant process's block message round-trips every field exactly, and says what is wrong with bytes that are not one."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from flexserve.sim import block_wire
from flexserve.sim.block_wire import BlockEncoder, PlantProgress, decode, encode_failure
from flexserve.sim.plant import Plant, PlantBlock, PlantConfig

pytestmark = pytest.mark.unit

PROGRESS = PlantProgress(12345.678901, 2**40 + 3, 0.0041, -1.5e-4, 7, 2, 1)


def assert_blocks_equal(a: PlantBlock, b: PlantBlock) -> None:
    for field in fields(PlantBlock):
        x, y = getattr(a, field.name), getattr(b, field.name)
        assert x.shape == y.shape and x.dtype == y.dtype, field.name
        # bit for bit: NaN payloads, signed zeros and all 32 status bits included
        assert x.tobytes() == np.ascontiguousarray(y).tobytes(), field.name


def test_a_plant_block_round_trips_bit_for_bit() -> None:
    plant = Plant("membrane", PlantConfig())
    block = plant.step(32)
    block = replace(
        block,
        status=np.arange(32, dtype=np.uint32) * np.uint32(0x0800_0001) | np.uint32(0xC000_0000),
        in_contact=np.arange(32) % 3 == 0,
        penetration_m=np.where(np.arange(32) % 2 == 0, np.nan, -0.0),
    )
    encoder = BlockEncoder(32, plant.model.n_dof)
    decoded, progress = decode(bytes(encoder.encode(block, PROGRESS)))  # type: ignore[misc]
    assert progress == PROGRESS
    assert_blocks_equal(block, decoded)
    assert not decoded.wrench_sensor.flags.writeable  # views of the message: the truth is not edited


def test_the_encoder_reuses_its_buffer_and_each_message_decodes_to_its_own_block() -> None:
    plant = Plant("free", PlantConfig())
    encoder = BlockEncoder(8, plant.model.n_dof)
    first, second = plant.step(8), plant.step(8)
    message = bytes(encoder.encode(first, PROGRESS))
    encoder.encode(second, PROGRESS)
    assert_blocks_equal(first, decode(message)[0])  # type: ignore[index]


def test_failure_text_round_trips() -> None:
    assert decode(encode_failure("Traceback: ValueError: ünïcode")) == "Traceback: ValueError: ünïcode"


def test_bytes_that_are_not_a_block_name_the_header_field() -> None:
    plant = Plant("free", PlantConfig())
    message = bytes(BlockEncoder(4, plant.model.n_dof).encode(plant.step(4), PROGRESS))
    with pytest.raises(ValueError, match="header"):
        decode(message[:10])
    with pytest.raises(ValueError, match="kind"):
        decode(b"JUNK" + message[4:])
    with pytest.raises(ValueError, match="n = 4 samples of n_dof"):
        decode(message[:-1])
    with pytest.raises(ValueError, match="n = 0"):
        decode(message[:4] + (0).to_bytes(4, "little") + message[8:])
    with pytest.raises(ValueError, match="n_dof"):
        decode(message[:8] + (0).to_bytes(4, "little") + message[12:])
    with pytest.raises(ValueError, match="the encoder's is 4"):
        BlockEncoder(4, plant.model.n_dof).encode(plant.step(5), PROGRESS)


def test_the_header_layout_is_the_documented_one() -> None:
    assert block_wire.HEADER.size == 72
    assert block_wire.record_dtype(20).itemsize % 8 == 0
