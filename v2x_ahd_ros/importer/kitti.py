"""KITTI object-benchmark reader: velodyne ``.bin`` sweeps, ``label_2`` boxes, ``calib`` files.

Labels are in the rectified *camera* frame (x right, y down, z forward): ``h w l`` and the
*bottom* centre ``x y z``, heading ``rotation_y`` about the camera's y axis (0 = the object's
length along camera +x). Boxes are converted to the LiDAR frame (REP 103: x forward, y left,
z up) with ``inverse(R0_rect @ Tr_velo_to_cam)``: the centre point and the heading direction are
both transformed, so the small rotation between the two frames is honoured (no hard-coded
``-ry - pi/2``). Output boxes use the project's convention (x, y, z centre, l, w, h, yaw).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["KittiCalib", "KittiFrame", "KittiObject", "label_to_lidar", "list_frames",
           "read_calib", "read_frame", "read_labels", "read_velodyne"]


@dataclass(frozen=True)
class KittiCalib:
    R0_rect: np.ndarray          # (3, 3)
    Tr_velo_to_cam: np.ndarray   # (3, 4)

    @property
    def T_cam_velo(self) -> np.ndarray:
        """4x4: LiDAR-frame points -> rectified camera frame."""
        R0 = np.eye(4)
        R0[:3, :3] = self.R0_rect
        Tv = np.eye(4)
        Tv[:3, :] = self.Tr_velo_to_cam
        return R0 @ Tv

    @property
    def T_velo_cam(self) -> np.ndarray:
        return np.linalg.inv(self.T_cam_velo)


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
    raw = np.fromfile(path, dtype="<f4")
    pts = raw.reshape(-1, 4).astype(np.float32)
    if not np.isfinite(pts).all():
        raise ValueError(f"{path}: non-finite values")
    return pts


def read_calib(path: str | Path) -> KittiCalib:
    path = Path(path)
    vals: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        k, v = line.split(":", 1)
        try:
            vals[k.strip()] = np.array([float(x) for x in v.split()])
        except ValueError as e:
            raise ValueError(f"{path}: bad numbers for {k.strip()}: {e}") from None
    for k, n in (("R0_rect", 9), ("Tr_velo_to_cam", 12)):
        if k not in vals or vals[k].size != n:
            raise ValueError(f"{path}: need {k} with {n} values")
    return KittiCalib(vals["R0_rect"].reshape(3, 3), vals["Tr_velo_to_cam"].reshape(3, 4))


def label_to_lidar(hwl: np.ndarray, xyz_bottom: np.ndarray, ry: np.ndarray,
                   calib: KittiCalib) -> np.ndarray:
    """Camera-frame labels (K,3) h,w,l, (K,3) bottom centre, (K,) rotation_y -> (K,7) boxes."""
    hwl = np.asarray(hwl, dtype=np.float64).reshape(-1, 3)
    xyz = np.asarray(xyz_bottom, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(ry, dtype=np.float64).reshape(-1)
    T = calib.T_velo_cam
    centre_cam = xyz.copy()
    centre_cam[:, 1] -= hwl[:, 0] / 2            # camera y points down: centre is above bottom
    c = centre_cam @ T[:3, :3].T + T[:3, 3]
    heading_cam = np.column_stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)])
    d = heading_cam @ T[:3, :3].T
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.column_stack([c, hwl[:, 2], hwl[:, 1], hwl[:, 0], yaw])


def read_labels(path: str | Path, calib: KittiCalib, *, keep_dontcare: bool = False
                ) -> list[KittiObject]:
    path = Path(path)
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        f = line.split()
        if not f:
            continue
        if len(f) < 15:
            raise ValueError(f"{path}:{i + 1}: {len(f)} fields, a KITTI label needs 15")
        if f[0] == "DontCare" and not keep_dontcare:
            continue
        try:
            rows.append((f[0], float(f[1]), int(float(f[2])), [float(x) for x in f[8:15]]))
        except ValueError as e:
            raise ValueError(f"{path}:{i + 1}: {e}") from None
    if not rows:
        return []
    num = np.array([r[3] for r in rows])
    boxes = label_to_lidar(num[:, 0:3], num[:, 3:6], num[:, 6], calib)
    return [KittiObject(r[0], r[1], r[2], b) for r, b in zip(rows, boxes, strict=True)]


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
