"""Bad input on the reader side: every case is skipped/counted with a warning naming the problem."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

from v2x_ahd_ros.bag.layout import CLOUD_TYPE, AgentInfo, points_topic
from v2x_ahd_ros.bag.reader import BagError, BagReader
from v2x_ahd_ros.bag.writer import ScenarioWriter
from v2x_ahd_ros.geometry import se3
from v2x_ahd_ros.msgs import get_typestore

AGENTS = [AgentInfo("cav_0", 0, 1.8), AgentInfo("rsu_0", 1, 5.0)]
T0 = 1_000_000_000
DT = 100_000_000


def _pts(n: int, seed: int) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 4)).astype(np.float32)
    p[:, 3] = np.abs(p[:, 3]) % 1.0  # intensity in [0, 1]
    return p


def _write(path: Path, n_frames: int = 5, n_pts: int = 32, agents_msg: bool = True,
           extra=None) -> Path:
    """Normal scenario; ``extra(writer, k, stamp)`` may add bad messages per frame."""
    with ScenarioWriter(path, AGENTS) as w:
        if agents_msg:
            w.write_agents()
        for k in range(n_frames):
            stamp = T0 + k * DT
            for j, a in enumerate(AGENTS):
                w.write_sweep(a, stamp, _pts(n_pts, k * 10 + j), se3([5.0 * j, 0, a.sensor_height]))
            w.write_ground_truth(stamp, np.array([[1, 2, 0, 4, 2, 1.5, 0]]), [k], ["car"])
            if extra is not None:
                extra(w, k, stamp)
    return path


def _raw_cloud(stamp: int, frame: str, *, point_step: int = 16, pts: np.ndarray | None = None
               ) -> bytes:
    ts = get_typestore()
    t = ts.types
    pts = _pts(4, 0) if pts is None else pts
    fields = [t["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
              for i, n in enumerate(("x", "y", "z", "intensity"))]
    msg = t[CLOUD_TYPE](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
            frame_id=frame),
        height=1, width=pts.shape[0], fields=fields, is_bigendian=False, point_step=point_step,
        row_step=point_step * pts.shape[0], data=np.frombuffer(pts.tobytes(), np.uint8),
        is_dense=True)
    return ts.serialize_cdr(msg, CLOUD_TYPE)


def _mcap(path: Path) -> Path:
    return path / f"{path.name}.mcap"


def test_truncated_bag_yields_readable_frames_then_reports(tmp_path: Path, caplog) -> None:
    path = _write(tmp_path / "cut", n_frames=40, n_pts=4000)  # several 1 MiB chunks
    f = _mcap(path)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    r = BagReader(path)
    with caplog.at_level(logging.WARNING, logger="v2x_ahd_ros.bag.reader"):
        frames = list(r.frames())
    assert 5 <= len(frames) < 40
    assert [fr.stamp_ns for fr in frames] == sorted(fr.stamp_ns for fr in frames)
    assert r.stats.corrupt and r.stats.counts["corrupt_file"] == 1
    assert str(f) in r.stats.errors[0] and "truncated" in r.stats.errors[0]
    assert any(str(f) in m and "truncated" in m for m in caplog.messages)
    # frames that were read are intact
    np.testing.assert_array_equal(frames[3].clouds["rsu_0"], _pts(4000, 31))
    with pytest.raises(BagError, match="truncated"):
        list(BagReader(path, strict=True).frames())


def test_corrupt_chunk_is_skipped_and_later_chunks_read(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = _write(tmp_path / "corrupt", n_frames=40, n_pts=4000)
    f = _mcap(path)
    with f.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 3
    data = bytearray(f.read_bytes())
    mid = chunks[1].chunk_start_offset + chunks[1].chunk_length // 2
    data[mid: mid + 400] = bytes(400)
    f.write_bytes(bytes(data))
    r = BagReader(path)
    frames = list(r.frames())
    assert r.stats.counts["corrupt_chunk"] == 1
    assert any("corrupt chunk" in e and str(f) in e for e in r.stats.errors)
    stamps = [fr.stamp_ns for fr in frames]
    assert stamps[0] == T0 and stamps[-1] == T0 + 39 * DT  # frames after the bad chunk survive
    assert len(frames) < 40


def test_sweep_without_pose_is_skipped_with_topic_and_stamp(tmp_path: Path, caplog) -> None:
    def extra(w: ScenarioWriter, k: int, stamp: int) -> None:
        if k == 2:  # a sweep of cav_0 at an extra stamp, with no pose
            w.write_raw(points_topic("cav_0"), CLOUD_TYPE, stamp + 50_000_000,
                        _raw_cloud(stamp + 50_000_000, "cav_0/lidar"))

    path = _write(tmp_path / "nopose", extra=extra)
    r = BagReader(path)
    with caplog.at_level(logging.WARNING, logger="v2x_ahd_ros.bag.reader"):
        frames = list(r.frames())
    assert len(frames) == 5  # the pose-less sweep makes no frame of its own
    assert r.stats.counts["sweep_without_pose"] == 1
    bad = T0 + 2 * DT + 50_000_000
    assert any("/cav_0/lidar/points" in m and str(bad) in m and "without a pose" in m
               for m in caplog.messages)


def test_unknown_topics_and_types_are_ignored_and_counted(tmp_path: Path) -> None:
    from mcap.writer import Writer as McapWriter

    ts = get_typestore()
    raw = ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String")

    def extra(w: ScenarioWriter, k: int, stamp: int) -> None:
        w.write_raw("/chatter", "std_msgs/msg/String", stamp, raw)

    path = _write(tmp_path / "unknown", extra=extra)
    # A second file with a schemaless channel: a type nobody can decode.
    extra_file = path / "extra.mcap"
    with extra_file.open("wb") as fh:
        mw = McapWriter(fh)
        mw.start(profile="ros2")
        cid = mw.register_channel("/mystery", "cdr", schema_id=0)
        mw.add_message(cid, log_time=T0, data=b"\x00\x01\x00\x00\x01\x02", publish_time=T0)
        mw.finish()
    meta = path / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    info["rosbag2_bagfile_information"]["relative_file_paths"].append("extra.mcap")
    meta.write_text(yaml.safe_dump(info))
    r = BagReader(path)
    frames = list(r.frames())
    assert len(frames) == 5
    assert r.stats.counts["unknown_topic"] == 5
    assert r.stats.counts["unknown_type"] == 1
    assert any("/mystery" in w and "cannot be decoded" in w for w in r.stats.warnings)
    assert any("/chatter" in w for w in r.stats.warnings)


def test_malformed_cloud_skipped_frame_kept(tmp_path: Path) -> None:
    with ScenarioWriter(tmp_path / "malformed", AGENTS) as w:
        w.write_agents()
        for k in range(3):
            stamp = T0 + k * DT
            w.write_sweep("rsu_0", stamp, _pts(8, k), se3([0, 0, 5.0]))
            if k == 1:  # point_step 8 < the 16 bytes of x, y, z, intensity
                w.write_raw(points_topic("cav_0"), CLOUD_TYPE, stamp,
                            _raw_cloud(stamp, "cav_0/lidar", point_step=8))
                pose = get_typestore().types["geometry_msgs/msg/PoseStamped"]
                hdr = get_typestore().types["std_msgs/msg/Header"]
                tt = get_typestore().types["builtin_interfaces/msg/Time"]
                P = get_typestore().types
                msg = pose(header=hdr(stamp=tt(sec=stamp // 10**9, nanosec=stamp % 10**9),
                                      frame_id="map"),
                           pose=P["geometry_msgs/msg/Pose"](
                               position=P["geometry_msgs/msg/Point"](x=0, y=0, z=1.8),
                               orientation=P["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1)))
                w.write_raw("/cav_0/pose", "geometry_msgs/msg/PoseStamped", stamp,
                            get_typestore().serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
            else:
                w.write_sweep("cav_0", stamp, _pts(8, k + 10), se3([1, 0, 1.8]))
    r = BagReader(tmp_path / "malformed")
    frames = list(r.frames())
    assert len(frames) == 3
    assert r.stats.counts["malformed_cloud"] == 1
    assert "cav_0" not in frames[1].clouds and "rsu_0" in frames[1].clouds
    assert "cav_0" in frames[0].clouds and "cav_0" in frames[2].clouds
    assert any("malformed PointCloud2" in m and "point_step 8" in m and str(T0 + DT) in m
               for m in r.stats.warnings)


def test_empty_and_all_nan_clouds_kept_as_empty_and_counted(tmp_path: Path) -> None:
    with ScenarioWriter(tmp_path / "empty", AGENTS) as w:
        w.write_agents()
        w.write_sweep("cav_0", T0, np.zeros((0, 4), np.float32), np.eye(4))
        w.write_sweep("rsu_0", T0, np.full((6, 4), np.nan, np.float32), np.eye(4))
        w.write_sweep("cav_0", T0 + DT, _pts(5, 1), np.eye(4))
    r = BagReader(tmp_path / "empty")
    frames = list(r.frames())
    assert len(frames) == 2
    assert frames[0].clouds["cav_0"].shape == (0, 4)
    assert frames[0].clouds["rsu_0"].shape == (0, 4)
    assert frames[0].clouds["rsu_0"].dtype == np.float32
    assert r.stats.counts["empty_cloud"] == 2 and r.stats.counts["nonfinite_points"] == 6
    assert any("all points non-finite" in m for m in r.stats.warnings)
    assert frames[0].gt_boxes.shape == (0, 7) and r.stats.counts["frame_without_gt"] == 2


def test_missing_agents_inferred_with_warning(tmp_path: Path, caplog) -> None:
    path = tmp_path / "noagents"
    with ScenarioWriter(path, AGENTS) as w:
        w._agents_pending = False  # simulate a recorder bag without /agents
        for k in range(2):
            for j, a in enumerate(AGENTS):
                w.write_sweep(a, T0 + k * DT, _pts(4, j), se3([j, 0, a.sensor_height]))
    r = BagReader(path)
    with caplog.at_level(logging.WARNING, logger="v2x_ahd_ros.bag.reader"):
        agents = r.agents
    assert [(a.name, a.agent_type) for a in agents] == [("cav_0", 0), ("rsu_0", 1)]
    assert agents[1].sensor_height == pytest.approx(5.0)
    assert r.stats.counts["missing_agents"] == 1
    assert any("no /agents" in m and str(path) in m for m in caplog.messages)
    assert len(list(r.frames())) == 2


def test_bag_without_agents_or_clouds_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "nothing"
    ts = get_typestore()
    raw = ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String")
    with ScenarioWriter(path, []) as w:
        w._agents_pending = False
        w.write_raw("/chatter", "std_msgs/msg/String", T0, raw)
    # An /agents connection exists but no message on it: still nothing to infer from.
    with pytest.raises(BagError, match="no /agents topic and no /<agent>/lidar/points"):
        _ = BagReader(path).agents


def test_unreadable_paths_and_missing_metadata(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such bag"):
        BagReader(tmp_path / "absent")
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(BagError, match="no .mcap files"):
        BagReader(tmp_path / "emptydir")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    r = BagReader(tmp_path / "junk.mcap")
    with pytest.raises(BagError, match="no /agents"):
        _ = r.agents
    assert r.stats.counts["corrupt_file"] == 1 and "junk.mcap" in r.stats.errors[0]
    path = _write(tmp_path / "nometa", n_frames=2)
    (path / "metadata.yaml").unlink()
    r = BagReader(path)
    assert r.stats.counts["missing_metadata"] == 1
    assert len(list(r.frames())) == 2


def test_out_of_order_recording_grouped_by_header_stamp(tmp_path: Path) -> None:
    """A recorder's log times differ from the stamps and sweeps arrive interleaved."""
    ts = get_typestore()
    t = ts.types

    def pose_raw(stamp: int, z: float) -> bytes:
        msg = t["geometry_msgs/msg/PoseStamped"](
            header=t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
                frame_id="map"),
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=0, y=0, z=z),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1)))
        return ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped")

    path = tmp_path / "recorded"
    log0 = 5 * 10**9  # log time = wall clock of the recorder, not the stamp
    with ScenarioWriter(path, AGENTS) as w:
        w.write_agents(log0)
        order = [("cav_0", 0), ("cav_0", 1), ("rsu_0", 0), ("rsu_0", 1), ("cav_0", 2),
                 ("rsu_0", 2), ("rsu_0", 0)]          # the last one is 2 frames late
        for j, (name, k) in enumerate(order):
            stamp = T0 + k * DT
            log_t = log0 + (j + 1) * 30_000_000
            w.write_raw(f"/{name}/lidar/points", CLOUD_TYPE, log_t,
                        _raw_cloud(stamp, f"{name}/lidar", pts=_pts(3, k)))
            w.write_raw(f"/{name}/pose", "geometry_msgs/msg/PoseStamped", log_t + 1,
                        pose_raw(stamp, 1.8))
    r = BagReader(path, reorder_window_ns=150_000_000)
    frames = list(r.frames())
    assert [f.stamp_ns for f in frames] == [T0, T0 + DT, T0 + 2 * DT]
    assert all(set(f.clouds) == {"cav_0", "rsu_0"} for f in frames)
    assert r.stats.counts["late_message"] == 2      # its cloud and its pose
    assert any("arrived after its frame was emitted" in m for m in r.stats.warnings)
    index = r.scan()
    fr = r.frame_at(index[1].stamp_ns, index[1].log_range)
    np.testing.assert_array_equal(fr.clouds["rsu_0"], frames[1].clouds["rsu_0"])


def _pose_raw(stamp: int, x: float) -> bytes:
    t = get_typestore().types
    msg = t["geometry_msgs/msg/PoseStamped"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
            frame_id="map"),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=0, z=1.8),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1)))
    return get_typestore().serialize_cdr(msg, "geometry_msgs/msg/PoseStamped")


def test_one_bad_gt_id_does_not_drop_the_frames_boxes(tmp_path: Path) -> None:
    # '--5' passed the old isdigit() test, then int() raised and every box of the frame was lost.
    boxes = np.array([[1, 2, 0, 4, 2, 1.5, 0], [8, 2, 0, 4, 2, 1.5, 0.5], [8, 9, 0, 4, 2, 1.5, 1]])
    with ScenarioWriter(tmp_path / "ids", AGENTS) as w:
        w.write_agents()
        w.write_sweep("cav_0", T0, _pts(8, 0), np.eye(4))
        w.write_ground_truth(T0, boxes, ["7", "--5", "1.5"], ["car", "van", "bus"])
    r = BagReader(tmp_path / "ids")
    (fr,) = list(r.frames())
    assert fr.gt_ids.tolist() == [7, -1, -1]
    np.testing.assert_allclose(fr.gt_boxes, boxes, atol=1e-12)
    assert r.stats.counts["bad_gt_id"] == 1 and r.stats.counts["bad_gt"] == 0


def test_unknown_cdr_encapsulation_is_reported_not_given_a_bogus_stamp(tmp_path: Path) -> None:
    raw = bytearray(_raw_cloud(T0 + DT, "cav_0/lidar"))
    raw[1] = 0x07                      # XCDR2 LE id: the stamp bytes would be read big-endian

    def extra(w: ScenarioWriter, k: int, stamp: int) -> None:
        if k == 1:
            w.write_raw(points_topic("cav_0"), CLOUD_TYPE, stamp, bytes(raw))

    r = BagReader(_write(tmp_path / "xcdr2", n_frames=3, extra=extra))
    frames = list(r.frames())
    assert [f.stamp_ns for f in frames] == [T0, T0 + DT, T0 + 2 * DT]   # no extra frame
    assert r.stats.counts["undecodable"] == 1
    assert any("/cav_0/lidar/points" in m and "encapsulation 0x0007" in m
               for m in r.stats.warnings)


def test_scan_drops_non_finite_poses_like_frames(tmp_path: Path) -> None:
    with ScenarioWriter(tmp_path / "nanpose", AGENTS) as w:
        w.write_agents()
        for k in range(2):
            stamp = T0 + k * DT
            w.write_sweep("rsu_0", stamp, _pts(8, k), se3([0, 0, 5.0]))
            w.write_raw(points_topic("cav_0"), CLOUD_TYPE, stamp, _raw_cloud(stamp, "cav_0/lidar"))
            w.write_raw("/cav_0/pose", "geometry_msgs/msg/PoseStamped", stamp,
                        _pose_raw(stamp, float("nan") if k == 1 else 1.0))
    r = BagReader(tmp_path / "nanpose")
    index = r.scan()
    assert [sorted(fi.sweeps) for fi in index] == [["cav_0", "rsu_0"], ["rsu_0"]]
    assert all(np.isfinite(T).all() for fi in index for T in fi.poses.values())
    assert any("non-finite pose" in m and str(T0 + DT) in m for m in r.stats.warnings)
    assert set(r.frame_at(index[1].stamp_ns).clouds) == set(index[1].sweeps)


def test_bad_intensity_scale_fails_at_construction(tmp_path: Path) -> None:
    path = _write(tmp_path / "scale", n_frames=1)
    with pytest.raises(ValueError, match="intensity_scale"):
        BagReader(path, intensity_scale="max")
    with pytest.raises(ValueError, match="positive"):
        BagReader(path, intensity_scale=0)
