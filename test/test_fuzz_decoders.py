"""Fuzzing of every decoder with hypothesis: no crash other than the documented error type, no
hang, bounded memory.

Fixed seed (``derandomize``) and example counts, no example database, so the default suite is
reproducible and fast. Decoders and their documented errors:

* PointCloud2 (``pointcloud.cloud_to_xyzi``): PointCloudError;
* CooperativeFeature (``features.fields_from_msg`` + ``decode_feature``): FeatureError; the
  verifier (``security.Verifier.verify``): AuthError;
* Detection3DArray (``convert.detections.detections_to_boxes``): none for a well-typed message; CDR
  bytes (rosbags ``deserialize_cdr``) may raise, the callers count that as ``malformed``;
* bags (``bag.reader.BagReader`` on mutated mcap bytes, strict=False): nothing, problems counted;
  strict=True: BagError only;
* importer (``importer.opv2v.read_pcd`` / ``load_yaml``): PcdError / ValueError.

Memory: each example runs under tracemalloc (numpy reports its buffers to it) and must peak below
``PEAK_MB``; a header that announces 10^12 points must be refused before anything is allocated.
"""

from __future__ import annotations

import copy
import struct
import tracemalloc
from pathlib import Path
from types import SimpleNamespace as NS

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from v2x_ahd_ros.bag.layout import DETECTIONS_TYPE, AgentInfo
from v2x_ahd_ros.bag.reader import BagError, BagReader
from v2x_ahd_ros.bag.writer import ScenarioWriter
from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.convert.detections import detections_to_boxes
from v2x_ahd_ros.convert.pointcloud import PointCloudError, cloud_to_xyzi, xyzi_to_cloud_fields
from v2x_ahd_ros.features import (
    ENCODING_SPARSE_COO,
    GRID_KEYS,
    FeatureError,
    FeatureSpec,
    decode_feature,
    encode_feature,
    fields_from_msg,
    fill_feature_msg,
)
from v2x_ahd_ros.geometry import se3
from v2x_ahd_ros.importer.opv2v import PcdError, load_yaml, read_pcd
from v2x_ahd_ros.msgs import get_typestore
from v2x_ahd_ros.security import AuthError, Signer, TrustStore, Verifier
from v2x_ahd_ros.security.keys import generate_key, trust_path

pytestmark = pytest.mark.timeout(300)

PEAK_MB = 64
FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=150,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
SLOW_FUZZ = settings(FUZZ, max_examples=40)

GRID = GridSpec(x_range=(-6.4, 6.4), y_range=(-3.2, 3.2), voxel=(0.8, 0.8))
SPEC = FeatureSpec.from_grid((3, 4, 8), GRID, 2, "m1")


def bounded(fn, *args, **kw):
    """Run ``fn`` under tracemalloc; assert the peak stays under PEAK_MB; return its result."""
    tracemalloc.start()
    try:
        return fn(*args, **kw)
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert peak < PEAK_MB * 2**20, f"{fn.__name__} peaked at {peak / 2**20:.0f} MB"


def mutate(data: bytes, edits: list[tuple[int, int]], cut: int | None) -> bytes:
    b = bytearray(data)
    for pos, val in edits:
        if b:
            b[pos % len(b)] = val
    if cut is not None and b:
        b = b[: cut % len(b)]
    return bytes(b)


EDITS = st.lists(st.tuples(st.integers(0, 2**31), st.integers(0, 255)), max_size=12)
CUT = st.one_of(st.none(), st.integers(0, 2**31))
U32 = st.one_of(st.integers(0, 64), st.sampled_from([2**31 - 1, 2**32 - 1, 2**31, 10**9]))
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


# -- PointCloud2 --------------------------------------------------------------------------------
def _field(name, offset, datatype, count):
    return NS(name=name, offset=offset, datatype=datatype, count=count)


cloud_fields = st.lists(
    st.builds(_field, st.sampled_from(["x", "y", "z", "intensity", "i", "rgb", "", "x"]),
              U32, st.integers(0, 12), st.integers(0, 5)),
    max_size=6)


@FUZZ
@given(fields=cloud_fields, point_step=U32, width=U32, height=U32, row_step=U32,
       big=st.booleans(), data=st.binary(max_size=512))
def test_fuzz_pointcloud2(fields, point_step, width, height, row_step, big, data):
    msg = NS(fields=fields, point_step=point_step, width=width, height=height,
             row_step=row_step, is_bigendian=big, data=data, is_dense=False)
    try:
        pts, stats = bounded(cloud_to_xyzi, msg)
    except PointCloudError:
        return
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4
    assert np.isfinite(pts[:, :3]).all() and ((pts[:, 3] >= 0) & (pts[:, 3] <= 1)).all()
    assert stats.n_out == len(pts)


@FUZZ
@given(edits=EDITS, cut=CUT, width=U32)
def test_fuzz_pointcloud2_mutated_valid_cloud(edits, cut, width):
    cf = xyzi_to_cloud_fields(np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32))
    msg = NS(fields=list(cf.fields), point_step=cf.point_step, width=width, height=1,
             row_step=cf.row_step, is_bigendian=False, data=mutate(cf.data, edits, cut))
    try:
        pts, _ = bounded(cloud_to_xyzi, msg)
    except PointCloudError:
        return
    assert np.isfinite(pts[:, :3]).all()


# -- CooperativeFeature ----------------------------------------------------------------------
def _blank_feature() -> NS:
    pose = NS(position=NS(x=0.0, y=0.0, z=0.0), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0))
    return NS(header=NS(stamp=NS(sec=0, nanosec=0), frame_id=""), agent_id="", agent_type=0,
              sensor_pose=pose, world_frame_id="", sensor_height=0.0,
              grid=NS(**{k: 0 for k in GRID_KEYS}), shape=[], dtype=0, encoding=0, payload=b"",
              sequence=0, model_id="", auth_scheme="", auth_tag=b"")


def _valid_feature(sparse: bool) -> NS:
    x = np.zeros(SPEC.shape, np.float32)
    x[:, 1, 2:5] = 1.5
    f = encode_feature(x, SPEC, agent_id="cav_1", agent_type=0, stamp_ns=10**9,
                       frame_id="cav_1/lidar", T_map_sensor=se3([1.0, 2.0, 1.8]),
                       sensor_height=1.8, sequence=7,
                       encoding=ENCODING_SPARSE_COO if sparse else 0)
    return fill_feature_msg(_blank_feature(), f)


@pytest.fixture(scope="module")
def signing(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    generate_key(d, "cav_1")
    return Signer.from_file(d / "cav_1.key", "cav_1"), TrustStore.load(trust_path(d))


@FUZZ
@given(sparse=st.booleans(), edits=EDITS, cut=CUT,
       shape=st.one_of(st.none(), st.lists(U32, max_size=4)),
       dtype=st.one_of(st.none(), st.integers(0, 255)),
       encoding=st.one_of(st.none(), st.integers(0, 255)),
       grid_key=st.sampled_from(GRID_KEYS), grid_val=st.one_of(st.none(), FLOATS),
       quat=st.one_of(st.none(), st.tuples(FLOATS, FLOATS, FLOATS, FLOATS)),
       pos=st.one_of(st.none(), st.tuples(FLOATS, FLOATS, FLOATS)),
       height=st.one_of(st.none(), FLOATS), agent=st.one_of(st.none(), st.text(max_size=8)),
       sign=st.booleans(), seq=st.integers(0, 2**64 - 1), tag=st.binary(max_size=80))
def test_fuzz_feature_message(signing, sparse, edits, cut, shape, dtype, encoding, grid_key,
                              grid_val, quat, pos, height, agent, sign, seq, tag):
    signer, trust = signing
    msg = _valid_feature(sparse)
    msg.payload = mutate(bytes(msg.payload), edits, cut)
    if shape is not None:
        msg.shape = shape
    if dtype is not None:
        msg.dtype = dtype
    if encoding is not None:
        msg.encoding = encoding
    if grid_val is not None:
        setattr(msg.grid, grid_key, grid_val)
    if quat is not None:
        o = msg.sensor_pose.orientation
        o.x, o.y, o.z, o.w = quat
    if pos is not None:
        p = msg.sensor_pose.position
        p.x, p.y, p.z = pos
    if height is not None:
        msg.sensor_height = height
    msg.sequence = seq
    if sign:
        try:
            signer.sign(msg)
        except (ValueError, OverflowError):   # a field the canonical layout cannot pack
            pass
    else:
        msg.auth_scheme, msg.auth_tag = "ed25519/1", tag
    if agent is not None:
        msg.agent_id = agent
    try:
        bounded(Verifier(trust).verify, msg, 0)
    except AuthError:
        pass
    try:
        fields = bounded(fields_from_msg, msg)
        f = bounded(decode_feature, fields, SPEC)
    except FeatureError:
        return
    assert f.tensor.shape == SPEC.shape and np.isfinite(f.tensor).all()


def test_fuzz_feature_sparse_count_is_bounded_before_allocation():
    msg = _valid_feature(True)
    msg.payload = struct.pack("<I", 2**32 - 1) + bytes(16)
    with pytest.raises(FeatureError):
        bounded(decode_feature, fields_from_msg(msg), SPEC)


def test_fuzz_verifier_turns_unpackable_fields_into_auth_errors(signing):
    signer, trust = signing
    msg = signer.sign(_valid_feature(False))
    for edit in (lambda m: setattr(m, "agent_type", 300), lambda m: setattr(m, "shape", None),
                 lambda m: setattr(m.header.stamp, "sec", 2**40),
                 lambda m: setattr(m, "model_id", "x" * 70000)):
        m = copy.deepcopy(msg)
        edit(m)
        with pytest.raises(AuthError) as ei:
            Verifier(trust).verify(m, 0)
        assert ei.value.reason in ("malformed", "agent_type")


# -- Detection3DArray ------------------------------------------------------------------------
def _det_msg(ts, values, n_results, class_id, stamp):
    t = ts.types
    Pose, Point, Quat = (t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/Point"],
                         t["geometry_msgs/msg/Quaternion"])
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=stamp,
                                                                             nanosec=0),
                                      frame_id="cav_1/lidar")
    dets = []
    for i, v in enumerate(values):
        pose = Pose(position=Point(x=v[0], y=v[1], z=v[2]),
                    orientation=Quat(x=v[6], y=v[7], z=v[8], w=v[9]))
        hyp = t["vision_msgs/msg/ObjectHypothesisWithPose"](
            hypothesis=t["vision_msgs/msg/ObjectHypothesis"](class_id=class_id, score=v[10]),
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)))
        dets.append(t["vision_msgs/msg/Detection3D"](
            header=header, results=[hyp] * (n_results % 3),
            bbox=t["vision_msgs/msg/BoundingBox3D"](
                center=pose, size=t["geometry_msgs/msg/Vector3"](x=v[3], y=v[4], z=v[5])),
            id=str(i)))
    return t[DETECTIONS_TYPE](header=header, detections=dets)


@FUZZ
@given(values=st.lists(st.lists(FLOATS, min_size=11, max_size=11), max_size=6),
       n_results=st.integers(0, 5), class_id=st.text(max_size=6), edits=EDITS, cut=CUT)
def test_fuzz_detections(values, n_results, class_id, edits, cut):
    ts = get_typestore()
    msg = _det_msg(ts, values, n_results, class_id, 5)
    ds = bounded(detections_to_boxes, msg)
    assert ds.boxes.shape == (len(values), 7) and ds.scores.shape == (len(values),)
    raw = mutate(bytes(ts.serialize_cdr(msg, DETECTIONS_TYPE)), edits, cut)
    try:
        decoded = bounded(ts.deserialize_cdr, raw, DETECTIONS_TYPE)
    except Exception:  # noqa: BLE001 - rosbags raises several types; callers count "malformed"
        return
    ds = bounded(detections_to_boxes, decoded)
    assert ds.boxes.shape[1] == 7 and len(ds.scores) == len(ds.boxes)


# -- bag reader ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("bag") / "small"
    agents = [AgentInfo("cav_0", 0, 1.8), AgentInfo("rsu_0", 1, 5.0)]
    rng = np.random.default_rng(0)
    with ScenarioWriter(path, agents) as w:
        w.write_agents()
        for k in range(4):
            stamp = 10**9 + k * 10**8
            for j, a in enumerate(agents):
                pts = rng.normal(size=(24, 4)).astype(np.float32)
                pts[:, 3] = np.abs(pts[:, 3]) % 1
                w.write_sweep(a, stamp, pts, se3([5.0 * j, 0, a.sensor_height]))
            w.write_ground_truth(stamp, np.array([[1, 2, 0, 4, 2, 1.5, 0]]), [k], ["car"])
    (mcap,) = path.glob("*.mcap")
    return mcap.read_bytes()


def _read_all(path: Path, strict: bool) -> int:
    r = BagReader(path, strict=strict)
    return sum(1 for _ in r.frames())


@SLOW_FUZZ
@given(edits=EDITS, cut=CUT)
def test_fuzz_bag_reader_on_mutated_mcap(small_bag, tmp_path_factory, edits, cut):
    d = tmp_path_factory.mktemp("fuzzbag")
    f = d / "x.mcap"
    f.write_bytes(mutate(small_bag, edits, cut))
    # lenient: problems are counted; BagError only when nothing can be read (no agents at all)
    try:
        n = bounded(_read_all, f, False)
        assert 0 <= n <= 4
    except BagError as exc:
        assert "agents" in str(exc) or "bag" in str(exc)
    try:
        bounded(_read_all, f, True)
    except BagError:
        pass


def test_fuzz_bag_reader_intact_bag_reads_all_frames(small_bag, tmp_path):
    f = tmp_path / "x.mcap"
    f.write_bytes(small_bag)
    assert _read_all(f, True) == 4


# -- importer --------------------------------------------------------------------------------
PCD_HEADER = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
              "COUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
              "DATA {kind}\n")


@FUZZ
@given(kind=st.sampled_from(["binary", "ascii"]), n=st.sampled_from([0, 3, 10**12, -1]),
       edits=EDITS, cut=CUT, body=st.binary(max_size=64))
def test_fuzz_read_pcd(tmp_path_factory, kind, n, edits, cut, body):
    pts = np.arange(12, dtype=np.float32).reshape(3, 4)
    data = pts.tobytes() if kind == "binary" else "\n".join(
        " ".join(str(v) for v in row) for row in pts).encode()
    raw = mutate(PCD_HEADER.format(n=n, kind=kind).encode() + data + body, edits, cut)
    f = tmp_path_factory.mktemp("pcd") / "x.pcd"
    f.write_bytes(raw)
    try:
        out = bounded(read_pcd, f)
    except PcdError:
        return
    assert out.ndim == 2 and out.shape[1] == 4 and np.isfinite(out[:, :3]).all()


@FUZZ
@given(text=st.one_of(st.text(max_size=200), st.binary(max_size=200)))
def test_fuzz_load_yaml(tmp_path_factory, text):
    f = tmp_path_factory.mktemp("yaml") / "x.yaml"
    if isinstance(text, str):
        f.write_text("lidar_pose: [1, 2, 3, 0, 0, 0]\nvehicles: {}\n" + text, encoding="utf-8")
    else:
        f.write_bytes(text)
    try:
        data = bounded(load_yaml, f)
    except ValueError:
        return
    assert isinstance(data, dict)
