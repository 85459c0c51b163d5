"""Sparse wire encoding: the encoder's automatic choice is the smallest payload of dense / sparse
cells / value bitmask, every encoding decodes bit-identically, malformed sparse payloads are
refused by reason, and on a real scene with the shipped checkpoint the message shrinks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.features import (
    ENCODING_DENSE,
    ENCODING_SPARSE_COO,
    ENCODING_SPARSE_MASK,
    FeatureError,
    FeatureSpec,
    decode_feature,
    encode_feature,
    wire_roundtrip,
)
from v2x_ahd_ros.geometry import se2_to_matrix
from v2x_ahd_ros.runtime.model_runner import ModelRunner

REPO = Path(__file__).resolve().parents[1]
GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.4, 0.4))
SHAPE = (6, 8, 16)


def _spec(dtype: str = "float16") -> FeatureSpec:
    return FeatureSpec.from_grid(SHAPE, GRID, 4, "m1", dtype)


def _enc(t: np.ndarray, spec: FeatureSpec, **kw) -> dict:
    return encode_feature(t, spec, agent_id="cav_1", agent_type=0, stamp_ns=5, frame_id="f",
                          T_map_sensor=se2_to_matrix(1.0, 2.0, 0.3, 1.8), sensor_height=1.8,
                          sequence=1, **kw)


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, np.float32).view(np.uint32)


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_auto_picks_smallest_and_decodes_bit_identically(dtype: str) -> None:
    rng = np.random.default_rng(0)
    spec = _spec(dtype)
    dense_t = rng.standard_normal(SHAPE).astype(np.float32)
    relu_t = np.maximum(dense_t, 0)                       # ~50 % zeros, no empty cell
    cells_t = np.zeros(SHAPE, np.float32)                 # 3 occupied cells of 128
    cells_t[:, [0, 3, 7], [1, 15, 0]] = rng.standard_normal((6, 3))
    cells_t[2, 3, 15] = -0.0                              # a negative zero stays a value
    zero_t = np.zeros(SHAPE, np.float32)
    for t, want in ((dense_t, ENCODING_DENSE), (relu_t, ENCODING_SPARSE_MASK),
                    (cells_t, ENCODING_SPARSE_COO), (zero_t, ENCODING_SPARSE_COO)):
        auto = _enc(t, spec)
        assert auto["encoding"] == want
        sizes = {e: len(_enc(t, spec, encoding=e)["payload"])
                 for e in (ENCODING_DENSE, ENCODING_SPARSE_COO, ENCODING_SPARSE_MASK)}
        assert len(auto["payload"]) == min(sizes.values())
        ref = wire_roundtrip(t, dtype)
        for e in sizes:          # each encoding forced: the same bits come back
            got = decode_feature(_enc(t, spec, encoding=e), spec).tensor
            np.testing.assert_array_equal(_bits(got), _bits(ref))
    assert np.signbit(decode_feature(_enc(cells_t, spec), spec).tensor[2, 3, 15])


def test_unknown_encoding_refused_on_both_sides() -> None:
    spec = _spec()
    t = np.ones(SHAPE, np.float32)
    with pytest.raises(FeatureError, match="unknown encoding") as e:
        _enc(t, spec, encoding="zip")
    assert e.value.reason == "encoding"
    f = _enc(t, spec)
    f["encoding"] = 3
    with pytest.raises(FeatureError) as e:
        decode_feature(f, spec)
    assert e.value.reason == "encoding"


def test_malformed_mask_payloads_refused_by_reason() -> None:
    spec = _spec()
    t = np.maximum(np.random.default_rng(1).standard_normal(SHAPE), 0).astype(np.float32)
    good = _enc(t, spec, encoding=ENCODING_SPARSE_MASK)
    p = bytes(good["payload"])
    nmask = (int(np.prod(SHAPE)) + 7) // 8
    cases = {
        "truncated": p[: nmask - 1],                     # shorter than the mask
        "truncated ": p[:-2],                            # one value short
        "payload_size": p + b"\0\0",                     # one value too many
    }
    flipped = bytearray(p)
    flipped[0] ^= 0x01                                   # mask no longer matches the values
    cases["flip"] = bytes(flipped)
    for name, payload in cases.items():
        with pytest.raises(FeatureError) as e:
            decode_feature({**good, "payload": payload}, spec)
        assert e.value.reason in ("truncated", "payload_size"), name
        assert "masked payload" in str(e.value)
    # Pad bits past C*H*W: SHAPE has 768 values = 96 bytes exactly; use an odd shape.
    odd = FeatureSpec.from_grid((3, 3, 3), GRID, 4, "m1")
    f = _enc(np.ones((3, 3, 3), np.float32) * (np.arange(27).reshape(3, 3, 3) % 2), odd,
             encoding=ENCODING_SPARSE_MASK)
    bad = bytearray(f["payload"])
    bad[3] |= 0x80                                        # bit 31 of 27 values
    with pytest.raises(FeatureError) as e:
        decode_feature({**f, "payload": bytes(bad)}, odd)
    assert e.value.reason == "sparse_index"


def test_real_scene_with_shipped_checkpoint_shrinks_and_matches() -> None:
    torch.set_num_threads(1)
    runner = ModelRunner.from_checkpoint(REPO / "checkpoints" / "compact.pt", device="cpu")
    spec = runner.feature_spec()
    reader = BagReader(REPO / "bags" / "sample_test_000")
    frame = next(iter(reader.frames()))
    for info in reader.agents:
        fmap = runner.encode(frame.clouds[info.name], info.sensor_height)
        f = encode_feature(fmap, spec, agent_id=info.name, agent_type=info.agent_type,
                           stamp_ns=frame.stamp_ns, frame_id=f"{info.name}/lidar",
                           T_map_sensor=frame.poses[info.name],
                           sensor_height=info.sensor_height, sequence=0)
        assert f["encoding"] != ENCODING_DENSE
        assert len(f["payload"]) < 0.8 * spec.nbytes_dense      # measured ~0.67
        got = decode_feature(f, spec).tensor
        np.testing.assert_array_equal(_bits(got), _bits(wire_roundtrip(fmap, runner.wire_dtype)))

