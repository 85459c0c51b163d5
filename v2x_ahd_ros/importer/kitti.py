"""KITTI object-benchmark folders (``velodyne/``, ``label_2/``, ``calib/``) frame by frame.

A thin dataset-folder helper: labels and calibration are parsed by :mod:`.labels` (one parser per
format; boxes go to the LiDAR frame there, see :func:`.labels.kitti_camera_to_lidar`), this module
only adds the velodyne ``.bin`` sweeps and the folder layout. Output boxes use the project's
convention (x, y, z centre, l, w, h, yaw) in the LiDAR frame; classes keep KITTI's names.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from v2x_ahd_ros.importer.labels import RAW_CLASSES, KittiCalib, read_kitti_calib, read_kitti_labels
from v2x_ahd_ros.importer.labels import kitti_camera_to_lidar as label_to_lidar

__all__ = ["KittiCalib", "KittiFrame", "KittiObject", "label_to_lidar", "list_frames",
           "read_calib", "read_frame", "read_labels", "read_velodyne"]


@dataclass(frozen=True)
class KittiObject:
    cls: str
    truncated: float
    occluded: int
    box: np.ndarray              # (7,) LiDAR frame x, y, z (centre), l, w, h, yaw


@dataclass(frozen=True)
class KittiFrame:
    name: str
    points: np.ndarray           # (N, 4) float32 x, y, z, reflectance (0-1)
    objects: list[KittiObject]
    calib: KittiCalib


def read_velodyne(path: str | Path) -> np.ndarray:
    """(N, 4) float32 from a KITTI ``.bin`` (x, y, z, reflectance little-endian float32)."""
    path = Path(path)
    size = path.stat().st_size
    if size % 16:
        raise ValueError(f"{path}: {size} bytes is not a whole number of 16-byte points")
    pts = np.fromfile(path, dtype="<f4").reshape(-1, 4).astype(np.float32)
    if not np.isfinite(pts).all():
        raise ValueError(f"{path}: non-finite values")
    return pts


def read_calib(path: str | Path) -> KittiCalib:
    """A ``calib/*.txt`` (see :func:`.labels.read_kitti_calib`)."""
    return read_kitti_calib(Path(path))


def read_labels(path: str | Path, calib: KittiCalib) -> list[KittiObject]:
    """A ``label_2/*.txt`` -> objects in the LiDAR frame, every class but DontCare kept."""
    ls, _ = read_kitti_labels(Path(path), calib, class_map=RAW_CLASSES)
    return [KittiObject(c, float(t), int(o), b) for c, t, o, b in
            zip(ls.classes, ls.attrs["truncated"], ls.attrs["occluded"], ls.boxes, strict=True)]


def list_frames(root: str | Path) -> list[str]:
    root = Path(root)
    names = sorted(p.stem for p in (root / "velodyne").glob("*.bin"))
    if not names:
        raise ValueError(f"{root}: no velodyne/*.bin (is this a KITTI object folder?)")
    return names


def read_frame(root: str | Path, name: str) -> KittiFrame:
    root = Path(root)
    calib = read_calib(root / "calib" / f"{name}.txt")
    lab = root / "label_2" / f"{name}.txt"
    objs = read_labels(lab, calib) if lab.exists() else []
    return KittiFrame(name, read_velodyne(root / "velodyne" / f"{name}.bin"), objs, calib)
