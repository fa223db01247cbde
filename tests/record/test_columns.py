"""Many binary messages decoded at once (record/columns.py) give what decoding each one gives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flexserve.bus.schema import RobotState, WrenchBatch, decode, encode
from flexserve.record.columns import binary_columns
from factories import robot_state, wrench_batch

pytestmark = pytest.mark.unit


def _newer_minor(payload: bytes) -> bytes:
    """The same message as a newer minor version writes it (magic, major, minor, ...): not plain."""
    return payload[:5] + bytes([payload[5] + 1]) + payload[6:]


def test_grouped_decoding_equals_decoding_each_message_in_order() -> None:
    batches = [wrench_batch(k, n) for k, n in enumerate([16, 15, 16, 17, 15, 16, 16])]
    batches[3] = dataclasses.replace(batches[3], robot_id="cell-two")  # another header length
    payloads = [encode(b) for b in batches]
    payloads[5] = _newer_minor(payloads[5])  # taken by the full decoder
    columns, counts = binary_columns(payloads, WrenchBatch)
    messages = [decode(p, WrenchBatch) for p in payloads]
    assert counts.tolist() == [m.n_samples for m in messages]
    for name, _dtype, _row in WrenchBatch.BINARY_LAYOUT:
        expected = np.concatenate([getattr(m, name) for m in messages])
        assert columns[name].dtype == expected.dtype and columns[name].shape == expected.shape
        np.testing.assert_array_equal(columns[name], expected)
    assert columns["robot_id"].tolist() == [m.robot_id for m in messages]
    assert columns["stamp_ns"].tolist() == [m.stamp_ns for m in messages]


def test_robot_states_and_no_messages() -> None:
    payloads = [encode(robot_state(k)) for k in range(5)]
    columns, counts = binary_columns(payloads, RobotState)
    np.testing.assert_array_equal(columns["tcp_pose_base"], np.concatenate([robot_state(k).tcp_pose_base for k in range(5)]))
    assert counts.tolist() == [1] * 5
    empty, no_counts = binary_columns([], WrenchBatch)
    assert empty["wrench_sensor"].shape == (0, 6) and len(no_counts) == 0


def test_messages_of_several_layouts_read_at_once_equal_decoding_each() -> None:
    """Every payload plain: the grouped numpy path (by n and header length), in message order."""
    batches = [wrench_batch(k, n) for k, n in enumerate([16, 15, 16, 17, 1, 15, 16])]
    batches[3] = dataclasses.replace(batches[3], robot_id="cell-two")
    payloads = [encode(b) for b in batches]
    columns, counts = binary_columns(payloads, WrenchBatch)
    assert counts.tolist() == [b.n_samples for b in batches]
    for name, _dtype, _row in WrenchBatch.BINARY_LAYOUT:
        expected = np.concatenate([getattr(b, name) for b in batches])
        assert columns[name].dtype == expected.dtype
        np.testing.assert_array_equal(columns[name], expected)
    assert columns["robot_id"].tolist() == [b.robot_id for b in batches]
    assert columns["stamp_ns"].tolist() == [b.stamp_ns for b in batches]
