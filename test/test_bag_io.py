"""Bag writer + streaming reader: round trip, interoperability (rosbags, mcap), compression."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.bag.layout import GT_TOPIC, AgentInfo, points_topic, pose_topic
from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.bag.writer import BagWriteError, ScenarioWriter
from v2x_ahd_ros.geometry import se3, yaw_to_quat
from v2x_ahd_ros.msgs import get_typestore

AGENTS = [AgentInfo("cav_0", 0, 1.8), AgentInfo("cav_1", 0, 1.7), AgentInfo("rsu_0", 1, 5.0)]
T0 = 1_700_000_000_000_000_000


def _scenario(n_frames: int, n_pts: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n_frames):
        stamp = T0 + k * 100_000_000
        clouds, poses = {}, {}
        for j, a in enumerate(AGENTS):
            pts = rng.uniform(-40, 40, (n_pts, 4)).astype(np.float32)
            pts[:, 3] = rng.uniform(0, 1, n_pts)
            clouds[a.name] = pts
            poses[a.name] = se3([10.0 * j + k, 2.0 * j, a.sensor_height], yaw_to_quat(0.3 * j))
        boxes = np.column_stack([rng.uniform(-30, 30, (4, 3)), rng.uniform(1.5, 5, (4, 3)),
                                 rng.uniform(-3, 3, 4)])
        frames.append((stamp, clouds, poses, boxes, np.arange(4) + 10 * k, ["car", "van",
                                                                               "truck", "bus"]))
    return frames


def _write(path: Path, frames, compress: bool = True) -> Path:
    with ScenarioWriter(path, AGENTS, compress=compress) as w:
        w.write_agents()
        for stamp, clouds, poses, boxes, ids, classes in frames:
            for a in AGENTS:
                w.write_sweep(a.name, stamp, clouds[a.name], poses[a.name])
            w.write_ground_truth(stamp, boxes, ids, classes)
    return path


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory):
    frames = _scenario(4, 64)
    return _write(tmp_path_factory.mktemp("bags") / "scn_small", frames), frames


def test_round_trip_identical(small_bag) -> None:
    path, frames = small_bag
    assert (path / "metadata.yaml").exists() and (path / f"{path.name}.mcap").exists()
    r = BagReader(path)
    assert r.agents == AGENTS
    got = list(r.frames())
    assert [f.stamp_ns for f in got] == [f[0] for f in frames]
    for fr, (_, clouds, poses, boxes, ids, classes) in zip(got, frames, strict=True):
        assert set(fr.clouds) == {a.name for a in AGENTS}
        for a in AGENTS:
            np.testing.assert_array_equal(fr.clouds[a.name], clouds[a.name])
            np.testing.assert_allclose(fr.poses[a.name], poses[a.name], atol=1e-12)
        np.testing.assert_allclose(fr.gt_boxes, boxes, atol=1e-9)
        np.testing.assert_array_equal(fr.gt_ids, ids)
        assert fr.gt_ids.dtype == np.int64 and fr.gt_classes == classes
    assert r.stats.counts["frames"] == 4 and r.stats.skipped() == {}
    assert r.name == "scn_small"


def test_readable_by_rosbags_anyreader(small_bag) -> None:
    from rosbags.highlevel import AnyReader

    path, frames = small_bag
    with AnyReader([path], default_typestore=get_typestore()) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics[points_topic("rsu_0")] == "sensor_msgs/msg/PointCloud2"
        conns = [c for c in reader.connections if c.topic == pose_topic("cav_1")]
        poses = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    assert len(poses) == len(frames)
    assert poses[2].pose.position.x == pytest.approx(frames[2][2]["cav_1"][0, 3])


def test_readable_by_mcap_ros2_decoder(small_bag) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, frames = small_bag
    with open(path / f"{path.name}.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        seen = {"agents": 0, "cloud": 0, "gt": 0}
        for _, channel, message, msg in reader.iter_decoded_messages():
            if channel.topic == "/agents":
                assert [a.name for a in msg.agents] == ["cav_0", "cav_1", "rsu_0"]
                assert msg.agents[2].agent_type == 1
                seen["agents"] += 1
            elif channel.topic == points_topic("cav_0"):
                k = seen["cloud"]
                pts = np.frombuffer(bytes(msg.data), np.float32).reshape(-1, 4)
                np.testing.assert_array_equal(pts, frames[k][1]["cav_0"])
                assert msg.header.frame_id == "cav_0/lidar"
                assert message.log_time == frames[k][0]
                seen["cloud"] += 1
            elif channel.topic == GT_TOPIC:
                assert msg.detections[0].results[0].hypothesis.class_id == "car"
                assert msg.header.frame_id == "map"
                seen["gt"] += 1
    assert seen == {"agents": 1, "cloud": 4, "gt": 4}


def test_chunk_compression_shrinks_structured_clouds(tmp_path: Path) -> None:
    # Ring-ordered clouds (as a spinning LiDAR produces) compress; random floats hardly do.
    az = np.linspace(-np.pi, np.pi, 2000, endpoint=False)
    ring = np.column_stack([20 * np.cos(az), 20 * np.sin(az), np.full_like(az, -1.8),
                            np.round(np.abs(np.sin(3 * az)) * 255) / 255]).astype(np.float32)
    frames = _scenario(3, 10)
    for fr in frames:
        for a in AGENTS:
            fr[1][a.name] = ring
    big = _write(tmp_path / "plain", frames, compress=False)
    small = _write(tmp_path / "zstd", frames, compress=True)
    size = {p.name: (p / f"{p.name}.mcap").stat().st_size for p in (big, small)}
    assert size["zstd"] < 0.7 * size["plain"], size
    np.testing.assert_array_equal(next(BagReader(small).frames()).clouds["cav_0"], ring)


def test_quantized_sweeps_are_smaller_and_within_half_a_step(tmp_path: Path) -> None:
    frames = _scenario(3, 3000, seed=5)
    exact = _write(tmp_path / "exact", frames)
    path = tmp_path / "quant"
    with ScenarioWriter(path, AGENTS, quantize_m=0.004) as w:
        assert w.quant_step == 2.0**-8
        for stamp, clouds, poses, *_ in frames:
            for a in AGENTS:
                w.write_sweep(a.name, stamp, clouds[a.name], poses[a.name])
    got = next(BagReader(path).frames()).clouds["cav_0"]
    err = np.abs(got[:, :3] - frames[0][1]["cav_0"][:, :3])
    assert err.max() <= 2.0**-9 + 1e-6 and err.max() > 0
    np.testing.assert_array_equal(got[:, 3], frames[0][1]["cav_0"][:, 3])
    size = {p.name: (p / f"{p.name}.mcap").stat().st_size for p in (exact, path)}
    assert size["quant"] < 0.85 * size["exact"], size
    with pytest.raises(ValueError, match="quantize_m"):
        ScenarioWriter(tmp_path / "bad", AGENTS, quantize_m=0.0)


def test_record_stream_and_scene_assembler_are_usable_apart(small_bag) -> None:
    from v2x_ahd_ros.bag.records import McapRecordStream
    from v2x_ahd_ros.bag.scenes import SceneAssembler

    path, frames = small_bag
    stream = McapRecordStream(path)
    topics = [m.topic for m in stream.messages()]
    # /agents once, then per frame 3 x (cloud, pose, tf) + GT
    assert topics.count("/agents") == 1 and topics.count(GT_TOPIC) == 4
    assert topics.count(points_topic("rsu_0")) == 4 and topics.count("/tf") == 12
    lo, hi = frames[1][0], frames[2][0]
    seen = {m.log_time_ns for m in stream.seek({GT_TOPIC}, (lo, hi))}
    assert seen == {lo, hi}
    got = list(SceneAssembler(McapRecordStream(path)).frames())
    ref = list(BagReader(path).frames())
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in ref] == [f[0] for f in frames]
    for a, b in zip(got, ref, strict=True):
        for k in a.clouds:
            np.testing.assert_array_equal(a.clouds[k], b.clouds[k])


def test_frame_at_and_scan_match_streaming(small_bag) -> None:
    path, frames = small_bag
    r = BagReader(path)
    index = r.scan()
    assert [fi.stamp_ns for fi in index] == [f[0] for f in frames]
    assert all(fi.sweeps == {"cav_0", "cav_1", "rsu_0"} for fi in index)
    np.testing.assert_allclose(index[1].poses["rsu_0"], frames[1][2]["rsu_0"], atol=1e-12)
    fr = r.frame_at(index[2].stamp_ns, index[2].log_range)
    assert fr is not None and fr.stamp_ns == frames[2][0]
    np.testing.assert_array_equal(fr.clouds["cav_1"], frames[2][1]["cav_1"])
    np.testing.assert_array_equal(fr.gt_ids, frames[2][4])
    assert r.frame_at(T0 + 12345) is None


def test_write_raw_and_messages(tmp_path: Path) -> None:
    ts = get_typestore()
    t = ts.types
    msg = t["std_msgs/msg/String"](data="hello")
    raw = ts.serialize_cdr(msg, "std_msgs/msg/String")
    with ScenarioWriter(tmp_path / "raw", AGENTS[:1]) as w:
        w.write_agents(T0)
        w.write_raw("/chatter", "std_msgs/msg/String", T0 + 5, raw)
        with pytest.raises(BagWriteError, match="has type std_msgs/msg/String"):
            w.write_raw("/chatter", "std_msgs/msg/Int32", T0 + 6, raw)
        with pytest.raises(BagWriteError, match="unknown agent 'cav_9'"):
            w.write_sweep("cav_9", T0, np.zeros((1, 4), np.float32), np.eye(4))
        w.write_detections("cav_0", T0 + 7, np.array([[1, 2, 0, 4, 2, 1.5, 0.1]]), [0.8])
    r = BagReader(tmp_path / "raw")
    got = list(r.messages(["/chatter"]))
    assert len(got) == 1 and got[0].data == raw and got[0].log_time_ns == T0 + 5
    assert r.decode(got[0]).data == "hello"
    det = r.decode(next(r.messages(["/cav_0/detections"])))
    assert det.header.frame_id == "cav_0/lidar"
    assert det.detections[0].results[0].hypothesis.score == pytest.approx(0.8)
    with pytest.raises(BagWriteError, match="already exists"):
        ScenarioWriter(tmp_path / "raw", AGENTS).open()


def _peak_while_reading(path: Path) -> tuple[int, int]:
    r = BagReader(path)
    _ = r.agents
    tracemalloc.start()
    n = 0
    for fr in r.frames():
        n += 1
        del fr
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return n, peak


def test_reader_streams_with_bounded_memory(tmp_path: Path) -> None:
    # A bag 4x longer must not need more memory to read: the reader holds a chunk and a few
    # frames, never the bag. (Both bags span several 1 MiB chunks.)
    short = _write(tmp_path / "short", _scenario(20, 2000, seed=3))
    long = _write(tmp_path / "long", _scenario(80, 2000, seed=4))
    n_s, peak_s = _peak_while_reading(short)
    n_l, peak_l = _peak_while_reading(long)
    long_bytes = (long / "long.mcap").stat().st_size
    assert (n_s, n_l) == (20, 80)
    assert peak_l < 1.3 * peak_s, (peak_s, peak_l)
    assert peak_l < 0.6 * long_bytes, (peak_l, long_bytes)


def test_fill_detection_array_on_default_constructible_messages() -> None:
    """rclpy-style messages (default-constructed, attributes set afterwards), duck-typed."""
    from dataclasses import dataclass, field

    from v2x_ahd_ros.convert.detections import detections_to_boxes, fill_detection_array

    @dataclass
    class V:
        x: float = 0.0
        y: float = 0.0
        z: float = 0.0
        w: float = 1.0

    @dataclass
    class Pose:
        position: V = field(default_factory=V)
        orientation: V = field(default_factory=V)

    @dataclass
    class Stamp:
        sec: int = 0
        nanosec: int = 0

    @dataclass
    class Header:
        stamp: Stamp = field(default_factory=Stamp)
        frame_id: str = ""

    @dataclass
    class BBox:
        center: Pose = field(default_factory=Pose)
        size: V = field(default_factory=V)

    @dataclass
    class Hyp:
        class_id: str = ""
        score: float = 0.0

    @dataclass
    class PwC:
        pose: Pose = field(default_factory=Pose)

    @dataclass
    class HypWithPose:
        hypothesis: Hyp = field(default_factory=Hyp)
        pose: PwC = field(default_factory=PwC)

    @dataclass
    class Det:
        header: Header = field(default_factory=Header)
        results: list = field(default_factory=list)
        bbox: BBox = field(default_factory=BBox)
        id: str = ""

    @dataclass
    class Arr:
        header: Header = field(default_factory=Header)
        detections: list = field(default_factory=list)

    boxes = np.array([[1, 2, 0.5, 4, 2, 1.5, 0.3], [-5, 3, 0.2, 10, 2.5, 3, -2.0]])
    msg = fill_detection_array(Arr(), T0 + 3, "cav_0/lidar", boxes, [0.9, 0.4], ["car", "bus"],
                               [11, 12], Det, HypWithPose)
    assert msg.header.stamp.sec == T0 // 10**9 and msg.header.stamp.nanosec == 3
    ds = detections_to_boxes(msg)
    np.testing.assert_allclose(ds.boxes, boxes, atol=1e-12)
    np.testing.assert_allclose(ds.scores, [0.9, 0.4])
    assert ds.classes == ["car", "bus"] and ds.ids == ["11", "12"]
    with pytest.raises(ValueError, match="2 boxes but 1 scores"):
        fill_detection_array(Arr(), 0, "x", boxes, [0.9], None, None, Det, HypWithPose)


def test_failed_open_closes_and_removes_the_new_bag(tmp_path: Path) -> None:
    from rosbags.typesys import Stores
    from rosbags.typesys import get_typestore as plain_store

    path = tmp_path / "no_types"
    # A stock typestore has no v2x_ahd_msgs: open() fails at the first connection. It used to
    # leave the writer (and its .mcap) open and the directory behind, refusing every rerun.
    with pytest.raises(BagWriteError, match="AgentList is not registered"):
        with ScenarioWriter(path, AGENTS[:1], typestore=plain_store(Stores.ROS2_JAZZY)):
            pass
    assert not path.exists()
    with ScenarioWriter(path, AGENTS[:1]) as w:   # the rerun is accepted
        w.write_sweep("cav_0", T0, np.zeros((2, 4), np.float32), np.eye(4))
    assert (path / "metadata.yaml").exists()


def test_writer_errors_name_bag_topic_and_stamp(tmp_path: Path) -> None:
    w = ScenarioWriter(tmp_path / "errs", AGENTS[:1])
    with pytest.raises(BagWriteError, match="not open"):
        w.write_raw("/chatter", "std_msgs/msg/String", T0, b"")
    with w:
        with pytest.raises(ValueError, match=r"/cav_0/lidar/points @ 1.*\(N, 4\).*\(5, 3\)"):
            w.write_sweep("cav_0", T0, np.zeros((5, 3), np.float32), np.eye(4))
        with pytest.raises(ValueError, match=r"errs: /ground_truth/objects @ 1.*non-finite"):
            w.write_ground_truth(T0, np.full((1, 7), np.nan), [1], ["car"])
    with pytest.raises(BagWriteError, match="errs: topic /cav_0/lidar/points: writer is not open"):
        w.write_sweep("cav_0", T0, np.zeros((2, 4), np.float32), np.eye(4))   # after close
