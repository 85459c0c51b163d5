"""PointCloud2 <-> structured numpy <-> (N, 4): layouts, datatypes, messages, malformed input."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from v2x_ahd_ros.convert import pointcloud as pc
from v2x_ahd_ros.convert.pointcloud import PointCloudError, PointFieldSpec

NP = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32, 6: np.uint32,
      7: np.float32, 8: np.float64}


def _values(dt: type, n: int, rng: np.random.Generator) -> np.ndarray:
    if np.issubdtype(dt, np.integer):
        info = np.iinfo(dt)
        v = rng.integers(info.min, info.max, n, endpoint=True, dtype=dt)
        v[:2] = [info.min, info.max]  # extremes exercise sign and byte order
        return v
    return rng.normal(size=n).astype(dt) * 1e3


def _xyzi(n: int, rng: np.random.Generator) -> np.ndarray:
    pts = rng.uniform(-50, 50, (n, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 1, n)
    return pts


@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("datatype", sorted(NP))
def test_round_trip_every_datatype_and_endianness(datatype: int, bigendian: bool) -> None:
    rng = np.random.default_rng(datatype)
    n = 37
    arr = np.zeros(n, dtype=[("v", NP[datatype]), ("x", "f4"), ("y", "f4"), ("z", "f4")])
    arr["v"] = _values(NP[datatype], n, rng)
    for c in "xyz":
        arr[c] = rng.normal(size=n)
    cf = pc.structured_to_cloud_fields(arr, bigendian=bigendian)
    assert cf.fields[0].datatype == datatype
    raw = np.frombuffer(cf.data, dtype=np.uint8)
    # the bytes of field v really are in the requested byte order
    first = np.frombuffer(raw[: np.dtype(NP[datatype]).itemsize].tobytes(),
                          dtype=np.dtype(NP[datatype]).newbyteorder(">" if bigendian else "<"))
    assert first[0] == arr["v"][0]
    back = pc.cloud_to_structured(cf)
    assert back.dtype.names == ("v", "x", "y", "z")
    for name in arr.dtype.names:
        np.testing.assert_array_equal(back[name], arr[name])


def test_field_order_offsets_padding_and_organized_cloud() -> None:
    rng = np.random.default_rng(5)
    h, w = 3, 11
    arr = np.zeros(h * w, dtype=[("intensity", "u1"), ("z", "f8"), ("ring", "u2"),
                                 ("y", "f4"), ("x", "f4"), ("rgb", "f4", (3,))])
    arr["intensity"] = rng.integers(0, 255, h * w)
    for c in "xyz":
        arr[c] = rng.normal(size=h * w)
    arr["ring"] = np.arange(h * w)
    arr["rgb"] = rng.normal(size=(h * w, 3))
    offsets = {"intensity": 40, "z": 0, "ring": 8, "y": 12, "x": 20, "rgb": 24}
    cf = pc.structured_to_cloud_fields(arr, point_step=48, row_padding=13, height=h,
                                       offsets=offsets)
    assert cf.point_step == 48 and cf.row_step == w * 48 + 13 and cf.height == h
    org = pc.cloud_to_structured(cf, organized=True)
    assert org.shape == (h, w)
    flat = pc.cloud_to_structured(cf)
    for name in arr.dtype.names:
        np.testing.assert_array_equal(flat[name], arr[name])
        np.testing.assert_array_equal(org[name], arr[name].reshape((h, w) + arr[name].shape[1:]))
    # the last row's padding may be missing from the payload
    cf.data = cf.data[:-13]
    np.testing.assert_array_equal(pc.cloud_to_structured(cf)["x"], arr["x"])
    pts, stats = pc.cloud_to_xyzi(cf)
    np.testing.assert_allclose(pts[:, 0], arr["x"])
    np.testing.assert_allclose(pts[:, 2], arr["z"].astype(np.float32))
    np.testing.assert_allclose(pts[:, 3], arr["intensity"] / 255.0, rtol=1e-6)
    assert stats.intensity_scale == 255.0


def test_rclpy_message_round_trip() -> None:
    from sensor_msgs.msg import PointCloud2, PointField

    pts = _xyzi(100, np.random.default_rng(6))
    msg = pc.cloud_msg(pc.CloudClasses.from_message_classes(PointCloud2, PointField), pts,
                       1_700_000_000_123_456_789, "lidar")
    assert msg.point_step == 16 and msg.width == 100 and len(msg.fields) == 4
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert msg.header.frame_id == "lidar"
    out, stats = pc.cloud_to_xyzi(msg)
    np.testing.assert_array_equal(out, pts)
    assert stats.nonfinite_dropped == 0 and not stats.intensity_missing


def test_rosbags_message_and_plain_dataclass() -> None:
    from v2x_ahd_ros.msgs import get_typestore

    ts = get_typestore()
    t = ts.types
    pts = _xyzi(50, np.random.default_rng(7))
    cf = pc.xyzi_to_cloud_fields(pts)
    msg = t["sensor_msgs/msg/PointCloud2"](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=2),
                                        frame_id="a/lidar"),
        height=1, width=50,
        fields=[t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype,
                                                count=f.count) for f in cf.fields],
        is_bigendian=False, point_step=16, row_step=800,
        data=np.frombuffer(cf.data, np.uint8), is_dense=True)
    back = ts.deserialize_cdr(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"),
                              "sensor_msgs/msg/PointCloud2")
    np.testing.assert_array_equal(pc.cloud_to_xyzi(back)[0], pts)

    @dataclass
    class Field:
        name: str
        offset: int
        datatype: int
        count: int

    @dataclass
    class Cloud:
        height: int
        width: int
        fields: list
        is_bigendian: bool
        point_step: int
        row_step: int
        data: list
        is_dense: bool

    plain = Cloud(1, 50, [Field(f.name, f.offset, f.datatype, f.count) for f in cf.fields],
                  False, 16, 800, list(cf.data), True)
    np.testing.assert_array_equal(pc.cloud_to_xyzi(plain)[0], pts)


def test_nonfinite_points_dropped_and_counted() -> None:
    pts = _xyzi(10, np.random.default_rng(8))
    pts[2, 0] = np.nan
    pts[5, 2] = np.inf
    pts[7, 3] = np.nan  # intensity only: point kept, intensity zeroed
    out, stats = pc.cloud_to_xyzi(pc.xyzi_to_cloud_fields(pts))
    assert out.shape == (8, 4)
    assert stats.nonfinite_dropped == 2 and stats.n_in == 10 and stats.n_out == 8
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[:, :3], np.delete(pts, [2, 5], axis=0)[:, :3])
    all_nan = np.full((4, 4), np.nan, np.float32)
    out, stats = pc.cloud_to_xyzi(pc.xyzi_to_cloud_fields(all_nan))
    assert out.shape == (0, 4) and out.dtype == np.float32 and stats.nonfinite_dropped == 4


def test_intensity_scaling_modes() -> None:
    pts = _xyzi(20, np.random.default_rng(9))
    raw255 = pts.copy()
    raw255[:, 3] = np.round(pts[:, 3] * 255)
    out, stats = pc.cloud_to_xyzi(pc.xyzi_to_cloud_fields(raw255))      # auto: max > 1
    np.testing.assert_allclose(out[:, 3], raw255[:, 3] / 255, rtol=1e-6)
    assert stats.intensity_scale == 255.0
    out, stats = pc.cloud_to_xyzi(pc.xyzi_to_cloud_fields(pts))         # already 0..1
    np.testing.assert_array_equal(out[:, 3], pts[:, 3])
    assert stats.intensity_scale == 1.0
    out, _ = pc.cloud_to_xyzi(pc.xyzi_to_cloud_fields(raw255), intensity_scale=100.0)
    np.testing.assert_allclose(out[:, 3], np.clip(raw255[:, 3] / 100, 0, 1), rtol=1e-6)
    xyz_only = np.zeros(5, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    xyz_only["x"] = 1.0
    out, stats = pc.cloud_to_xyzi(pc.structured_to_cloud_fields(xyz_only))
    assert stats.intensity_missing and (out[:, 3] == 0).all() and (out[:, 0] == 1).all()


def _good() -> pc.CloudFields:
    return pc.xyzi_to_cloud_fields(_xyzi(6, np.random.default_rng(10)))


@pytest.mark.parametrize("mutate, match", [
    (lambda c: setattr(c, "fields", [f for f in c.fields if f.name != "y"]), "lacks field.*y"),
    (lambda c: setattr(c, "point_step", 12), "does not fit in point_step 12"),
    (lambda c: setattr(c, "data", c.data[:-5]), "truncated data"),
    (lambda c: setattr(c, "height", 2), "truncated data"),
    (lambda c: setattr(c, "row_step", 40), "height x width mismatch: row_step"),
    (lambda c: setattr(c, "data", c.data + c.data), "height x width mismatch"),
    (lambda c: setattr(c, "fields", c.fields[:3] + [PointFieldSpec("intensity", 12, 9, 1)]),
     "unknown datatype 9"),
    (lambda c: setattr(c, "fields", c.fields + [PointFieldSpec("x", 0, 7, 1)]),
     "duplicate field 'x'"),
    # numpy builds overlapping structured dtypes without complaint; the cloud must not be read
    (lambda c: setattr(c, "fields", c.fields[:1] + [PointFieldSpec("y", 2, 7, 1)] + c.fields[2:]),
     "fields overlap: 'x'.*'y'"),
    (lambda c: setattr(c, "point_step", 1 << 31), "not a usable point size"),
])
def test_malformed_clouds_raise_named_errors(mutate, match: str) -> None:
    c = _good()
    mutate(c)
    with pytest.raises(PointCloudError, match=match):
        pc.cloud_to_xyzi(c)


def test_builder_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        pc.xyzi_to_cloud_fields(np.zeros((3, 3)))
    arr = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    with pytest.raises(ValueError, match="point_step"):
        pc.structured_to_cloud_fields(arr, point_step=8)


def test_huge_row_step_with_short_last_row_is_read_without_padding_copy() -> None:
    # A corrupt row_step (the last row's padding may legally be absent) used to allocate
    # height * row_step bytes: a MemoryError that no reader catches.
    c = _good()
    ref, _ = pc.cloud_to_xyzi(c)
    c.row_step = 1 << 42
    out, stats = pc.cloud_to_xyzi(c)
    np.testing.assert_array_equal(out, ref)
    assert stats.n_in == 6


def test_padded_rows_of_an_organized_cloud_are_skipped() -> None:
    rng = np.random.default_rng(11)
    pts = _xyzi(6, rng)
    arr = np.zeros(6, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    for k, n in enumerate(("x", "y", "z", "intensity")):
        arr[n] = pts[:, k]
    cf = pc.structured_to_cloud_fields(arr, height=2, row_padding=7)
    cf.data = cf.data[:-7]          # the last row's padding is absent
    out, _ = pc.cloud_to_xyzi(cf)
    np.testing.assert_array_equal(out, pts)


def test_multidimensional_numpy_payload_is_flattened() -> None:
    pts = _xyzi(6, np.random.default_rng(12))
    arr = np.zeros(6, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    for k, n in enumerate(("x", "y", "z", "intensity")):
        arr[n] = pts[:, k]
    cf = pc.structured_to_cloud_fields(arr, height=2, row_padding=8)
    cf.data = np.frombuffer(cf.data, np.float32).reshape(2, -1)   # one float32 row per cloud row
    out, _ = pc.cloud_to_xyzi(cf)
    np.testing.assert_array_equal(out, pts)
