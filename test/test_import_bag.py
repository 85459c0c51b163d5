"""v2x-ahd-import-bag: a user's rosbag2 (mcap, sqlite3) with its own topics and tf tree -> our
layout; labels from a Detection3DArray topic, SUSTechPOINTS JSON and KITTI files (real samples);
an imported bag trains one step and evaluates."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import legacy_demo_bag

from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.convert.detections import boxes_to_rosbags_msg
from v2x_ahd_ros.convert.pointcloud import CloudClasses, cloud_msg, structured_to_cloud_fields
from v2x_ahd_ros.convert.poses import TfEdge, tf_message_rosbags
from v2x_ahd_ros.geometry import inv_se3, points_in_boxes, rpy_to_rot, se3, transform_boxes
from v2x_ahd_ros.importer.labels import read_sustech_labels
from v2x_ahd_ros.importer.pcd import read_pcd
from v2x_ahd_ros.importer.user_bag import MappingError, import_bag, load_mapping, parse_mapping
from v2x_ahd_ros.msgs import get_typestore

ROOT = Path(__file__).resolve().parents[1]
DATA = next((p for p in (ROOT.parent / "shared" / "data", ROOT.parents[1] / "shared" / "data")
             if p.is_dir()), ROOT.parent / "shared" / "data")
MS = 1_000_000

T_BASE_VELO = se3([1.2, 0.0, 1.6])                    # lidar on the roof, 1.2 m ahead
T_MAP_ODOM = np.eye(4)
T_MAP_ODOM[:3, :3] = rpy_to_rot(0.0, 0.0, 0.3)
T_MAP_ODOM[:3, 3] = (5.0, -2.0, 0.0)


def _ring_cloud(pts: np.ndarray) -> object:
    """A driver-like record: x y z float32, intensity uint8 (0-255), ring uint16, time float32."""
    a = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"),
                                  ("ring", "<u2"), ("time", "<f4")])
    a["x"], a["y"], a["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    a["intensity"] = np.round(pts[:, 3] * 255)
    a["ring"] = np.arange(len(pts)) % 32
    return structured_to_cloud_fields(a, point_step=24)


class _Writer:
    """A rosbag2 written the way a robot records it (rosbags; mcap or sqlite3)."""

    def __init__(self, path: Path, storage: str) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.ts = get_typestore()
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.w = Writer(path, version=9, storage_plugin=plugin)
        self.w.open()
        self.conns: dict[str, object] = {}

    def put(self, topic: str, msgtype: str, t_ns: int, msg: object) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        self.w.write(self.conns[topic], int(t_ns), self.ts.serialize_cdr(msg, msgtype))

    def close(self) -> None:
        self.w.close()


def write_robot_bag(path: Path, storage: str = "mcap", n_frames: int = 3) -> dict:
    """cav_0 (map -> odom -> base_link -> velodyne, /tf + /tf_static) and rsu_0 (static
    map -> rsu_lidar) from the generator-1 demo scenario (LEGACY_DEMO), with their own topic
    names, jittered stamps and tracked objects on a Detection3DArray topic in base_link (plus a
    pedestrian to be dropped)."""
    frames = []
    for k, fr in enumerate(BagReader(legacy_demo_bag(6)).frames()):
        if k >= n_frames:
            break
        frames.append(fr)
    w = _Writer(path, storage)
    ts = w.ts
    cc = CloudClasses.from_typestore(ts)
    t0 = frames[0].stamp_ns
    statics = [TfEdge("base_link", "velodyne", t0, T_BASE_VELO),
               TfEdge("base_link", "base_footprint", t0, se3([0.0, 0.0, -0.2])),
               TfEdge("map", "rsu_lidar", t0, frames[0].poses["rsu_0"])]
    w.put("/tf_static", "tf2_msgs/msg/TFMessage", t0, tf_message_rosbags(ts, statics))
    truth = []
    for fr in frames:
        s_v = fr.stamp_ns + 3 * MS                     # the vehicle's own sweep time
        s_r = fr.stamp_ns + 20 * MS                    # the RSU's, 20 ms later
        T_map_base = fr.poses["cav_0"] @ inv_se3(T_BASE_VELO)
        T_odom_base = inv_se3(T_MAP_ODOM) @ T_map_base
        # odom -> base_link at 20 Hz around the sweep (interpolated to the sweep's stamp)
        for dt in (-25 * MS, 25 * MS):
            w.put("/tf", "tf2_msgs/msg/TFMessage", s_v + dt, tf_message_rosbags(
                ts, [TfEdge("map", "odom", s_v + dt, T_MAP_ODOM),
                     TfEdge("odom", "base_link", s_v + dt, T_odom_base)]))
        w.put("/velodyne_points", "sensor_msgs/msg/PointCloud2", s_v,
              cloud_msg(cc, _ring_cloud(fr.clouds["cav_0"]), s_v, "velodyne"))
        w.put("/rsu/lidar", "sensor_msgs/msg/PointCloud2", s_r,
              cloud_msg(cc, fr.clouds["rsu_0"], s_r, "rsu_lidar"))
        boxes = transform_boxes(inv_se3(T_map_base), fr.gt_boxes)
        ped = np.array([[3.0, 1.0, -1.0, 0.6, 0.6, 1.7, 0.0]])
        classes = [c.capitalize() for c in fr.gt_classes] + ["Pedestrian"]
        w.put("/tracker/objects", "vision_msgs/msg/Detection3DArray", s_v, boxes_to_rosbags_msg(
            ts, s_v, "base_link", np.vstack([boxes, ped]), classes=classes,
            ids=[*fr.gt_ids.tolist(), 999]))
        truth.append(fr)
    w.close()
    return {"frames": truth}


MAPPING = """
world_frame: map
sync_tolerance_ms: 40
agents:
  - name: cav_0
    points_topic: /velodyne_points
    sensor_frame: velodyne
    agent_type: vehicle
    sensor_height: "tf:base_footprint"
  - name: rsu_0
    points_topic: /rsu/lidar
    agent_type: infrastructure
    sensor_height: auto
labels:
  source: topic
  topic: /tracker/objects
"""


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_robot_bag_imports_with_poses_from_the_tf_chain(tmp_path: Path, storage: str) -> None:
    src = tmp_path / "robot"
    ref = write_robot_bag(src, storage)["frames"]
    (tmp_path / "map.yaml").write_text(MAPPING)
    st = import_bag(src, load_mapping(tmp_path / "map.yaml"), tmp_path / "out")
    assert (st.frames, st.sweeps) == (3, 6)
    assert st.skipped["label_class_dropped"] == 3           # one pedestrian per frame
    r = BagReader(tmp_path / "out")
    cav, rsu = r.agents
    assert (cav.name, cav.agent_type, rsu.name, rsu.agent_type) == ("cav_0", 0, "rsu_0", 1)
    assert cav.sensor_height == pytest.approx(1.8, abs=1e-6)     # from base_footprint in tf
    assert rsu.sensor_height == pytest.approx(4.91, abs=0.15)    # from the ground ring
    got = list(r.frames())
    assert [f.stamp_ns for f in got] == [f.stamp_ns + 3 * MS for f in ref]
    for g, f in zip(got, ref, strict=True):
        # the pose composed from map -> odom -> base_link (interpolated) -> velodyne (static)
        np.testing.assert_allclose(g.poses["cav_0"], f.poses["cav_0"], atol=1e-6)
        np.testing.assert_allclose(g.poses["rsu_0"], f.poses["rsu_0"], atol=1e-9)
        np.testing.assert_array_equal(g.clouds["cav_0"][:, :3], f.clouds["cav_0"][:, :3])
        np.testing.assert_allclose(g.clouds["cav_0"][:, 3], f.clouds["cav_0"][:, 3], atol=0.003)
        np.testing.assert_array_equal(g.clouds["rsu_0"], f.clouds["rsu_0"])
        assert g.gt_ids.tolist() == f.gt_ids.tolist()
        np.testing.assert_allclose(g.gt_boxes, f.gt_boxes, atol=1e-5)
        assert g.gt_classes == f.gt_classes


def test_unmatched_sweeps_and_missing_tf_are_counted(tmp_path: Path) -> None:
    src = tmp_path / "robot"
    write_robot_bag(src, "mcap", n_frames=2)
    m = parse_mapping(json.loads(json.dumps(__import__("yaml").safe_load(MAPPING))))
    m.sync_tolerance_ms = 10.0                       # the RSU is 17 ms off: no sweep matches
    m.agents[1].sensor_height = 5.0
    st = import_bag(src, m, tmp_path / "out")
    assert st.frames == 2 and st.sweeps == 2 and st.skipped["unmatched_sweep"] == 1
    assert "2 of 2 sweeps have no cav_0 sweep within 10.0 ms" in " ".join(st.warnings)
    m.agents[0].sensor_frame = "no_such_frame"
    m.agents[0].sensor_height = 1.8
    with pytest.raises(ValueError, match="no frame could be written"):
        import_bag(src, m, tmp_path / "out2")


def test_mapping_errors_name_the_key(tmp_path: Path) -> None:
    base = {"agents": [{"name": "cav_0", "points_topic": "/p"}]}
    with pytest.raises(MappingError, match=r"agents\[0\]: unknown key\(s\) \['topic'\]"):
        parse_mapping({"agents": [{"name": "cav_0", "points_topic": "/p", "topic": "x"}]})
    with pytest.raises(MappingError, match="agent_type 'boat'"):
        parse_mapping({"agents": [{**base["agents"][0], "agent_type": "boat"}]})
    with pytest.raises(MappingError, match="sensor_height must be metres"):
        parse_mapping({"agents": [{**base["agents"][0], "sensor_height": "high"}]})
    with pytest.raises(MappingError, match="labels: source 'topic' needs 'topic'"):
        parse_mapping({**base, "labels": {"source": "topic"}})
    with pytest.raises(MappingError, match="agent name 'cav-0'"):
        parse_mapping({"agents": [{"name": "cav-0", "points_topic": "/p"}]})
    (tmp_path / "m.yaml").write_text("agents: [")
    with pytest.raises(MappingError, match="m.yaml: unreadable mapping"):
        load_mapping(tmp_path / "m.yaml")
    assert load_mapping(ROOT / "config" / "import_bag_example.yaml").agents[0].name == "cav_0"


def test_real_sustech_sweeps_with_their_json_labels(tmp_path: Path) -> None:
    """The real 40-beam sweeps (the padded PCD record) and SUSTechPOINTS labels, one bag."""
    pcds = sorted((DATA / "sustech_sample" / "lidar").glob("*.pcd"))
    assert len(pcds) == 4
    w = _Writer(tmp_path / "sus", "mcap")
    cc = CloudClasses.from_typestore(w.ts)
    T_map_lidar = se3([100.0, 50.0, 2.0])
    t0 = 1_650_000_000 * 1_000_000_000
    w.put("/tf_static", "tf2_msgs/msg/TFMessage", t0,
          tf_message_rosbags(w.ts, [TfEdge("map", "lidar", t0, T_map_lidar)]))
    for k, p in enumerate(pcds):
        s = t0 + k * 100 * MS
        w.put("/points_raw", "sensor_msgs/msg/PointCloud2", s, cloud_msg(cc, read_pcd(p), s,
                                                                       "lidar"))
    w.close()
    (tmp_path / "m.yaml").write_text(f"""
agents: [{{name: cav_0, points_topic: /points_raw, sensor_height: 1.9}}]
labels: {{source: sustech, dir: {DATA / 'sustech_sample' / 'label'}}}
""")
    st = import_bag(tmp_path / "sus", load_mapping(tmp_path / "m.yaml"), tmp_path / "out")
    # Car 35 + Truck 4 + Bus 3 kept; Motor 4, Rider 14, Pedestrian 27 dropped (not vehicles)
    assert st.frames == 4 and st.objects == 42 and st.skipped["label_class_dropped"] == 45
    got = list(BagReader(tmp_path / "out").frames())
    lab, _ = read_sustech_labels(DATA / "sustech_sample" / "label" / "000950.json")
    np.testing.assert_allclose(got[0].gt_boxes[:, :3], lab.boxes[:, :3] + [100.0, 50.0, 2.0],
                               atol=1e-6)
    assert set(got[0].gt_classes) <= {"car", "truck", "bus"}
    # ids are the annotation's stable obj_id: a car seen in all 4 sweeps keeps its id
    common = set.intersection(*(set(f.gt_ids.tolist()) for f in got))
    assert len(common) >= 5
    # labelled cars hold real points (the boxes and the cloud agree)
    inside = points_in_boxes(got[0].clouds["cav_0"][:, :3].astype(np.float64),
                             transform_boxes(inv_se3(got[0].poses["cav_0"]), got[0].gt_boxes))
    assert (inside.sum(axis=0) >= 10).mean() > 0.8


def test_real_kitti_scans_with_camera_frame_labels(tmp_path: Path) -> None:
    kitti = DATA / "kitti_sample"
    w = _Writer(tmp_path / "k", "mcap")
    cc = CloudClasses.from_typestore(w.ts)
    t0 = 1_300_000_000 * 1_000_000_000
    w.put("/tf_static", "tf2_msgs/msg/TFMessage", t0,
          tf_message_rosbags(w.ts, [TfEdge("map", "velo_link", t0, se3([0.0, 0.0, 1.73]))]))
    for k in range(2):
        pts = np.fromfile(kitti / "velodyne" / f"{k:06d}.bin", dtype="<f4").reshape(-1, 4)
        s = t0 + k * 100 * MS
        w.put("/kitti/velo", "sensor_msgs/msg/PointCloud2", s, cloud_msg(cc, pts, s, "velo_link"))
    w.close()
    (tmp_path / "m.yaml").write_text(f"""
agents: [{{name: cav_0, points_topic: /kitti/velo, sensor_height: 1.73}}]
labels: {{source: kitti, dir: {kitti / 'label_2'}, calib: {kitti / 'calib'},
          classes: {{Car: car, Van: van, Truck: truck, Pedestrian: pedestrian}}}}
""")
    # 6 label files for 2 sweeps: the 4 without a sweep are reported
    st = import_bag(tmp_path / "k", load_mapping(tmp_path / "m.yaml"), tmp_path / "out")
    assert st.frames == 2 and st.skipped["label_without_sweep"] == 1
    fr = list(BagReader(tmp_path / "out").frames())
    # 000000: one pedestrian (1.2 x 0.48 x 1.89 at 8.4 m): its points are inside the box
    assert fr[0].gt_classes == ["pedestrian"]
    b = transform_boxes(inv_se3(fr[0].poses["cav_0"]), fr[0].gt_boxes)
    assert b[0, 3:6] == pytest.approx([1.2, 0.48, 1.89])
    n_in = points_in_boxes(fr[0].clouds["cav_0"][:, :3].astype(np.float64), b).sum()
    assert n_in > 300
    assert 8.0 < np.hypot(*b[0, :2]) < 9.0


def train_one_step_and_evaluate(tmp_path: Path, bag: Path) -> None:
    """One real training step (tiny config) on an imported 3-frame bag, then v2x-ahd-eval on it.

    Shared by the import-bag and import-dair end-to-end tests.
    """
    from test_train import tiny_yaml

    from v2x_ahd_ros.eval.cli import main as eval_main
    from v2x_ahd_ros.train.cli import main as train_main

    out = tmp_path / "run"
    assert train_main(["--config", str(tiny_yaml(tmp_path)), "--data", str(bag), "--out",
                       str(out), "--epochs", "1", "--max-iters", "1", "--no-progress",
                       "--device", "cpu", "--threads", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iterations"] == 1 and summary["skipped"]["unreadable_samples"] == 0
    # Inside the tiny grid the only vehicle is the ego's own car: protocol opencood scores it,
    # protocol v2 (the default) knows it is the ego and scores nothing.
    for protocol, n_gt in (("opencood", 3), ("v2", 0)):
        js = tmp_path / f"eval_{protocol}.json"
        assert eval_main(["--checkpoint", str(out / "last.pt"), "--bags", str(bag),
                          "--protocol", protocol, "--out-json", str(js)]) == 0
        rep = json.loads(js.read_text())
        assert rep["counts"]["frames"] == 3 and rep["counts"]["gt"] == n_gt, rep["counts"]


def test_imported_robot_bag_trains_one_step_and_evaluates(tmp_path: Path) -> None:
    """import-bag -> one real training step (tiny config) -> v2x-ahd-eval on the imported bag."""
    write_robot_bag(tmp_path / "robot", "mcap")
    (tmp_path / "map.yaml").write_text(MAPPING)
    bag = tmp_path / "imported"
    r = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.importer.user_bag", str(tmp_path /
                        "robot"), "--mapping", str(tmp_path / "map.yaml"), "--out", str(bag)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "3 frames, 6 sweeps" in r.stdout
    train_one_step_and_evaluate(tmp_path, bag)


def test_cloud_in_base_link_and_an_agent_world_frame_placed_through_tf(tmp_path: Path) -> None:
    """Clouds published in base_link are moved into the sensor frame; an agent whose world is
    'site' is placed in 'map' through a static map -> site edge; labels matched by a stamps file."""
    rng = np.random.default_rng(3)
    w = _Writer(tmp_path / "b", "sqlite3")
    cc = CloudClasses.from_typestore(w.ts)
    t0 = 1_700_000_000 * 1_000_000_000
    T_map_site = se3([100.0, -40.0, 0.0], [0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    w.put("/tf_static", "tf2_msgs/msg/TFMessage", t0, tf_message_rosbags(w.ts, [
        TfEdge("map", "site", t0, T_map_site), TfEdge("base_link", "velodyne", t0, T_BASE_VELO)]))
    truth = []
    for k in range(3):
        s = t0 + k * 100 * MS
        T_site_base = se3([5.0 * k, 1.0, 0.0], [0.0, 0.0, np.sin(0.05 * k), np.cos(0.05 * k)])
        w.put("/tf", "tf2_msgs/msg/TFMessage", s, tf_message_rosbags(
            w.ts, [TfEdge("site", "base_link", s, T_site_base)]))
        pts_v = rng.uniform(-30, 30, (400, 4)).astype(np.float32)
        pts_v[:, 3] = 0.5
        pts_b = pts_v.copy()
        pts_b[:, :3] = (pts_v[:, :3].astype(np.float64) @ T_BASE_VELO[:3, :3].T
                        + T_BASE_VELO[:3, 3]).astype(np.float32)
        w.put("/points_base", "sensor_msgs/msg/PointCloud2", s, cloud_msg(cc, pts_b, s,
                                                                        "base_link"))
        truth.append((pts_v, T_map_site @ T_site_base @ T_BASE_VELO))
    w.close()
    labels = tmp_path / "labels"
    labels.mkdir()
    for k in (0, 2):                       # labels for the 1st and 3rd sweep only
        (labels / f"{k:06d}.json").write_text(json.dumps([{
            "psr": {"position": {"x": 10.0 + k, "y": 2.0, "z": -1.0},
                    "scale": {"x": 4.0, "y": 1.8, "z": 1.5},
                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.3}},
            "obj_type": "Car", "obj_id": "7"}]))
    (tmp_path / "stamps.txt").write_text(f"{t0 / 1e9:.3f}\n{(t0 + 200 * MS) / 1e9:.3f}\n")
    (tmp_path / "m.yaml").write_text("""
agents: [{name: cav_0, points_topic: /points_base, sensor_frame: velodyne, world_frame: site,
          sensor_height: 1.6}]
labels: {source: sustech, dir: labels, match: stamps, stamps_file: stamps.txt}
""")
    st = import_bag(tmp_path / "b", load_mapping(tmp_path / "m.yaml"), tmp_path / "out")
    assert st.frames == 3 and st.objects == 2
    assert st.skipped["frame_without_labels"] == 1
    got = list(BagReader(tmp_path / "out").frames())
    for g, (pts_v, T) in zip(got, truth, strict=True):
        np.testing.assert_allclose(g.clouds["cav_0"][:, :3], pts_v[:, :3], atol=2e-5)
        np.testing.assert_allclose(g.poses["cav_0"], T, atol=1e-9)
    np.testing.assert_allclose(got[2].gt_boxes[0, :3],
                               (truth[2][1] @ [12.0, 2.0, -1.0, 1.0])[:3], atol=1e-9)
    assert got[0].gt_ids.tolist() == [7] and len(got[1].gt_ids) == 0
