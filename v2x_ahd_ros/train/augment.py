"""Global augmentation of a cooperative sample, consistent across teacher, students and GT.

The augmentation is a similarity G = R(theta) F S in the ego frame (S: scale about the ego origin,
F: optional flip y -> -y about the ego x axis, R: rotation about z). Applied to the fused cloud
and the GT boxes directly. A per-agent cloud lives in its own sensor frame, so it cannot simply
be multiplied by G without breaking its pose; instead every agent's cloud gets the same G in
its *own* frame and its pose becomes T' = G T G^-1. Then

    T' p'_a = G T G^-1 G p_a = G (T p_a),

i.e. the fused cloud equals the per-agent clouds moved by the augmented poses, T' is still rigid
(F and S conjugate a rigid motion into a rigid motion), and the ego's T stays the identity.

This is the whole scene (every agent's pose, every cloud, the GT) rotated about the ego sensor
in a common (world-aligned) frame. Conjugating the poses, rather than rotating the poses alone,
also rotates what each agent sees in its *own* frame, so every student encoder (ego, vehicles,
roadside units) sees the new headings, not only the fused view.

Rotation and down-scaling would pull points from outside the labelled range into view without
labels, teaching the model to suppress real objects; so points whose ego-frame position lies
outside the labelled region are cropped before G is applied, with the same rule for the fused
cloud and every agent's cloud:
- a sample built with ``label_radius`` = 0 is labelled inside the grid only: the crop is the
  grid (for a large rotation of a 2:1 grid, part of the grid then stays empty);
- ``TrainConfig.augment_full_scene`` (v2): the dataset labels every box centred within
  ``label_radius(grid, cfg)`` of the ego (the grid's half-diagonal over the smallest scale), the
  crop is that disk, and after G only GT centred in the grid is kept. Any rotation, the full
  circle included, then fills the grid with labelled points.
The don't-care boxes and the ego's own box move with G too.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from typing import Any

import numpy as np

from ..config import GridSpec, TrainConfig


def similarity(theta: float, flip: bool, scale: float) -> np.ndarray:
    """4x4 G = R(theta) @ F @ S."""
    c, s = math.cos(theta), math.sin(theta)
    r = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
    f = np.diag([1.0, -1.0 if flip else 1.0, 1.0, 1.0])
    return r @ f @ np.diag([scale, scale, scale, 1.0])


def transform_cloud(G: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    # In the cloud's own dtype: float32 points stay within ~1e-5 m of the float64 product and
    # the product is ~6x cheaper (the loader is the bottleneck of a CPU training step).
    out = cloud.copy()
    out[:, :3] = cloud[:, :3] @ G[:3, :3].T.astype(cloud.dtype) + G[:3, 3].astype(cloud.dtype)
    return out


def transform_gt(boxes: np.ndarray, theta: float, flip: bool, scale: float) -> np.ndarray:
    """(K, 7) boxes under G: centre moved, sizes scaled, yaw mirrored then rotated."""
    G = similarity(theta, flip, scale)
    out = boxes.astype(np.float64).copy()
    out[:, :3] = boxes[:, :3] @ G[:3, :3].T + G[:3, 3]
    out[:, 3:6] = boxes[:, 3:6] * scale
    yaw = -boxes[:, 6] if flip else boxes[:, 6]
    out[:, 6] = np.arctan2(np.sin(yaw + theta), np.cos(yaw + theta))
    return out.astype(boxes.dtype)


def conjugate_poses(G: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(A, 4, 4) T' = G T G^-1, re-orthonormalized against float drift."""
    out = G[None] @ T.astype(np.float64) @ np.linalg.inv(G)[None]
    u, _, vt = np.linalg.svd(out[:, :3, :3])
    out[:, :3, :3] = u @ vt
    return out


def label_radius(grid: GridSpec, cfg: TrainConfig) -> float:
    """Radius around the ego whose labels cover the grid after any rotation and scale of ``cfg``
    (0 when ``cfg.augment_full_scene`` is off: the old grid-only labels)."""
    if not cfg.augment_full_scene:
        return 0.0
    half_diag = math.hypot(max(abs(v) for v in grid.x_range), max(abs(v) for v in grid.y_range))
    return half_diag / min(1.0, float(cfg.augment_scale[0]))


def in_range_xy(xy: np.ndarray, grid: GridSpec) -> np.ndarray:
    return ((xy[:, 0] >= grid.x_range[0]) & (xy[:, 0] < grid.x_range[1])
            & (xy[:, 1] >= grid.y_range[0]) & (xy[:, 1] < grid.y_range[1]))


class Augmenter:
    """Callable transform for ``CoopDataset(transform=...)``.

    Randomness is a function of (seed, epoch, scenario, stamp, ego) alone, so a run is
    reproducible whatever the worker count or sampling order; call ``set_epoch`` each epoch.
    """

    def __init__(self, cfg: TrainConfig, grid: GridSpec, seed: int | None = None) -> None:
        self.cfg = cfg
        self.grid = grid
        self.seed = cfg.seed if seed is None else seed
        self.epoch = 0
        # GT boxes whose centre left the grid after augmentation (in this process: DataLoader
        # workers keep their own count). Not samples: every sample is still trained on.
        self.boxes_dropped = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    @property
    def active(self) -> bool:
        c = self.cfg
        return c.augment_flip or c.augment_rotation_deg > 0 or tuple(c.augment_scale) != (1.0, 1.0)

    def rng_for(self, sample: Any) -> np.random.Generator:
        key = [self.seed, self.epoch, zlib.crc32(str(sample.scenario).encode()),
               int(sample.stamp_ns) % (1 << 32), int(sample.stamp_ns) >> 32 & 0xFFFFFFFF,
               zlib.crc32(str(sample.ego).encode())]
        return np.random.default_rng(key)

    def draw(self, rng: np.random.Generator) -> tuple[float, bool, float]:
        c = self.cfg
        flip = bool(c.augment_flip and rng.random() < 0.5)
        max_rot = math.radians(c.augment_rotation_deg)
        theta = float(rng.uniform(-max_rot, max_rot)) if max_rot > 0 else 0.0
        lo, hi = c.augment_scale
        scale = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
        return theta, flip, scale

    def __call__(self, sample: Any) -> Any:
        if not self.active:
            return sample
        return self.apply(sample, *self.draw(self.rng_for(sample)))

    def labelled(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """(N,) bool: ego-frame positions inside the labelled region of a sample."""
        inside = in_range_xy(xy, self.grid)
        if radius > 0:
            inside |= np.hypot(xy[:, 0], xy[:, 1]) <= radius
        return inside

    def apply(self, sample: Any, theta: float, flip: bool, scale: float) -> Any:
        G = similarity(theta, flip, scale)
        T = np.asarray(sample.T_ego_agent, dtype=np.float64)
        radius = float(getattr(sample, "label_radius", 0.0))
        clouds = []
        for cloud, T_a in zip(sample.clouds, T, strict=True):
            R, t = T_a[:2, :2].T.astype(cloud.dtype), T_a[:2, 3].astype(cloud.dtype)
            ego_xy = cloud[:, :2] @ R + t
            clouds.append(transform_cloud(G, cloud[self.labelled(ego_xy, radius)]))
        fused = sample.fused[self.labelled(sample.fused[:, :2], radius)]
        gt = transform_gt(np.asarray(sample.gt_boxes).reshape(-1, 7), theta, flip, scale)
        keep = in_range_xy(gt[:, :2], self.grid)
        # Boxes labelled only for the rotation (outside the grid before it) are not "dropped".
        was_in = in_range_xy(np.asarray(sample.gt_boxes).reshape(-1, 7)[:, :2], self.grid)
        self.boxes_dropped += int((was_in & ~keep).sum())
        changes: dict[str, Any] = dict(
            clouds=clouds, fused=transform_cloud(G, fused),
            T_ego_agent=conjugate_poses(G, T).astype(np.asarray(sample.T_ego_agent).dtype),
            gt_boxes=gt[keep], label_radius=0.0,
        )
        if getattr(sample, "gt_ids", None) is not None:
            changes["gt_ids"] = np.asarray(sample.gt_ids)[keep]
        classes = getattr(sample, "gt_classes", None)
        if classes is not None and len(classes) == len(keep):
            changes["gt_classes"] = [c for c, k in zip(classes, keep, strict=True) if k]
        for name in ("dontcare_boxes", "ego_box"):
            if getattr(sample, name, None) is not None:
                b = transform_gt(np.asarray(getattr(sample, name)).reshape(-1, 7), theta, flip,
                                 scale)
                changes[name] = b[in_range_xy(b[:, :2], self.grid)] if name != "ego_box" else b
        return dataclasses.replace(sample, **changes)
