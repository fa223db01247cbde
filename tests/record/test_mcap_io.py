"""MCAP files: what goes in comes out, schemas describe the payloads, cut-off and foreign files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from factories import (
    killed_recording,
    EPOCH,
    ROBOT,
    estimate,
    every_message,
    robot_state,
    wrench_batch,
)
from mcap.writer import Writer

from flexserve.bus.schema import (
    SCHEMA_VERSION,
    ConfigSnapshot,
    Estimate,
    RobotState,
    SchemaError,
    WrenchBatch,
    encode,
    encode_json,
)
from flexserve.record.mcap_io import (
    RECORDING_METADATA,
    Recording,
    RecordingError,
    RecordingWriter,
)
from flexserve.record.schemas import json_schema, sample_json_schema
from flexserve.record.truth import PlantTruth

pytestmark = pytest.mark.live


def test_messages_metadata_and_sample_view_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    messages = every_message()
    config = {"robot": {"id": ROBOT}, "beam": {"length_m": 0.015}}
    with RecordingWriter(path, robot_id=ROBOT, source="test") as writer:
        writer.write_config(ConfigSnapshot(robot_id=ROBOT, stamp_ns=EPOCH, config=config))
        for i, msg in enumerate(messages):
            writer.write(msg, EPOCH + i)
        writer.close({"drops": 0})
    recording = Recording(path)
    assert not recording.truncated and recording.robot_id == ROBOT
    assert recording.config_json() == config
    assert recording.metadata[RECORDING_METADATA]["schema_version"] == SCHEMA_VERSION
    stored = list(recording.messages())
    assert [type(m.decode()) for m in stored] == [type(m) for m in messages]
    assert all(a.decode() == b for a, b in zip(stored, messages))
    assert [m.topic for m in stored][:2] == ["flexserve/ur5e/robot/state", "flexserve/ur5e/wrench/raw"]
    assert [m.log_time_ns for m in stored] == [EPOCH + i for i in range(len(messages))]

    # the per-sample view (what Foxglove plots) holds every sample of every batch, stamped with its own time
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        views = [(channel.topic, message.log_time, json.loads(message.data))
                 for _schema, channel, message in reader.iter_messages(topics=["flexserve/ur5e/wrench/raw/sample"])]
    batches = [m for m in messages if isinstance(m, WrenchBatch)]
    assert len(views) == sum(len(b.rdt_sequence) for b in batches)
    samples = {v[2]["rdt_sequence"]: v for v in views}
    for batch in batches:
        for i, sequence in enumerate(batch.rdt_sequence.tolist()):
            _topic, log_time, document = samples[sequence]
            assert log_time == batch.sample_stamp_ns[i]
            assert document["wrench_sensor"] == batch.wrench_sensor[i].tolist()  # exact: float repr round trip
            assert document["ft_sequence"] == sequence + 7


def test_generated_json_schemas_accept_the_bus_payloads_and_refuse_wrong_ones() -> None:
    from flexserve.record.schemas import sample_documents

    validators: dict = {}
    for msg in every_message()[:12] + every_message()[-2:]:
        cls = type(msg)
        schema = sample_json_schema(cls) if cls.FIXED_LAYOUT else json_schema(cls)
        validator = validators.setdefault(cls, jsonschema.Draft202012Validator(schema))
        documents = sample_documents(msg)[:3] if cls.FIXED_LAYOUT else [encode_json(msg)]
        for document in documents:
            validator.validate(json.loads(document))
    bad = json.loads(sample_documents(robot_state(0))[0])
    bad["tcp_pose_base"] = bad["tcp_pose_base"][:5]
    with pytest.raises(jsonschema.ValidationError):
        validators[RobotState].validate(bad)
    bad = json.loads(sample_documents(robot_state(0))[0])
    del bad["sample_stamp_ns"]
    with pytest.raises(jsonschema.ValidationError):
        validators[RobotState].validate(bad)
    assert {Estimate, WrenchBatch, PlantTruth, RobotState} <= set(validators)


def test_cut_off_file_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    path = tmp_path / "long.mcap"
    rng = np.random.default_rng(1)
    batches = [wrench_batch(k, rng=rng) for k in range(400)]
    with RecordingWriter(path, robot_id=ROBOT, source="test", samples=False, chunk_size_bytes=16_000) as writer:
        for k, batch in enumerate(batches):
            writer.write(batch, EPOCH + k)
    data = path.read_bytes()
    complete = Recording(path)
    assert complete.chunks > 20 and not complete.truncated
    for fraction in (0.13, 0.5, 0.77, 0.999):
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        recording = Recording(cut)
        got = [m.decode() for m in recording.messages()]
        assert recording.truncated and 0 < recording.chunks <= complete.chunks
        assert 0 < len(got) <= len(batches) and (len(got) < len(batches)) == (recording.chunks < complete.chunks)
        assert all(a == b for a, b in zip(got, batches))  # an exact prefix: nothing garbled, nothing skipped
        assert "cut off" in recording.describe()
    (tmp_path / "empty.mcap").write_bytes(data[:5])
    with pytest.raises(RecordingError, match="empty.mcap"):
        Recording(tmp_path / "empty.mcap")


def test_a_killed_recorder_leaves_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    killed_recording(path)
    recording = Recording(path)
    got = [m.decode() for m in recording.messages()]
    assert recording.truncated
    assert len(got) >= 200  # at most the last 50 ms (one flush interval) and the unflushed tail are lost
    assert [int(b.rdt_sequence[0]) for b in got] == [k * 16 + 1 for k in range(len(got))]


def test_a_file_from_a_newer_schema_major_is_refused_naming_the_version(tmp_path: Path) -> None:
    path = tmp_path / "future.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        writer.add_metadata(RECORDING_METADATA, {"schema_version": "3.0", "robot_id": ROBOT, "source": "flexserve 9"})
        writer.finish()
    with pytest.raises(RecordingError, match=r"future\.mcap.*schema 3\.0, newer than this reader's 2\.0"):
        Recording(path)

    # a newer-major message inside an otherwise readable file: decoding names message and version
    path = tmp_path / "mixed.mcap"
    payload = bytearray(encode(wrench_batch(0)))
    payload[4] = 3  # schema major of the binary header
    with RecordingWriter(path, robot_id=ROBOT, source="test", samples=False) as writer:
        writer.write_payload(WrenchBatch, bytes(payload), EPOCH, EPOCH)
    (stored,) = Recording(path).messages()
    with pytest.raises(SchemaError, match=r"WrenchBatch: schema version 3\.0 is newer than this decoder's 2\.0"):
        stored.decode()


def test_a_file_that_is_not_a_flexserve_recording(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        writer.finish()
    with pytest.raises(RecordingError, match="not a flexserve recording"):
        Recording(path)
    (tmp_path / "text.mcap").write_text("hello, not an mcap file at all")
    with pytest.raises(RecordingError, match="text.mcap"):
        Recording(tmp_path / "text.mcap")
    with pytest.raises(RecordingError, match="no such file"):
        Recording(tmp_path / "missing.mcap")
    assert os.path.exists(path)


def test_message_indexes_give_the_messages_walking_the_chunks_gives(tmp_path: Path, monkeypatch) -> None:
    """Chunks are read through their message indexes (only the wanted channels); walking every
    record (a chunk without indexes, the last chunk of a cut-off file) finds the same messages."""
    import flexserve.record.mcap_io as mcap_io

    path = tmp_path / "indexed.mcap"
    messages = [m for k in range(300) for m in (robot_state(k), wrench_batch(k, 16))]
    with RecordingWriter(path, robot_id=ROBOT, source="test", chunk_size_bytes=20_000) as writer:
        for i, msg in enumerate(messages):
            writer.write(msg, EPOCH + i)
    recording = Recording(path)
    assert recording.chunks > 3

    def stored(types):
        return [(m.topic, m.log_time_ns, m.publish_time_ns, m.payload) for m in recording.messages(types)]

    indexed = {types: stored(types) for types in (frozenset({WrenchBatch}), frozenset({WrenchBatch, RobotState}))}
    monkeypatch.setattr(mcap_io, "_indexed_messages", lambda *_args: None)
    for types, found in indexed.items():
        assert found == stored(types)
    assert len(indexed[frozenset({WrenchBatch})]) == 300


def test_payloads_written_at_once_are_stored_as_written_one_by_one(tmp_path: Path) -> None:
    """write_payloads (replay's Estimates, one call per pipeline block) stores what write_payload
    does message by message, chunk for chunk: the chunk in progress still closes after the message
    that fills it, and the per-sample view of binary batches follows each batch."""
    from mcap.reader import make_reader

    runs = [(WrenchBatch, [encode(wrench_batch(k)) for k in range(40)]), (Estimate, [encode_json(estimate(k)) for k in range(300)]),
            (WrenchBatch, [encode(wrench_batch(k)) for k in range(40, 60)])]

    def stored(path: Path, at_once: bool) -> tuple[list[int], list[tuple]]:
        with RecordingWriter(path, robot_id=ROBOT, source="test", chunk_size_bytes=20_000) as writer:
            for cls, payloads in runs:
                stamps = [EPOCH + i for i in range(len(payloads))]
                if at_once:
                    writer.write_payloads(cls, payloads, stamps, stamps)
                else:
                    for payload, stamp in zip(payloads, stamps):
                        writer.write_payload(cls, payload, stamp, stamp)
        with open(path, "rb") as f:
            messages = [(c.topic, m.sequence, m.log_time, m.publish_time, m.data) for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]
        return [len(chunk) for chunk in Recording(path).chunk_messages()], messages

    one_by_one, at_once = stored(tmp_path / "one.mcap", False), stored(tmp_path / "batch.mcap", True)
    assert len(one_by_one[0]) > 5 and one_by_one == at_once
