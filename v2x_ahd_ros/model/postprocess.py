"""Detection post-processing with the peers' filters (OpenCOOD ``VoxelPostprocessor.post_process``).

Input: decoded boxes (N, 7) x,y,z,l,w,h,yaw and scores (N,) (sigmoid probabilities) of one
sample, in the height-normalized ego frame of the grid (before the model shifts z back to the
true sensor frame), as numpy arrays or torch tensors (returned in the same kind, device and
dtype). Steps, in the peers' order:
1. score > ``cfg.score_threshold`` (strict, as ``torch.gt``);
2. sanity: footprint extent <= ``cfg.max_box_extent`` (peers: the x and y extent of the rotated
   corners; ``extent_mode="lw"`` tests l and w instead) and the whole box inside the grid's z
   range (bottom >= z_min, top <= z_max);
   ego footprint: with ``cfg.ego_footprint_lw`` set and ``ego_vehicle`` (the default), a box
   covering more than ``cfg.ego_overlap`` of the ego's own vehicle (or of itself) is dropped,
   before NMS so that it suppresses no neighbour, and counted in ``stats["on_ego_footprint"]``
   (``model/ego_footprint.py``); the vehicle is ``footprint`` when given (the ego's own box as
   recorded, offline), else the configured one;
3. exact rotated BEV NMS at ``cfg.nms_iou`` on the ``cfg.pre_nms_top_k`` best (``nms.py``);
4. keep boxes whose 4 BEV corners lie inside the x/y range (bounds inclusive; default the grid's
   x_range/y_range, or ``limit_range`` = [x_min, y_min, z_min, x_max, y_max, z_max]);
5. at most ``cfg.max_detections`` boxes, by descending score (our addition; the peers keep all).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..config import GridSpec, HeadConfig
from .ego_footprint import footprint_box, on_footprint
from .iou import _half_extents, box_corners_bev
from .nms import nms_rotated


def postprocess_indices(
    boxes: np.ndarray,
    scores: np.ndarray,
    cfg: HeadConfig,
    grid: GridSpec,
    *,
    limit_range: Sequence[float] | None = None,
    extent_mode: str = "peers",
    ego_vehicle: bool = True,
    footprint: np.ndarray | None = None,
    stats: dict[str, int] | None = None,
) -> np.ndarray:
    """Indices (int64, descending score) of the boxes that survive post-processing.

    ``ego_vehicle=False`` (a roadside unit's frame) skips the ego-footprint filter; ``stats``
    (optional) gets ``on_ego_footprint`` += the boxes dropped for lying on it. ``footprint``
    ((1, 7), optional): this frame's own vehicle, in place of ``cfg.ego_footprint_lw`` (which
    still switches the filter on or off).
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    s = np.asarray(scores).reshape(-1)
    if s.shape[0] != b.shape[0]:
        raise ValueError(f"postprocess: {b.shape[0]} boxes but {s.shape[0]} scores")
    if extent_mode not in ("peers", "lw"):
        raise ValueError(f"postprocess: extent_mode must be 'peers' or 'lw', got {extent_mode!r}")
    keep = s > cfg.score_threshold
    keep &= np.all(np.isfinite(b), axis=1)
    if extent_mode == "peers":
        ext = 2.0 * _half_extents(b)
    else:
        ext = b[:, 3:5]
    keep &= np.all(ext <= cfg.max_box_extent, axis=1)
    z0, z1 = grid.z_range
    keep &= (b[:, 2] - b[:, 5] / 2 >= z0) & (b[:, 2] + b[:, 5] / 2 <= z1)
    own = footprint_box(cfg, footprint) if ego_vehicle else None
    if own is not None and keep.any():
        on_ego = np.zeros_like(keep)
        on_ego[keep] = on_footprint(b[keep], own, cfg.ego_overlap)
        keep &= ~on_ego
        if stats is not None:
            stats["on_ego_footprint"] = stats.get("on_ego_footprint", 0) + int(on_ego.sum())
    idx = np.nonzero(keep)[0]
    idx = idx[nms_rotated(b[idx], s[idx], cfg.nms_iou, cfg.pre_nms_top_k)]
    if limit_range is None:
        lo = np.array([grid.x_range[0], grid.y_range[0]])
        hi = np.array([grid.x_range[1], grid.y_range[1]])
    else:
        lr = np.asarray(limit_range, dtype=np.float64).reshape(-1)
        if lr.shape != (6,):
            raise ValueError(f"postprocess: limit_range must have 6 values, got {lr.tolist()}")
        lo, hi = lr[[0, 1]], lr[[3, 4]]
    c = box_corners_bev(b[idx])
    inside = np.all((c >= lo) & (c <= hi), axis=(1, 2))
    return idx[inside][: cfg.max_detections].astype(np.int64)


def postprocess(
    boxes: Any,
    scores: Any,
    cfg: HeadConfig,
    grid: GridSpec,
    *,
    limit_range: Sequence[float] | None = None,
    extent_mode: str = "peers",
    ego_vehicle: bool = True,
    footprint: np.ndarray | None = None,
    stats: dict[str, int] | None = None,
) -> tuple[Any, Any]:
    """Filtered (boxes, scores), descending score; numpy in -> numpy out, torch in -> torch out."""
    if hasattr(boxes, "detach"):    # torch tensor: run on CPU numpy copies, index the originals
        import torch

        idx = postprocess_indices(
            boxes.detach().to("cpu", torch.float64).numpy(), scores.detach().to("cpu").numpy(),
            cfg, grid, limit_range=limit_range, extent_mode=extent_mode,
            ego_vehicle=ego_vehicle, footprint=footprint, stats=stats,
        )
        sel = torch.from_numpy(idx).to(boxes.device)
        return boxes[sel], scores[sel]
    idx = postprocess_indices(boxes, scores, cfg, grid, limit_range=limit_range,
                              extent_mode=extent_mode, ego_vehicle=ego_vehicle,
                              footprint=footprint, stats=stats)
    return np.asarray(boxes)[idx].reshape(-1, 7), np.asarray(scores).reshape(-1)[idx]
