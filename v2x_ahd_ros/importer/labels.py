"""3D box labels from annotation files, into a LiDAR frame as (K, 7) x, y, z, l, w, h, yaw.

* KITTI object format (``label_2/*.txt``): ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z
  rotation_y [score]`` in the *camera* frame, (x, y, z) the bottom centre, ``rotation_y`` about
  the camera's y axis (down). With the calibration (``R0_rect``, ``Tr_velo_to_cam``) a box goes
  to the LiDAR frame: centre = inverse(R0_rect Tr_velo_to_cam) (x, y - h/2, z), heading = the
  camera-frame direction (cos ry, 0, -sin ry) carried by the same rotation. ``frame: lidar``
  reads files whose (x, y, z) is already the bottom centre in the LiDAR frame and whose last
  angle is the yaw about its z axis (a common export of LiDAR-only tools).
* SUSTechPOINTS JSON (``label/*.json``): a list of ``{psr: {position, scale, rotation}, obj_type,
  obj_id}`` in the LiDAR frame; ``position`` the box centre, ``scale`` (x = length, y = width,
  z = height), ``rotation.z`` the yaw (roll and pitch are ignored: boxes here are upright).

Class names are mapped with a table (default: the vehicle classes of this project's detector;
others are dropped and counted). Malformed lines/objects raise :class:`LabelError` naming the
file and line/object.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from v2x_ahd_ros.geometry import wrap_angle

__all__ = ["DEFAULT_CLASS_MAP", "RAW_CLASSES", "KittiCalib", "LabelError", "LabelSet",
           "kitti_camera_to_lidar", "map_classes", "read_kitti_calib", "read_kitti_labels",
           "read_sustech_labels"]

#: Annotation class (case-insensitive) -> this project's class; unlisted classes are dropped.
DEFAULT_CLASS_MAP: dict[str, str] = {"car": "car", "van": "van", "truck": "truck", "bus": "bus",
                                     "vehicle": "car", "suv": "car", "pickup": "car",
                                     "bigcar": "truck", "trailer": "truck", "tram": "bus"}
#: ``class_map=RAW_CLASSES`` keeps every class under its annotation name (dataset tools, realism).
RAW_CLASSES = "raw"


class LabelError(ValueError):
    """A label file cannot be read; the message names the file and line or object."""


@dataclass
class LabelSet:
    """Boxes (K, 7) in one frame, their class (mapped), object id (-1 if none) and source name.

    ``attrs``: per-box extras of a format (KITTI: ``truncated`` float, ``occluded`` int), (K,).
    """

    boxes: np.ndarray
    classes: list[str]
    ids: list[str]
    raw_classes: list[str] = field(default_factory=list)
    attrs: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.classes)


@dataclass(frozen=True)
class KittiCalib:
    """``T_cam_velo`` = R0_rect (4x4) @ Tr_velo_to_cam (4x4): LiDAR points -> rectified camera."""

    T_cam_velo: np.ndarray

    @property
    def T_velo_cam(self) -> np.ndarray:
        return np.linalg.inv(self.T_cam_velo)


def read_kitti_calib(path: Path) -> KittiCalib:
    """A KITTI ``calib/*.txt`` (``R0_rect: 9 numbers``, ``Tr_velo_to_cam: 12 numbers``)."""
    vals: dict[str, np.ndarray] = {}
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise LabelError(f"{path}: cannot read calibration: {e}") from e
    for ln in text.splitlines():
        if ":" not in ln:
            continue
        k, v = ln.split(":", 1)
        try:
            vals[k.strip()] = np.array(v.split(), dtype=np.float64)
        except ValueError as e:
            raise LabelError(f"{path}: {k.strip()}: not numbers ({e})") from e
    tr = vals.get("Tr_velo_to_cam", vals.get("Tr_velo_cam"))
    r0 = vals.get("R0_rect", vals.get("R_rect", np.eye(3).reshape(-1)))
    if tr is None or tr.size != 12 or r0.size != 9:
        raise LabelError(f"{path}: need Tr_velo_to_cam (12 numbers) and R0_rect (9); got "
                         f"{sorted(vals)}")
    R0 = np.eye(4)
    R0[:3, :3] = r0.reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3, :] = tr.reshape(3, 4)
    return KittiCalib(R0 @ Tr)


def map_classes(raw: list[str], class_map: dict[str, str] | str | None
                ) -> tuple[np.ndarray, list[str]]:
    """Keep mask and mapped names (case-insensitive lookup) for annotation classes.

    ``class_map``: a table, None (:data:`DEFAULT_CLASS_MAP`) or :data:`RAW_CLASSES` (keep all).
    """
    if isinstance(class_map, str):
        if class_map != RAW_CLASSES:
            raise ValueError(f"class_map must be a dict, None or {RAW_CLASSES!r}, "
                             f"got {class_map!r}")
        return np.ones(len(raw), dtype=bool), list(raw)
    table = {k.lower(): v for k, v in (class_map or DEFAULT_CLASS_MAP).items()}
    mapped = [table.get(c.lower(), "") for c in raw]
    keep = np.array([bool(m) for m in mapped], dtype=bool)
    return keep, [m for m in mapped if m]


def kitti_camera_to_lidar(hwl: np.ndarray, xyz_bottom: np.ndarray, ry: np.ndarray,
                          calib: KittiCalib) -> np.ndarray:
    """Camera-frame KITTI boxes (K,3) h,w,l, (K,3) bottom centre, (K,) rotation_y -> (K, 7).

    Centre and heading both go through inverse(R0_rect Tr_velo_to_cam), so the small rotation
    between the two frames is honoured (no hard-coded ``-ry - pi/2``).
    """
    hwl = np.asarray(hwl, dtype=np.float64).reshape(-1, 3)
    xyz = np.asarray(xyz_bottom, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(ry, dtype=np.float64).reshape(-1)
    T = calib.T_velo_cam
    ctr = np.column_stack([xyz[:, 0], xyz[:, 1] - hwl[:, 0] / 2, xyz[:, 2]])  # y down: centre up
    ctr = ctr @ T[:3, :3].T + T[:3, 3]
    head = np.column_stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)]) @ T[:3, :3].T
    return np.column_stack([ctr, hwl[:, 2], hwl[:, 1], hwl[:, 0],
                            np.arctan2(head[:, 1], head[:, 0])])


def read_kitti_labels(path: Path, calib: KittiCalib | None, *, frame: str = "camera",
                      class_map: dict[str, str] | str | None = None) -> tuple[LabelSet, int]:
    """A KITTI label file -> boxes in the LiDAR frame and the number of boxes dropped by class.

    ``frame``: ``camera`` (KITTI's own; needs ``calib``) or ``lidar`` (see the module docstring).
    """
    if frame not in ("camera", "lidar"):
        raise ValueError(f"KITTI label frame must be 'camera' or 'lidar', got {frame!r}")
    if frame == "camera" and calib is None:
        raise LabelError(f"{path}: camera-frame KITTI labels need a calibration (calib:)")
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise LabelError(f"{path}: cannot read: {e}") from e
    raw, rows, trunc, occ = [], [], [], []
    for i, ln in enumerate(lines, 1):
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "DontCare":          # 2D-only regions: no 3D box (sizes are -1)
            continue
        if len(parts) not in (15, 16):
            raise LabelError(f"{path}:{i}: {len(parts)} fields, a KITTI label line has 15 "
                             "(16 with a score)")
        try:
            v = np.array(parts[8:15], dtype=np.float64)
            tr_occ = float(parts[1]), int(float(parts[2]))
        except ValueError as e:
            raise LabelError(f"{path}:{i}: not a number ({e})") from e
        if not np.isfinite(v).all() or (v[:3] <= 0).any():
            raise LabelError(f"{path}:{i}: non-finite value or non-positive size")
        raw.append(parts[0])
        rows.append(v)
        trunc.append(tr_occ[0])
        occ.append(tr_occ[1])
    keep, classes = map_classes(raw, class_map)
    v = np.asarray(rows, dtype=np.float64).reshape(-1, 7)[keep]
    h, w, l, x, y, z, ry = v.T
    if frame == "camera":
        assert calib is not None
        boxes = kitti_camera_to_lidar(v[:, 0:3], v[:, 3:6], ry, calib)
    else:
        boxes = np.column_stack([x, y, z + h / 2, l, w, h, wrap_angle(ry)]).reshape(-1, 7)
    attrs = {"truncated": np.asarray(trunc, dtype=np.float64)[keep],
             "occluded": np.asarray(occ, dtype=np.int64)[keep]}
    return LabelSet(boxes, classes, ["-1"] * len(classes),
                    [r for r, k in zip(raw, keep, strict=True) if k], attrs), int((~keep).sum())


def read_sustech_labels(path: Path, *, class_map: dict[str, str] | str | None = None,
                        wrap_yaw: bool = True) -> tuple[LabelSet, int]:
    """A SUSTechPOINTS label JSON -> boxes in its LiDAR frame and the number dropped by class.

    ``wrap_yaw=False`` keeps ``rotation.z`` as written (the realism report's bit-exact input).
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LabelError(f"{path}: unreadable JSON: {e}") from e
    if isinstance(data, dict) and "objs" in data:      # newer tool versions wrap the list
        data = data["objs"]
    if not isinstance(data, list):
        raise LabelError(f"{path}: expected a list of objects, got {type(data).__name__}")
    raw, rows, ids = [], [], []
    for k, o in enumerate(data):
        try:
            psr = o["psr"]
            p, s, r = psr["position"], psr["scale"], psr["rotation"]
            row = [float(p["x"]), float(p["y"]), float(p["z"]), float(s["x"]), float(s["y"]),
                   float(s["z"]), float(r["z"])]
            cls = str(o["obj_type"])
        except (KeyError, TypeError, ValueError) as e:
            raise LabelError(f"{path}: object {k}: missing/invalid field "
                             f"({type(e).__name__}: {e})") from e
        if not np.isfinite(row).all() or min(row[3:6]) <= 0:
            raise LabelError(f"{path}: object {k}: non-finite value or non-positive size")
        raw.append(cls)
        rows.append(row)
        ids.append(str(o.get("obj_id", "-1")))
    keep, classes = map_classes(raw, class_map)
    boxes = np.asarray(rows, dtype=np.float64).reshape(-1, 7)[keep]
    if wrap_yaw:
        boxes[:, 6] = wrap_angle(boxes[:, 6])
    return LabelSet(boxes, classes, [i for i, kk in zip(ids, keep, strict=True) if kk],
                    [r for r, kk in zip(raw, keep, strict=True) if kk]), int((~keep).sum())
