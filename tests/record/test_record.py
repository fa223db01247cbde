"""The recorder: drops counted from rdt_sequence, malformed payloads counted and kept out, config stored."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest
from factories import robot_state, wrench_batch

from flexserve.bus.client import Bus
from flexserve.bus.schema import ConfigSnapshot, RobotState, WrenchBatch, encode
from flexserve.record.mcap_io import Recording, RecordingWriter
from flexserve.record.record import Recorder, RecorderCounts

pytestmark = pytest.mark.live


def test_drops_are_the_missing_rdt_sequence_numbers_and_a_restart_is_none() -> None:
    counts = RecorderCounts()
    stamps = np.arange(10, dtype=np.int64)
    counts.add_wrench(stamps[:5], np.array([1, 2, 3, 4, 5], np.uint32))
    counts.add_wrench(stamps[:3], np.array([9, 10, 12], np.uint32))  # 6, 7, 8 and 11 missing
    counts.add_wrench(stamps[:2], np.array([1, 2], np.uint32))  # a new RDT stream request
    assert (counts.gaps.missing, counts.gaps.restarts, counts.wrench_samples) == (4, 1, 10)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_malformed_and_foreign_payloads_are_counted_and_not_stored(tmp_path: Path) -> None:
    port = free_port()
    path = tmp_path / "rec.mcap"
    snapshot = {"robot": {"id": "ur5e"}}
    with Bus({"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}) as daemon, \
         Bus({"connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}) as bus:
        daemon.serve("ur5e", "config", lambda _payload: ConfigSnapshot(robot_id="ur5e", stamp_ns=1, config=snapshot))
        writer = RecordingWriter(path, robot_id="ur5e", source="test", samples=False)
        recorder = Recorder(bus, writer, "ur5e")
        try:
            time.sleep(0.5)  # the recorder's subscriptions reach the publishing session
            raw = daemon.session.declare_publisher("flexserve/ur5e/wrench/raw")
            good = [wrench_batch(k) for k in range(3)]
            raw.put(encode(good[0]))
            raw.put(b"FXSB\x01\x00\x01\x04garbage")  # a binary header that lies about its length
            raw.put(encode(good[1]))
            other = encode(wrench_batch(7)).replace(b"ur5e", b"ur5f", 1)  # another robot's batch on this key
            raw.put(other)
            raw.put(encode(good[2]))
            daemon.session.put("flexserve/ur5e/robot/state", encode(robot_state(0)))
            daemon.session.put("flexserve/ur5e/robot/state", b'{"message_type": "RobotState", "schema_version": "2.0"}')
            deadline = time.monotonic() + 10.0
            while (sum(recorder.counts.messages.values()) < 4 or not recorder.config_written) and time.monotonic() < deadline:
                recorder.poll()
                time.sleep(0.02)
            raw.undeclare()
        finally:
            recorder.close()
            writer.close(recorder.counts.summary())
    assert recorder.counts.malformed == 3
    assert "RobotState" in recorder.counts.last_error or "WrenchBatch" in recorder.counts.last_error
    recording = Recording(path)
    assert [m.decode() for m in recording.messages({WrenchBatch})] == good
    assert [m.decode() for m in recording.messages({RobotState})] == [robot_state(0)]
    assert recording.config_json() == snapshot
    summary = recording.metadata["flexserve.summary"]
    assert (summary["malformed"], summary["drops"], summary["wrench_samples"]) == ("3", "0", "48")


def test_ros2_topics_are_recorded_as_ros2msg_cdr_channels(tmp_path: Path) -> None:
    """--ros2: the node is found by its liveliness tokens; its topics land on ros2msg/cdr channels with rosbag2's QoS."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    from flexserve.bus.schema import Status
    from flexserve.core.step import EstimationStep, StepConfig
    from flexserve.ros2.config import Ros2Config
    from flexserve.ros2.node import Ros2Node

    port = free_port()
    path = tmp_path / "ros2.mcap"
    with Bus({"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}) as daemon, \
         Bus({"connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}) as bus:
        daemon.serve("ur5e", "config", lambda _payload: ConfigSnapshot(robot_id="ur5e", stamp_ns=1, config={}))
        node = Ros2Node(daemon.session, Ros2Config(enabled=True), "ur5e", EstimationStep(StepConfig()), lambda n: (True, n))
        writer = RecordingWriter(path, robot_id="ur5e", source="test", samples=False)
        recorder = Recorder(bus, writer, "ur5e", ros2=True)
        try:
            deadline = time.monotonic() + 15.0
            while not (recorder.counts.messages.get("ros2:/diagnostics") and recorder.counts.messages.get("ros2:/tf_static")) \
                    and time.monotonic() < deadline:
                node.publish_status(Status(robot_id="ur5e", stamp_ns=time.time_ns()))
                recorder.poll()
                time.sleep(0.1)
        finally:
            recorder.close()
            writer.close()
            node.close()
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert "/diagnostics" in channels
        diagnostics = channels["/diagnostics"]
        schema = summary.schemas[diagnostics.schema_id]
        assert (diagnostics.message_encoding, schema.encoding, schema.name) == ("cdr", "ros2msg", "diagnostic_msgs/msg/DiagnosticArray")
        assert "depth: 10" in diagnostics.metadata["offered_qos_profiles"]
        assert "durability: 1" in channels["/tf_static"].metadata["offered_qos_profiles"]  # transient local
        messages = [m for _s, c, m in reader.iter_messages(topics=["/diagnostics"])]
        static = [m for _s, c, m in reader.iter_messages(topics=["/tf_static"])]  # published before the recorder came
    store = get_typestore(Stores.ROS2_KILTED)
    decoded = store.deserialize_cdr(messages[0].data, "diagnostic_msgs/msg/DiagnosticArray")
    assert decoded.status[0].hardware_id == "ur5e"
    assert len(store.deserialize_cdr(static[0].data, "tf2_msgs/msg/TFMessage").transforms) == 2
    assert Recording(path).message_types == set()  # replay ignores the ROS 2 channels
