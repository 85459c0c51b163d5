"""``v2x-ahd-export-opv2v``: our bags -> the OPV2V / V2XSet folder format, so that the field's
own frameworks (OpenCOOD, HEAL, ...) can train on exactly our benchmark.

Output: ``out/<scenario>/<agent id>/<frame:06d>.pcd`` + ``<frame:06d>.yaml`` per agent and
frame (the layout ``v2x-ahd-import-opv2v`` reads). Conversions are the importer's inverses:
- coordinates go back to CARLA's left-handed convention (y flipped; yaw and pitch negated;
  angles in degrees; poses as [x, y, z, roll, yaw, pitch]);
- clouds are binary PCDs with fields x y z intensity (float32, intensity in [0, 1]) in the
  sensor frame;
- frame numbers count 50 ms steps from the scenario's first stamp (OPV2V records at 20 Hz and
  keeps every 2nd frame, so our 100 ms sweeps get even numbers as in OPV2V; import with the
  importer's default ``--frame-dt-ms 50``);
- agent ids: ``cav_<n>`` -> ``n``; ``rsu_<k>`` -> ``-(k+1)`` (V2XSet's negative RSU ids; -0 does
  not exist, so the importer names it ``rsu_<k+1>``); other names get the next free id;
- each agent's yaml lists every GT object of the frame (``vehicles``: location, angle, extent =
  half sizes, center = 0) except the agent's own vehicle (the box whose centre lies within
  ``own_box_radius`` of its sensor in x/y), which the other agents' yamls carry, as in OPV2V.
The importer's union of the agents' objects (by id) is then the bag's GT again.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from v2x_ahd_ros.geometry import rot_to_rpy

__all__ = ["agent_ids", "boxes_to_vehicles", "export_bag", "main", "matrix_to_carla_pose",
           "write_pcd"]

log = logging.getLogger("v2x_ahd_ros.importer.export_opv2v")

FRAME_DT_NS = 50_000_000


def matrix_to_carla_pose(T: np.ndarray) -> list[float]:
    """REP 103 4x4 -> CARLA [x, y, z, roll, yaw, pitch] (degrees): the inverse of
    ``importer.opv2v.carla_pose_to_matrix``."""
    T = np.asarray(T, dtype=np.float64)
    roll, pitch, yaw = np.rad2deg(rot_to_rpy(T[:3, :3]))
    return [float(T[0, 3]), float(-T[1, 3]), float(T[2, 3]), float(roll), float(-yaw),
            float(-pitch)]


def boxes_to_vehicles(boxes: np.ndarray, ids: np.ndarray) -> dict[int, dict[str, list[float]]]:
    """(K, 7) map boxes (REP 103) -> OPV2V ``vehicles`` (CARLA frame, half extents)."""
    out = {}
    for b, i in zip(np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
                    np.asarray(ids).reshape(-1), strict=True):
        out[int(i)] = {"location": [float(b[0]), float(-b[1]), float(b[2])],
                       "angle": [0.0, float(-np.rad2deg(b[6])), 0.0],
                       "extent": [float(b[3] / 2), float(b[4] / 2), float(b[5] / 2)],
                       "center": [0.0, 0.0, 0.0]}
    return out


def write_pcd(path: Path, points: np.ndarray) -> None:
    """(N, 4) x, y, z, intensity float32 -> binary PCD (the OPV2V files are PCD v0.7)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 4))
    n = len(pts)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              "FIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    path.write_bytes(header.encode("ascii") + pts.astype("<f4").tobytes())


_CAV = re.compile(r"^cav_(\d+)$")
_RSU = re.compile(r"^rsu_(\d+)$")


def agent_ids(names: list[str]) -> dict[str, int]:
    """Our agent names -> OPV2V integer ids (see the module docstring)."""
    out: dict[str, int] = {}
    for n in names:
        m, r = _CAV.match(n), _RSU.match(n)
        if m:
            out[n] = int(m.group(1))
        elif r:
            out[n] = -(int(r.group(1)) + 1)
    taken = set(out.values())
    nxt = max([v for v in taken if v >= 0], default=-1) + 1
    for n in names:
        if n not in out:
            while nxt in taken:
                nxt += 1
            out[n] = nxt
            taken.add(nxt)
    return out


def export_bag(bag: Path, out: Path, *, own_box_radius: float = 1.5, force: bool = False,
               name: str | None = None) -> dict[str, int]:
    """Write one bag as ``out/<name or bag name>/``; returns counts (frames, files, objects)."""
    import shutil

    from v2x_ahd_ros.bag.reader import BagReader

    reader = BagReader(bag)
    dst = Path(out) / (name or Path(bag).name)
    if dst.exists():
        if not force:
            raise FileExistsError(f"{dst}: exists (use --force to overwrite)")
        shutil.rmtree(dst)
    ids = agent_ids([a.name for a in reader.agents])
    counts = {"frames": 0, "files": 0, "objects": 0}
    t0: int | None = None
    for frame in reader.frames():
        t0 = frame.stamp_ns if t0 is None else t0
        steps = (frame.stamp_ns - t0) / FRAME_DT_NS
        number = int(round(steps))
        if abs(steps - number) > 1e-3:
            log.warning("%s: stamp %d is not on the 50 ms grid of the first stamp; frame %06d",
                        bag, frame.stamp_ns, number)
        present = [a for a in reader.agents if a.name in frame.clouds and a.name in frame.poses]
        if not present:
            continue
        vehicles = boxes_to_vehicles(frame.gt_boxes, frame.gt_ids)
        centres = np.asarray(frame.gt_boxes, dtype=np.float64).reshape(-1, 7)[:, :2]
        gid = [int(i) for i in np.asarray(frame.gt_ids).reshape(-1)]
        # Each agent's own vehicle: the GT box nearest to its sensor within the radius.
        own: dict[str, int] = {}
        for a in present:
            if len(centres) and a.agent_type == 0:
                d = np.linalg.norm(centres - frame.poses[a.name][:2, 3], axis=1)
                k = int(np.argmin(d))
                if d[k] <= own_box_radius:
                    own[a.name] = gid[k]
        for a in present:
            listed = {k: v for k, v in vehicles.items()
                      # drop the own box only where another present agent lists it
                      if not (own.get(a.name) == k and len(present) > 1)}
            d = dst / str(ids[a.name])
            d.mkdir(parents=True, exist_ok=True)
            pts = frame.clouds[a.name].astype(np.float32, copy=True)
            pts[:, 1] *= -1.0                                  # REP 103 -> CARLA (y right)
            write_pcd(d / f"{number:06d}.pcd", pts)
            pose = matrix_to_carla_pose(frame.poses[a.name])
            meta: dict[str, Any] = {"lidar_pose": pose, "true_ego_pos": pose,
                                    "vehicles": listed,
                                    "v2x_ahd": {"agent": a.name, "agent_type": int(a.agent_type),
                                                "sensor_height": float(a.sensor_height),
                                                "stamp_ns": int(frame.stamp_ns)}}
            (d / f"{number:06d}.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
            counts["files"] += 2
        counts["frames"] += 1
        counts["objects"] += len(vehicles)
    if counts["frames"] == 0:
        raise ValueError(f"{bag}: no frame with a cloud and a pose; nothing exported")
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-export-opv2v", description=__doc__.split("\n")[0])
    ap.add_argument("bags", nargs="+", type=Path, help="bag directories (or folders of bags)")
    ap.add_argument("--out", type=Path, required=True, help="OPV2V root (one folder per bag)")
    ap.add_argument("--force", action="store_true", help="overwrite existing scenario folders")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    bags: list[Path] = []
    for b in a.bags:
        if (b / "metadata.yaml").exists():
            bags.append(b)
        elif b.is_dir():
            bags += sorted(p for p in b.iterdir() if (p / "metadata.yaml").exists())
        else:
            print(f"v2x-ahd-export-opv2v: error: {b}: not a bag directory", file=sys.stderr)
            return 2
    if not bags:
        print("v2x-ahd-export-opv2v: error: no bag found", file=sys.stderr)
        return 2
    failed = 0
    for b in bags:
        try:
            c = export_bag(b, a.out, force=a.force)
        except (FileExistsError, ValueError, OSError) as e:
            print(f"{b.name}: FAILED: {e}", file=sys.stderr)
            failed += 1
            continue
        print(f"{b.name}: {c['frames']} frames, {c['files']} files, {c['objects']} GT objects "
              f"-> {a.out / b.name}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
