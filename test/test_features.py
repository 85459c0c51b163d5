"""Feature codec: round trips, the fp16 wire cast, and every validation failure by reason."""

from __future__ import annotations

import types

import numpy as np
import pytest

from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.features import (
    DTYPE_FLOAT32,
    ENCODING_SPARSE_COO,
    FeatureError,
    FeatureSpec,
    decode_feature,
    encode_feature,
    fields_from_msg,
    fill_feature_msg,
    wire_roundtrip,
)
from v2x_ahd_ros.geometry import se2_to_matrix

GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.4, 0.4))
SHAPE = (4, 8, 16)


def _spec(**kw) -> FeatureSpec:
    return FeatureSpec.from_grid(kw.pop("shape", SHAPE), kw.pop("grid", GRID), kw.pop("stride", 4),
                                 kw.pop("model_id", "abc123"), **kw)


def _tensor(rng: np.random.Generator, shape=SHAPE) -> np.ndarray:
    return (rng.standard_normal(shape) * 3).astype(np.float32)


def _encode(t: np.ndarray, spec: FeatureSpec, **kw) -> dict:
    args = dict(agent_id="cav_1", agent_type=0, stamp_ns=1_700_000_000_123_456_789,
                frame_id="cav_1/lidar", T_map_sensor=se2_to_matrix(10.0, -3.0, 0.4, 1.9),
                sensor_height=1.8, sequence=7)
    args.update(kw)
    return encode_feature(t, spec, **args)


def test_dense_roundtrip_is_the_fp16_cast_exactly():
    rng = np.random.default_rng(0)
    t, spec = _tensor(rng), _spec()
    f = _encode(t, spec)
    assert len(f["payload"]) == spec.nbytes_dense == 4 * 8 * 16 * 2
    d = decode_feature(f, spec)
    assert d.tensor.dtype == np.float32 and d.tensor.shape == SHAPE
    np.testing.assert_array_equal(d.tensor, wire_roundtrip(t))
    assert np.abs(d.tensor - t).max() > 0          # fp16 really rounds
    assert np.abs(d.tensor - t).max() < 1e-2
    assert (d.agent_id, d.sequence, d.stamp_ns) == ("cav_1", 7, 1_700_000_000_123_456_789)
    np.testing.assert_allclose(d.T_map_sensor, f["sensor_pose"])


def test_wire_roundtrip_matches_torch_half():
    import torch

    t = _tensor(np.random.default_rng(1))
    np.testing.assert_array_equal(wire_roundtrip(t), torch.from_numpy(t).half().float().numpy())


def test_wire_dtype_codes_as_numpy_integers():
    # A code read back from a message array is a numpy scalar; it used to be "unknown".
    t = _tensor(np.random.default_rng(3))
    np.testing.assert_array_equal(wire_roundtrip(t, np.uint8(DTYPE_FLOAT32)), t)
    assert _spec(dtype=np.int64(DTYPE_FLOAT32)).dtype == DTYPE_FLOAT32
    with pytest.raises(FeatureError, match="unknown wire dtype"):
        wire_roundtrip(t, np.int64(7))


def test_float32_wire_is_lossless():
    t = _tensor(np.random.default_rng(2))
    spec = _spec(dtype="float32")
    d = decode_feature(_encode(t, spec), spec)
    assert spec.dtype == DTYPE_FLOAT32
    np.testing.assert_array_equal(d.tensor, t)


def test_sparse_coo_roundtrip_and_size():
    rng = np.random.default_rng(3)
    t = _tensor(rng)
    t[:, rng.random(SHAPE[1:]) < 0.9] = 0.0        # 90 % empty cells
    spec = _spec()
    f = _encode(t, spec, encoding=ENCODING_SPARSE_COO)
    assert len(f["payload"]) < spec.nbytes_dense
    np.testing.assert_array_equal(decode_feature(f, spec).tensor, wire_roundtrip(t))


def test_message_fill_and_read_back():
    t, spec = _tensor(np.random.default_rng(4)), _spec()
    f = _encode(t, spec)
    ns = types.SimpleNamespace
    msg = ns(header=ns(stamp=ns(sec=0, nanosec=0), frame_id=""),
             sensor_pose=ns(position=ns(x=0, y=0, z=0), orientation=ns(x=0, y=0, z=0, w=1)),
             grid=ns())
    fill_feature_msg(msg, f)
    back = fields_from_msg(msg)
    d = decode_feature(back, spec)
    np.testing.assert_array_equal(d.tensor, wire_roundtrip(t))
    np.testing.assert_allclose(d.T_map_sensor, f["sensor_pose"], atol=1e-12)
    assert d.stamp_ns == f["header"]["stamp_ns"] and d.frame_id == "cav_1/lidar"


@pytest.mark.parametrize("mutate, reason, words", [
    (lambda f: f.update(shape=[4, 8, 8]), "shape", "shape"),
    (lambda f: f.update(dtype=DTYPE_FLOAT32), "dtype", "float32"),
    (lambda f: f.update(dtype=9), "dtype", "dtype"),
    (lambda f: f["grid"].update(cell_x=0.2), "grid", "cell_x"),
    (lambda f: f["grid"].update(stride=2), "grid", "stride"),
    # NaN compares False with everything: it must not slip through the tolerance test.
    (lambda f: f["grid"].update(x_min=float("nan")), "grid", "x_min"),
    (lambda f: f["grid"].update(ref_sensor_height=float("nan")), "grid", "ref_sensor_height"),
    (lambda f: f.update(model_id="other"), "model_id", "other"),
    (lambda f: f.update(payload=f["payload"][:-10]), "truncated", "bytes"),
    (lambda f: f.update(payload=f["payload"] + b"\0\0"), "payload_size", "bytes"),
    (lambda f: f.update(encoding=5), "encoding", "encoding"),
    (lambda f: f.update(agent_id=""), "agent_id", "agent_id"),
    (lambda f: f.update(sensor_pose=np.full((4, 4), np.nan)), "pose", "pose"),
])
def test_validation_names_the_problem(mutate, reason, words):
    spec = _spec()
    f = _encode(_tensor(np.random.default_rng(5)), spec)
    mutate(f)
    with pytest.raises(FeatureError) as ei:
        decode_feature(f, spec)
    assert ei.value.reason == reason
    assert words in str(ei.value)
    assert "1700000000123456789" in str(ei.value)   # the stamp is named


def test_nan_payload_is_refused():
    spec = _spec()
    f = _encode(_tensor(np.random.default_rng(6)), spec)
    vals = np.frombuffer(f["payload"], "<f2").copy()
    vals[17] = np.nan
    f["payload"] = vals.tobytes()
    with pytest.raises(FeatureError) as ei:
        decode_feature(f, spec)
    assert ei.value.reason == "nonfinite" and "1 of 512" in str(ei.value)


def test_encode_refuses_overflow_and_wrong_shape():
    spec = _spec()
    t = _tensor(np.random.default_rng(7))
    t[0, 0, 0] = 1e6                                    # beyond float16's 65504
    with pytest.raises(FeatureError) as ei:
        _encode(t, spec)
    assert ei.value.reason == "nonfinite"
    with pytest.raises(FeatureError) as ei:
        _encode(np.zeros((4, 8, 8), np.float32), spec)
    assert ei.value.reason == "shape"


def test_sparse_corrupt_indices_and_truncation():
    rng = np.random.default_rng(8)
    t = _tensor(rng)
    t[:, :4] = 0
    spec = _spec()
    f = _encode(t, spec, encoding=ENCODING_SPARSE_COO)
    raw = bytearray(f["payload"])
    nnz = int(np.frombuffer(bytes(raw[:4]), "<u4")[0])
    idx = np.frombuffer(bytes(raw[4:4 + 4 * nnz]), "<u4").copy()
    idx[[0, 1]] = idx[[1, 0]]                            # not increasing
    raw[4:4 + 4 * nnz] = idx.tobytes()
    bad = dict(f, payload=bytes(raw))
    with pytest.raises(FeatureError) as ei:
        decode_feature(bad, spec)
    assert ei.value.reason == "sparse_index"
    with pytest.raises(FeatureError) as ei:
        decode_feature(dict(f, payload=f["payload"][:-3]), spec)
    assert ei.value.reason == "truncated"
    with pytest.raises(FeatureError) as ei:
        decode_feature(dict(f, payload=b"\1"), spec)
    assert ei.value.reason == "truncated"


def test_fields_from_msg_reports_missing_fields():
    with pytest.raises(FeatureError) as ei:
        fields_from_msg(types.SimpleNamespace(header=None))
    assert ei.value.reason == "malformed"
