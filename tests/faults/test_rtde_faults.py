"""Issue: a non-finite or absurd controller value, or a recipe typed differently from the RTDE table,
must be counted and dropped with a clear note — never kill the reader thread or the daemon."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexserve.devices.rtde import RTDEClient, RTDEClientConfig
from flexserve.devices.rtde_protocol import (
    PackageFramer,
    Recipe,
    RTDEError,
    decode_setup_reply,
    decode_text_message,
)
from flexserve.testing import wait_for
from tests.fakes import POSE, ScriptedController, u_package

pytestmark = pytest.mark.live


def _client(controller: ScriptedController) -> RTDEClient:
    return RTDEClient(RTDEClientConfig(*controller.address, variables=("actual_TCP_pose",), silence_timeout_s=0.3))


@pytest.mark.parametrize("bad", [
    dict(timestamp=math.inf), dict(timestamp=math.nan), dict(timestamp=-1.0), dict(timestamp=1e300),
    dict(pose=(1e154, 0, 0, 0, 0, 0)), dict(pose=(0.5, 0.1, 0.3, math.nan, 0, 0)), dict(pose=(0, 0, 0, 0, 0, -math.inf)),
])
def test_a_bad_value_is_rejected_and_the_stream_goes_on(bad):
    good = lambda i: u_package(1, 1.0 + 0.002 * i, POSE)  # noqa: E731
    script = [good(i) for i in range(20)] + [u_package(1, bad.get("timestamp", 1.04), bad.get("pose", POSE))]
    script += [good(i) for i in range(21, 40)]  # then a clean stream after the reconnect

    controller = ScriptedController(script)
    try:
        with _client(controller) as client:
            wait_for(lambda: client.status().packets > 60, 3.0, "60 packages")
            rows = client.drain()
            status = client.status()
            assert client._thread.is_alive() and status.state == "streaming"
    finally:
        controller.close()
    assert status.rejected == 1  # counted (last_error then names the reconnect that followed the scripted burst)
    assert np.all(np.isfinite(rows.tcp_pose)) and np.all(np.isfinite(rows.timestamp_s))
    assert np.all(np.abs(rows.tcp_pose) < 10)


def test_a_recipe_typed_differently_names_the_variable_and_is_retried():
    controller = ScriptedController([u_package(1, 1.0)], types=b"DOUBLE,VECTOR3D")
    try:
        with _client(controller) as client:
            wait_for(lambda: controller.connections >= 2, 5.0, "a second connection")  # backs off and tries again
            status = client.status()
            assert client._thread.is_alive()
    finally:
        controller.close()
    assert status.packets == 0
    assert "actual_TCP_pose is VECTOR3D, expected VECTOR6D" in status.last_error


@pytest.mark.fuzz
@settings(max_examples=10_000, deadline=None)
@given(st.binary(max_size=120), st.sampled_from("OIVvSPMU"))
def test_fuzz_decoders_raise_only_rtde_errors(payload, kind):
    recipe = Recipe(1, ("timestamp", "actual_TCP_pose"), ("DOUBLE", "VECTOR6D"))
    for decode in (lambda: decode_setup_reply(payload, ord(kind)), lambda: decode_text_message(payload),
                   lambda: recipe.check_payload(payload), lambda: PackageFramer().feed(struct.pack(">HB", len(payload) + 3, ord(kind)) + payload)):
        try:
            decode()
        except RTDEError:
            pass
