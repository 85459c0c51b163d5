"""``v2x-ahd-import-dair``: DAIR-V2X cooperative (DAIR-V2X-C) -> one bag per driving segment.

Input: the dataset's published folder ``cooperative-vehicle-infrastructure/``::

    vehicle-side/        velodyne/{id}.pcd, calib/lidar_to_novatel/{id}.json,
                         calib/novatel_to_world/{id}.json, label/lidar/{id}.json, data_info.json
    infrastructure-side/ velodyne/{id}.pcd, calib/virtuallidar_to_world/{id}.json,
                         label/virtuallidar/{id}.json, data_info.json
    cooperative/         label_world/{id}.json, data_info.json

``cooperative/data_info.json`` pairs a vehicle sweep with an infrastructure sweep
(``vehicle_pointcloud_path``, ``infrastructure_pointcloud_path``, ``cooperative_label_path``,
``system_error_offset``); each side's ``data_info.json`` gives the sweep's
``pointcloud_timestamp`` (microseconds), its calibration files and its ``batch_id`` (the driving
segment: one output bag ``dair_<batch_id>`` each, frames in time order).

Poses (all REP 103, right-handed, metres; DAIR's world is a local metric map frame, written as
``map``): vehicle ``T_world_lidar = novatel_to_world @ lidar_to_novatel``; infrastructure
``T_world_virtuallidar`` from ``virtuallidar_to_world`` with the pair's ``system_error_offset``
(delta_x, delta_y; else the calibration's ``relative_error``) added to its translation, the
correction DAIR publishes for the infrastructure-to-vehicle misalignment. The infrastructure
clouds are stored in the "virtual LiDAR" frame already (the dataset's convention); calibration
JSON stores ``rotation`` as a 3x3 and ``translation`` as a 3x1.

Labels: ``--labels cooperative`` (default) reads ``cooperative/label_world`` (world frame, the
union both sides see; classes Car/Truck/Van/Bus): centre ``3d_location``, size ``3d_dimensions``
and the yaw from ``world_8_points`` (the bottom edge whose length matches ``l``; its sign is
ambiguous by pi, so yaw is given in (-pi/2, pi/2]). ``--labels vehicle`` reads the vehicle-side
``label/lidar`` files (vehicle LiDAR frame, with ``rotation`` the yaw, unambiguous; only what the
vehicle sees). DAIR gives no cross-frame object ids here: ids are unique per object and frame.

All sweeps of one pair are written with the vehicle sweep's stamp (this layout groups a frame by
one stamp); the infrastructure's own stamp, typically tens of ms apart, is kept in the pose
(each pose is its own sweep's). Missing or broken files skip the pair with a warning naming the
file; nothing is silently dropped.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE, AGENT_VEHICLE, AgentInfo
from v2x_ahd_ros.geometry import transform_boxes, wrap_angle
from v2x_ahd_ros.importer.labels import map_classes
from v2x_ahd_ros.importer.opv2v import ImportStats, sensor_height_from_ground
from v2x_ahd_ros.importer.pcd import PcdError, read_pcd

__all__ = ["DairError", "calib_to_matrix", "import_dair", "main", "world_label_boxes"]

log = logging.getLogger("v2x_ahd_ros.importer.dair")

VEH, INF, COOP = "vehicle-side", "infrastructure-side", "cooperative"


class DairError(ValueError):
    """A DAIR-V2X file is missing or malformed; the message names it."""


def _json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DairError(f"{path}: unreadable JSON: {e}") from e


def calib_to_matrix(calib: dict[str, Any], where: str = "calib") -> np.ndarray:
    """``{"rotation": 3x3, "translation": 3x1}`` (or under ``"transform"``) -> 4x4 float64."""
    c = calib.get("transform", calib) if isinstance(calib, dict) else None
    try:
        R = np.asarray(c["rotation"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(c["translation"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError) as e:
        raise DairError(f"{where}: need rotation (3x3) and translation (3x1): "
                        f"{type(e).__name__}: {e}") from e
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise DairError(f"{where}: non-finite calibration")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise DairError(f"{where}: rotation is not a proper rotation (R R^T != I or det < 0)")
    # Re-orthonormalize (published matrices carry ~1e-6 rounding).
    u, _, vt = np.linalg.svd(R)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = u @ vt, t
    return T


def _offset(d: Any) -> tuple[float, float]:
    if not isinstance(d, dict):
        return 0.0, 0.0

    def num(v: Any) -> float:
        return 0.0 if v in ("", None) else float(v)

    return num(d.get("delta_x")), num(d.get("delta_y"))


def world_label_boxes(objs: list[dict[str, Any]], where: str) -> tuple[np.ndarray, list[str]]:
    """Cooperative ``label_world`` objects -> boxes (K, 7) in the world frame, raw classes."""
    ctr, dims, corners, cls = [], [], [], []
    for k, o in enumerate(objs):
        try:
            p, d = o["3d_location"], o["3d_dimensions"]
            ctr.append([float(p["x"]), float(p["y"]), float(p["z"])])
            dims.append([float(d["l"]), float(d["w"]), float(d["h"])])
            c = np.asarray(o["world_8_points"], dtype=np.float64).reshape(8, 3)
            corners.append(c)
            cls.append(str(o["type"]))
        except (KeyError, TypeError, ValueError) as e:
            raise DairError(f"{where}: object {k}: missing/invalid field "
                            f"({type(e).__name__}: {e})") from e
    if not cls:
        return np.zeros((0, 7)), []
    c = np.asarray(corners)
    dm = np.asarray(dims)
    # Bottom face = the 4 lowest corners; of the edges from one of them, the one as long as l.
    bottom = np.take_along_axis(c, np.argsort(c[:, :, 2], axis=1)[:, :4, None], axis=1)
    e = bottom[:, 1:, :2] - bottom[:, :1, :2]                           # (K, 3, 2)
    n = np.linalg.norm(e, axis=2)
    j = np.argmin(np.abs(n - dm[:, :1]), axis=1)
    v = e[np.arange(len(e)), j]
    yaw = np.arctan2(v[:, 1], v[:, 0])
    yaw = np.where(yaw > np.pi / 2, yaw - np.pi, np.where(yaw <= -np.pi / 2, yaw + np.pi, yaw))
    boxes = np.column_stack([np.asarray(ctr), dm, yaw])
    if not np.isfinite(boxes).all() or (dm <= 0).any():
        raise DairError(f"{where}: non-finite value or non-positive size")
    return boxes, cls


def _lidar_label_boxes(objs: list[dict[str, Any]], where: str) -> tuple[np.ndarray, list[str]]:
    rows, cls = [], []
    for k, o in enumerate(objs):
        try:
            p, d = o["3d_location"], o["3d_dimensions"]
            rows.append([float(p["x"]), float(p["y"]), float(p["z"]), float(d["l"]),
                         float(d["w"]), float(d["h"]), float(o["rotation"])])
            cls.append(str(o["type"]))
        except (KeyError, TypeError, ValueError) as e:
            raise DairError(f"{where}: object {k}: missing/invalid field "
                            f"({type(e).__name__}: {e})") from e
    b = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    b[:, 6] = wrap_angle(b[:, 6])
    return b, cls


def _stamp_ns(v: Any, where: str) -> int:
    """DAIR stamps are microseconds as a string; ms / s / ns are recognized by their size."""
    try:
        x = int(str(v).split(".")[0])
    except ValueError as e:
        raise DairError(f"{where}: pointcloud_timestamp {v!r} is not a number") from e
    for lo, scale in ((1e17, 1), (1e14, 1_000), (1e11, 1_000_000), (1e8, 1_000_000_000)):
        if x >= lo:
            return x * scale
    raise DairError(f"{where}: pointcloud_timestamp {v!r} is not a Unix time")


def _side_index(root: Path, side: str) -> dict[str, dict[str, Any]]:
    """``velodyne/<id>.pcd`` stem -> that side's data_info entry."""
    info = _json(root / side / "data_info.json")
    if not isinstance(info, list):
        raise DairError(f"{root / side / 'data_info.json'}: expected a list of frames")
    return {Path(str(e.get("pointcloud_path", ""))).stem: e for e in info if isinstance(e, dict)}


def _side_file(root: Path, side: str, rel: str) -> Path:
    """A path from a data_info entry: relative to the side folder or to the root."""
    p = root / side / rel
    return p if p.exists() or not (root / rel).exists() else root / rel


@dataclass
class _Pair:
    stamp: int
    veh: dict[str, Any]
    inf: dict[str, Any]
    coop: dict[str, Any]
    veh_id: str
    inf_id: str


def _pairs(root: Path, st: ImportStats) -> dict[str, list[_Pair]]:
    """Cooperative pairs grouped by the vehicle's batch_id, in time order."""
    veh, inf = _side_index(root, VEH), _side_index(root, INF)
    coop = _json(root / COOP / "data_info.json")
    if not isinstance(coop, list):
        raise DairError(f"{root / COOP / 'data_info.json'}: expected a list of pairs")
    out: dict[str, list[_Pair]] = {}
    for k, c in enumerate(coop):
        try:
            vid = Path(str(c["vehicle_pointcloud_path"])).stem
            iid = Path(str(c["infrastructure_pointcloud_path"])).stem
        except (KeyError, TypeError):
            st.warn("bad_pair", f"{root / COOP / 'data_info.json'}: pair {k} lacks a point "
                    "cloud path; skipped")
            continue
        if vid not in veh or iid not in inf:
            st.warn("bad_pair", f"pair {k}: {vid if vid not in veh else iid} is not in its side's "
                    "data_info.json; skipped")
            continue
        try:
            stamp = _stamp_ns(veh[vid].get("pointcloud_timestamp"), f"{VEH} {vid}")
        except DairError as e:
            st.warn("bad_pair", f"{e}; pair skipped")
            continue
        out.setdefault(str(veh[vid].get("batch_id", "0")), []).append(
            _Pair(stamp, veh[vid], inf[iid], c, vid, iid))
    for v in out.values():
        v.sort(key=lambda p: p.stamp)
    return out


def _load_pair(root: Path, p: _Pair, labels: str, class_map: dict[str, str] | None,
               st: ImportStats) -> dict[str, Any] | None:
    try:
        vpts = read_pcd(_side_file(root, VEH, p.veh["pointcloud_path"]))
        ipts = read_pcd(_side_file(root, INF, p.inf["pointcloud_path"]))
        l2n = calib_to_matrix(_json(_side_file(root, VEH, p.veh["calib_lidar_to_novatel_path"])),
                              f"{VEH} {p.veh_id} lidar_to_novatel")
        n2w = calib_to_matrix(_json(_side_file(root, VEH, p.veh["calib_novatel_to_world_path"])),
                              f"{VEH} {p.veh_id} novatel_to_world")
        v2w_raw = _json(_side_file(root, INF, p.inf["calib_virtuallidar_to_world_path"]))
        v2w = calib_to_matrix(v2w_raw, f"{INF} {p.inf_id} virtuallidar_to_world")
    except (DairError, PcdError, KeyError) as e:
        st.warn("bad_file", f"pair {p.veh_id}/{p.inf_id}: {e}; skipped")
        return None
    dx, dy = _offset(p.coop.get("system_error_offset", v2w_raw.get("relative_error")))
    v2w[0, 3] += dx
    v2w[1, 3] += dy
    T_v = n2w @ l2n
    try:
        if labels == "cooperative":
            path = root / str(p.coop["cooperative_label_path"])
            if not path.exists():
                path = root / COOP / "label_world" / f"{p.veh_id}.json"
            boxes, raw = world_label_boxes(_json(path), str(path))
        else:
            path = _side_file(root, VEH, p.veh["label_lidar_std_path"])
            boxes, raw = _lidar_label_boxes(_json(path), str(path))
            boxes = transform_boxes(T_v, boxes)
    except (DairError, KeyError) as e:
        st.warn("bad_label", f"pair {p.veh_id}/{p.inf_id}: {e}; frame kept without labels")
        boxes, raw = None, []
    out: dict[str, Any] = {"veh": (vpts, T_v), "inf": (ipts, v2w)}
    if boxes is not None:
        keep, cls = map_classes(raw, class_map)
        st.skipped["label_class_dropped"] += int((~keep).sum())
        out["gt"] = (boxes[keep], cls)
    return out


def import_dair(root: Path, out: Path, *, labels: str = "cooperative",
                class_map: dict[str, str] | None = None, max_frames: int | None = None,
                force: bool = False) -> dict[str, ImportStats]:
    """Import every segment of a DAIR-V2X-C folder into ``out/dair_<batch_id>``."""
    from v2x_ahd_ros.bag.writer import ScenarioWriter

    root = Path(root)
    for side in (VEH, INF, COOP):
        if not (root / side / "data_info.json").is_file():
            raise DairError(f"{root}: no {side}/data_info.json (expected the "
                            "cooperative-vehicle-infrastructure folder)")
    if labels not in ("cooperative", "vehicle"):
        raise ValueError(f"labels must be 'cooperative' or 'vehicle', got {labels!r}")
    st0 = ImportStats(logger=log)
    groups = _pairs(root, st0)
    if not groups:
        raise DairError(f"{root}: no usable cooperative pair (see warnings)")
    done: dict[str, ImportStats] = {}
    for batch, pairs in sorted(groups.items()):
        st = ImportStats(logger=log)
        st.skipped.update(st0.skipped)
        dst = Path(out) / f"dair_{batch}"
        if dst.exists():
            if not force:
                raise ValueError(f"{dst}: exists (use --force)")
            shutil.rmtree(dst)
        loaded = []
        for p in pairs[:max_frames]:
            got = _load_pair(root, p, labels, class_map, st)
            if got is not None:
                loaded.append((p, got))
        if not loaded:
            st.warn("empty_segment", f"segment {batch}: no readable pair; no bag written")
            done[batch] = st
            continue
        first = loaded[0][1]
        infos = [AgentInfo("cav_0", AGENT_VEHICLE, round(sensor_height_from_ground(
                     first["veh"][0], 1.8), 3)),
                 AgentInfo("rsu_0", AGENT_INFRASTRUCTURE, round(sensor_height_from_ground(
                     first["inf"][0], 5.0), 3))]
        n_obj = 0
        with ScenarioWriter(dst, infos) as w:
            w.write_agents()
            for k, (p, got) in enumerate(loaded):
                w.write_sweep("cav_0", p.stamp, *got["veh"])
                w.write_sweep("rsu_0", p.stamp, *got["inf"])
                if "gt" in got:
                    boxes, cls = got["gt"]
                    w.write_ground_truth(p.stamp, boxes, np.arange(len(cls)) + 1000 * k, cls)
                    n_obj += len(cls)
                st.frames += 1
                st.sweeps += 2
        st.objects = n_obj
        done[batch] = st
    return done


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-import-dair", description=__doc__.split("\n")[0])
    ap.add_argument("root", type=Path, help="the cooperative-vehicle-infrastructure folder")
    ap.add_argument("--out", type=Path, required=True, help="folder for the bags (one a segment)")
    ap.add_argument("--labels", choices=("cooperative", "vehicle"), default="cooperative")
    ap.add_argument("--max-frames", type=int, default=None, help="per segment")
    ap.add_argument("--force", action="store_true", help="overwrite existing bags")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    try:
        done = import_dair(a.root, a.out, labels=a.labels, max_frames=a.max_frames, force=a.force)
    except (ValueError, OSError) as e:
        print(f"v2x-ahd-import-dair: error: {e}", file=sys.stderr)
        return 2
    for batch, st in done.items():
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(st.skipped.items()) if v) or "none"
        print(f"segment {batch}: {st.frames} frames, {st.sweeps} sweeps, {st.objects} GT "
              f"objects; skipped: {skipped} -> {a.out / f'dair_{batch}'}")
    return 0 if any(st.frames for st in done.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
