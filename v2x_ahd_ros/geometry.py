"""SE(3)/SE(2) helpers, Pose/Transform <-> 4x4, frame changes of points and boxes (numpy only).

Conventions (docs/architecture.md): REP 103 frames; ``T_a_b`` maps points of frame b into frame a;
quaternions are (x, y, z, w); boxes are (N, 7) = x, y, z, l, w, h, yaw (z = box centre).

Pose-like inputs are duck-typed: anything with ``.position.x`` / ``.orientation.w`` (a Pose), with
``.translation`` / ``.rotation`` (a Transform), a stamped wrapper (``.pose`` / ``.transform``), or
the same structure as nested dicts. This covers rclpy messages, rosbags messages and plain dicts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "BOX_CORNER_ORDER",
    "boxes_to_corners",
    "corners_to_boxes",
    "inv_se3",
    "is_rigid_transform",
    "points_in_boxes",
    "matrix_to_pose_dict",
    "matrix_to_transform_dict",
    "pose_to_matrix",
    "quat_to_rot",
    "rot_to_quat",
    "rot_to_rpy",
    "rpy_to_rot",
    "se2_of",
    "se2_to_matrix",
    "se3",
    "se3_to_tq",
    "relative_transform",
    "set_pose",
    "set_transform",
    "transform_boxes",
    "transform_points",
    "wrap_angle",
    "yaw_of",
    "yaw_to_quat",
    "quat_to_yaw",
]

#: Corner order of :func:`boxes_to_corners`, in box coordinates (l along +x, w along +y):
#: bottom face counter-clockwise seen from above starting front-right, then the top face in the
#: same order. Index i and i + 4 are vertically aligned.
BOX_CORNER_ORDER = np.array(
    [[1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
     [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1]],
    dtype=np.float64,
) * 0.5


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions xyzw (need not be unit) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("quaternion of zero norm")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions xyzw with w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    # Branch-free method: compute all four candidates, keep the numerically largest per matrix.
    t = np.stack([
        1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2],
        1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2],
        1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2],
        1 + r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2],
    ], axis=-1)
    k = np.argmax(t, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(t, k[..., None], -1)[..., 0], 1e-300)) * 2
    q = np.empty(r.shape[:-2] + (4,))
    c = [
        np.stack([s / 4, (r[..., 0, 1] + r[..., 1, 0]) / s, (r[..., 0, 2] + r[..., 2, 0]) / s,
                  (r[..., 2, 1] - r[..., 1, 2]) / s], -1),
        np.stack([(r[..., 0, 1] + r[..., 1, 0]) / s, s / 4, (r[..., 1, 2] + r[..., 2, 1]) / s,
                  (r[..., 0, 2] - r[..., 2, 0]) / s], -1),
        np.stack([(r[..., 0, 2] + r[..., 2, 0]) / s, (r[..., 1, 2] + r[..., 2, 1]) / s, s / 4,
                  (r[..., 1, 0] - r[..., 0, 1]) / s], -1),
        np.stack([(r[..., 2, 1] - r[..., 1, 2]) / s, (r[..., 0, 2] - r[..., 2, 0]) / s,
                  (r[..., 1, 0] - r[..., 0, 1]) / s, s / 4], -1),
    ]
    for i in range(4):  # 4 branches, vectorized over matrices
        sel = k == i
        q[sel] = c[i][sel]
    q *= np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rpy_to_rot(roll: Any, pitch: Any, yaw: Any) -> np.ndarray:
    """Fixed-axis roll (x), pitch (y), yaw (z): R = Rz(yaw) Ry(pitch) Rx(roll); broadcasts."""
    roll, pitch, yaw = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (roll, pitch, yaw)))
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    r = np.empty(roll.shape + (3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def rot_to_rpy(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) roll, pitch, yaw (inverse of :func:`rpy_to_rot`)."""
    r = np.asarray(r, dtype=np.float64)
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def yaw_to_quat(yaw: Any) -> np.ndarray:
    """Yaw angle(s) -> (..., 4) quaternion xyzw about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def quat_to_yaw(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion xyzw (need not be unit) -> yaw of the rotated x axis on the ground."""
    q = np.asarray(q, dtype=np.float64)
    # The closed form below assumes |q| = 1; rescale only the quaternions that are not unit so
    # unit ones (everything this project writes) give bit-identical yaws. Zero stays yaw 0.
    n2 = (q * q).sum(axis=-1, keepdims=True)
    q = np.where((np.abs(n2 - 1.0) > 1e-9) & (n2 > 0), q / np.sqrt(np.where(n2 > 0, n2, 1.0)), q)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def se3(translation: Any = (0.0, 0.0, 0.0), quat_xyzw: Any = (0.0, 0.0, 0.0, 1.0)) -> np.ndarray:
    """Translation (..., 3) + quaternion (..., 4) -> (..., 4, 4) float64."""
    t = np.asarray(translation, dtype=np.float64)
    r = quat_to_rot(quat_xyzw)
    shape = np.broadcast_shapes(t.shape[:-1], r.shape[:-2])
    out = np.zeros(shape + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def se3_to_tq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) -> translation (..., 3), quaternion xyzw (..., 4)."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, 3].copy(), rot_to_quat(T[..., :3, :3])


def inv_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def is_rigid_transform(T: np.ndarray) -> bool:
    """A finite 4x4 rigid transform: rotation orthonormal to 1e-3 with det +1, bottom row 0 0 0 1.

    An orthonormal matrix with det -1 is a reflection (mirrors a cloud left/right), and a bottom
    row other than (0, 0, 0, 1) makes ``inv_se3`` silently wrong; both are refused.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return bool(np.abs(R @ R.T - np.eye(3)).max() < 1e-3 and np.linalg.det(R) > 0
                and np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() < 1e-9)


def relative_transform(T_map_ego: np.ndarray, T_map_agent: np.ndarray) -> np.ndarray:
    """T_ego_agent = inv(T_map_ego) @ T_map_agent (broadcasts over leading axes)."""
    return inv_se3(T_map_ego) @ np.asarray(T_map_agent, dtype=np.float64)


def yaw_of(T: np.ndarray) -> np.ndarray:
    """Yaw of the x axis of (..., 4, 4) (or 3x3) transforms."""
    T = np.asarray(T, dtype=np.float64)
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def se2_of(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 3) = x, y, yaw (the planar part, as used for BEV warping)."""
    T = np.asarray(T, dtype=np.float64)
    return np.stack([T[..., 0, 3], T[..., 1, 3], yaw_of(T)], axis=-1)


def se2_to_matrix(x: Any, y: Any, yaw: Any, z: Any = 0.0) -> np.ndarray:
    """Planar pose(s) -> (..., 4, 4) with rotation about +z only."""
    x, y, yaw, z = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, yaw, z)))
    out = np.zeros(x.shape + (4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = out[..., 3, 3] = 1.0
    out[..., 0, 3], out[..., 1, 3], out[..., 2, 3] = x, y, z
    return out


def _get(obj: Any, name: str) -> Any:
    if isinstance(obj, dict):
        return obj[name]
    return getattr(obj, name)


def _has(obj: Any, name: str) -> bool:
    return name in obj if isinstance(obj, dict) else hasattr(obj, name)


def _vec(obj: Any, names: str) -> list[float]:
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [float(v) for v in obj]
    return [float(_get(obj, n)) for n in names]


def pose_to_matrix(pose: Any) -> np.ndarray:
    """Pose, Transform, PoseStamped, TransformStamped (objects or dicts) -> 4x4 float64.

    Vectors may also be sequences: ``{"position": [x, y, z], "orientation": [x, y, z, w]}``.
    """
    if _has(pose, "pose") and not _has(pose, "position"):
        pose = _get(pose, "pose")
        if _has(pose, "pose") and not _has(pose, "position"):  # PoseWithCovariance(Stamped)
            pose = _get(pose, "pose")
    if _has(pose, "transform") and not _has(pose, "translation"):
        pose = _get(pose, "transform")
    if _has(pose, "position"):
        t, q = _get(pose, "position"), _get(pose, "orientation")
    elif _has(pose, "translation"):
        t, q = _get(pose, "translation"), _get(pose, "rotation")
    else:
        raise TypeError(f"not a Pose/Transform-like object: {type(pose).__name__}")
    return se3(_vec(t, "xyz"), _vec(q, "xyzw"))


def matrix_to_pose_dict(T: np.ndarray) -> dict[str, dict[str, float]]:
    """4x4 -> {"position": {x,y,z}, "orientation": {x,y,z,w}}."""
    t, q = se3_to_tq(T)
    return {"position": dict(zip("xyz", map(float, t), strict=True)),
            "orientation": dict(zip("xyzw", map(float, q), strict=True))}


def matrix_to_transform_dict(T: np.ndarray) -> dict[str, dict[str, float]]:
    """4x4 -> {"translation": {x,y,z}, "rotation": {x,y,z,w}}."""
    t, q = se3_to_tq(T)
    return {"translation": dict(zip("xyz", map(float, t), strict=True)),
            "rotation": dict(zip("xyzw", map(float, q), strict=True))}


def _set_tq(vec: Any, quat: Any, T: np.ndarray) -> None:
    """Write a 4x4's translation into ``vec.x/y/z`` and its rotation into ``quat.x/y/z/w``."""
    t, q = se3_to_tq(T)
    for n, v in zip("xyz", t, strict=True):
        setattr(vec, n, float(v))
    for n, v in zip("xyzw", q, strict=True):
        setattr(quat, n, float(v))


def set_pose(pose: Any, T: np.ndarray) -> Any:
    """Fill a mutable Pose-like message (rclpy or rosbags) in place from a 4x4; returns it."""
    _set_tq(pose.position, pose.orientation, T)
    return pose


def set_transform(tf: Any, T: np.ndarray) -> Any:
    """Fill a mutable Transform-like message in place from a 4x4; returns it."""
    _set_tq(tf.translation, tf.rotation, T)
    return tf


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 to (N, >=3) points; extra columns (intensity...) are kept; dtype is kept."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got {points.shape}")
    T = np.asarray(T, dtype=np.float64)
    out = points.copy()
    xyz = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    out[:, :3] = xyz.astype(points.dtype, copy=False)
    return out


def transform_boxes(T: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Move (N, 7) boxes by a 4x4: centres transformed, yaw += yaw(T) (roll/pitch of T ~ 0)."""
    boxes = np.asarray(boxes)
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"boxes must be (N, 7), got {boxes.shape}")
    out = transform_points(T, boxes)
    out[:, 6] = wrap_angle(boxes[:, 6].astype(np.float64) + float(yaw_of(T)))
    return out


def boxes_to_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 8, 3) corners in :data:`BOX_CORNER_ORDER`."""
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"boxes must be (N, 7), got {b.shape}")
    local = BOX_CORNER_ORDER[None] * b[:, None, 3:6]          # (N, 8, 3)
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    out = np.empty_like(local)
    out[..., 0] = c * local[..., 0] - s * local[..., 1] + b[:, None, 0]
    out[..., 1] = s * local[..., 0] + c * local[..., 1] + b[:, None, 1]
    out[..., 2] = local[..., 2] + b[:, None, 2]
    return out


def corners_to_boxes(corners: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners in :data:`BOX_CORNER_ORDER` -> (N, 7) boxes (upright boxes)."""
    c = np.asarray(corners, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (8, 3):
        raise ValueError(f"corners must be (N, 8, 3), got {c.shape}")
    centre = c.mean(axis=1)
    front = (c[:, 0] + c[:, 1]) / 2
    rear = (c[:, 2] + c[:, 3]) / 2
    heading = front[:, :2] - rear[:, :2]
    length = np.linalg.norm(heading, axis=1)
    width = np.linalg.norm(c[:, 1, :2] - c[:, 0, :2], axis=1)
    height = c[:, 4:, 2].mean(axis=1) - c[:, :4, 2].mean(axis=1)
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    return np.column_stack([centre, length, width, height, yaw])


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, block: int = 65536) -> np.ndarray:
    """(K,) number of points (M, >=3) inside each upright box (K, 7), both in one frame.

    Vectorized over points x boxes in blocks of at most ``block`` points, fewer when there are
    many boxes, so one block's (m, K, 3) float64 temporaries stay around 50 MB.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    p = np.asarray(points)[:, :3]
    counts = np.zeros(b.shape[0], dtype=np.int64)
    if b.shape[0] == 0 or p.shape[0] == 0:
        return counts
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    half = b[:, 3:6] / 2
    step = max(1, min(int(block), (1 << 21) // b.shape[0]))
    for i in range(0, p.shape[0], step):  # blocks of points, each fully vectorized
        d = p[i:i + step, None, :].astype(np.float64) - b[None, :, :3]      # (m, K, 3)
        lx = d[..., 0] * c + d[..., 1] * s                                 # rotate by -yaw
        ly = -d[..., 0] * s + d[..., 1] * c
        inside = ((np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1])
                  & (np.abs(d[..., 2]) <= half[:, 2]))
        counts += inside.sum(axis=0)
    return counts
