"""Exact rotated-box IoU (BEV polygon IoU and 3D IoU), vectorized in numpy.

Boxes are (N, 7) = x, y, z, l, w, h, yaw with z the box centre (architecture.md). The BEV
footprint is the rectangle l x w rotated by yaw; corners are ordered as the peers do
(OpenCOOD ``boxes_to_corners_3d``): (+l/2, -w/2), (+l/2, +w/2), (-l/2, +w/2), (-l/2, -w/2),
i.e. counter-clockwise.

The intersection of two convex quadrilaterals is computed exactly (up to float64 rounding) by
clipping one by the four half-planes of the other (Sutherland-Hodgman, vectorized over pairs,
with a small scale-relative tolerance so collinear and touching edges keep their vertices) and
applying the shoelace formula. Pairs whose axis-aligned
bounding boxes do not overlap are never clipped (their IoU is exactly 0).
"""

from __future__ import annotations

import numpy as np

# Corner template in the box frame, counter-clockwise, same order as the peers' corners 0..3.
_TEMPLATE = np.array([[0.5, -0.5], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5]])


def _as_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(
            f"{name}: expected an (N, 7) array of x,y,z,l,w,h,yaw, got shape {arr.shape}"
        )
    return arr


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 4, 2) float64 BEV corners, counter-clockwise (peers' order)."""
    b = _as_boxes(boxes)
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    lx = _TEMPLATE[None, :, 0] * b[:, 3:4]
    ly = _TEMPLATE[None, :, 1] * b[:, 4:5]
    x = lx * c - ly * s + b[:, 0:1]
    y = lx * s + ly * c + b[:, 1:2]
    return np.stack([x, y], axis=-1)


def box_corners_3d(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 8, 3) corners: bottom face 0..3 then top face 4..7 (peers' order)."""
    b = _as_boxes(boxes)
    bev = box_corners_bev(b)
    z0 = (b[:, 2] - b[:, 5] / 2)[:, None, None]
    z1 = (b[:, 2] + b[:, 5] / 2)[:, None, None]
    bottom = np.concatenate([bev, np.broadcast_to(z0, (len(b), 4, 1))], axis=-1)
    top = np.concatenate([bev, np.broadcast_to(z1, (len(b), 4, 1))], axis=-1)
    return np.concatenate([bottom, top], axis=1)


def _half_extents(boxes: np.ndarray) -> np.ndarray:
    """(N, 2) half sizes of the axis-aligned bounding box of each rotated footprint."""
    c, s = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    return np.stack([c * hl + s * hw, s * hl + c * hw], axis=-1)


def _cross(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    return ax * by - ay * bx


# Clipping tolerance, relative to the pair's coordinate scale: a vertex closer than this to a
# clip line counts as on it, so collinear and touching edges neither drop nor invent vertices.
_CLIP_RTOL = 1e-11
# Slots kept per polygon between clip steps: a convex quad clipped by 4 half-planes has at most 8
# vertices; the margin absorbs the (harmless, zero-area) duplicates that tolerance can produce.
_CLIP_SLOTS = 12


def _clip_half_plane(pts: np.ndarray, n: np.ndarray, e0: np.ndarray, e1: np.ndarray,
                     eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Sutherland-Hodgman step: keep the part of each polygon left of the line e0 -> e1.

    pts (P, K, 2) with the first n[p] slots valid, e0/e1 (P, 2), eps (P,) absolute tolerance.
    Returns the clipped polygons compacted the same way (P, min(2K, _CLIP_SLOTS), 2) and counts.
    """
    p, k = pts.shape[:2]
    ed = e1 - e0
    rel = pts - e0[:, None, :]
    # Signed distance times |edge| (no division: a zero-length edge gives 0, not NaN).
    side = _cross(ed[:, None, 0], ed[:, None, 1], rel[..., 0], rel[..., 1])
    tol = (eps * np.hypot(ed[:, 0], ed[:, 1]))[:, None]
    slot = np.arange(k)[None, :]
    valid = slot < n[:, None]
    inside = side >= -tol
    nxt = np.where(slot + 1 < n[:, None], slot + 1, 0)
    pts_n = np.take_along_axis(pts, nxt[..., None], axis=1)
    side_n = np.take_along_axis(side, nxt, axis=1)
    inside_n = np.take_along_axis(inside, nxt, axis=1)
    crossing = valid & (inside != inside_n)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.where(crossing, side / (side - side_n), 0.0), 0.0, 1.0)
    xpt = pts + t[..., None] * (pts_n - pts)
    # Output order per input slot: the vertex itself (if kept), then the crossing on its edge.
    out = np.stack([pts, xpt], axis=2).reshape(p, 2 * k, 2)
    emit = np.stack([valid & inside, crossing], axis=2).reshape(p, 2 * k)
    order = np.argsort(~emit, axis=1, kind="stable")[:, : min(2 * k, _CLIP_SLOTS)]
    return np.take_along_axis(out, order[..., None], axis=1), np.minimum(
        emit.sum(axis=1), order.shape[1])


def convex_quad_intersection_area(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Intersection areas of paired convex CCW quadrilaterals qa[i], qb[i], each (P, 4, 2).

    qa is clipped by the four half-planes of qb (Sutherland-Hodgman, all pairs at once) with a
    tolerance relative to the pair's scale; unlike collecting corners and edge crossings, this
    keeps every vertex when edges are collinear or touch (same-heading boxes side by side).
    """
    qa = np.asarray(qa, dtype=np.float64)
    qb = np.asarray(qb, dtype=np.float64)
    p = qa.shape[0]
    if p == 0:
        return np.zeros(0)
    # Work relative to a per-pair origin: coordinates of ~100 m would cost digits in the shoelace.
    origin = qa.mean(axis=1, keepdims=True)
    qa = qa - origin
    qb = qb - origin
    scale = np.maximum(np.abs(qa).max(axis=(1, 2)), np.abs(qb).max(axis=(1, 2)))
    eps = _CLIP_RTOL * np.maximum(scale, 1e-300)
    poly, count = qa, np.full(p, 4)
    for k in range(4):
        poly, count = _clip_half_plane(poly, count, qb[:, k], qb[:, (k + 1) % 4], eps)
    slot = np.arange(poly.shape[1])[None, :]
    # Unused slots repeat the first vertex: they add zero-area terms to the closed polygon.
    poly = np.where((slot < count[:, None])[..., None], poly, poly[:, :1, :])
    nxt = np.roll(poly, -1, axis=1)
    area = 0.5 * np.abs(_cross(poly[..., 0], poly[..., 1], nxt[..., 0], nxt[..., 1]).sum(axis=1))
    # A degenerate clipper (zero-length edges) clips nothing; the intersection is bounded by it.
    qn = np.roll(qb, -1, axis=1)
    area_b = 0.5 * np.abs(_cross(qb[..., 0], qb[..., 1], qn[..., 0], qn[..., 1]).sum(axis=1))
    return np.where(count >= 3, np.minimum(area, area_b), 0.0)


def candidate_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) bool: True where the axis-aligned bounding boxes of a[i] and b[j] overlap."""
    a = _as_boxes(a, "a")
    b = _as_boxes(b, "b")
    ha, hb = _half_extents(a), _half_extents(b)
    # x and y separately: two (N, M) passes instead of one (N, M, 2) temporary.
    out = np.abs(a[:, None, 0] - b[None, :, 0]) < ha[:, None, 0] + hb[None, :, 0]
    out &= np.abs(a[:, None, 1] - b[None, :, 1]) < ha[:, None, 1] + hb[None, :, 1]
    return out


def paired_iou(a: np.ndarray, b: np.ndarray, mode: str = "bev") -> np.ndarray:
    """IoU of a[i] with b[i] for paired (P, 7) arrays; mode "bev" (footprint) or "3d"."""
    a = _as_boxes(a, "a")
    b = _as_boxes(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired_iou: shapes differ: {a.shape} vs {b.shape}")
    if mode not in ("bev", "3d"):
        raise ValueError(f"iou mode must be 'bev' or '3d', got {mode!r}")
    inter = convex_quad_intersection_area(box_corners_bev(a), box_corners_bev(b))
    area_a = a[:, 3] * a[:, 4]
    area_b = b[:, 3] * b[:, 4]
    if mode == "bev":
        union = area_a + area_b - inter
    else:
        lo = np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
        hi = np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        inter = inter * np.clip(hi - lo, 0.0, None)
        union = area_a * a[:, 5] + area_b * b[:, 5] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def pairwise_iou(a: np.ndarray, b: np.ndarray, mode: str = "bev") -> np.ndarray:
    """(N, M) float64 IoU matrix between a (N, 7) and b (M, 7); exact, rotated."""
    a = _as_boxes(a, "a")
    b = _as_boxes(b, "b")
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    ii, jj = np.nonzero(candidate_pairs(a, b))
    out[ii, jj] = paired_iou(a[ii], b[jj], mode)
    return out


CORNER_PRECISIONS = ("float32", "float64")


def _cos_sin_float32(yaw32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 cos/sin as torch computes them (OpenCOOD's corners), numpy's rounding otherwise."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is in the venv; the fallback differs <= 1 ulp
        y = yaw32.astype(np.float64)
        return np.cos(y).astype(np.float32), np.sin(y).astype(np.float32)
    t = torch.from_numpy(np.ascontiguousarray(yaw32))
    return torch.cos(t).numpy(), torch.sin(t).numpy()


def box_geometry(boxes: np.ndarray, precision: str = "float64"
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 7) boxes -> BEV corners (N, 4, 2), footprint areas (N,), z bottom/top (N, 2).

    ``precision="float64"``: exact corners of the given boxes. ``"float32"``: the corners the
    peers' protocol actually compares, i.e. OpenCOOD ``boxes_to_corners_3d`` on float32 tensors
    (inputs rounded to float32; (template * size) @ R + centre evaluated in float32 without fused
    multiply-add, bit-identical to torch's result on this CPU), areas from those corners. The
    two differ by ~1e-7 relative, which only matters for an IoU within float32 rounding of a
    threshold (e.g. boxes built to have IoU exactly 0.5 with non-dyadic coordinates).
    """
    b = _as_boxes(boxes)
    if precision == "float64":
        z = np.stack([b[:, 2] - b[:, 5] / 2, b[:, 2] + b[:, 5] / 2], axis=-1)
        return box_corners_bev(b), b[:, 3] * b[:, 4], z
    if precision != "float32":
        raise ValueError(f"corner precision must be one of {CORNER_PRECISIONS}, got {precision!r}")
    b32 = b.astype(np.float32)
    c, s = _cos_sin_float32(b32[:, 6])
    t = _TEMPLATE.astype(np.float32)
    lx = b32[:, None, 3] * t[None, :, 0]
    ly = b32[:, None, 4] * t[None, :, 1]
    x = (lx * c[:, None] + ly * (-s[:, None])) + b32[:, None, 0]
    y = (lx * s[:, None] + ly * c[:, None]) + b32[:, None, 1]
    corners = np.stack([x, y], axis=-1).astype(np.float64)
    half_h = b32[:, 5] * np.float32(0.5)
    z = np.stack([b32[:, 2] - half_h, b32[:, 2] + half_h], axis=-1).astype(np.float64)
    rel = corners - corners[:, :1, :]
    nxt = np.roll(rel, -1, axis=1)
    area = 0.5 * np.abs(_cross(rel[..., 0], rel[..., 1], nxt[..., 0], nxt[..., 1]).sum(axis=1))
    return corners, area, z


def geometry_iou(ca: np.ndarray, aa: np.ndarray, za: np.ndarray, cb: np.ndarray,
                 ab: np.ndarray, zb: np.ndarray, mode: str = "bev") -> np.ndarray:
    """Paired IoU from :func:`box_geometry` outputs (corners, areas, z extents) of P pairs."""
    if mode not in ("bev", "3d"):
        raise ValueError(f"iou mode must be 'bev' or '3d', got {mode!r}")
    inter = convex_quad_intersection_area(ca, cb)
    if mode == "bev":
        union = aa + ab - inter
    else:
        lo = np.maximum(za[:, 0], zb[:, 0])
        hi = np.minimum(za[:, 1], zb[:, 1])
        inter = inter * np.clip(hi - lo, 0.0, None)
        union = aa * (za[:, 1] - za[:, 0]) + ab * (zb[:, 1] - zb[:, 0]) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)
