"""Cheap, bounded intake of serialized PointCloud2 messages (plain Python + numpy, no ROS).

A node subscribed raw (rclpy ``raw=True``) gets the CDR bytes of every cloud. :func:`parse_cloud`
reads the header and layout fields straight from those bytes (a few ``struct`` reads; the point
data stays a zero-copy view of the buffer), so that

* a malformed message (truncated, bad lengths, any field a real deserializer would choke on) is
  refused with a reason before anything is allocated, and is counted, instead of being lost
  inside the middleware;
* a cloud whose data exceeds ``max_bytes`` is refused from its length field alone;
* a cloud with more than ``max_points`` points is subsampled from the raw buffer (evenly spaced
  points, order kept) *before* conversion: conversion then touches ``max_points`` points only,
  not the whole 5 M-point cloud.

The returned :class:`RawCloud` duck-types a PointCloud2 for :func:`v2x_ahd_ros.convert.pointcloud.
cloud_to_xyzi` (same field handling, same validation, same result as the deserialized message).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from v2x_ahd_ros.convert.pointcloud import PointFieldSpec
from v2x_ahd_ros.convert.stamps import NS_PER_S

__all__ = ["CloudRejected", "RawCloud", "parse_cloud", "subsample_raw"]

# A PointCloud2 never legitimately has more fields than this; a corrupt count must not loop.
_MAX_FIELDS = 64
_MAX_STRING = 4096


class CloudRejected(ValueError):
    """The serialized cloud is refused; ``reason`` is a drop-counter key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class RawCloud:
    """A PointCloud2 read from CDR bytes; ``data`` is a uint8 view into the message buffer."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    fields: list[PointFieldSpec]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: np.ndarray
    is_dense: bool
    subsampled_from: int = 0          # > 0: points in the message before subsample_raw

    @property
    def n_points(self) -> int:
        return self.height * self.width


class _Cdr:
    """Minimal XCDR1 reader (alignment relative to the end of the 4-byte encapsulation)."""

    def __init__(self, buf: memoryview) -> None:
        if len(buf) < 4:
            raise CloudRejected("malformed_cloud", f"serialized cloud of {len(buf)} bytes")
        if buf[0] != 0 or buf[1] not in (0, 1):
            raise CloudRejected("malformed_cloud", f"unknown CDR encapsulation "
                                                   f"{bytes(buf[:2]).hex()}")
        self.buf, self.pos = buf, 4
        self.e = "<" if buf[1] == 1 else ">"

    def _align(self, n: int) -> None:
        self.pos += (-(self.pos - 4)) % n

    def _take(self, fmt: str, size: int) -> tuple:
        self._align(size)
        end = self.pos + size
        if end > len(self.buf):
            raise CloudRejected("malformed_cloud", f"serialized cloud truncated at byte "
                                                   f"{self.pos} of {len(self.buf)}")
        v = struct.unpack_from(self.e + fmt, self.buf, self.pos)
        self.pos = end
        return v

    def u8(self) -> int:
        end = self.pos + 1
        if end > len(self.buf):
            raise CloudRejected("malformed_cloud", "serialized cloud truncated")
        v = self.buf[self.pos]
        self.pos = end
        return int(v)

    def i32(self) -> int:
        return int(self._take("i", 4)[0])

    def u32(self) -> int:
        return int(self._take("I", 4)[0])

    def string(self, what: str) -> str:
        n = self.u32()
        if n == 0 or n > _MAX_STRING or self.pos + n > len(self.buf):
            raise CloudRejected("malformed_cloud", f"{what}: bad string length {n}")
        raw = bytes(self.buf[self.pos:self.pos + n - 1])   # drop the terminating NUL
        self.pos += n
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CloudRejected("malformed_cloud", f"{what}: not UTF-8") from None


def parse_cloud(raw: bytes | memoryview, *, max_bytes: int | None = None) -> RawCloud:
    """Serialized sensor_msgs/PointCloud2 -> :class:`RawCloud` (data not copied).

    Raises :class:`CloudRejected` ("malformed_cloud" or "cloud_too_large").
    """
    r = _Cdr(memoryview(raw).cast("B"))
    sec, nsec = r.i32(), r.u32()
    frame_id = r.string("header.frame_id")
    height, width = r.u32(), r.u32()
    nf = r.u32()
    if nf > _MAX_FIELDS:
        raise CloudRejected("malformed_cloud", f"{nf} point fields (at most {_MAX_FIELDS})")
    fields = []
    for _ in range(nf):
        name = r.string("field name")
        off = r.u32()
        dt = r.u8()
        cnt = r.u32()
        fields.append(PointFieldSpec(name, off, dt, cnt))
    big = bool(r.u8())
    point_step, row_step = r.u32(), r.u32()
    n = r.u32()
    start = r.pos
    if max_bytes is not None and n > max_bytes:
        raise CloudRejected("cloud_too_large", f"cloud data of {n} bytes exceeds max_cloud_bytes "
                                               f"{max_bytes} ({height} x {width} points)")
    if start + n > len(r.buf):
        raise CloudRejected("malformed_cloud", f"data length {n} runs past the message end "
                                               f"({len(r.buf) - start} bytes left)")
    r.pos = start + n
    dense = bool(r.u8()) if r.pos < len(r.buf) else True
    data = np.frombuffer(r.buf, dtype=np.uint8, count=n, offset=start)
    if sec < 0:
        raise CloudRejected("malformed_cloud", f"negative stamp seconds {sec}")
    return RawCloud(sec * NS_PER_S + nsec, frame_id, height, width, fields, big,
                    point_step, row_step, data, dense)


def subsample_raw(cloud: RawCloud, max_points: int) -> RawCloud:
    """Keep ``max_points`` evenly spaced points (order kept), gathered from the raw buffer.

    Only the chosen points are copied; the layout (fields, point_step, byte order) is kept, so
    the result converts exactly like the full cloud would, point for point. A cloud whose
    lengths do not add up is returned unchanged (conversion then reports the problem).
    """
    n = cloud.n_points
    ps = cloud.point_step
    if n <= max_points or ps <= 0 or cloud.row_step < cloud.width * ps:
        return cloud
    need = (cloud.height - 1) * cloud.row_step + cloud.width * ps
    if cloud.data.size < need or cloud.data.size > cloud.height * cloud.row_step:
        return cloud
    idx = np.linspace(0, n - 1, max_points).astype(np.int64)
    row, col = np.divmod(idx, cloud.width)
    # (height, width, point_step) view of the buffer (row padding skipped), then one gather.
    grid = np.lib.stride_tricks.as_strided(cloud.data, shape=(cloud.height, cloud.width, ps),
                                           strides=(cloud.row_step, ps, 1), writeable=False)
    data = np.ascontiguousarray(grid[row, col]).reshape(-1)
    return RawCloud(cloud.stamp_ns, cloud.frame_id, 1, max_points, cloud.fields,
                    cloud.is_bigendian, ps, max_points * ps, data, cloud.is_dense,
                    subsampled_from=n)
