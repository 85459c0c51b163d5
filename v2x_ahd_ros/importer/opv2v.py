"""``v2x-ahd-import-opv2v``: OPV2V / V2XSet / V2V4Real folders -> one bag per scenario (REP 103).

Input layout: ``root/<scenario>/<agent id>/<frame>.pcd`` + ``<frame>.yaml`` (camera images and
other files are ignored). Agent ids >= 0 are connected vehicles (``cav_<id>``), negative ids
roadside units (``rsu_<-id>``, V2XSet).

Coordinates: CARLA is left-handed (x forward, y right, z up; angles in degrees, yaw clockwise
seen from above). With F = diag(1, -1, 1), a CARLA pose T_c becomes T = F T_c F in REP 103; for
angles that is roll' = roll, pitch' = -pitch, yaw' = -yaw with R = Rz Ry Rx. Points flip y.
A vehicle's ``center`` is the box-centre offset in the vehicle's own frame (CARLA's
``bounding_box.location``), so it is rotated by the vehicle pose (OpenCOOD adds it unrotated;
the difference is a few centimetres for CARLA's vehicles). ``extent`` holds half sizes.

V2V4Real (``--flavor v2v4real``; real data from two connected vehicles, published in this same
folder format) differs in four ways, read from its own loader (the OpenCOOD-based V2V4Real code):

* the ``vehicles`` of an agent's yaml are in *that agent's LiDAR frame* (its loader projects them
  with the agent-to-ego matrix), not in the world as in OPV2V/V2XSet: they are moved to ``map``
  through the agent's ``lidar_pose``;
* ``ass_id`` links the same object seen by both vehicles (-1: seen by one only), so the union
  de-duplicates by ``ass_id`` (others get ids unique per agent);
* objects carry ``obj_type`` (Car, Van, Truck, Bus, Pedestrian, ...): classes come from it (the
  vehicle classes are kept, others dropped and counted) instead of from the box size;
* frames are numbered at 10 Hz (``--frame-dt-ms`` defaults to 100), two agents, no roadside unit.

Handedness: V2V4Real's loader builds every pose with CARLA's rotator formula and its viewer
mirrors every dataset alike, i.e. the release is stored in the CARLA (left-handed) convention,
so it is converted exactly like OPV2V by default. ``--right-handed`` skips the conversion for a
folder written in a right-handed frame (poses then use the same formula without the mirror); no
V2V4Real sample is available here to confirm, so check one scene in a viewer (boxes on their
points) the first time.

Bad input never aborts a scenario silently: an agent-frame with a missing or broken yaml or pcd
is skipped with a warning that names the file, objects with missing fields are skipped and
counted, and a scenario with nothing usable is reported as failed.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE, AGENT_VEHICLE, AgentInfo
from v2x_ahd_ros.geometry import rpy_to_rot, wrap_angle
from v2x_ahd_ros.importer.pcd import PcdError, read_pcd  # re-exported: older imports

__all__ = ["ImportStats", "PcdError", "carla_pose_to_matrix", "import_root", "import_scenario",
           "load_yaml", "main", "read_pcd", "sensor_height_from_ground", "vehicles_to_boxes"]

log = logging.getLogger("v2x_ahd_ros.importer.opv2v")

FLIP = np.diag([1.0, -1.0, 1.0, 1.0])


@dataclass
class ImportStats:
    """What an importer wrote, and what it skipped (counted by reason, with the warnings)."""

    frames: int = 0
    sweeps: int = 0
    objects: int = 0
    skipped: Counter = field(default_factory=Counter)
    warnings: list[str] = field(default_factory=list)
    logger: logging.Logger = field(default=log, repr=False)   # the importer's own logger

    def warn(self, reason: str, text: str) -> None:
        self.skipped[reason] += 1
        self.warnings.append(text)
        self.logger.warning(text)


# -- YAML ------------------------------------------------------------------------------------
class _Loader(yaml.SafeLoader):
    """SafeLoader that turns unknown tags (CARLA yamls carry ``!!python/...``) into plain data."""


def _unknown(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_Loader.add_multi_constructor("!", _unknown)
_Loader.add_multi_constructor("tag:", _unknown)


def load_yaml(path: Path) -> dict[str, Any]:
    """Parse a per-frame yaml safely (no code execution); raises ValueError naming the file."""
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.load(f, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: unreadable yaml: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: yaml is not a mapping")
    return data


# -- coordinates -----------------------------------------------------------------------------
def carla_pose_to_matrix(pose: Any) -> np.ndarray:
    """CARLA [x, y, z, roll, yaw, pitch] (left-handed, degrees) -> REP 103 4x4 T (float64)."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.size != 6 or not np.isfinite(p).all():
        raise ValueError(f"pose must be 6 finite numbers [x, y, z, roll, yaw, pitch], got {pose}")
    x, y, z, roll, yaw, pitch = p
    T = np.eye(4)
    T[:3, :3] = rpy_to_rot(np.deg2rad(roll), -np.deg2rad(pitch), -np.deg2rad(yaw))
    T[:3, 3] = (x, -y, z)
    return T


def _class_of(l: float, h: float) -> str:
    # OPV2V has no class field: classify by size (our class set).
    if l > 9.5:
        return "bus" if h < 4.0 else "truck"
    if l > 6.2:
        return "truck"
    if l > 5.2 or h > 1.9:
        return "van"
    return "car"


def _pose_matrix(pose: Any, right_handed: bool) -> np.ndarray:
    """``[x, y, z, roll, yaw, pitch]`` -> 4x4: REP 103 from CARLA, or the raw formula unmirrored."""
    T = carla_pose_to_matrix(pose)
    return FLIP @ T @ FLIP if right_handed else T


_V2V4REAL_CLASSES = {"car": "car", "van": "van", "truck": "truck", "bus": "bus",
                     "pickup truck": "car", "pickup": "car", "semi-truck": "truck",
                     "semi": "truck"}


def vehicles_to_boxes(vehicles: Any, where: str, stats: ImportStats, *,
                      T_map_lidar: np.ndarray | None = None, agent_id: int = 0,
                      right_handed: bool = False) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The yaml ``vehicles`` mapping -> boxes (K, 7) in map (REP 103), ids (K,), classes.

    ``T_map_lidar`` given (V2V4Real): the objects are in that agent's LiDAR frame, ids come from
    ``ass_id`` and classes from ``obj_type`` (see the module docstring).
    """
    boxes, ids, classes = [], [], []
    if not isinstance(vehicles, dict):
        if vehicles is not None:
            stats.warn("bad_vehicles", f"{where}: 'vehicles' is not a mapping; no objects used")
        return np.zeros((0, 7)), np.zeros(0, np.int64), []
    sign = np.array([1.0, 1.0, 1.0]) if right_handed else np.array([1.0, -1.0, 1.0])
    for vid, v in vehicles.items():
        try:
            loc = np.asarray(v["location"], dtype=np.float64).reshape(3)
            ang = np.asarray(v["angle"], dtype=np.float64).reshape(3)
            ext = np.asarray(v["extent"], dtype=np.float64).reshape(3)
            ctr = np.asarray(v.get("center", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3)
            oid = int(vid)
            ass = int(v.get("ass_id", -1)) if T_map_lidar is not None else -1
            if not (np.isfinite(loc).all() and np.isfinite(ang).all() and np.isfinite(ext).all()
                    and np.isfinite(ctr).all()) or (ext <= 0).any():
                raise ValueError("non-finite value or non-positive extent")
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            stats.warn("bad_object", f"{where}: vehicle {vid!r} skipped: missing/invalid field "
                       f"({type(e).__name__}: {e})")
            continue
        if T_map_lidar is None:
            cls = _class_of(2 * ext[0], 2 * ext[2])
        else:
            raw = str(v.get("obj_type", "Car"))
            cls = _V2V4REAL_CLASSES.get(raw.lower(), "")
            if not cls:
                stats.skipped["class_dropped"] += 1
                continue
            oid = ass if ass >= 0 else (1 + agent_id) * 1_000_000 + oid
        T = _pose_matrix([*loc, *ang], right_handed)
        if T_map_lidar is not None:
            T = T_map_lidar @ T
        c = T[:3, :3] @ (ctr * sign) + T[:3, 3]
        boxes.append([c[0], c[1], c[2], 2 * ext[0], 2 * ext[1], 2 * ext[2],
                      float(wrap_angle(np.arctan2(T[1, 0], T[0, 0])))])
        ids.append(oid)
        classes.append(cls)
    return (np.asarray(boxes, dtype=np.float64).reshape(-1, 7), np.asarray(ids, dtype=np.int64),
            classes)


# -- scenario import --------------------------------------------------------------------------
_SCEN_RE = re.compile(r"(\d{4})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{2})")


def _agent_name(agent_id: int) -> str:
    return f"rsu_{-agent_id}" if agent_id < 0 else f"cav_{agent_id}"


def _start_ns(scenario: Path) -> int:
    m = _SCEN_RE.search(scenario.name)
    if m:
        t = _dt.datetime(*(int(g) for g in m.groups()), tzinfo=_dt.timezone.utc)
        return int(t.timestamp()) * 1_000_000_000
    return 1_600_000_000 * 1_000_000_000


def sensor_height_from_ground(points: np.ndarray, fallback: float) -> float:
    """Sensor height from the ground ring: the densest 10 cm z bin below the sensor."""
    r = np.hypot(points[:, 0], points[:, 1])
    z = points[(r > 3.0) & (r < 40.0) & (points[:, 2] < -0.5), 2]
    if len(z) < 200:
        return fallback
    hist, edges = np.histogram(z, bins=np.arange(z.min(), 0.0 + 0.1, 0.1))
    if hist.size == 0:
        return fallback
    k = int(np.argmax(hist))
    return float(-(edges[k] + edges[k + 1]) / 2)


def _agents_of(scenario: Path) -> dict[int, Path]:
    out = {}
    for d in sorted(scenario.iterdir()):
        if not d.is_dir():
            continue
        try:
            out[int(d.name)] = d
        except ValueError:
            log.info("%s: not an agent folder (name is not an integer id), ignored", d)
    return out


def import_scenario(scenario: Path, out: Path, *, frame_dt_ns: int = 50_000_000,
                    stats: ImportStats | None = None, flavor: str = "opv2v",
                    right_handed: bool = False) -> ImportStats:
    """Convert one scenario folder into the bag ``out``; ValueError when nothing is usable.

    ``flavor``: ``opv2v`` (also V2XSet) or ``v2v4real`` (see the module docstring).
    """
    if flavor not in ("opv2v", "v2v4real"):
        raise ValueError(f"flavor must be 'opv2v' or 'v2v4real', got {flavor!r}")
    from v2x_ahd_ros.bag.writer import ScenarioWriter

    stats = stats if stats is not None else ImportStats()
    agents = _agents_of(scenario)
    if not agents:
        raise ValueError(f"{scenario}: no agent folders (integer-named subfolders)")
    # frame number -> agent id -> (pcd, yaml)
    frames: dict[int, dict[int, tuple[Path, Path]]] = {}
    for aid, d in agents.items():
        for pcd in sorted(d.glob("*.pcd")):
            try:
                f = int(pcd.stem)
            except ValueError:
                stats.warn("bad_name", f"{pcd}: frame name is not a number, skipped")
                continue
            y = pcd.with_suffix(".yaml")
            if not y.exists():
                stats.warn("missing_yaml", f"{pcd}: no {y.name} next to it, frame skipped")
                continue
            frames.setdefault(f, {})[aid] = (pcd, y)
        for y in sorted(d.glob("*.yaml")):
            if not y.with_suffix(".pcd").exists() and y.stem.isdigit():
                stats.warn("missing_pcd", f"{y}: no {y.stem}.pcd next to it, frame skipped")
    if not frames:
        raise ValueError(f"{scenario}: no frame with both a .pcd and a .yaml")

    # Load one frame ahead per agent to know its sensor height before the agent list is written.
    def load(aid: int, pcd: Path, ypath: Path) -> tuple[np.ndarray, np.ndarray, dict] | None:
        try:
            meta = load_yaml(ypath)
        except ValueError as e:
            stats.warn("bad_yaml", f"{e}; frame skipped")
            return None
        if "lidar_pose" not in meta:
            stats.warn("missing_field", f"{ypath}: no 'lidar_pose'; frame skipped")
            return None
        try:
            T = _pose_matrix(meta["lidar_pose"], right_handed)
        except ValueError as e:
            stats.warn("missing_field", f"{ypath}: lidar_pose: {e}; frame skipped")
            return None
        try:
            pts = read_pcd(pcd)
        except PcdError as e:
            stats.warn("bad_pcd", f"{e}; frame skipped")
            return None
        if not right_handed:
            pts[:, 1] *= -1.0      # CARLA sensor frame (y right) -> REP 103 (y left)
        return pts, T, meta

    heights: dict[int, float] = {}
    cache: dict[tuple[int, int], Any] = {}
    for f in sorted(frames):
        for aid, (pcd, ypath) in frames[f].items():
            if aid in heights:
                continue
            got = load(aid, pcd, ypath)
            cache[(f, aid)] = got
            if got is not None:
                heights[aid] = sensor_height_from_ground(got[0], 5.0 if aid < 0 else 1.8)
        if len(heights) == len(agents):
            break
    infos = [AgentInfo(name=_agent_name(a), agent_type=AGENT_INFRASTRUCTURE if a < 0
                       else AGENT_VEHICLE, sensor_height=round(heights[a], 3))
             for a in sorted(heights)]
    if not infos:
        raise ValueError(f"{scenario}: no readable agent frame (see warnings)")
    for a in agents:
        if a not in heights:
            stats.warn("agent_unusable", f"{scenario / str(a)}: no readable frame; agent dropped")

    t0 = _start_ns(scenario)
    f0 = min(frames)
    with ScenarioWriter(out, infos) as w:
        w.write_agents()
        for f in sorted(frames):
            stamp = t0 + (f - f0) * frame_dt_ns
            gt: dict[int, tuple[np.ndarray, str]] = {}
            n_ok = 0
            for aid, (pcd, ypath) in sorted(frames[f].items()):
                if aid not in heights:
                    continue
                got = cache.pop((f, aid)) if (f, aid) in cache else load(aid, pcd, ypath)
                if got is None:
                    continue
                pts, T, meta = got
                w.write_sweep(_agent_name(aid), stamp, pts, T)
                n_ok += 1
                b, ids, cls = vehicles_to_boxes(
                    meta.get("vehicles"), str(ypath), stats, right_handed=right_handed,
                    T_map_lidar=T if flavor == "v2v4real" else None, agent_id=aid)
                for box, oid, c in zip(b, ids, cls, strict=False):
                    gt.setdefault(int(oid), (box, c))   # union, de-duplicated by id
            if n_ok == 0:
                stats.warn("empty_frame", f"{scenario}: frame {f:06d}: no usable agent; skipped")
                continue
            keys = sorted(gt)
            boxes = np.asarray([gt[k][0] for k in keys], dtype=np.float64).reshape(-1, 7)
            w.write_ground_truth(stamp, boxes, np.asarray(keys, dtype=np.int64),
                                 [gt[k][1] for k in keys])
            stats.frames += 1
            stats.sweeps += n_ok
            stats.objects += len(keys)
    return stats


def import_root(root: Path, out: Path, *, frame_dt_ns: int = 50_000_000,
                force: bool = False, flavor: str = "opv2v", right_handed: bool = False
                ) -> tuple[dict[str, ImportStats], dict[str, str]]:
    """Import every scenario folder under ``root`` (a split folder) or ``root`` itself."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder")
    subs = sorted(d for d in root.iterdir() if d.is_dir())
    is_scenario = any(d.name.lstrip("-").isdigit() for d in subs)
    scenarios = [root] if is_scenario else subs
    done, failed = {}, {}
    for sc in scenarios:
        dst = Path(out) / sc.name
        if dst.exists():
            if not force:
                failed[sc.name] = f"{dst}: exists (use --force)"
                continue
            import shutil
            shutil.rmtree(dst)
        try:
            done[sc.name] = import_scenario(sc, dst, frame_dt_ns=frame_dt_ns, flavor=flavor,
                                            right_handed=right_handed)
        except (ValueError, OSError) as e:
            failed[sc.name] = str(e)
            log.error("scenario %s failed: %s", sc, e)
    return done, failed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-import-opv2v", description=__doc__.split("\n")[0])
    ap.add_argument("root", type=Path, help="a split folder (train/, test/...) or one scenario")
    ap.add_argument("--out", type=Path, required=True, help="folder for the bags (one each)")
    ap.add_argument("--flavor", choices=("opv2v", "v2v4real"), default="opv2v",
                    help="opv2v (also V2XSet; objects in the world) or v2v4real (objects in "
                         "each agent's LiDAR frame, ass_id, obj_type)")
    ap.add_argument("--right-handed", action="store_true",
                    help="the folder is right-handed already: no CARLA mirror conversion")
    ap.add_argument("--frame-dt-ms", type=float, default=None,
                    help="time per frame number (default 50: OPV2V numbers frames at 20 Hz and "
                         "saves every 2nd; 100 for v2v4real, 10 Hz)")
    ap.add_argument("--force", action="store_true", help="overwrite existing bags")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    try:
        dt = a.frame_dt_ms if a.frame_dt_ms is not None else (
            100.0 if a.flavor == "v2v4real" else 50.0)
        done, failed = import_root(a.root, a.out, frame_dt_ns=int(dt * 1e6), force=a.force,
                                   flavor=a.flavor, right_handed=a.right_handed)
    except ValueError as e:
        print(f"v2x-ahd-import-opv2v: error: {e}", file=sys.stderr)
        return 2
    for name, st in done.items():
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(st.skipped.items())) or "none"
        print(f"{name}: {st.frames} frames, {st.sweeps} sweeps, {st.objects} GT objects; "
              f"skipped: {skipped} -> {a.out / name}")
    for name, why in failed.items():
        print(f"{name}: FAILED: {why}", file=sys.stderr)
    return 1 if failed or not done else 0


if __name__ == "__main__":
    sys.exit(main())
