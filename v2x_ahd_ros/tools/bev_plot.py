"""Bird's-eye-view pictures of one frame in the ego sensor frame (headless, matplotlib Agg).

Points grey, ground truth green, detections red (with scores), the ego at the origin in blue and
the other agents' sensors as blue triangles. No ROS, no torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from v2x_ahd_ros.geometry import boxes_to_corners

__all__ = ["plot_bev"]

_MAX_POINTS = 60_000      # enough to see the scene; keeps a picture ~0.3 s


def _footprints(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) -> (N, 5, 2) closed BEV outlines (the 4 bottom corners, first repeated)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(b) == 0:
        return np.zeros((0, 5, 2))
    # Corners 0-3 are the bottom face in ring order (geometry.BOX_CORNER_ORDER).
    return boxes_to_corners(b)[:, [0, 1, 2, 3, 0], :2]


def _heading_ticks(boxes: np.ndarray) -> np.ndarray:
    """(N, 2, 2) segments from each box centre to the middle of its front face."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    front = b[:, :2] + 0.5 * b[:, 3:4] * np.stack([np.cos(b[:, 6]), np.sin(b[:, 6])], axis=1)
    return np.stack([b[:, :2], front], axis=1)


def plot_bev(path: str | Path, points: np.ndarray, gt_boxes: np.ndarray,
             det_boxes: np.ndarray, det_scores: np.ndarray | None = None, *,
             x_range: Sequence[float] = (-70.0, 70.0), y_range: Sequence[float] = (-40.0, 40.0),
             agent_positions: np.ndarray | None = None, title: str = "",
             score_labels: bool = True) -> Path:
    """Write a PNG of one frame (everything already in the ego frame). Returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pts = np.asarray(points, dtype=np.float32)
    pts = pts.reshape(-1, pts.shape[-1]) if pts.ndim == 2 else np.zeros((0, 4), np.float32)
    inside = ((pts[:, 0] >= x_range[0]) & (pts[:, 0] <= x_range[1])
              & (pts[:, 1] >= y_range[0]) & (pts[:, 1] <= y_range[1]))
    pts = pts[inside]
    if len(pts) > _MAX_POINTS:     # even stride: deterministic thinning
        pts = pts[np.linspace(0, len(pts) - 1, _MAX_POINTS).astype(np.int64)]
    width = 12.0
    height = max(3.0, width * (y_range[1] - y_range[0]) / (x_range[1] - x_range[0]) + 0.8)
    fig, ax = plt.subplots(figsize=(width, height), dpi=100)
    try:
        ax.set_facecolor("white")
        ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c="0.55", linewidths=0, rasterized=True)
        gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)
        det = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 7)
        ax.add_collection(LineCollection(_footprints(gt), colors="tab:green", linewidths=1.6,
                                         label=f"ground truth ({len(gt)})"))
        ax.add_collection(LineCollection(_footprints(det), colors="tab:red", linewidths=1.0,
                                         label=f"detections ({len(det)})"))
        ax.add_collection(LineCollection(_heading_ticks(det), colors="tab:red", linewidths=1.0))
        if score_labels and det_scores is not None and len(det):
            for (x, y), s in zip(det[:, :2], np.asarray(det_scores).reshape(-1), strict=False):
                if x_range[0] <= x <= x_range[1] and y_range[0] <= y <= y_range[1]:
                    ax.text(x, y + 1.2, f"{s:.2f}", color="tab:red", fontsize=6,
                            ha="center", va="bottom")
        ax.plot([0.0], [0.0], marker=(3, 0, -90), markersize=12, color="tab:blue",
                linestyle="none", label="ego (x forward)")
        if agent_positions is not None and len(agent_positions):
            ap = np.asarray(agent_positions, dtype=np.float64).reshape(-1, 2)
            ax.plot(ap[:, 0], ap[:, 1], marker="^", markersize=8, color="tab:cyan",
                    linestyle="none", label="other agents")
        ax.set_xlim(*x_range)
        ax.set_ylim(*y_range)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m] (ego frame)")
        ax.set_ylabel("y [m]")
        if title:
            ax.set_title(title, fontsize=9)
        ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path
