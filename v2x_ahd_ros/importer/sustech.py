"""SUSTechPOINTS example folders (``lidar/*.pcd``, ``label/*.json``) frame by frame.

A thin dataset-folder helper: the PCD sweeps are read by :func:`.pcd.read_pcd_fields` (which sees
through the misleading ``COUNT 0`` pad of these files' headers, finds the real 48-byte record and
validates it) and the ``psr`` boxes by :func:`.labels.read_sustech_labels`; this module picks the
fields a 40-ring sweep has and checks the ring range.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from v2x_ahd_ros.importer.labels import RAW_CLASSES, read_sustech_labels
from v2x_ahd_ros.importer.pcd import PcdError, read_pcd_fields

__all__ = ["SustechFrame", "list_frames", "read_frame", "read_labels", "read_sustech_pcd"]

_FIELDS = ("x", "y", "z", "intensity", "timestamp", "ring")


@dataclass(frozen=True)
class SustechFrame:
    name: str
    points: np.ndarray       # (N, 4) float32 x, y, z, intensity (raw 0-255)
    ring: np.ndarray         # (N,) int64, 0..39
    time: np.ndarray         # (N,) float64 seconds since the sweep's first point
    boxes: np.ndarray        # (K, 7) x, y, z (centre), l, w, h, yaw (LiDAR frame)
    classes: list[str]


def read_sustech_pcd(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (N,4) x,y,z,intensity, ring (N,), time (N,)) from one SUSTech example PCD."""
    path = Path(path)
    try:
        f = read_pcd_fields(path, require=_FIELDS).fields
    except PcdError as e:   # say what was expected: the sweeps' real record is 48 bytes
        raise PcdError(f"{e} (a SUSTech 40-ring sweep has 48-byte records)") from e
    ring = f["ring"].astype(np.int64)
    if ring.size and ring.max() >= 64:
        raise PcdError(f"{path}: ring up to {ring.max()}: record layout misread")
    pts = np.column_stack([f[c] for c in ("x", "y", "z", "intensity")]).astype(np.float32)
    fin = np.isfinite(pts).all(axis=1)
    t = f["timestamp"].astype(np.float64)
    t = t - t[fin].min() if fin.any() else t
    return pts[fin], ring[fin], t[fin]


def read_labels(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """(K, 7) boxes and their SUSTech class names (all kept) from one ``label/*.json``."""
    ls, _ = read_sustech_labels(Path(path), class_map=RAW_CLASSES, wrap_yaw=False)
    return ls.boxes, ls.classes


def list_frames(root: str | Path) -> list[str]:
    names = sorted(p.stem for p in (Path(root) / "lidar").glob("*.pcd"))
    if not names:
        raise ValueError(f"{root}: no lidar/*.pcd (is this a SUSTechPOINTS folder?)")
    return names


def read_frame(root: str | Path, name: str) -> SustechFrame:
    root = Path(root)
    pts, ring, t = read_sustech_pcd(root / "lidar" / f"{name}.pcd")
    lab = root / "label" / f"{name}.json"
    boxes, cls = read_labels(lab) if lab.exists() else (np.zeros((0, 7)), [])
    return SustechFrame(name, pts, ring, t, boxes, cls)
