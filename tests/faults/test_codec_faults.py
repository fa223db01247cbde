"""Issue: foreign bytes never crash a decoder: a corrupted binary Estimate is a SchemaError naming the problem."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexserve.bus.schema import SchemaError, decode, encode
from tests.bus.test_schema import estimate



@pytest.mark.fuzz
@settings(max_examples=10_000, deadline=None)
@given(st.integers(0, 400), st.binary(min_size=1, max_size=8))
def test_fuzz_a_corrupted_binary_estimate_is_a_schema_error(position, garbage):
    data = bytearray(encode(estimate(2)))
    data[position % len(data) : position % len(data) + len(garbage)] = garbage
    try:
        decode(bytes(data))
    except SchemaError:
        pass
