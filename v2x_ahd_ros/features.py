"""Cooperative-feature codec: BEV tensor <-> ``v2x_ahd_msgs/CooperativeFeature`` fields (numpy).

What travels on the wire is the compressed BEV map of one agent, (C, H, W), in the agent's own
height-normalized sensor frame, cast to the wire dtype (float16 by default). This module is the one
place that defines that cast (:func:`wire_roundtrip`), so the offline path can apply the very same
rounding and produce the same detections as the live nodes.

Encodings (``encoding`` field):

* ``ENCODING_DENSE`` (0): payload = C*H*W little-endian values, C-order.
* ``ENCODING_SPARSE_COO`` (1): payload = ``uint32 nnz`` + ``uint32 cell[nnz]`` (flat ``h * W + w``,
  strictly increasing) + ``values[nnz, C]`` (wire dtype); cells absent from the list are all-zero.
  Only pays off when most cells are exactly zero (e.g. features masked to occupied pillars).
* ``ENCODING_SPARSE_MASK`` (2): payload = occupancy bitmask of the C*H*W values (``np.packbits``
  little bit order, ceil(C*H*W / 8) bytes, pad bits zero) + the values whose bit is set (wire
  dtype, C-order). Pays off when a good part of the values are zero, cell by cell or not (the
  compact model's ReLU maps: ~40 % zeros, no all-zero cell).

"Zero" means an all-zero bit pattern (-0.0 is a value), so every encoding decodes to the
bit-identical tensor. :func:`encode_feature` picks the encoding by default (``encoding="auto"``):
the smallest payload of the three, dense on ties.

The .msg (``msg_schemas/v2x_ahd_msgs/msg/CooperativeFeature.msg``) declares only constants 0 and 1
and still calls 1 "reserved": its text is left unchanged on purpose (a change would change the
type hash, and every peer would have to be rebuilt). The codes above are the authority.

Decoding validates everything a receiver must not trust (shape, dtype, encoding, grid, model id,
payload size, sparse indices, NaN/Inf) and raises :class:`FeatureError` whose ``reason`` is a short
code for drop counters and whose message names the agent, stamp and problem.

Messages are duck-typed (rclpy or rosbags ``CooperativeFeature``): :func:`fill_feature_msg` and
:func:`fields_from_msg` only use attribute access, so this module imports neither ROS nor torch.
"""

from __future__ import annotations

import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import ns_to_stamp as _ns_to_stamp
from v2x_ahd_ros.convert.stamps import stamp_to_ns  # re-exported (the one stamp helper)
from v2x_ahd_ros.geometry import is_rigid_transform, pose_to_matrix, set_pose

__all__ = [
    "AGENT_INFRASTRUCTURE",
    "AGENT_VEHICLE",
    "DTYPE_FLOAT16",
    "DTYPE_FLOAT32",
    "ENCODING_DENSE",
    "ENCODING_SPARSE_COO",
    "ENCODING_AUTO",
    "ENCODING_SPARSE_MASK",
    "DecodedFeature",
    "FeatureError",
    "FeatureSpec",
    "GRID_KEYS",
    "decode_feature",
    "encode_feature",
    "fields_from_msg",
    "fill_feature_msg",
    "grid_dict",
    "mask_payload_nbytes",
    "sparse_payload_nbytes",
    "stamp_to_ns",
    "ns_to_stamp",
    "wire_roundtrip",
]

AGENT_VEHICLE, AGENT_INFRASTRUCTURE = 0, 1
DTYPE_FLOAT16, DTYPE_FLOAT32 = 1, 2
ENCODING_DENSE, ENCODING_SPARSE_COO, ENCODING_SPARSE_MASK = 0, 1, 2
_ENCODINGS = (ENCODING_DENSE, ENCODING_SPARSE_COO, ENCODING_SPARSE_MASK)
ENCODING_AUTO = "auto"      # encode_feature only: the smallest of the three (never on the wire)
_WIRE_DTYPES = {DTYPE_FLOAT16: np.dtype("<f2"), DTYPE_FLOAT32: np.dtype("<f4")}
_DTYPE_NAMES = {"float16": DTYPE_FLOAT16, "float32": DTYPE_FLOAT32}
GRID_KEYS = ("x_min", "y_min", "z_min", "x_max", "y_max", "z_max", "cell_x", "cell_y", "stride",
             "ref_sensor_height")
# Grid values travel as float32: compare with a tolerance well above float32 rounding of metres.
_GRID_TOL = 1e-4


class FeatureError(ValueError):
    """A feature cannot be encoded or must not be used; ``reason`` is a short counter key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def wire_dtype_code(name: str | int) -> int:
    """``"float16"``/``"float32"`` (or the code itself) -> message dtype code."""
    # np.integer too: codes read back from arrays or messages are often numpy scalars.
    if isinstance(name, (int, np.integer)) and int(name) in _WIRE_DTYPES:
        return int(name)
    if name not in _DTYPE_NAMES:
        raise FeatureError("dtype", f"unknown wire dtype {name!r} (valid: {sorted(_DTYPE_NAMES)})")
    return _DTYPE_NAMES[name]


def wire_roundtrip(x: np.ndarray, dtype: str | int = "float16") -> np.ndarray:
    """What the receiver gets back for ``x`` (float32 array): cast to the wire dtype and back.

    The offline path applies this to its per-agent features to match the live nodes exactly
    (numpy and torch both round float32 -> float16 to nearest-even, so ``t.half().float()`` is
    equivalent for torch tensors).
    """
    wd = _WIRE_DTYPES[wire_dtype_code(dtype)]
    with np.errstate(over="ignore"):
        return np.asarray(x, dtype=np.float32).astype(wd).astype(np.float32)


def grid_dict(grid: Any, stride: int) -> dict[str, float | int]:
    """A ``GridSpec`` (config.py) + feature stride -> the ``BevGrid`` field values."""
    return {
        "x_min": float(grid.x_range[0]), "y_min": float(grid.y_range[0]),
        "z_min": float(grid.z_range[0]), "x_max": float(grid.x_range[1]),
        "y_max": float(grid.y_range[1]), "z_max": float(grid.z_range[1]),
        "cell_x": float(grid.voxel[0]), "cell_y": float(grid.voxel[1]),
        "stride": int(stride), "ref_sensor_height": float(grid.ref_sensor_height),
    }


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    """int nanoseconds -> (sec, nanosec) (convert.stamps); a stamp ROS Time cannot hold raises
    FeatureError("stamp")."""
    try:
        return _ns_to_stamp(stamp_ns)
    except ValueError as e:
        raise FeatureError("stamp", str(e)) from None


@dataclass(frozen=True)
class FeatureSpec:
    """What a receiver expects of every feature: shape (C, H, W), wire dtype, grid, model id."""

    shape: tuple[int, int, int]
    grid: dict[str, float | int]
    model_id: str
    dtype: int = DTYPE_FLOAT16

    @classmethod
    def from_grid(cls, shape: tuple[int, int, int], grid: Any, stride: int, model_id: str,
                  dtype: str | int = "float16") -> FeatureSpec:
        return cls(tuple(int(s) for s in shape), grid_dict(grid, stride), model_id,
                   wire_dtype_code(dtype))

    @property
    def nbytes_dense(self) -> int:
        return int(np.prod(self.shape)) * _WIRE_DTYPES[self.dtype].itemsize


@dataclass
class DecodedFeature:
    """A validated feature, ready for fusion (tensor float32 in the sender's normalized frame)."""

    agent_id: str
    agent_type: int
    stamp_ns: int
    frame_id: str
    T_map_sensor: np.ndarray
    sensor_height: float
    tensor: np.ndarray
    sequence: int
    model_id: str
    nbytes: int = 0                       # payload bytes as received
    world_frame_id: str = "map"
    extra: dict[str, Any] = field(default_factory=dict)


def _where(fields: dict[str, Any]) -> str:
    hdr = fields.get("header", {})
    return f"feature from agent '{fields.get('agent_id', '?')}' stamp {hdr.get('stamp_ns', '?')} ns"


def encode_feature(tensor: np.ndarray, spec: FeatureSpec, *, agent_id: str, agent_type: int,
                   stamp_ns: int, frame_id: str, T_map_sensor: np.ndarray, sensor_height: float,
                   sequence: int, world_frame_id: str = "map",
                   encoding: int | str = ENCODING_AUTO) -> dict[str, Any]:
    """(C, H, W) float array -> CooperativeFeature field values (see :func:`fill_feature_msg`).

    ``encoding``: ENCODING_DENSE, ENCODING_SPARSE_COO, ENCODING_SPARSE_MASK or ENCODING_AUTO (the
    smallest payload of the three). Raises FeatureError when the tensor does not fit ``spec`` or
    is not finite after the cast (float16 overflows beyond 65504).
    """
    x = np.asarray(tensor)
    where = f"feature of agent '{agent_id}' stamp {stamp_ns} ns"
    if x.shape != spec.shape:
        raise FeatureError("shape", f"{where}: tensor shape {x.shape} != expected {spec.shape}")
    wd = _WIRE_DTYPES[spec.dtype]
    with np.errstate(over="ignore"):           # overflow -> inf, reported just below
        wire = np.ascontiguousarray(x.astype(wd))
    if not np.isfinite(wire).all():
        bad = int((~np.isfinite(wire)).sum())
        raise FeatureError("nonfinite", f"{where}: {bad} values are NaN/Inf after the cast to {wd}")
    T = np.asarray(T_map_sensor, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise FeatureError("pose", f"{where}: sensor pose must be a finite 4x4, got {T.shape}")
    if isinstance(encoding, str) and encoding != ENCODING_AUTO:
        raise FeatureError("encoding", f"{where}: unknown encoding {encoding!r} (valid: "
                                       f"{list(_ENCODINGS)} or {ENCODING_AUTO!r})")
    if encoding not in (*_ENCODINGS, ENCODING_AUTO):
        raise FeatureError("encoding", f"{where}: unknown encoding {encoding}")
    c, h, w = spec.shape
    # Non-zero bit patterns (-0.0 included), so that every encoding decodes bit-identically.
    nonzero = wire.view(np.uint16 if wd.itemsize == 2 else np.uint32) != 0
    if encoding == ENCODING_AUTO:
        n_cells = int(np.count_nonzero(nonzero.any(axis=0)))
        sizes = {ENCODING_DENSE: spec.nbytes_dense,
                 ENCODING_SPARSE_COO: sparse_payload_nbytes(n_cells, c, wd.itemsize),
                 ENCODING_SPARSE_MASK: mask_payload_nbytes(int(np.count_nonzero(nonzero)),
                                                           c * h * w, wd.itemsize)}
        encoding = min(sizes, key=lambda e: (sizes[e], e))
    if encoding == ENCODING_DENSE:
        payload = wire.tobytes()
    elif encoding == ENCODING_SPARSE_COO:
        idx = np.flatnonzero(nonzero.any(axis=0).reshape(-1)).astype("<u4")
        vals = wire.reshape(c, h * w)[:, idx].T           # (nnz, C), gathered before transposing
        payload = (np.array([idx.size], "<u4").tobytes() + idx.tobytes()
                   + np.ascontiguousarray(vals).tobytes())
    else:
        flat = nonzero.reshape(-1)
        payload = (np.packbits(flat, bitorder="little").tobytes()
                   + wire.reshape(-1)[flat].tobytes())
    return {
        "header": {"stamp_ns": int(stamp_ns), "frame_id": frame_id},
        "agent_id": agent_id, "agent_type": int(agent_type), "sensor_pose": T,
        "world_frame_id": world_frame_id, "sensor_height": float(sensor_height),
        "grid": dict(spec.grid), "shape": list(spec.shape), "dtype": spec.dtype,
        "encoding": int(encoding), "payload": payload, "sequence": int(sequence),
        "model_id": spec.model_id, "auth_scheme": "", "auth_tag": b"",
    }


def sparse_payload_nbytes(nnz: int, channels: int, itemsize: int) -> int:
    """Bytes of an ENCODING_SPARSE_COO payload with ``nnz`` occupied cells."""
    return 4 + 4 * nnz + nnz * channels * itemsize


def mask_payload_nbytes(nnz: int, size: int, itemsize: int) -> int:
    """Bytes of an ENCODING_SPARSE_MASK payload with ``nnz`` non-zero of ``size`` values."""
    return (size + 7) // 8 + nnz * itemsize


def _payload_view(payload: Any) -> np.ndarray:
    if isinstance(payload, np.ndarray):
        return payload.reshape(-1).view(np.uint8)
    if isinstance(payload, (list, tuple)):
        return np.asarray(payload, dtype=np.uint8)
    return np.frombuffer(memoryview(payload).cast("B"), dtype=np.uint8)


def decode_feature(fields: dict[str, Any], spec: FeatureSpec) -> DecodedFeature:
    """Validate CooperativeFeature field values against ``spec`` and return the float32 tensor.

    Checks, in order: agent id, stamp, shape, dtype, encoding, grid, model id, pose, payload size
    (and sparse indices), NaN/Inf. Each failure raises FeatureError with its own ``reason``.
    """
    where = _where(fields)
    agent_id = str(fields.get("agent_id", ""))
    if not agent_id:
        raise FeatureError("agent_id", f"{where}: empty agent_id")
    shape = tuple(int(s) for s in fields.get("shape", ()))
    if shape != spec.shape:
        raise FeatureError("shape", f"{where}: shape {shape} != expected {spec.shape} (C, H, W)")
    dtype = int(fields.get("dtype", -1))
    if dtype != spec.dtype:
        names = {v: k for k, v in _DTYPE_NAMES.items()}
        raise FeatureError("dtype", f"{where}: dtype {names.get(dtype, dtype)} != expected "
                                    f"{names[spec.dtype]}")
    encoding = int(fields.get("encoding", -1))
    if encoding not in _ENCODINGS:
        raise FeatureError("encoding", f"{where}: unknown encoding {encoding}")
    grid = fields.get("grid", {})
    for k in GRID_KEYS:
        got, want = grid.get(k), spec.grid[k]
        # Written as "not <=" so that a NaN value (every comparison False) is refused too.
        if got is None or not abs(float(got) - float(want)) <= _GRID_TOL:
            raise FeatureError("grid", f"{where}: grid {k} = {got} != expected {want}")
    model_id = str(fields.get("model_id", ""))
    if model_id != spec.model_id:
        raise FeatureError("model_id", f"{where}: model_id '{model_id}' != expected "
                                       f"'{spec.model_id}' (different checkpoint)")
    T = np.asarray(fields.get("sensor_pose"), dtype=np.float64)
    if not is_rigid_transform(T):      # a scaled or mirrored pose would warp the map wrongly
        raise FeatureError("pose", f"{where}: sensor pose is not a finite rigid 4x4 transform")
    sensor_height = float(fields.get("sensor_height", np.nan))
    if not np.isfinite(sensor_height):
        raise FeatureError("pose", f"{where}: sensor_height is not finite")
    wd = _WIRE_DTYPES[dtype]
    buf = _payload_view(fields.get("payload", b""))
    c, h, w = shape
    if encoding == ENCODING_DENSE:
        if buf.size != spec.nbytes_dense:
            raise FeatureError("truncated" if buf.size < spec.nbytes_dense else "payload_size",
                               f"{where}: payload has {buf.size} bytes, expected "
                               f"{spec.nbytes_dense} for {shape} {wd}")
        tensor = buf.view(wd).astype(np.float32).reshape(shape)
    elif encoding == ENCODING_SPARSE_COO:
        tensor = _decode_sparse(buf, shape, wd, where)
    else:
        tensor = _decode_mask(buf, shape, wd, where)
    if not np.isfinite(tensor).all():
        bad = int((~np.isfinite(tensor)).sum())
        raise FeatureError("nonfinite", f"{where}: {bad} of {tensor.size} values are NaN/Inf")
    hdr = fields.get("header", {})
    return DecodedFeature(
        agent_id=agent_id, agent_type=int(fields.get("agent_type", 0)),
        stamp_ns=int(hdr.get("stamp_ns", 0)), frame_id=str(hdr.get("frame_id", "")),
        T_map_sensor=T, sensor_height=sensor_height, tensor=tensor,
        sequence=int(fields.get("sequence", 0)), model_id=model_id, nbytes=int(buf.size),
        world_frame_id=str(fields.get("world_frame_id", "map")))


def _decode_sparse(buf: np.ndarray, shape: tuple[int, int, int], wd: np.dtype,
                   where: str) -> np.ndarray:
    c, h, w = shape
    if buf.size < 4:
        raise FeatureError("truncated", f"{where}: sparse payload of {buf.size} bytes has no count")
    nnz = int(buf[:4].view("<u4")[0])
    need = sparse_payload_nbytes(nnz, c, wd.itemsize)
    if nnz > h * w or buf.size != need:
        raise FeatureError("truncated" if buf.size < need else "payload_size",
                           f"{where}: sparse payload has {buf.size} bytes, expected {need} for "
                           f"{nnz} cells of {c} channels")
    idx = buf[4:4 + 4 * nnz].view("<u4").astype(np.int64)
    if nnz and (idx[-1] >= h * w or (np.diff(idx) <= 0).any()):
        raise FeatureError("sparse_index", f"{where}: sparse cell indices are out of range or "
                                           f"not strictly increasing")
    vals = buf[4 + 4 * nnz:].view(wd).astype(np.float32).reshape(nnz, c)
    dense = np.zeros((h * w, c), np.float32)
    dense[idx] = vals
    return np.ascontiguousarray(dense.T).reshape(shape)


def _decode_mask(buf: np.ndarray, shape: tuple[int, int, int], wd: np.dtype,
                 where: str) -> np.ndarray:
    size = int(np.prod(shape))
    nmask = (size + 7) // 8
    if buf.size < nmask:
        raise FeatureError("truncated", f"{where}: masked payload of {buf.size} bytes is shorter "
                                        f"than its {nmask}-byte mask")
    bits = np.unpackbits(buf[:nmask], bitorder="little")
    if bits[size:].any():
        raise FeatureError("sparse_index", f"{where}: masked payload sets pad bits past "
                                           f"{size} values")
    flat = bits[:size].astype(bool)
    nnz = int(np.count_nonzero(flat))
    need = mask_payload_nbytes(nnz, size, wd.itemsize)
    if buf.size != need:
        raise FeatureError("truncated" if buf.size < need else "payload_size",
                           f"{where}: masked payload has {buf.size} bytes, expected {need} for "
                           f"{nnz} non-zero values")
    out = np.zeros(size, np.float32)
    out[flat] = buf[nmask:].view(wd).astype(np.float32)
    return out.reshape(shape)


def fill_feature_msg(msg: Any, fields: dict[str, Any]) -> Any:
    """Fill a CooperativeFeature message (rclpy or rosbags) in place; returns it.

    Byte arrays are handed over as ``array.array`` so rclpy skips its per-element checks.
    """
    sec, nsec = ns_to_stamp(fields["header"]["stamp_ns"])
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    msg.header.frame_id = fields["header"]["frame_id"]
    msg.agent_id = fields["agent_id"]
    msg.agent_type = int(fields["agent_type"])
    set_pose(msg.sensor_pose, fields["sensor_pose"])
    msg.world_frame_id = fields["world_frame_id"]
    msg.sensor_height = float(fields["sensor_height"])
    for k in GRID_KEYS:
        setattr(msg.grid, k, int(fields["grid"][k]) if k == "stride" else float(fields["grid"][k]))
    msg.shape = array.array("I", [int(s) for s in fields["shape"]])
    msg.dtype = int(fields["dtype"])
    msg.encoding = int(fields["encoding"])
    msg.payload = array.array("B", fields["payload"])
    msg.sequence = int(fields["sequence"])
    msg.model_id = fields["model_id"]
    msg.auth_scheme = fields.get("auth_scheme", "")
    msg.auth_tag = array.array("B", fields.get("auth_tag", b""))
    return msg


def fields_from_msg(msg: Any) -> dict[str, Any]:
    """A received CooperativeFeature (any msg-like object) -> fields for :func:`decode_feature`.

    Raises FeatureError("malformed") when the message lacks a field or its pose is unusable.
    """
    try:
        try:
            T = pose_to_matrix(msg.sensor_pose)
        except ValueError:
            T = np.full((4, 4), np.nan)       # zero quaternion: decode_feature rejects it
        return {
            "header": {"stamp_ns": stamp_to_ns(msg.header.stamp), "frame_id": msg.header.frame_id},
            "agent_id": msg.agent_id, "agent_type": int(msg.agent_type), "sensor_pose": T,
            "world_frame_id": msg.world_frame_id, "sensor_height": float(msg.sensor_height),
            "grid": {k: getattr(msg.grid, k) for k in GRID_KEYS},
            "shape": [int(s) for s in msg.shape], "dtype": int(msg.dtype),
            "encoding": int(msg.encoding), "payload": msg.payload, "sequence": int(msg.sequence),
            "model_id": msg.model_id, "auth_scheme": msg.auth_scheme, "auth_tag": msg.auth_tag,
        }
    except AttributeError as exc:
        raise FeatureError("malformed", f"feature message lacks a field: {exc}") from None
