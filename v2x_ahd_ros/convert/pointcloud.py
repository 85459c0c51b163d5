"""sensor_msgs/PointCloud2 <-> structured numpy <-> (N, 4) float32 x, y, z, intensity (numpy only).

Reading: :func:`cloud_to_structured`, :func:`cloud_to_xyzi`. Building: :func:`cloud_msg` is the
one PointCloud2 builder, for rclpy and rosbags messages alike (the message classes are handed in
as :class:`CloudClasses`, so this module imports no ROS).

A cloud is any object with ``height width fields is_bigendian point_step row_step data is_dense``
(rclpy message, rosbags message, :class:`CloudFields`, or a dict with those keys); a field is any
object (or dict) with ``name offset datatype count``. ``data`` may be bytes, bytearray,
``array.array`` (rclpy), a uint8 numpy array (rosbags) or a list of ints.
"""

from __future__ import annotations

import array
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "DATATYPES",
    "CloudClasses",
    "CloudFields",
    "CloudStats",
    "PointCloudError",
    "PointFieldSpec",
    "cloud_dtype",
    "cloud_msg",
    "cloud_to_structured",
    "cloud_to_xyzi",
    "structured_to_cloud_fields",
    "xyzi_to_cloud_fields",
]

INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
#: PointField datatype constant -> numpy type character (without byte order).
DATATYPES: dict[int, str] = {INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2",
                             INT32: "i4", UINT32: "u4", FLOAT32: "f4", FLOAT64: "f8"}
_NP_TO_DATATYPE = {np.dtype(v).kind + str(np.dtype(v).itemsize): k for k, v in DATATYPES.items()}
INTENSITY_NAMES = ("intensity", "i", "reflectance", "reflectivity")


class PointCloudError(ValueError):
    """A PointCloud2 is malformed; the message names the problem."""


@dataclass(frozen=True)
class PointFieldSpec:
    """Plain-Python sensor_msgs/PointField."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class CloudFields:
    """The pieces of a PointCloud2 (also usable directly as a cloud by the readers here)."""

    fields: list[PointFieldSpec]
    point_step: int
    row_step: int
    data: bytes
    height: int = 1
    width: int = 0
    is_bigendian: bool = False
    is_dense: bool = True


@dataclass
class CloudStats:
    """What :func:`cloud_to_xyzi` dropped or changed."""

    n_in: int = 0
    n_out: int = 0
    nonfinite_dropped: int = 0
    nonfinite_intensity: int = 0          # NaN/Inf intensities (set to 0)
    intensity_missing: bool = False
    intensity_scale: float = 1.0          # divisor applied to the raw intensity
    notes: list[str] = field(default_factory=list)


def _attr(obj: Any, name: str) -> Any:
    if isinstance(obj, dict):
        if name not in obj:
            raise PointCloudError(f"cloud has no '{name}'")
        return obj[name]
    try:
        return getattr(obj, name)
    except AttributeError:
        raise PointCloudError(f"cloud has no '{name}'") from None


def _data_bytes(data: Any) -> np.ndarray:
    """Zero-copy uint8 view of the message payload whatever container it comes in."""
    if isinstance(data, np.ndarray):
        # reshape(-1) first: a multi-dimensional or strided payload must become one flat buffer.
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    if isinstance(data, (list, tuple)):
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)


def cloud_dtype(msg: Any) -> np.dtype:
    """Structured dtype (with offsets, itemsize = point_step, byte order) of a cloud's points."""
    fields = list(_attr(msg, "fields"))
    point_step = int(_attr(msg, "point_step"))
    order = ">" if bool(_attr(msg, "is_bigendian")) else "<"
    names, formats, offsets, ends = [], [], [], []
    for f in fields:
        name, off = str(_attr(f, "name")), int(_attr(f, "offset"))
        dt, count = int(_attr(f, "datatype")), int(_attr(f, "count"))
        if dt not in DATATYPES:
            raise PointCloudError(f"field '{name}' has unknown datatype {dt} (valid 1-8)")
        if name in names:
            raise PointCloudError(f"duplicate field '{name}'")
        count = max(count, 1)  # count 0 is seen in the wild and means 1
        base = np.dtype(order + DATATYPES[dt])
        end = off + base.itemsize * count
        if off < 0 or end > point_step:
            raise PointCloudError(
                f"field '{name}' (offset {off}, {base.itemsize * count} bytes) does not fit in "
                f"point_step {point_step}")
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(off)
        ends.append(end)
    if not names:
        raise PointCloudError("cloud has no fields")
    # numpy accepts overlapping fields silently, which would read garbage coordinates.
    by_offset = np.argsort(offsets, kind="stable")
    for a, b in zip(by_offset[:-1], by_offset[1:], strict=True):
        if ends[a] > offsets[b]:
            raise PointCloudError(
                f"fields overlap: '{names[a]}' (offset {offsets[a]}, ends at {ends[a]}) and "
                f"'{names[b]}' (offset {offsets[b]})")
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": point_step})
    except ValueError as e:  # e.g. a corrupt point_step >= 2**31 ("won't fit into a C int")
        raise PointCloudError(f"point_step {point_step} is not a usable point size: {e}") from None


def cloud_to_structured(msg: Any, *, organized: bool = False) -> np.ndarray:
    """Cloud -> structured array (H*W,) in row-major order, or (H, W) when ``organized``.

    Handles any field order and offsets, padding inside a point (point_step) and at the end of a
    row (row_step), big/little endian. The result is native-endian and owns its memory.
    """
    height, width = int(_attr(msg, "height")), int(_attr(msg, "width"))
    point_step, row_step = int(_attr(msg, "point_step")), int(_attr(msg, "row_step"))
    dtype = cloud_dtype(msg)
    buf = _data_bytes(_attr(msg, "data"))
    if height < 0 or width < 0:
        raise PointCloudError(f"negative height {height} or width {width}")
    if point_step <= 0:
        raise PointCloudError(f"point_step {point_step} must be positive")
    if row_step < width * point_step:
        raise PointCloudError(
            f"height x width mismatch: row_step {row_step} < width {width} x point_step "
            f"{point_step}")
    n = height * width
    if n == 0:
        out = np.zeros(0, dtype=dtype.newbyteorder("="))
        return out.reshape(height, width) if organized else out
    need = (height - 1) * row_step + width * point_step  # last row's padding may be absent
    if buf.size < need:
        raise PointCloudError(
            f"truncated data: {buf.size} bytes for height {height} x row_step {row_step} "
            f"(need at least {need})")
    if buf.size > height * row_step:
        raise PointCloudError(
            f"height x width mismatch: {buf.size} bytes of data but height {height} x row_step "
            f"{row_step} = {height * row_step}")
    if row_step == width * point_step:
        rows = buf[: n * point_step]
    else:
        # Strided view over the rows, no padded copy: a corrupt (huge) row_step with a short
        # last row must not allocate height * row_step bytes. Bounds: buf.size >= need above.
        rows = np.lib.stride_tricks.as_strided(
            buf, shape=(height, width * point_step), strides=(row_step * buf.strides[0],
                                                              buf.strides[0]), writeable=False)
    arr = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    # Repack into a compact, native-endian array (drops padding, copies away from the message).
    native = np.dtype([(nm, dtype.fields[nm][0].newbyteorder("=")) for nm in dtype.names])
    out = np.empty(n, dtype=native)
    for nm in dtype.names:
        out[nm] = arr[nm]
    return out.reshape(height, width) if organized else out


def _field_column(arr: np.ndarray, name: str) -> np.ndarray:
    col = arr[name]
    if col.ndim > 1:  # count > 1: the first element is the value
        col = col[:, 0]
    return col


def cloud_to_xyzi(msg: Any, *, intensity_scale: float | str = "auto",
                  intensity_field: str | None = None) -> tuple[np.ndarray, CloudStats]:
    """Cloud -> (N, 4) float32 x, y, z, intensity in [0, 1] and :class:`CloudStats`.

    Points with a non-finite x, y or z are dropped and counted. ``intensity_scale``: ``"auto"``
    divides integer intensities by their type's maximum and float intensities by 255 when the
    cloud's maximum exceeds 1.0; a number divides by that number. Missing intensity -> zeros.
    """
    arr = cloud_to_structured(msg)
    names = arr.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise PointCloudError(f"cloud lacks field(s) {', '.join(missing)} (has {list(names)})")
    stats = CloudStats(n_in=int(arr.shape[0]))
    xyz = np.column_stack([_field_column(arr, c).astype(np.float32) for c in "xyz"])
    iname = intensity_field if intensity_field is not None else next(
        (n for n in INTENSITY_NAMES if n in names), None)
    out = np.zeros((arr.shape[0], 4), dtype=np.float32)
    out[:, :3] = xyz
    if iname is None or iname not in names:
        stats.intensity_missing = True
    else:
        raw = _field_column(arr, iname)
        inten = raw.astype(np.float32)
        if isinstance(intensity_scale, str):
            if intensity_scale != "auto":
                raise ValueError(
                    f"intensity_scale must be 'auto' or a number, got {intensity_scale!r}")
            if np.issubdtype(raw.dtype, np.integer):
                scale = float(np.iinfo(raw.dtype).max)
            else:
                finite = inten[np.isfinite(inten)]
                scale = 255.0 if finite.size and float(finite.max()) > 1.0 else 1.0
        else:
            scale = float(intensity_scale)
        if scale <= 0:
            raise ValueError(f"intensity_scale must be positive, got {scale}")
        stats.intensity_scale = scale
        inten = inten / np.float32(scale)
        bad_i = ~np.isfinite(inten)
        if bad_i.any():
            stats.nonfinite_intensity = int(bad_i.sum())
            stats.notes.append(f"{int(bad_i.sum())} non-finite intensities set to 0")
            inten[bad_i] = 0.0
        out[:, 3] = np.clip(inten, 0.0, 1.0)
    keep = np.isfinite(xyz).all(axis=1)
    stats.nonfinite_dropped = int((~keep).sum())
    if stats.nonfinite_dropped:
        out = out[keep]
    stats.n_out = int(out.shape[0])
    return out, stats


def structured_to_cloud_fields(arr: np.ndarray, *, bigendian: bool = False,
                               point_step: int | None = None, row_padding: int = 0,
                               height: int = 1, offsets: dict[str, int] | None = None
                               ) -> CloudFields:
    """Structured array -> :class:`CloudFields` (general builder: any field types and layout).

    Fields are laid out in the array's order (or at ``offsets``), points padded to
    ``point_step``, each row padded by ``row_padding`` bytes; ``height`` > 1 makes an organized
    cloud (the array length must be divisible by it).
    """
    arr = np.asarray(arr).reshape(-1)
    if arr.dtype.names is None:
        raise ValueError("need a structured array")
    if height <= 0 or arr.shape[0] % height:
        raise ValueError(f"{arr.shape[0]} points cannot form {height} rows")
    order = ">" if bigendian else "<"
    specs, names, formats, offs = [], [], [], []
    pos = 0
    for nm in arr.dtype.names:
        sub = arr.dtype.fields[nm][0]
        base, shape = (sub.subdtype if sub.subdtype else (sub, ()))
        count = int(np.prod(shape)) if shape else 1
        key = base.kind + str(base.itemsize)
        if key not in _NP_TO_DATATYPE:
            raise ValueError(f"field '{nm}': dtype {base} has no PointField datatype")
        off = offsets[nm] if offsets and nm in offsets else pos
        specs.append(PointFieldSpec(nm, off, _NP_TO_DATATYPE[key], count))
        names.append(nm)
        formats.append(np.dtype(order + key) if count == 1 else (np.dtype(order + key), shape))
        offs.append(off)
        pos = max(pos, off + base.itemsize * count)
    step = pos if point_step is None else int(point_step)
    if step < pos:
        raise ValueError(f"point_step {step} smaller than the fields ({pos} bytes)")
    dt = np.dtype({"names": names, "formats": formats, "offsets": offs, "itemsize": step})
    packed = np.zeros(arr.shape[0], dtype=dt)
    for nm in names:
        packed[nm] = arr[nm]
    width = arr.shape[0] // height
    raw = packed.view(np.uint8).reshape(height, width * step)
    if row_padding:
        raw = np.concatenate([raw, np.zeros((height, row_padding), np.uint8)], axis=1)
    return CloudFields(fields=specs, point_step=step, row_step=width * step + row_padding,
                       data=raw.tobytes(), height=height, width=width, is_bigendian=bigendian,
                       is_dense=True)


def xyzi_to_cloud_fields(points: np.ndarray) -> CloudFields:
    """(N, 4) x, y, z, intensity -> CloudFields of four float32 fields (point_step 16)."""
    pts = np.ascontiguousarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] < 4:
        raise ValueError(f"points must be (N, 4), got {pts.shape}")
    pts = np.ascontiguousarray(pts[:, :4]).astype("<f4", copy=False)
    fields = [PointFieldSpec(n, 4 * k, FLOAT32, 1)
              for k, n in enumerate(("x", "y", "z", "intensity"))]
    return CloudFields(fields=fields, point_step=16, row_step=16 * pts.shape[0], data=pts.tobytes(),
                       height=1, width=pts.shape[0], is_bigendian=False,
                       is_dense=bool(np.isfinite(pts[:, :3]).all()))


@dataclass(frozen=True)
class CloudClasses:
    """The message classes :func:`cloud_msg` builds with, and how ``data`` must be handed over."""

    cloud: Any
    field: Any
    header: Any
    time: Any
    to_data: Callable[[bytes], Any]

    @classmethod
    def from_message_classes(cls, cloud: Any, field: Any) -> CloudClasses:
        """rclpy's ``PointCloud2`` and ``PointField`` (default-constructible messages).

        ``data`` goes in as ``array.array('B')``: rclpy then skips its per-byte check.
        """
        header = type(cloud().header)
        return cls(cloud, field, header, type(header().stamp),
                   lambda b: array.array("B", b))

    @classmethod
    def from_typestore(cls, typestore: Any) -> CloudClasses:
        """A rosbags typestore's classes (``data`` as a uint8 numpy array)."""
        t = typestore.types
        return cls(t["sensor_msgs/msg/PointCloud2"], t["sensor_msgs/msg/PointField"],
                   t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"],
                   lambda b: np.frombuffer(b, dtype=np.uint8))


def cloud_msg(classes: CloudClasses, cloud: np.ndarray | CloudFields, stamp_ns: int,
              frame_id: str) -> Any:
    """(N, 4) x, y, z, intensity (or prepared :class:`CloudFields`) -> a PointCloud2 message."""
    from v2x_ahd_ros.convert.stamps import ns_to_stamp

    cf = cloud if isinstance(cloud, CloudFields) else xyzi_to_cloud_fields(cloud)
    sec, nsec = ns_to_stamp(stamp_ns)
    header = classes.header(stamp=classes.time(sec=sec, nanosec=nsec), frame_id=frame_id)
    fields = [classes.field(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
              for f in cf.fields]
    return classes.cloud(header=header, height=cf.height, width=cf.width, fields=fields,
                         is_bigendian=cf.is_bigendian, point_step=cf.point_step,
                         row_step=cf.row_step, data=classes.to_data(cf.data),
                         is_dense=cf.is_dense)
