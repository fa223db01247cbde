"""The Foxglove view of a recording: frame transforms and a scene, checked against Foxglove's published definitions."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from factories import EPOCH, estimate, robot_state

from flexserve.bus.schema import ReferenceNormal
from flexserve.daemon.config import DaemonConfig
from flexserve.record.foxglove import SCHEMAS, FoxgloveView
from flexserve.record.mcap_io import RecordingWriter

pytestmark = pytest.mark.unit
protobuf = pytest.importorskip("foxglove_schemas_protobuf", reason="Foxglove's published schemas (pip foxglove-schemas-protobuf)")
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms  # noqa: E402
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # noqa: E402
from google.protobuf import json_format  # noqa: E402

PUBLISHED = {"foxglove.FrameTransforms": FrameTransforms, "foxglove.SceneUpdate": SceneUpdate}


def _as_protobuf_json(node):
    """Foxglove's JSON encoding → protobuf's JSON mapping: times {sec, nsec} become RFC 3339 / "<s>s" strings."""
    if isinstance(node, list):
        return [_as_protobuf_json(v) for v in node]
    if not isinstance(node, dict):
        return node
    out = {}
    for key, value in node.items():
        if key == "timestamp":
            out[key] = np.datetime_as_string(np.datetime64(value["sec"] * 10**9 + value["nsec"], "ns"), unit="ns") + "Z"
        elif key == "lifetime":
            out[key] = f"{value['sec']}.{value['nsec']:09d}s"
        else:
            out[key] = _as_protobuf_json(value)
    return out


def _validate(schema: str, document: bytes):
    body = json.loads(document)
    jsonschema.validate(body, SCHEMAS[schema])
    return json_format.ParseDict(_as_protobuf_json(body), PUBLISHED[schema]())  # unknown field or wrong type: ParseError


def test_transforms_and_scene_follow_foxgloves_definitions_and_carry_the_estimate() -> None:
    config = DaemonConfig()
    view = FoxgloveView(config, "flexserve/ur5e")
    state = robot_state(0)
    (topic, schema, document, stamp), = view.add(state)
    assert (topic, schema, stamp) == ("flexserve/ur5e/foxglove/tf", "foxglove.FrameTransforms", state.sample_stamp_ns[-1])
    transforms = _validate(schema, document).transforms
    assert [(t.parent_frame_id, t.child_frame_id) for t in transforms] == [
        ("base", "flexserve_tcp"), ("flexserve_tcp", "flexserve_ft_sensor"), ("flexserve_ft_sensor", "flexserve_nozzle_root")]
    np.testing.assert_allclose([transforms[0].translation.x, transforms[0].translation.y, transforms[0].translation.z],
                               state.tcp_pose_base[-1, :3])
    assert abs(transforms[0].rotation.x) == pytest.approx(1.0)  # the pose's half turn about x
    assert view.add(robot_state(1)) == []  # 2 ms later: thinned to 30 Hz

    view.add(ReferenceNormal(robot_id="ur5e", stamp_ns=EPOCH, surface="plane", contact_point_world=np.zeros(3),
                             normal_world=np.array([0.0, 0.0, 1.0])))
    message = estimate(0)
    out = {schema: (topic, _validate(schema, document)) for topic, schema, document, _stamp in view.add(message)}
    tip = out["foxglove.FrameTransforms"][1].transforms[0]
    np.testing.assert_allclose([tip.translation.x, tip.translation.y, tip.translation.z], message.tip_position_nozzle[-1])
    topic, scene = out["foxglove.SceneUpdate"]
    assert topic == "flexserve/ur5e/foxglove/scene"
    nozzle, contact = scene.entities
    assert (nozzle.frame_id, contact.frame_id) == ("flexserve_nozzle_root", "base")
    last = nozzle.lines[0].points[-1]
    q = message.q[-1]  # the factory's q and tip are unrelated: the tip point is (e_r.x, w_y(L), w_z(L)) of q
    np.testing.assert_allclose([last.x, last.y, last.z], [message.tip_position_nozzle[-1, 0], q[0, -2], q[1, -2]], rtol=1e-12)
    np.testing.assert_allclose([contact.spheres[0].pose.position.x, contact.spheres[0].pose.position.y,
                                contact.spheres[0].pose.position.z], message.contact_point_world[-1])
    assert len(contact.arrows) == 3  # estimated normal, reference normal, contact force
    reference = contact.arrows[1].pose.orientation  # the arrow's x axis rotated onto +z
    x_axis = _rotate_x(reference.x, reference.y, reference.z, reference.w)
    np.testing.assert_allclose(x_axis, [0.0, 0.0, 1.0], atol=1e-12)


def _rotate_x(x: float, y: float, z: float, w: float) -> list[float]:
    """The image of (1, 0, 0) under the unit quaternion (x, y, z, w) (first column of its rotation matrix)."""
    return [1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)]


def test_the_writer_stores_them_under_foxgloves_schema_names(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / "fox.mcap"
    view = FoxgloveView(DaemonConfig(), "flexserve/ur5e")
    with RecordingWriter(path, robot_id="ur5e", source="test") as writer:
        for topic, schema, document, stamp in view.add(robot_state(0)):
            writer.write_foxglove(topic, schema, document, stamp, stamp)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    channel, = summary.channels.values()
    schema = summary.schemas[channel.schema_id]
    assert (channel.topic, channel.message_encoding, schema.name, schema.encoding) == (
        "flexserve/ur5e/foxglove/tf", "json", "foxglove.FrameTransforms", "jsonschema")
