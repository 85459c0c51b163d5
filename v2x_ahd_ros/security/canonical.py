"""Canonical signed bytes of a shared payload (layout ``v2x-ahd-sig/1``), duck-typed messages.

What a signature covers is a short, fixed byte string built from the message fields, never the
CDR serialization (whose padding bytes are not defined) and never Python reprs. Both sides build
it from the *message* they hold (rclpy, rosbags or plain objects), so float32 fields are packed
as float32 (``<f``): the float64 the sender set and the float32 the receiver reads round to the
same bits.

Layout v1 (little-endian, ``str`` = ``u16 length + UTF-8``; ``f4``/``f8`` IEEE floats):

====================  ============================================================
``magic``             ``b"V2XAHD-SIG"`` + ``u8 version (1)`` + ``u8 kind``
``stamp``             ``i32 sec, u32 nanosec`` of ``header.stamp``
``frame``             ``str header.frame_id``
``agent``             ``str agent_id, u8 agent_type``
``sequence``          ``u64``
``pose``              ``f8 x 7`` position x y z, orientation x y z w, as carried
``world``             ``str world_frame_id, f4 sensor_height``
``grid``              ``f4 x 9`` (x_min .. cell_y, ref_sensor_height) ``u32 stride``
``tensor``            ``u8 n, u32 shape[n], u8 dtype, u8 encoding``
``model``             ``str model_id``
``scheme``            ``str auth_scheme``
``payload``           ``u64 length + SHA-256 (32 bytes)`` of the payload bytes
====================  ============================================================

Kinds: ``KIND_FEATURE`` (1) a CooperativeFeature, payload = its ``payload`` field;
``KIND_DETECTIONS`` (2) and ``KIND_CLOUD`` (3) are attestations of a late/early payload (see
:mod:`v2x_ahd_ros.security.attest`): the attestation is a CooperativeFeature with an empty tensor
whose ``payload`` field carries the 32-byte digest of the payload message's content
(:func:`detections_digest`, :func:`cloud_digest`: hashes of the decoded numbers, never of CDR).
"""

from __future__ import annotations

import hashlib
import struct
from typing import Any

import numpy as np

__all__ = [
    "KIND_CLOUD", "KIND_DETECTIONS", "KIND_FEATURE", "KINDS", "MAGIC", "VERSION",
    "boxes_digest", "cloud_digest", "detections_digest", "payload_bytes", "points_digest",
    "signed_bytes",
]

MAGIC = b"V2XAHD-SIG"
VERSION = 1
KIND_FEATURE, KIND_DETECTIONS, KIND_CLOUD = 1, 2, 3
KINDS = {KIND_FEATURE: "feature", KIND_DETECTIONS: "detections", KIND_CLOUD: "cloud"}
_GRID_F4 = ("x_min", "y_min", "z_min", "x_max", "y_max", "z_max", "cell_x", "cell_y",
            "ref_sensor_height")


def _s(text: Any) -> bytes:
    b = str(text).encode("utf-8")
    if len(b) > 0xFFFF:
        raise ValueError(f"string field of {len(b)} bytes is too long to sign")
    return struct.pack("<H", len(b)) + b


def payload_bytes(payload: Any) -> memoryview:
    """A ``uint8[]`` field as rclpy (array.array), rosbags (numpy) or Python bytes -> bytes view."""
    if isinstance(payload, np.ndarray):
        return memoryview(np.ascontiguousarray(payload).reshape(-1).view(np.uint8))
    if isinstance(payload, (list, tuple)):
        return memoryview(bytes(payload))
    return memoryview(payload).cast("B")


def signed_bytes(msg: Any, kind: int = KIND_FEATURE, digest: bytes | None = None) -> bytes:
    """The bytes an Ed25519 signature covers for CooperativeFeature-shaped ``msg``.

    ``digest``: SHA-256 of the payload when the caller already has it (else computed from
    ``msg.payload``). Raises AttributeError/TypeError on a message lacking fields, ValueError on
    a value the layout cannot carry (e.g. a stride beyond uint32).
    """
    try:
        return _signed_bytes(msg, kind, digest)
    except struct.error as exc:
        raise ValueError(f"a field is out of range for the signed layout: {exc}") from None


def _signed_bytes(msg: Any, kind: int, digest: bytes | None) -> bytes:
    if kind not in KINDS:
        raise ValueError(f"unknown signed kind {kind}")
    payload = payload_bytes(msg.payload)
    if digest is None:
        digest = hashlib.sha256(payload).digest()
    st, p, q, g = msg.header.stamp, msg.sensor_pose.position, msg.sensor_pose.orientation, msg.grid
    shape = [int(s) for s in msg.shape]
    if len(shape) > 255:
        raise ValueError("tensor rank above 255")
    parts = [
        MAGIC, struct.pack("<BB", VERSION, kind),
        struct.pack("<iI", int(st.sec), int(st.nanosec)), _s(msg.header.frame_id),
        _s(msg.agent_id), struct.pack("<B", int(msg.agent_type)),
        struct.pack("<Q", int(msg.sequence)),
        struct.pack("<7d", p.x, p.y, p.z, q.x, q.y, q.z, q.w),
        _s(msg.world_frame_id), struct.pack("<f", float(msg.sensor_height)),
        struct.pack("<9f", *(float(getattr(g, k)) for k in _GRID_F4)),
        struct.pack("<I", int(g.stride)),
        struct.pack(f"<B{len(shape)}I", len(shape), *shape),
        struct.pack("<BB", int(msg.dtype), int(msg.encoding)),
        _s(msg.model_id), _s(msg.auth_scheme),
        struct.pack("<Q", len(payload)), bytes(digest),
    ]
    return b"".join(parts)


def boxes_digest(boxes: np.ndarray, scores: np.ndarray) -> bytes:
    """SHA-256 of late-mode content: (K, 7) boxes and (K,) scores as float64."""
    b = np.ascontiguousarray(np.asarray(boxes, np.float64).reshape(-1, 7), "<f8")
    s = np.ascontiguousarray(np.asarray(scores, np.float64).reshape(-1), "<f8")
    h = hashlib.sha256(b"detections/1")
    h.update(struct.pack("<Q", len(s)))
    h.update(b.tobytes())
    h.update(s.tobytes())
    return h.digest()


def points_digest(points: np.ndarray) -> bytes:
    """SHA-256 of early-mode content: (N, 4) float32 x, y, z, intensity."""
    p = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 4), "<f4")
    h = hashlib.sha256(b"points/1")
    h.update(struct.pack("<Q", len(p)))
    h.update(p.tobytes())
    return h.digest()


def detections_digest(msg: Any) -> bytes:
    """Digest of a Detection3DArray: :func:`boxes_digest` of what the fusion decodes from it
    (``convert.detections.detections_to_boxes``), so sender and receiver hash the same numbers
    whatever the CDR padding or message library."""
    from v2x_ahd_ros.convert.detections import detections_to_boxes

    ds = detections_to_boxes(msg)
    return boxes_digest(ds.boxes, ds.scores)


def cloud_digest(msg: Any) -> bytes:
    """Digest of a PointCloud2: :func:`points_digest` of what the fusion decodes from it
    (``pointcloud.cloud_to_xyzi``); raises PointCloudError on a malformed cloud."""
    from v2x_ahd_ros.convert.pointcloud import cloud_to_xyzi

    return points_digest(cloud_to_xyzi(msg)[0])
