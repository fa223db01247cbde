"""ROS 2 wire formats: type hashes, key expressions, tokens, attachments, and every message's CDR (pure)."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh.ext as zext
from rmw_formats import MSG, rihs01
from rosbags.typesys import Stores, get_typestore

from flexserve.bus import messages
from flexserve.bus.schema import Status
from flexserve.core.pipeline import PipelineConfig
from flexserve.core.step import EstimationStep, StepConfig
from flexserve.estimation.surfaces import PlaneSurface
from flexserve.ros2 import keys, types
from flexserve.ros2.config import Ros2Config, node_name
from flexserve.ros2.encode import BlockEncoder, diagnostic_level

pytestmark = pytest.mark.unit

# design.md (ros2/rmw_zenoh), "Topic and Service name mapping" and "Graph Cache" examples
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
PUBLISHED = [types.WRENCH_STAMPED, types.POINT_STAMPED, types.VECTOR3_STAMPED, types.MARKER, types.TF_MESSAGE, types.DIAGNOSTIC_ARRAY]
ROS = get_typestore(Stores.ROS2_KILTED)  # the decoder side: rosbags' own store, not flexserve's


def test_the_independent_hash_reproduces_the_design_documents_examples() -> None:
    assert rihs01("std_msgs/msg/String") == STRING_HASH
    assert rihs01("example_interfaces/srv/AddTwoInts") == ADD_TWO_INTS_HASH


@pytest.mark.parametrize("type_name", PUBLISHED)
def test_message_type_hashes_agree_with_an_independent_computation_from_the_msg_definitions(type_name: str) -> None:
    assert type_name in MSG
    assert types.type_hash(type_name) == rihs01(type_name)


def test_the_trigger_service_hash_agrees_with_an_independent_computation() -> None:
    assert types.service_type_hash(types.TRIGGER) == rihs01(types.TRIGGER)
    assert types.dds_type_name(types.TRIGGER) == "std_srvs::srv::dds_::Trigger_"
    assert types.dds_type_name("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"


def test_data_keys_follow_the_design_document() -> None:
    assert keys.data_key(0, "/chatter", "std_msgs::msg::dds_::String_", STRING_HASH) == \
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert keys.data_key(0, keys.resolve("/robot1", "talker", "chatter"), "std_msgs::msg::dds_::String_", STRING_HASH) == \
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert keys.data_key(2, "/add_two_ints", "example_interfaces::srv::dds_::AddTwoInts_", ADD_TWO_INTS_HASH) == \
        f"2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS_HASH}"
    assert keys.resolve("/flexserve", "ur5e", "~/wrench/sensor") == "/flexserve/ur5e/wrench/sensor"
    assert keys.resolve("/flexserve", "ur5e", "/tf") == "/tf"


def test_liveliness_tokens_follow_the_design_documents_examples() -> None:
    listener = keys.NodeIdentity(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener")
    assert listener.node_token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    talker = keys.NodeIdentity(2, "8b20917502ee955ac4476e0266340d5c", 0, "/", "talker")
    assert talker.entity_token(10, keys.EntityKind.PUBLISHER, "/chatter", "std_msgs::msg::dds_::String_", STRING_HASH,
                               keys.QoS(depth=7)) == (
        f"@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    server = keys.NodeIdentity(2, "f9980ee0495eaafb3e38f0d19e2eae12", 0, "/", "add_two_ints_server")
    assert server.entity_token(10, keys.EntityKind.SERVICE, "/add_two_ints", "example_interfaces::srv::dds_::AddTwoInts_",
                               ADD_TWO_INTS_HASH, keys.DEFAULT_QOS) == (
        "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
        f"example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS_HASH}/::,10:,:,:,,")


def test_qos_strings_of_tf_and_a_best_effort_sensor_topic() -> None:
    assert keys.TF_STATIC_QOS.keyexpr() == ":1:,1:,:,:,,"  # what tf2's static broadcaster announces
    assert keys.TF_QOS.keyexpr() == "::,100:,:,:,,"
    assert keys.QoS(depth=5, reliability=keys.Reliability.BEST_EFFORT).keyexpr() == "2::,5:,:,:,,"
    assert keys.QoS(depth=42).keyexpr() == "::,:,:,:,,"  # rmw_zenoh's default depth is left out


def test_the_attachment_is_zenohs_serialisation_of_sequence_timestamp_and_gid() -> None:
    gid = bytes(range(16))
    data = keys.attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(data) == 33
    expected = zext.z_serialize((zext.Int64(7), zext.Int64(1_700_000_000_123_456_789), [zext.UInt8(b) for b in gid]))
    assert data == expected.to_bytes()
    assert keys.parse_attachment(data) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError, match="33"):
        keys.parse_attachment(data[:-1])


def test_gids_are_rmw_zenohs_xxh3_128_of_the_token() -> None:
    import xxhash

    token = keys.NodeIdentity(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/flexserve", "ur5e").entity_token(
        1, keys.EntityKind.PUBLISHER, "/flexserve/ur5e/wrench/sensor", types.dds_type_name(types.WRENCH_STAMPED),
        types.type_hash(types.WRENCH_STAMPED), keys.DEFAULT_QOS)
    digest = xxhash.xxh3_128(token.encode()).intdigest()  # rmw_zenoh: memcpy of low64, then high64
    assert keys.gid(token) == (digest & (2**64 - 1)).to_bytes(8, "little") + (digest >> 64).to_bytes(8, "little")


def test_config_names_the_key_and_range() -> None:
    with pytest.raises(ValueError, match="domain_id = 300"):
        Ros2Config(domain_id=300)
    with pytest.raises(ValueError, match="namespace = 'flexserve'"):
        Ros2Config(namespace="flexserve")
    with pytest.raises(ValueError, match="base_frame = '/base'"):
        Ros2Config(base_frame="/base")
    assert node_name("ur5e-1.left") == "ur5e_1_left" and node_name("5e") == "robot_5e"


# --- every message against the Estimate -------------------------------------------------------------------

def _block_in_contact(step: EstimationStep, t0_ns: int, n: int, force_N: float):
    """n F/T samples of a steady lateral push at the tip (plane y) with the robot at rest, from t0_ns."""
    rate = step.config.pipeline.sensor_rate_hz
    sample_ns = t0_ns + np.rint(np.arange(n) * 1e9 / rate).astype(np.int64)
    pose = np.array([0.45, 0.0, 0.1, np.pi, 0.0, 0.0])
    robot_ns = np.arange(t0_ns - 20_000_000, sample_ns[-1] + 20_000_000, 2_000_000, dtype=np.int64)
    step.add_robot_states(robot_ns, np.tile(pose, (len(robot_ns), 1)), np.zeros((len(robot_ns), 6)))
    length = step.pipeline.model.length_m
    mount = step.config.pipeline.mount
    q_m = np.array([[-force_N, -length * force_N], [0.0, 0.0]])  # a +force push at the tip along y (docs/model.md §4)
    f, tau = mount.root_to_wrench(q_m, np.array(0.5))
    wrench = np.tile(np.concatenate([f, tau]), (n, 1))
    return sample_ns, wrench


def _decode(payload: bytes, type_name: str):
    return ROS.deserialize_cdr(payload, type_name)


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_every_message_decodes_into_its_type_with_the_estimates_values() -> None:
    surface = PlaneSurface((0.45, 0.0, 0.0), (0.0, 0.0, 1.0))
    step = EstimationStep(StepConfig(pipeline=PipelineConfig(), surface=surface, surface_name="plane", tare_at_start_s=0.0))
    config = Ros2Config(enabled=True, estimate_rate_hz=1000.0)  # every estimate
    encoder = BlockEncoder(config, step)
    t0 = 1_766_000_000_000_000_000
    payloads: dict[str, list[bytes]] = {}
    estimates = []
    for i in range(6):
        sample_ns, wrench = _block_in_contact(step, t0 + i * 2_048_000, 16, force_N=1.0)
        result = step.process(sample_ns, wrench, np.zeros(16, np.uint32), np.zeros(16, bool), np.arange(16, dtype=np.uint32) + 16 * i)
        for key, items in encoder.block(result, sample_ns, wrench).items():
            payloads.setdefault(key, []).extend(items)
        if result.pipeline is not None and result.pipeline.n_samples:
            estimates += messages.step_messages("ur5e", 0, result, step, step.config.pipeline.mount)[0]
    estimate_stamps = np.concatenate([e.sample_stamp_ns for e in estimates])
    force = np.concatenate([e.tip_force_nozzle for e in estimates])
    point = np.concatenate([e.contact_point_world for e in estimates])
    normal = np.concatenate([e.normal_world for e in estimates])
    assert len(estimate_stamps) >= 5 and np.isfinite(point).all(), "the synthetic push should be a contact"

    tip = [_decode(p, types.WRENCH_STAMPED) for p in payloads["wrench_tip"]]
    assert [_stamp_ns(m.header) for m in tip] == estimate_stamps.tolist()
    assert all(m.header.frame_id == config.frame("nozzle_tip") for m in tip)
    np.testing.assert_allclose([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in tip], force, rtol=1e-12)
    assert all(m.wrench.torque.x == m.wrench.torque.y == m.wrench.torque.z == 0 for m in tip)

    sensor = [_decode(p, types.WRENCH_STAMPED) for p in payloads["wrench_sensor"]]
    assert [_stamp_ns(m.header) for m in sensor] == estimate_stamps.tolist()
    expected = wrench[0] - step.pipeline.bias
    np.testing.assert_allclose([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z, m.wrench.torque.x,
                                 m.wrench.torque.y, m.wrench.torque.z] for m in sensor], np.tile(expected, (len(sensor), 1)), atol=1e-12)

    points = [_decode(p, types.POINT_STAMPED) for p in payloads["contact_point"]]
    assert all(m.header.frame_id == "base" for m in points)
    np.testing.assert_allclose([[m.point.x, m.point.y, m.point.z] for m in points], point, rtol=1e-12)

    normals = [_decode(p, types.VECTOR3_STAMPED) for p in payloads["normal_estimated"]]
    np.testing.assert_allclose([[m.vector.x, m.vector.y, m.vector.z] for m in normals], normal, rtol=1e-12)
    reference = _decode(payloads["normal_reference"][-1], types.VECTOR3_STAMPED)
    np.testing.assert_allclose([reference.vector.x, reference.vector.y, reference.vector.z], [0.0, 0.0, 1.0], atol=1e-12)

    tf = [_decode(p, types.TF_MESSAGE) for p in payloads["tf"]]
    base_tcp, root_tip = tf[-1].transforms
    assert (base_tcp.header.frame_id, base_tcp.child_frame_id) == ("base", config.frame("tcp"))
    assert (root_tip.header.frame_id, root_tip.child_frame_id) == (config.frame("nozzle_root"), config.frame("nozzle_tip"))
    np.testing.assert_allclose([base_tcp.transform.translation.x, base_tcp.transform.translation.y, base_tcp.transform.translation.z],
                               [0.45, 0.0, 0.1])
    np.testing.assert_allclose(abs(base_tcp.transform.rotation.x), 1.0, atol=1e-12)  # a half turn about x
    tip_nozzle = estimates[-1].tip_position_nozzle[-1]
    np.testing.assert_allclose([root_tip.transform.translation.x, root_tip.transform.translation.y, root_tip.transform.translation.z],
                               tip_nozzle, rtol=1e-12)

    markers = [_decode(p, types.MARKER) for p in payloads["markers"]]
    nozzle = next(m for m in markers if m.ns == "nozzle")
    assert nozzle.type == 4 and len(nozzle.points) == config.nozzle_points and nozzle.header.frame_id == config.frame("nozzle_root")
    np.testing.assert_allclose([nozzle.points[-1].x, nozzle.points[-1].y, nozzle.points[-1].z], tip_nozzle, rtol=1e-12)
    assert {m.ns for m in markers} >= {"normal_estimated", "normal_reference"}

    static = _decode(encoder.static_transforms(t0), types.TF_MESSAGE)
    assert [(t.header.frame_id, t.child_frame_id) for t in static.transforms] == [
        (config.frame("tcp"), config.frame("ft_sensor")), (config.frame("ft_sensor"), config.frame("nozzle_root"))]
    assert static.transforms[0].transform.translation.z == pytest.approx(step.config.pipeline.mount.tcp_to_sensor_offset_m[2])


def test_diagnostics_carry_the_status_flags() -> None:
    step = EstimationStep(StepConfig(tare_at_start_s=0.0))
    encoder = BlockEncoder(Ros2Config(enabled=True), step)
    status = Status(robot_id="ur5e", stamp_ns=1_766_000_000_500_000_000, robot_stale=True, notes=("taring", "x"),
                    flags=("robot_stale",), health="degraded", health_reason="The robot state is stale.")
    decoded = _decode(encoder.diagnostics(status, "/flexserve/ur5e: estimator"), types.DIAGNOSTIC_ARRAY)
    entry = decoded.status[0]
    assert (entry.level, entry.message, entry.hardware_id) == (1, "The robot state is stale.", "ur5e")
    values = {kv.key: kv.value for kv in entry.values}
    assert values["robot_stale"] == "true" and values["ft_stale"] == "false" and values["notes"] == "taring; x"
    assert values["flags"] == "robot_stale" and values["health"] == "degraded"
    assert _stamp_ns(decoded.header) == status.stamp_ns
    assert diagnostic_level(Status(robot_id="ur5e", stamp_ns=0, health="fault", health_reason="No F/T data."))[0] == 2
    assert diagnostic_level(Status(robot_id="ur5e", stamp_ns=0, ft_stale=True))[0] == 2
    assert diagnostic_level(Status(robot_id="ur5e", stamp_ns=0))[0] == 0


def test_full_rate_publishes_every_tared_raw_sample_at_its_own_time() -> None:
    step = EstimationStep(StepConfig(tare_at_start_s=0.0))
    encoder = BlockEncoder(Ros2Config(enabled=True, wrench_full_rate=True), step)
    sample_ns, wrench = _block_in_contact(step, 1_766_000_000_000_000_000, 16, force_N=0.5)
    wrench = wrench + np.arange(16)[:, None] * 1e-3  # every sample different
    result = step.process(sample_ns, wrench, np.zeros(16, np.uint32), np.zeros(16, bool), np.arange(16, dtype=np.uint32))
    decoded = [_decode(p, types.WRENCH_STAMPED) for p in encoder.block(result, sample_ns, wrench)["wrench_sensor"]]
    assert [_stamp_ns(m.header) for m in decoded] == sample_ns.tolist()
    np.testing.assert_allclose([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z, m.wrench.torque.x, m.wrench.torque.y,
                                 m.wrench.torque.z] for m in decoded], wrench - step.pipeline.bias, rtol=1e-12)


def test_quaternions_match_scipy_including_the_zero_rotation() -> None:
    from scipy.spatial.transform import Rotation

    from flexserve.ros2.frames import quaternion_xyzw

    rotvecs = np.vstack([np.zeros(3), np.random.default_rng(3).normal(size=(20, 3))])
    ours = np.array([quaternion_xyzw(r.tolist()) for r in rotvecs])
    np.testing.assert_allclose(ours, Rotation.from_rotvec(rotvecs).as_quat(), atol=1e-15)


def test_tokens_parse_back() -> None:
    identity = keys.NodeIdentity(3, "abc", 0, "/flexserve", "ur5e")
    token = identity.entity_token(4, keys.EntityKind.PUBLISHER, "/flexserve/ur5e/wrench/tip", "geometry_msgs::msg::dds_::WrenchStamped_",
                                  types.type_hash(types.WRENCH_STAMPED), keys.TF_STATIC_QOS)
    parsed = keys.Token.parse(token)
    assert (parsed.namespace, parsed.node, parsed.topic, parsed.type_name) == (
        "/flexserve", "ur5e", "/flexserve/ur5e/wrench/tip", types.WRENCH_STAMPED)
    assert keys.QoS.from_keyexpr(parsed.qos) == keys.TF_STATIC_QOS
    assert parsed.data_key == f"3/flexserve/ur5e/wrench/tip/geometry_msgs::msg::dds_::WrenchStamped_/{types.type_hash(types.WRENCH_STAMPED)}"
    with pytest.raises(ValueError, match="not an rmw_zenoh liveliness token"):
        keys.Token.parse("flexserve/ur5e/alive")


def test_the_daemon_config_reads_the_ros2_table_and_names_a_wrong_key(tmp_path) -> None:
    from flexserve.config_loader import ConfigError
    from flexserve.daemon.config import DEFAULT_CONFIG, load_config

    assert load_config().ros2 == Ros2Config()  # off unless asked for
    path = tmp_path / "flexserve.toml"
    zenoh_table = f'[zenoh]\nconfig_file = "{DEFAULT_CONFIG.parent / "zenoh-peer.json5"}"\n'
    path.write_text(zenoh_table + "[ros2]\nenabled = true\ndomain_id = 5\n")
    assert load_config(path).ros2 == Ros2Config(enabled=True, domain_id=5)
    path.write_text(zenoh_table + "[ros2]\ndomain_id = 300\n")
    with pytest.raises(ConfigError, match=r"ros2.*domain_id = 300"):
        load_config(path)


def test_estimate_topics_come_at_most_at_estimate_rate_hz_and_the_sensor_wrench_at_every_window() -> None:
    step = EstimationStep(StepConfig(pipeline=PipelineConfig(), tare_at_start_s=0.0))
    encoder = BlockEncoder(Ros2Config(enabled=True, estimate_rate_hz=100.0), step)
    t0 = 1_766_000_000_000_000_000
    counts: dict[str, int] = {}
    tip_stamps = []
    for i in range(50):  # 50 windows of 2.048 ms: 102 ms
        sample_ns, wrench = _block_in_contact(step, t0 + i * 2_048_000, 16, force_N=1.0)
        result = step.process(sample_ns, wrench, np.zeros(16, np.uint32), np.zeros(16, bool), np.arange(16, dtype=np.uint32) + 16 * i)
        for key, items in encoder.block(result, sample_ns, wrench).items():
            counts[key] = counts.get(key, 0) + len(items)
            if key == "wrench_tip":
                tip_stamps += [_stamp_ns(_decode(p, types.WRENCH_STAMPED).header) for p in items]
    assert counts["wrench_sensor"] >= 49  # every estimation window
    assert counts["wrench_tip"] == counts["tf"] == counts["normal_estimated"] in (10, 11)  # 102 ms on a 100 Hz grid
    assert np.diff(tip_stamps).min() >= 10_000_000 - 2_048_000  # the first window at or after each tick
