"""Core objects of the nodes without ROS: encoder/fusion cores on a tiny random-init model,
gathering rules, bad input, markers and diagnostics; live core == offline model path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from v2x_ahd_ros.data.dataset import collate
from v2x_ahd_ros.data.view import build_sample
from v2x_ahd_ros.features import FeatureSpec, decode_feature, wire_roundtrip
from v2x_ahd_ros.geometry import se2_to_matrix
from v2x_ahd_ros.model.inference import detect_batch
from v2x_ahd_ros.runtime.diagnostics import Diagnostics, ThrottledLog
from v2x_ahd_ros.runtime.encoder_core import EncoderCore, EncoderParams, PoseBuffer, subsample
from v2x_ahd_ros.runtime.fusion_core import FusionCore, FusionParams
from v2x_ahd_ros.runtime.markers import DELETEALL, LINE_LIST, TEXT_VIEW_FACING, marker_dicts
from v2x_ahd_ros.runtime.model_runner import ModelRunner
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, toy_frame

MS = 1_000_000
T0 = 1_000_000_000


@pytest.fixture(scope="module")
def runner(tmp_path_factory) -> ModelRunner:
    ck = make_random_checkpoint(tmp_path_factory.mktemp("ck") / "tiny.pt")
    return ModelRunner.from_checkpoint(ck, device="cpu")


@pytest.fixture(scope="module")
def scene():
    return toy_frame(T0)


@pytest.fixture(scope="module")
def feats(runner, scene):
    """Each agent's feature of the scene (encoded once per module)."""
    frame, infos = scene
    return _features(runner, frame, infos)


def _diag() -> tuple[Diagnostics, list[str]]:
    msgs: list[str] = []
    return Diagnostics("test", msgs.append, period_s=0.0), msgs


def _encoder(runner, info, diag, **kw) -> EncoderCore:
    return EncoderCore(EncoderParams(agent_id=info.name, agent_type=info.agent_type,
                                     sensor_height=info.sensor_height, **kw), runner, diag)


def _features(runner, frame, infos, stamp=T0):
    """Each agent's CooperativeFeature fields for ``frame`` through a fresh EncoderCore."""
    out = {}
    for info in infos:
        diag, _ = _diag()
        enc = _encoder(runner, info, diag)
        enc.on_pose(stamp, frame.poses[info.name], stamp)
        (o,) = enc.on_cloud(frame.clouds[info.name], stamp, stamp)
        out[info.name] = o.feature
    return out


def _offline(runner, frame, infos, ego="cav_0", mode="intermediate"):
    """The offline path on the same frame: the strategy's batched ``detect_batch`` (batched
    encode, the wire cast, fuse / merge, predict)."""
    s = build_sample(frame, infos, ego, runner.cfg.grid)
    det = detect_batch(runner.model, collate([s]), mode)[0]
    ego_h = next(i.sensor_height for i in infos if i.name == ego)
    shift = ego_h - runner.cfg.grid.ref_sensor_height
    boxes = det.boxes.numpy().astype(np.float64)
    boxes[:, 2] -= shift
    return s, boxes, det.scores.numpy()


# -- encoder core ----------------------------------------------------------------------------
def test_encoder_feature_matches_model_and_codec(runner, scene):
    frame, infos = scene
    rsu = infos[2]
    diag, _ = _diag()
    enc = _encoder(runner, rsu, diag)
    assert enc.on_pose(T0, frame.poses["rsu_0"], T0) == []
    (o,) = enc.on_cloud(frame.clouds["rsu_0"], T0, T0, frame_id="rsu_0/lidar")
    # the sequence starts at wall-clock microseconds (a restart continues above it)
    assert o.processing_ms > 0 and o.feature["sequence"] == o.sequence > 1_600_000_000_000_000
    d = decode_feature(o.feature, enc.spec)
    # The encoder applies the RSU's height normalization before the model.
    pts = frame.clouds["rsu_0"].copy()
    pts[:, 2] += np.float32(4.0 - 1.8)
    with torch.inference_mode():
        idx = torch.zeros(len(pts), 1)
        ref = runner.model.encode(torch.cat([idx, torch.from_numpy(pts)], 1), 1)[0].numpy()
    np.testing.assert_array_equal(d.tensor, wire_roundtrip(ref))
    assert d.agent_type == 1 and d.sensor_height == pytest.approx(4.0)
    np.testing.assert_allclose(d.T_map_sensor, frame.poses["rsu_0"])
    assert diag.counts["published"] == 1 and not diag.drops


def test_cloud_waits_for_its_pose_then_times_out(runner, scene):
    frame, infos = scene
    diag, msgs = _diag()
    enc = _encoder(runner, infos[0], diag, pose_tolerance_s=0.02, pose_wait_s=0.2)
    cloud = frame.clouds["cav_0"]
    assert enc.on_cloud(cloud, T0, T0) == []                       # no pose yet: waits
    out = enc.on_pose(T0 + 10 * MS, frame.poses["cav_0"], T0 + 5 * MS)   # within 20 ms
    assert len(out) == 1 and out[0].stamp_ns == T0
    assert enc.on_cloud(cloud, T0 + 100 * MS, T0 + 100 * MS) == []   # nearest pose 90 ms away
    assert enc.poll(T0 + 200 * MS) == []
    assert diag.drops["missing_pose"] == 0
    assert enc.poll(T0 + 400 * MS) == []
    assert diag.drops["missing_pose"] == 1
    assert any("no pose within 20 ms" in m and str(T0 + 100 * MS) in m for m in msgs)


def test_encoder_bad_clouds_and_stamps(runner, scene):
    frame, infos = scene
    diag, msgs = _diag()
    enc = _encoder(runner, infos[0], diag, max_points=1000, future_tolerance_s=0.5)
    cloud = frame.clouds["cav_0"]
    for k in range(6):
        enc.on_pose(T0 + k * 100 * MS, frame.poses["cav_0"], T0)
    assert len(enc.on_cloud(cloud, T0 + 100 * MS, T0)) == 1
    assert enc.on_cloud(cloud, T0 + 100 * MS, T0) == []             # same stamp again
    assert enc.on_cloud(cloud, T0, T0) == []                         # older
    assert enc.on_cloud(cloud, T0 + 5 * 10**9, T0) == []              # 5 s in the future
    assert enc.on_cloud(np.zeros((0, 4), np.float32), T0 + 200 * MS, T0) == []
    nan = np.full((50, 4), np.nan, np.float32)
    assert enc.on_cloud(nan, T0 + 200 * MS, T0) == []                # all NaN -> empty
    assert enc.on_cloud(np.zeros((10, 3), np.float32), T0 + 200 * MS, T0) == []
    assert dict(diag.drops) == {"repeated_stamp": 1, "out_of_order": 1, "future_stamp": 1,
                                "empty_cloud": 2, "malformed_cloud": 1}
    # Partly NaN and 10x too large: cleaned and subsampled, still published.
    big = np.concatenate([cloud] * 5)
    big[::7, 0] = np.nan
    (o,) = enc.on_cloud(big, T0 + 300 * MS, T0)
    assert o.n_points == 1000
    assert diag.counts["nonfinite_points"] == 2 and diag.counts["subsampled"] == 2
    assert any("subsampled deterministically" in m for m in msgs)
    assert any("5.000 s ahead" in m for m in msgs)


def test_subsample_is_deterministic_and_even():
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    a, b = subsample(pts, 4), subsample(pts.copy(), 4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[:, 0], [0, 12, 24, 36])
    assert subsample(pts, 20) is pts


def test_pose_buffer_nearest_within_tolerance():
    buf = PoseBuffer(size=3)
    for k in range(5):
        buf.add(k * 100, np.eye(4) * (k + 1))
    assert len(buf) == 3 and buf.latest_stamp == 400
    assert buf.match(290, 20)[0, 0] == 4          # stamp 300 (k = 3)
    assert buf.match(350, 20) is None
    assert buf.match(100, 1000)[0, 0] == 3                   # 0 and 100 were evicted


def test_late_and_early_encoder_outputs(runner, scene):
    frame, infos = scene
    diag, _ = _diag()
    late = _encoder(runner, infos[1], diag, mode="late")
    late.on_pose(T0, frame.poses["cav_1"], T0)
    (o,) = late.on_cloud(frame.clouds["cav_1"], T0, T0)
    ref_b, ref_s = runner.detect_local(frame.clouds["cav_1"], 1.8)
    assert len(o.boxes) > 0 and o.feature is None
    np.testing.assert_array_equal(o.boxes, ref_b)
    early = EncoderCore(EncoderParams(agent_id="cav_1", mode="early"), None, diag)
    early.on_pose(T0, frame.poses["cav_1"], T0)
    (o,) = early.on_cloud(frame.clouds["cav_1"], T0, T0)
    np.testing.assert_array_equal(o.points, frame.clouds["cav_1"])


# -- fusion core -----------------------------------------------------------------------------
def test_live_core_equals_offline_model(runner, scene, feats):
    frame, infos = scene
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", agents=("cav_0", "cav_1", "rsu_0")), runner,
                     diag)
    out = []
    for name in ("rsu_0", "cav_0", "cav_1"):        # arrival order does not matter
        out += fus.on_feature(feats[name], T0 + MS, topic_agent=name)
    assert len(out) == 1                              # fired as soon as all three arrived
    s, boxes, scores = _offline(runner, frame, infos)
    o = out[0]
    assert o.agents == s.agents == ["cav_0", "rsu_0", "cav_1"]   # ego, then by distance
    assert len(boxes) > 5
    np.testing.assert_allclose(o.boxes, boxes, atol=1e-4)
    np.testing.assert_allclose(o.scores, scores, atol=1e-4)
    # payload bytes as received: the encoder picks the smallest encoding (at most dense)
    assert o.bytes_received == sum(len(f["payload"]) for f in feats.values())
    assert o.bytes_received <= 3 * fus.spec.nbytes_dense
    assert o.frame_id == "cav_0/lidar" and o.stamp_ns == T0 and not diag.drops


def test_early_core_equals_offline_teacher(runner, scene):
    frame, infos = scene
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", mode="early",
                                  agents=("cav_0", "cav_1", "rsu_0")), runner, diag)
    out = []
    for info in infos:
        out += fus.on_points(info.name, T0, frame.clouds[info.name], 100, T0)
        out += fus.on_shared_pose(info.name, T0, frame.poses[info.name], T0)
    (o,) = out
    _, boxes, scores = _offline(runner, frame, infos, mode="early")
    assert len(boxes) > 5
    np.testing.assert_allclose(o.boxes, boxes, atol=1e-4)
    np.testing.assert_allclose(o.scores, scores, atol=1e-4)


def test_late_core_moves_boxes_to_ego_and_suppresses(runner):
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", mode="late", agents=("cav_0", "cav_1")),
                     None, diag, cfg=runner.cfg)
    T_ego, T_1 = se2_to_matrix(0, 0, 0, 1.8), se2_to_matrix(10, 2, np.pi / 2, 1.8)
    car_map = np.array([[12.0, 5.0, -1.0, 4.0, 1.8, 1.5, 0.2]])
    ego_boxes = car_map.copy()
    # The same car seen by cav_1 in its own frame (rotated 90 degrees, shifted).
    b1 = np.array([[3.0, -2.0, -1.0, 4.0, 1.8, 1.5, 0.2 - np.pi / 2]])
    out = fus.on_detections("cav_0", T0, ego_boxes, np.array([0.9]), 500, T0)
    out += fus.on_detections("cav_1", T0, np.concatenate([b1, [[-5, 0, -1, 4, 1.8, 1.5, 0]]]),
                             np.array([0.6, 0.8]), 500, T0)
    out += fus.on_shared_pose("cav_1", T0, T_1, T0)
    out += fus.on_shared_pose("cav_0", T0, T_ego, T0)
    (o,) = out
    assert len(o.boxes) == 2                        # duplicate suppressed, the other kept
    np.testing.assert_allclose(o.scores, [0.9, 0.8])
    np.testing.assert_allclose(o.boxes[0], car_map[0], atol=1e-9)
    np.testing.assert_allclose(o.boxes[1, :2], [10, -3], atol=1e-9)   # (-5, 0) seen by cav_1
    assert o.bytes_received == 1000


def _fields_at(feats, name, stamp, **over):
    f = {**feats[name], "header": {**feats[name]["header"], "stamp_ns": stamp}}
    f.update(over)
    return f


def test_fusion_gathering_rules(runner, scene, feats):
    frame, infos = scene
    diag, msgs = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", agents=("cav_0", "cav_1"), wait_s=0.05,
                                  max_age_s=0.15), runner, diag)
    # ego alone: waits for the window, then publishes ego-only detections
    assert fus.on_feature(_fields_at(feats, "cav_0", T0), T0) == []
    assert fus.poll(T0 + 40 * MS) == []
    (o,) = fus.poll(T0 + 60 * MS)
    assert o.agents == ["cav_0"] and len(o.boxes) > 0
    # unknown agent, agent/topic mismatch, bad model id
    fus.on_feature(_fields_at(feats, "rsu_0", T0 + 100 * MS), T0, topic_agent="rsu_0")
    fus.on_feature(_fields_at(feats, "cav_1", T0 + 100 * MS), T0, topic_agent="cav_0")
    fus.on_feature(_fields_at(feats, "cav_1", T0 + 100 * MS, model_id="x"), T0, "cav_1")
    # a stale one (older than the last ego sweep by more than max_age)
    fus.on_feature(_fields_at(feats, "cav_1", T0 - 500 * MS), T0, "cav_1")
    # duplicate agent for one stamp: the first is kept
    assert fus.on_feature(_fields_at(feats, "cav_1", T0 + 200 * MS), T0, "cav_1") == []
    fus.on_feature(_fields_at(feats, "cav_1", T0 + 200 * MS), T0, "cav_1")
    assert dict(diag.drops) == {"unknown_agent": 1, "agent_mismatch": 1, "model_id": 1,
                                "stale": 1, "duplicate_agent": 1}
    # the ego's sweep 200 ms: cav_1 already there -> fires at once with both
    (o,) = fus.on_feature(_fields_at(feats, "cav_0", T0 + 200 * MS), T0 + 210 * MS)
    assert o.agents == ["cav_0", "cav_1"] and o.stamp_ns == T0 + 200 * MS
    # the same (agent, stamp) again after it was fused is still a duplicate
    fus.on_feature(_fields_at(feats, "cav_1", T0 + 200 * MS), T0, "cav_1")
    assert diag.drops["duplicate_agent"] == 2
    # ego stamp going backwards
    assert fus.on_feature(_fields_at(feats, "cav_0", T0 + 100 * MS), T0 + 220 * MS) == []
    assert diag.drops["out_of_order"] == 1
    assert any("rsu_0" in m and "not in the agents list" in m for m in msgs)


def test_fusion_comm_range_and_max_agents(runner, scene, feats):
    frame, infos = scene
    diag, msgs = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", comm_range=70.0, max_agents=2), runner, diag)
    far = se2_to_matrix(80.0, 0.0, 0.0, 1.8)
    fus.on_feature(_fields_at(feats, "cav_1", T0, sensor_pose=far), T0, "cav_1")
    fus.on_feature(_fields_at(feats, "rsu_0", T0), T0, "rsu_0")
    fus.on_feature(_fields_at(feats, "cav_0", T0), T0)
    (o,) = fus.poll(T0 + 100 * MS)        # agents list empty: only the window fires frames
    assert o.agents == ["cav_0", "rsu_0"]
    assert diag.drops["out_of_range"] == 1 and any("80.0 m" in m for m in msgs)
    # max_agents=2: the nearer of two in-range agents is kept
    fus.on_feature(_fields_at(feats, "cav_1", T0 + 100 * MS), T0, "cav_1")
    fus.on_feature(_fields_at(feats, "rsu_0", T0 + 100 * MS), T0, "rsu_0")
    fus.on_feature(_fields_at(feats, "cav_0", T0 + 100 * MS), T0)
    (o,) = fus.poll(T0 + 200 * MS)
    assert o.agents == ["cav_0", "rsu_0"] and diag.drops["over_max_agents"] == 1


# -- markers and diagnostics -----------------------------------------------------------------
def test_markers_edges_labels_lifetime():
    boxes = np.array([[1.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.0], [5, 5, -1, 4, 2, 1.5, 1.0]])
    ms = marker_dicts(boxes, np.array([0.91, 0.5]), frame_id="cav_0/lidar", stamp_ns=T0,
                      lifetime_s=0.3)
    assert [m["action"] for m in ms][:1] == [DELETEALL]
    lines = [m for m in ms if m["type"] == LINE_LIST and m["action"] != DELETEALL]
    texts = [m for m in ms if m["type"] == TEXT_VIEW_FACING]
    assert len(lines) == 1 and lines[0]["points"].shape == (2 * 14 * 2, 3)
    assert [t["text"] for t in texts] == ["0.91", "0.50"]
    assert all(m["lifetime_s"] == 0.3 and m["frame_id"] == "cav_0/lidar" for m in ms)
    # the first box's bottom front edge: corners (x +- l/2, y - w/2, z - h/2)
    np.testing.assert_allclose(lines[0]["points"][:2], [[3, 1, -1.75], [3, 3, -1.75]])
    assert texts[0]["position"] == (1.0, 2.0, -1.0 + 0.75 + 0.8)
    assert len(marker_dicts(np.zeros((0, 7)), np.zeros(0), frame_id="f", stamp_ns=0)) == 1


def test_throttled_log_and_status():
    t = [0.0]
    out: list[str] = []
    log = ThrottledLog(out.append, period_s=1.0, clock=lambda: t[0])
    assert log("a", "one") and not log("a", "two") and log("b", "other")
    t[0] = 1.5
    assert log("a", "three")
    assert out == ["one", "other", "three (+1 similar suppressed)"]
    d = Diagnostics("n", out.append, period_s=10.0, clock=lambda: t[0])
    d.drop("stale", "x")
    d.drop("stale", "y")
    d.time("processing_ms", 5.0)
    st = d.status("hw")
    assert st.level == 1 and st.values["drop/stale"] == "2" and "stale=2" in st.message
    assert st.values["processing_ms/p50"] == "5.000"


def test_fusion_spec_rejects_other_grid(runner, scene, feats):
    frame, infos = scene
    other = FeatureSpec(shape=runner.feature_shape, grid={**feats["cav_0"]["grid"], "x_min": 0.0},
                        model_id=runner.model_id)
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0"), runner, diag, spec=other)
    assert fus.on_feature(feats["cav_0"], T0) == [] and diag.drops["grid"] == 1


def test_staged_pipeline_is_the_model_computation(runner, scene, feats):
    """The benchmarks' stage-by-stage path computes exactly what the nodes compute."""
    from v2x_ahd_ros.runtime.profiling import AGENT_STAGES, EGO_STAGES, StagedPipeline, StageTimes

    frame, infos = scene
    pipe = StagedPipeline(runner.model, runner.cfg, torch.device("cpu"), runner.model_id)
    times = StageTimes()
    fields = [pipe.agent_side(frame.clouds[i.name], frame.poses[i.name], i.sensor_height, times,
                              agent_id=i.name)[0] for i in infos]
    for f, i in zip(fields, infos, strict=True):
        assert f["payload"] == feats[i.name]["payload"]
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0"), runner, diag)
    for i in infos:
        fus.on_feature(feats[i.name], T0, i.name)
    (o,) = fus.poll(T0 + 10**9)
    by_name = {i.name: f for i, f in zip(infos, fields, strict=True)}
    boxes, scores = pipe.ego_side([by_name[a] for a in o.agents], times)
    stages = set(AGENT_STAGES) | set(EGO_STAGES)
    assert set(times.ms) == stages | {f"{k}/cpu" for k in stages}
    assert all(times.median(k) >= 0 for k in times.ms)
    assert len(boxes) > 5
    np.testing.assert_allclose(boxes, o.boxes, atol=1e-5)     # ego at 1.8 m: no z shift
    np.testing.assert_allclose(scores, o.scores, atol=1e-6)


def test_ego_alone_in_the_agents_list_fires_at_once(runner, scene, feats):
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", agents=("cav_0",), wait_s=5.0), runner, diag)
    (o,) = fus.on_feature(feats["cav_0"], T0)          # nobody else expected: no waiting
    assert o.agents == ["cav_0"]


# -- review fixes: each of these failed before the fix ---------------------------------------
def test_mirrored_or_projective_pose_is_not_rigid(runner, scene):
    frame, infos = scene
    diag, msgs = _diag()
    enc = EncoderCore(EncoderParams(agent_id="cav_1", mode="early"), None, diag)
    mirror = frame.poses["cav_1"] @ np.diag([1.0, -1.0, 1.0, 1.0])   # orthonormal, det -1
    skewed = frame.poses["cav_1"].copy()
    skewed[3, 0] = 0.5                                                # not an SE(3) matrix
    assert enc.on_pose(T0, mirror, T0) == [] and enc.on_pose(T0, skewed, T0) == []
    assert diag.drops["bad_pose"] == 2 and len(enc.poses) == 0
    assert enc.on_cloud(frame.clouds["cav_1"], T0, T0) == []          # still waits for a pose


def test_feature_with_mirrored_pose_is_dropped(runner, scene, feats):
    frame, _ = scene
    diag, msgs = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0"), runner, diag)
    mirror = frame.poses["cav_1"] @ np.diag([1.0, -1.0, 1.0, 1.0])
    assert fus.on_feature(_fields_at(feats, "cav_1", T0, sensor_pose=mirror), T0, "cav_1") == []
    assert dict(diag.drops) == {"pose": 1} and "cav_1" in msgs[0] and str(T0) in msgs[0]


def test_encoder_shares_only_xyzi_columns(scene):
    frame, _ = scene
    diag, _ = _diag()
    enc = EncoderCore(EncoderParams(agent_id="cav_1", mode="early"), None, diag)
    cloud = frame.clouds["cav_1"]
    ring = np.concatenate([cloud, np.ones((len(cloud), 2), np.float32)], axis=1)   # (N, 6)
    enc.on_pose(T0, frame.poses["cav_1"], T0)
    (o,) = enc.on_cloud(ring, T0, T0)
    np.testing.assert_array_equal(o.points, cloud)


def test_fusion_refuses_malformed_shared_cloud(runner):
    diag, msgs = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", mode="early"), runner, diag)
    assert fus.on_points("cav_1", T0, np.zeros(12, np.float32), 48, T0) == []
    assert fus.on_points("cav_1", T0 + 1, np.zeros((5, 3), np.float32), 60, T0) == []
    assert dict(diag.drops) == {"malformed_cloud": 2} and "(5, 3)" in msgs[1]


def test_fusion_buffer_overflow_is_counted(runner, scene, feats):
    diag, msgs = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", buffer_per_agent=3), runner, diag)
    for k in range(5):       # the ego is silent: cav_1's contributions pile up
        assert fus.on_feature(_fields_at(feats, "cav_1", T0 + k * 100 * MS), T0, "cav_1") == []
    assert dict(diag.drops) == {"buffer_overflow": 2}
    assert len(fus._buf["cav_1"]) == 3 and min(fus._buf["cav_1"]) == T0 + 200 * MS
    assert str(T0) in msgs[0] and "max 3" in msgs[0]


def test_lagging_ego_still_fuses_an_agent_that_ran_ahead(runner, scene, feats):
    """The ego's sweeps arrive 12 frames (1.2 s) behind another agent's features (its encoder
    catching up a queue): every ego frame still fuses that agent, nothing is dropped."""
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", agents=("cav_0", "cav_1"), wait_s=0.05,
                                  max_age_s=0.15), runner, diag)
    lag, fused = 12, []
    for k in range(lag + 8):
        now = T0 + k * 100 * MS
        fus.on_feature(_fields_at(feats, "cav_1", now), now, "cav_1")
        if k >= lag:
            ego_stamp = T0 + (k - lag) * 100 * MS
            fused += [o.agents for o in fus.on_feature(_fields_at(feats, "cav_0", ego_stamp),
                                                       now)]
    assert fused == [["cav_0", "cav_1"]] * 8, fused
    assert not diag.drops, dict(diag.drops)


def test_deferred_frames_fuse_oldest_first_and_drop_what_lags(runner, scene, feats):
    """deferred (the node): due frames wait for flush(), which fuses them one at a time, oldest
    first; a node that fell behind (8 ego sweeps and their partner features taken at once)
    drops, as ``behind``, the frames more than max_lag_s older than the newest due one; a due
    frame keeps its place in the ordering rules and the input it had when it became due."""
    diag, msgs = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", agents=("cav_0", "cav_1"), wait_s=0.05,
                                  max_age_s=0.15, deferred=True, max_lag_s=0.25), runner, diag)
    now = T0 + 800 * MS
    for k in range(8):
        stamp = T0 + k * 100 * MS
        assert fus.on_feature(_fields_at(feats, "cav_1", stamp), now, "cav_1") == []
        assert fus.on_feature(_fields_at(feats, "cav_0", stamp), now, "cav_0") == []
    assert fus.due_count == 8
    fused = []
    while out := fus.flush():
        fused += [(o.stamp_ns - T0) // MS for o in out]
        assert out[0].agents == ["cav_0", "cav_1"]
    assert fused == [500, 600, 700], fused          # 700 - 250 ms: 500 is the oldest kept
    assert diag.drops["behind"] == 5, dict(diag.drops)
    assert any(str(T0) in m and "max_lag 0.25 s" in m for m in msgs)
    # A due frame that waits for flush() counts for ordering: its stamp again is refused.
    fus.on_feature(_fields_at(feats, "cav_0", T0 + 800 * MS), now, "cav_0")
    assert fus.poll(now + 60 * MS) == [] and fus.due_count == 1   # due (window passed)
    fus.on_feature(_fields_at(feats, "cav_0", T0 + 800 * MS), now, "cav_0")
    assert diag.drops["duplicate_agent"] == 1
    # Its input was fixed when it became due: a partner arriving while it waits is not in it.
    fus.on_feature(_fields_at(feats, "cav_1", T0 + 800 * MS), now, "cav_1")
    (o,) = fus.flush()
    assert o.stamp_ns == T0 + 800 * MS and o.agents == ["cav_0"]


def test_clouds_waiting_for_a_pose_are_capped(scene):
    frame, _ = scene
    diag, msgs = _diag()
    # A clock that never advances (use_sim_time without /clock): the wait alone never expires.
    enc = EncoderCore(EncoderParams(agent_id="cav_1", mode="early", max_pending=4,
                                    future_tolerance_s=-1.0), None, diag)
    for k in range(10):
        assert enc.on_cloud(frame.clouds["cav_1"], T0 + k * 100 * MS, T0) == []
    assert len(enc._pending) == 4 and diag.drops["missing_pose"] == 6
    assert any(str(T0) in m and "wait for a pose" in m for m in msgs)
    (o,) = enc.on_pose(T0 + 900 * MS, frame.poses["cav_1"], T0)   # the newest still goes out
    assert o.stamp_ns == T0 + 900 * MS


def test_payloads_waiting_for_a_shared_pose_are_capped(runner):
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", mode="early"), runner, diag)
    fus.pairer.size = 3
    pts = np.ones((5, 4), np.float32)
    for k in range(7):
        fus.on_points("cav_1", T0 + k * 100 * MS, pts, 80, T0)
    assert len(fus.pairer._items["cav_1"]) == 3 and diag.drops["missing_pose"] == 4


def test_marker_lifetime_is_exact_in_the_message():
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker, MarkerArray

    from v2x_ahd_ros.runtime.markers import build_marker_array

    boxes = np.array([[1.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.3]])
    arr = build_marker_array(marker_dicts(boxes, np.array([0.9]), frame_id="cav_0/lidar",
                                          stamp_ns=T0 + 7, lifetime_s=2.3),
                             MarkerArray, Marker, Point)
    # divmod(2.3, 1.0)[1] * 1e9 truncates to 299999999 ns
    assert [(m.lifetime.sec, m.lifetime.nanosec) for m in arr.markers] == [(2, 300_000_000)] * 3
    line = arr.markers[1]
    assert len(line.points) == 28 and (line.header.stamp.sec, line.header.stamp.nanosec) == (1, 7)
    ref = marker_dicts(boxes, np.array([0.9]), frame_id="f", stamp_ns=0)[1]["points"]
    np.testing.assert_array_equal([[p.x, p.y, p.z] for p in line.points], ref)


def test_repeated_stamp_of_a_waiting_cloud_is_counted(scene):
    frame, _ = scene
    diag, msgs = _diag()
    enc = EncoderCore(EncoderParams(agent_id="cav_1", mode="early"), None, diag)
    cloud = frame.clouds["cav_1"]
    assert enc.on_cloud(cloud[:100], T0, T0) == [] and enc.on_cloud(cloud, T0, T0) == []
    assert dict(diag.drops) == {"repeated_stamp": 1} and "already waiting" in msgs[0]
    (o,) = enc.on_pose(T0, frame.poses["cav_1"], T0)
    assert o.n_points == len(cloud)                      # the newer copy was kept


# -- strategies: live core == offline, for every strategy ------------------------------------
def _live(runner, frame, infos, mode):
    """Encoder cores of every agent + the fusion core of cav_0, all under ``mode``."""
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", mode=mode,
                                  agents=tuple(i.name for i in infos)), runner, diag)
    out = []
    for info in infos:
        enc = _encoder(runner, info, diag, mode=mode)
        enc.on_pose(T0, frame.poses[info.name], T0)
        (o,) = enc.on_cloud(frame.clouds[info.name], T0, T0)
        if o.feature is not None:
            out += fus.on_feature(o.feature, T0, topic_agent=info.name)
        else:
            if o.boxes is not None:
                out += fus.on_detections(info.name, T0, o.boxes, o.scores, 100, T0)
            else:
                out += fus.on_points(info.name, T0, o.points, 100, T0)
            out += fus.on_shared_pose(info.name, T0, o.T_map_sensor, T0)
    out += fus.poll(T0 + 10 * 10**9)
    return out, diag


@pytest.mark.parametrize("mode", ["late", "none"])
def test_live_strategy_equals_offline_strategy(runner, scene, mode):
    frame, infos = scene
    (o,), diag = _live(runner, frame, infos, mode)
    s, boxes, scores = _offline(runner, frame, infos, mode=mode)
    assert len(boxes) > 3
    np.testing.assert_allclose(o.boxes, boxes, atol=1e-4)
    np.testing.assert_allclose(o.scores, scores, atol=1e-4)
    if mode == "none":
        # The ego alone: the others' features are refused, counted under their reason.
        assert o.agents == ["cav_0"] and diag.drops["ego_only"] == len(infos) - 1
    else:
        assert o.agents == s.agents and not diag.drops


def test_none_differs_from_intermediate_when_others_see_more(runner, scene):
    frame, infos = scene
    _, b_none, _ = _offline(runner, frame, infos, mode="none")
    _, b_int, _ = _offline(runner, frame, infos, mode="intermediate")
    assert b_none.shape != b_int.shape or not np.allclose(b_none, b_int)


def test_fusion_core_passes_agent_types_and_delays(runner, scene, feats, monkeypatch):
    """Live: agent types from the feature messages, delays from the stamps (ego 0)."""
    seen = {}
    real = runner.fuse_detect

    def spy(maps, T, h, timings=None, **kw):
        seen.update(kw)
        return real(maps, T, h, timings, **kw)

    monkeypatch.setattr(runner, "fuse_detect", spy)
    diag, _ = _diag()
    fus = FusionCore(FusionParams(ego_id="cav_0", agents=("cav_0", "rsu_0"), max_age_s=0.2),
                     runner, diag)
    late_rsu = _fields_at(feats, "rsu_0", T0 - 40 * MS)
    out = fus.on_feature(feats["cav_0"], T0) + fus.on_feature(late_rsu, T0, "rsu_0")
    (o,) = out
    assert o.agents == ["cav_0", "rsu_0"]
    assert list(seen["agent_types"]) == [0, 1]
    np.testing.assert_allclose(seen["time_delay"], [0.0, 0.04], atol=1e-9)


def test_stage_timings_are_named_and_outputs_typed(runner, scene):
    from v2x_ahd_ros.model.detector import AGENT_STAGES, EGO_STAGES
    from v2x_ahd_ros.model.head import Detections, HeadOutput
    from v2x_ahd_ros.model.pillars import Pillars
    from v2x_ahd_ros.model.stages import AgentState, EgoInput, Timings, Warped, run_stages

    frame, _ = scene
    tm = Timings(cpu=True)
    fmap = runner.encode(frame.clouds["cav_0"], 1.8, tm)
    assert fmap.shape == runner.feature_shape               # from the config, no probe
    runner.fuse_detect([wire_roundtrip(fmap), wire_roundtrip(fmap)],
                       np.stack([np.eye(4), np.eye(4)]), 1.8, tm)
    names = [k for k in tm.ms if not k.endswith("/cpu")]
    assert names == [s for s in AGENT_STAGES + EGO_STAGES if s != "select"]
    assert all(tm.ms[k] >= 0 and f"{k}/cpu" in tm.ms for k in names)
    m = runner.model
    trace: list = []
    pts = torch.from_numpy(np.column_stack([np.zeros(len(frame.clouds["cav_0"]), np.float32),
                                            frame.clouds["cav_0"]]))
    with torch.inference_mode():
        st = run_stages(m.agent_stages(1), pts, trace=trace)
        run_stages(m.ego_stages(), EgoInput(st.wire, torch.tensor([1]), torch.eye(4)[None]),
                   trace=trace)
    kinds = dict(zip([n for n, _ in trace], [type(x) for _, x in trace], strict=True))
    assert kinds["pillars"] is Pillars and kinds["encoder"] is torch.Tensor
    assert kinds["compress"] is AgentState and kinds["warp"] is Warped
    assert kinds["head"] is HeadOutput and kinds["postprocess"] is list
    assert all(isinstance(d, Detections) for d in trace[-1][1])
    assert st.wire.shape[1:] == m.wire_shape and runner.feature_stride == m.cfg.student.neck_stride
