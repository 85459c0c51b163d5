"""The interfaces of msg_schemas/: rosidl build == rosbags registration == upstream, and real
rclpy processes exchange them (a ~100 KB CooperativeFeature and a Detection3DArray)."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from v2x_ahd_ros import msgs

REPO = Path(__file__).resolve().parents[1]

OUR_TYPES = [
    msgs.COOPERATIVE_FEATURE,
    msgs.BEV_GRID,
    msgs.AGENT_INFO,
    msgs.AGENT_LIST,
    msgs.DETECTION3D_ARRAY,
    msgs.DETECTION3D,
    msgs.BOUNDING_BOX3D,
    msgs.OBJECT_HYPOTHESIS,
    msgs.OBJECT_HYPOTHESIS_WITH_POSE,
    msgs.TF_MESSAGE,
]

# Hashes of upstream ROS 2 Jazzy vision_msgs 4.1.x (from its rosidl-generated type descriptions):
# the bundled .msg text must produce exactly these, or tools built against the real package
# would refuse our topics and bags.
UPSTREAM_VISION_MSGS_HASHES = {
    msgs.DETECTION3D_ARRAY: "793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018",
    msgs.DETECTION3D: "ddd703be132ab0b69d33121f1bb034132bfbb3b0ac5f9fb1516005ba1c8a265b",
    msgs.BOUNDING_BOX3D: "bbb73a65c163d7f9bb29009c7bde9f7faa576bd2d23299c4511d19230dab4698",
    msgs.OBJECT_HYPOTHESIS: "51da43cec11c01957a64d1e05a24acd18aae7745ec30b74348ad5f6d634f7f90",
    msgs.OBJECT_HYPOTHESIS_WITH_POSE: (
        "41c12344c0396c48b81df12467c192d99b2a0eb1463c5c37194e4223251c80bc"
    ),
}


def _ros_class(type_name: str) -> type:
    import importlib

    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _ros_env(domain_id: int) -> dict[str, str]:
    """Environment for an isolated rclpy process: loopback discovery, own domain, big-message
    FastDDS profile. The bootstrap flag is dropped so a child python sets LD_LIBRARY_PATH."""
    env = dict(os.environ)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.update(
        ROS_DOMAIN_ID=str(domain_id),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
        FASTRTPS_DEFAULT_PROFILES_FILE=str(msgs.fastdds_profile_path()),
    )
    return env


@pytest.fixture
def ros_context(monkeypatch: pytest.MonkeyPatch):
    """A fresh rclpy Context on a random domain (per test), environment set for this process."""
    import rclpy

    domain_id = 1 + secrets.randbelow(200)
    for key, value in _ros_env(domain_id).items():
        if key.startswith(("ROS_", "RMW_", "FASTRTPS_")):
            monkeypatch.setenv(key, value)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        yield context, domain_id
    finally:
        rclpy.shutdown(context=context)


def test_schema_texts_cover_all_types():
    texts = msgs.msg_texts()
    assert set(OUR_TYPES) <= set(texts)
    assert msgs.schema_dir() == REPO / "msg_schemas"
    # Constants in Python agree with the .msg text (plain ints are used without ROS).
    feature = texts[msgs.COOPERATIVE_FEATURE]
    for line in ("uint8 AGENT_VEHICLE=0", "uint8 AGENT_INFRASTRUCTURE=1", "uint8 FLOAT16=1",
                 "uint8 FLOAT32=2", "uint8 ENCODING_DENSE=0", "uint8 ENCODING_SPARSE_COO=1"):
        assert line in feature


def test_typestore_roundtrip_without_ros():
    """rosbags alone (no rclpy) serializes and reads back a CooperativeFeature."""
    import numpy as np

    ts = msgs.get_typestore()
    T = ts.types
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=7), frame_id="cav_0/lidar"
    )
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    grid = T[msgs.BEV_GRID](
        x_min=-140.8, y_min=-38.4, z_min=-3.0, x_max=140.8, y_max=38.4, z_max=1.0,
        cell_x=0.4, cell_y=0.4, stride=2, ref_sensor_height=1.8,
    )
    payload = np.arange(1000, dtype=np.uint8)
    msg = T[msgs.COOPERATIVE_FEATURE](
        header=header, agent_id="cav_0", agent_type=msgs.AGENT_VEHICLE, sensor_pose=pose,
        world_frame_id="map", sensor_height=1.8, grid=grid,
        shape=np.array([8, 96, 352], dtype=np.uint32), dtype=msgs.DTYPE_FLOAT16,
        encoding=msgs.ENCODING_DENSE, payload=payload, sequence=42, model_id="abc",
        auth_scheme="", auth_tag=np.zeros(0, dtype=np.uint8),
    )
    raw = ts.serialize_cdr(msg, msgs.COOPERATIVE_FEATURE)
    back = ts.deserialize_cdr(raw, msgs.COOPERATIVE_FEATURE)
    assert back.agent_id == "cav_0" and back.grid.stride == 2 and back.sequence == 42
    assert back.shape.tolist() == [8, 96, 352]
    np.testing.assert_array_equal(back.payload, payload)
    assert T[msgs.COOPERATIVE_FEATURE].AGENT_INFRASTRUCTURE == 1


def test_bundled_vision_msgs_and_tf2_msgs_match_upstream():
    from rosbags.typesys import Stores, get_typestore

    ts = msgs.get_typestore()
    for name, upstream in UPSTREAM_VISION_MSGS_HASHES.items():
        assert ts.hash_rihs01(name) == "RIHS01_" + upstream, name
    # rosbags ships upstream Jazzy tf2_msgs; our text must give the same hash.
    assert ts.hash_rihs01(msgs.TF_MESSAGE) == get_typestore(Stores.ROS2_JAZZY).hash_rihs01(
        msgs.TF_MESSAGE
    )


def test_rosidl_type_hash_equals_rosbags_hash(ros_context):
    """The hash the rosidl-built C type support announces on the wire == rosbags' hash."""
    import rclpy

    context, _ = ros_context
    ts = msgs.get_typestore()
    node = rclpy.create_node("hash_probe", context=context)
    try:
        for i, name in enumerate(OUR_TYPES):
            topic = f"/hash_probe_{i}"
            node.create_publisher(_ros_class(name), topic, 1)
            infos = node.get_publishers_info_by_topic(topic)
            assert len(infos) == 1, topic
            assert infos[0].topic_type == name
            assert str(infos[0].topic_type_hash) == ts.hash_rihs01(name), name
    finally:
        node.destroy_node()


SUBSCRIBER = textwrap.dedent(
    """
    import json, sys, time
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from v2x_ahd_msgs.msg import CooperativeFeature
    from vision_msgs.msg import Detection3DArray

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("iface_sub", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    got = {}
    node.create_subscription(CooperativeFeature, "/test/feature",
                             lambda m: got.setdefault("feature", m), qos)
    node.create_subscription(Detection3DArray, "/test/detections",
                             lambda m: got.setdefault("dets", m), qos)
    print("SUBSCRIBED", flush=True)
    deadline = time.monotonic() + float(sys.argv[1])
    while len(got) < 2 and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    out = {"received": sorted(got)}
    f = got.get("feature")
    if f is not None:
        payload = bytes(f.payload)
        out["feature"] = dict(
            stamp=[f.header.stamp.sec, f.header.stamp.nanosec], frame_id=f.header.frame_id,
            agent_id=f.agent_id, agent_type=f.agent_type,
            is_infra=f.agent_type == CooperativeFeature.AGENT_INFRASTRUCTURE,
            pose=[f.sensor_pose.position.x, f.sensor_pose.position.y, f.sensor_pose.position.z,
                  f.sensor_pose.orientation.z, f.sensor_pose.orientation.w],
            world=f.world_frame_id, height=f.sensor_height,
            grid=[f.grid.x_min, f.grid.y_max, f.grid.cell_x, f.grid.stride,
                  f.grid.ref_sensor_height],
            shape=list(f.shape), dtype=f.dtype, encoding=f.encoding,
            payload_len=len(payload), payload_sum=sum(payload[::997]),
            payload_head=list(payload[:4]), sequence=f.sequence, model_id=f.model_id,
            auth_scheme=f.auth_scheme, auth_tag=list(f.auth_tag))
    d = got.get("dets")
    if d is not None:
        out["dets"] = [dict(id=x.id, cls=x.results[0].hypothesis.class_id,
                            score=x.results[0].hypothesis.score,
                            center=[x.bbox.center.position.x, x.bbox.center.position.y],
                            size=[x.bbox.size.x, x.bbox.size.y, x.bbox.size.z])
                       for x in d.detections]
        out["dets_frame"] = d.header.frame_id
    out["pub_hashes"] = {
        t: [str(i.topic_type_hash) for i in node.get_publishers_info_by_topic(t)]
        for t in ("/test/feature", "/test/detections")}
    print("RESULT " + json.dumps(out), flush=True)
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)
    """
)


def _make_feature(payload: bytes):
    from v2x_ahd_msgs.msg import BevGrid, CooperativeFeature

    m = CooperativeFeature()
    m.header.stamp.sec, m.header.stamp.nanosec = 1700000000, 123456789
    m.header.frame_id = "rsu_0/lidar"
    m.agent_id = "rsu_0"
    m.agent_type = CooperativeFeature.AGENT_INFRASTRUCTURE
    m.sensor_pose.position.x, m.sensor_pose.position.y, m.sensor_pose.position.z = 10.5, -3.25, 5.0
    m.sensor_pose.orientation.z, m.sensor_pose.orientation.w = 0.6, 0.8
    m.world_frame_id = "map"
    m.sensor_height = 5.0
    m.grid = BevGrid(x_min=-140.8, y_min=-38.4, z_min=-3.0, x_max=140.8, y_max=38.4, z_max=1.0,
                     cell_x=0.4, cell_y=0.4, stride=2, ref_sensor_height=1.8)
    m.shape = [2, 96, 256]  # 2*96*256 fp16 = 98304 bytes
    m.dtype = CooperativeFeature.FLOAT16
    m.encoding = CooperativeFeature.ENCODING_DENSE
    m.payload = payload
    m.sequence = 2**40 + 7
    m.model_id = "sha256:0123abcd"
    m.auth_scheme = "hmac-sha256"
    m.auth_tag = bytes(range(32))
    return m


def _make_detections():
    from vision_msgs.msg import Detection3D, Detection3DArray, ObjectHypothesisWithPose

    arr = Detection3DArray()
    arr.header.frame_id = "cav_0/lidar"
    for k in range(2):
        det = Detection3D()
        det.id = f"obj{k}"
        hyp = ObjectHypothesisWithPose()
        hyp.hypothesis.class_id = "vehicle"
        hyp.hypothesis.score = 0.5 + 0.25 * k
        det.results = [hyp]
        det.bbox.center.position.x, det.bbox.center.position.y = 12.0 + k, -4.0 - k
        det.bbox.size.x, det.bbox.size.y, det.bbox.size.z = 4.5, 1.9, 1.6 + k
        arr.detections.append(det)
    return arr


def test_two_processes_exchange_feature_and_detections(ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from v2x_ahd_msgs.msg import CooperativeFeature
    from vision_msgs.msg import Detection3DArray

    context, domain_id = ros_context
    payload = bytes((i * 7) % 251 for i in range(2 * 96 * 256 * 2))
    child = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, "30"],
        env=_ros_env(domain_id), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    node = rclpy.create_node("iface_pub", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        pub_f = node.create_publisher(CooperativeFeature, "/test/feature", qos)
        pub_d = node.create_publisher(Detection3DArray, "/test/detections", qos)
        feature, dets = _make_feature(payload), _make_detections()
        deadline = time.monotonic() + 40.0
        # Publish until the subscriber has both and exits (it may join late: no bare sleeps).
        while child.poll() is None and time.monotonic() < deadline:
            if pub_f.get_subscription_count() and pub_d.get_subscription_count():
                pub_f.publish(feature)
                pub_d.publish(dets)
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        if child.poll() is None:
            child.kill()
        out, err = child.communicate(timeout=10)
    assert child.returncode == 0, f"subscriber failed (rc={child.returncode}):\n{err[-3000:]}"
    lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"no result from subscriber:\n{out}\n{err[-3000:]}"
    res = json.loads(lines[-1][len("RESULT "):])
    assert res["received"] == ["dets", "feature"], res["received"]

    f = res["feature"]
    assert f["stamp"] == [1700000000, 123456789]
    assert f["frame_id"] == "rsu_0/lidar" and f["agent_id"] == "rsu_0"
    assert f["agent_type"] == 1 and f["is_infra"]
    assert f["pose"] == pytest.approx([10.5, -3.25, 5.0, 0.6, 0.8])
    assert f["world"] == "map" and f["height"] == pytest.approx(5.0)
    assert f["grid"] == pytest.approx([-140.8, 38.4, 0.4, 2, 1.8], rel=1e-6)
    assert f["shape"] == [2, 96, 256] and f["dtype"] == 1 and f["encoding"] == 0
    assert f["payload_len"] == len(payload) == 98304
    assert f["payload_sum"] == sum(payload[::997]) and f["payload_head"] == list(payload[:4])
    assert f["sequence"] == 2**40 + 7 and f["model_id"] == "sha256:0123abcd"
    assert f["auth_scheme"] == "hmac-sha256" and f["auth_tag"] == list(range(32))

    assert res["dets_frame"] == "cav_0/lidar"
    assert [d["id"] for d in res["dets"]] == ["obj0", "obj1"]
    assert [d["cls"] for d in res["dets"]] == ["vehicle", "vehicle"]
    assert [d["score"] for d in res["dets"]] == pytest.approx([0.5, 0.75])
    assert res["dets"][1]["center"] == pytest.approx([13.0, -5.0])
    assert res["dets"][1]["size"] == pytest.approx([4.5, 1.9, 2.6])

    # The subscriber saw our publishers with the hashes rosbags computes from the .msg text.
    ts = msgs.get_typestore()
    assert res["pub_hashes"]["/test/feature"] == [ts.hash_rihs01(msgs.COOPERATIVE_FEATURE)]
    assert res["pub_hashes"]["/test/detections"] == [ts.hash_rihs01(msgs.DETECTION3D_ARRAY)]
