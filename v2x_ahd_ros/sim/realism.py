"""Realism report: the generator's sensor models against real sweeps (KITTI, SUSTech 40-beam).

Two parts, both with the datasheet preset of the real sensor (KITTI: ``hdl64e`` at 1.73 m;
SUSTech: ``hesai40``):

1. *Per object.* Every labelled vehicle of a real sweep (KITTI: ``Car``; SUSTech: ``Car``,
   ``Truck``, ``Bus``) is cast at its real position, heading and size, together with the sweep's
   other labelled objects (they occlude) over the real ground (KITTI: flat, 1.73 m below the
   sensor; SUSTech: the plane through the labelled boxes' bottoms, as that sensor is tilted). The
   points inside the label box are counted the same way in the real and the simulated sweep
   (mean of a few sensor-noise draws); each must be within +-35 % of the real count.
2. *Per sweep.* Street scenes from the project's generator (roads, buildings, trees, poles,
   traffic; materials from sim/materials.py) are cast with the same preset and compared with
   the real sweeps, pooled: points per sweep (+-20 %), ground share, intensity mean and std
   overall / on the ground / on vehicles (each +-0.05), zero-intensity share (+-5 points), and
   the range histogram (total-variation distance). Ground and vehicle points are found by the
   same estimators in both: ground = within 0.25 m above the ground height estimated from the
   sweep itself (the mode of z at 4-12 m); vehicles = inside the labelled / generated boxes.

Nothing is fitted per frame: the knobs are the sensor presets (sim/sensors.py) and the material
table (sim/materials.py); the reviewers re-run this on other real frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from v2x_ahd_ros.sim.lidar import PRESETS, Scene, SensorModel, cast
from v2x_ahd_ros.sim.materials import Material, draw_object_reflectance

__all__ = ["Measure", "RealSweep", "SweepStats", "car_parts", "load_real", "object_measures",
           "report", "sweep_measures", "sweep_stats"]

RANGE_BINS = np.array([0.0, 5.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 120.0, 250.0])
VEHICLE_CLASSES = {"kitti": ("Car",), "sustech": ("Car", "Truck", "Bus")}


@dataclass(frozen=True)
class Measure:
    name: str
    real: float
    sim: float
    tol: float
    relative: bool = False          # tolerance is a fraction of the real value

    @property
    def passed(self) -> bool:
        lim = self.tol * abs(self.real) if self.relative else self.tol
        return bool(abs(self.sim - self.real) <= lim + 1e-12)

    def line(self) -> str:
        tol = f"+-{100 * self.tol:.0f} %" if self.relative else f"+-{self.tol:g}"
        return (f"{self.name}: real {self.real:.4g}, simulated {self.sim:.4g}, tolerance {tol}, "
                f"{'pass' if self.passed else 'FAIL'}")


@dataclass
class RealSweep:
    name: str
    points: np.ndarray          # (N, 4) x, y, z, intensity in [0, 1], sensor frame
    boxes: np.ndarray           # (K, 7) labelled objects, sensor frame
    classes: list[str]


@dataclass
class SweepStats:
    """Sums over sweeps, so several sweeps pool into one set of statistics."""

    n_sweeps: int = 0
    n: int = 0
    n_ground: int = 0
    n_zero: int = 0
    sums: dict[str, np.ndarray] = field(default_factory=lambda: {
        k: np.zeros(3) for k in ("all", "ground", "vehicle")})
    hist: np.ndarray = field(default_factory=lambda: np.zeros(len(RANGE_BINS) - 1))

    def add(self, other: SweepStats) -> None:
        self.n_sweeps += other.n_sweeps
        self.n += other.n
        self.n_ground += other.n_ground
        self.n_zero += other.n_zero
        for k in self.sums:
            self.sums[k] += other.sums[k]
        self.hist += other.hist

    def mean_std(self, key: str) -> tuple[float, float]:
        c, s, s2 = self.sums[key]
        if c == 0:
            return float("nan"), float("nan")
        m = s / c
        return float(m), float(np.sqrt(max(s2 / c - m * m, 0.0)))


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) index of the first box (K,7) containing each point, -1 for none (vectorized)."""
    out = np.full(len(xyz), -1, dtype=np.int64)
    if len(boxes) == 0 or len(xyz) == 0:
        return out
    d = xyz[:, None, :] - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    u = c * d[..., 0] + s * d[..., 1]
    v = -s * d[..., 0] + c * d[..., 1]
    inside = ((np.abs(u) <= boxes[:, 3] / 2) & (np.abs(v) <= boxes[:, 4] / 2)
              & (np.abs(d[..., 2]) <= boxes[:, 5] / 2))
    anyin = inside.any(axis=1)
    out[anyin] = np.argmax(inside[anyin], axis=1)
    return out


def ground_height(points: np.ndarray) -> float:
    """Ground height under the sensor, from the sweep itself: mode of z at 4-12 m (5 cm bins)."""
    rxy = np.hypot(points[:, 0], points[:, 1])
    z = points[(rxy > 4) & (rxy < 12) & (points[:, 2] < 0), 2]
    if len(z) < 50:
        return float(np.percentile(points[:, 2], 5)) if len(points) else 0.0
    h, e = np.histogram(z, bins=np.arange(z.min(), z.max() + 0.05, 0.05))
    return float(e[np.argmax(h)] + 0.025)


def sweep_stats(points: np.ndarray, vehicle_boxes: np.ndarray) -> SweepStats:
    """Statistics of one sweep (intensity already scaled to [0, 1])."""
    st = SweepStats(n_sweeps=1, n=len(points))
    if len(points) == 0:
        return st
    inten = points[:, 3].astype(np.float64)
    g = points[:, 2] < ground_height(points) + 0.25
    veh = points_in_boxes(points[:, :3].astype(np.float64), vehicle_boxes) >= 0
    st.n_ground = int(g.sum())
    st.n_zero = int((inten == 0).sum())
    for k, m in (("all", np.ones(len(points), bool)), ("ground", g), ("vehicle", veh)):
        x = inten[m]
        st.sums[k] = np.array([len(x), x.sum(), (x * x).sum()])
    r = np.linalg.norm(points[:, :3], axis=1)
    st.hist = np.histogram(r, bins=RANGE_BINS)[0].astype(np.float64)
    return st


def sweep_measures(real: SweepStats, sim: SweepStats) -> list[Measure]:
    out = [Measure("points per sweep", real.n / max(real.n_sweeps, 1),
                   sim.n / max(sim.n_sweeps, 1), 0.20, relative=True),
           Measure("ground share", real.n_ground / max(real.n, 1), sim.n_ground / max(sim.n, 1),
                   0.10)]
    for key, label in (("all", "overall"), ("ground", "ground"), ("vehicle", "vehicles")):
        (mr, sr), (ms, ss) = real.mean_std(key), sim.mean_std(key)
        out.append(Measure(f"intensity mean, {label}", mr, ms, 0.05))
        out.append(Measure(f"intensity std, {label}", sr, ss, 0.05))
    out.append(Measure("zero-intensity share", real.n_zero / max(real.n, 1),
                       sim.n_zero / max(sim.n, 1), 0.05))
    hr = real.hist / max(real.hist.sum(), 1)
    hs = sim.hist / max(sim.hist.sum(), 1)
    out.append(Measure("range histogram, total-variation distance (0 = identical)", 0.0,
                       float(0.5 * np.abs(hr - hs).sum()), 0.10))
    for lo, hi in ((0, 10), (10, 20), (20, 50), (50, 250)):
        sel = (RANGE_BINS[:-1] >= lo) & (RANGE_BINS[1:] <= hi)
        out.append(Measure(f"range share {lo}-{hi} m", float(hr[sel].sum()),
                           float(hs[sel].sum()), 0.05))
    return out


# -- scenes ----------------------------------------------------------------------------------
def car_parts(boxes: np.ndarray, rng: np.random.Generator, owner0: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Simple multi-part vehicles (used until sim/vehicles.py provides them): per box (K,7)
    a painted lower body, a glass cabin with a dark interior, roof, four tyres, plates, lights.

    Returns part boxes (P,7), materials (P,), reflectance scale (P,), owner (P,)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    k = len(boxes)
    x, y, z, L, W, H, yaw = boxes.T
    z0 = z - H / 2
    tall = (H > 2.3) | (L > 6.0)                  # vans, trucks, buses: mostly painted body
    belt = z0 + np.where(tall, 0.75, 0.55) * H
    wr = np.where(tall, 0.5, 0.33)                # wheel radius
    cab_l = L * np.where(tall, 0.9, 0.5)
    cab_u = np.where(tall, 0.0, -0.05 * L)
    paint = draw_object_reflectance(np.full(k, int(Material.CAR_PAINT)), rng) / 0.14
    one, zero = np.ones(k), np.zeros(k)
    # (u, v, z_lo, z_hi, length, width, material, reflectance scale) per part, over vehicles
    spec = [(zero, zero, z0 + 0.25, belt, L, W, Material.CAR_PAINT, paint),
            (cab_u, zero, belt, z0 + 0.96 * H, cab_l, 0.9 * W, Material.GLASS, one),
            (cab_u, zero, belt - 0.1, z0 + 0.8 * H, 0.8 * cab_l, 0.75 * W, Material.CLOTHING,
             one),
            (cab_u, zero, z0 + 0.96 * H, z0 + H, cab_l, 0.9 * W, Material.CAR_PAINT, paint)]
    for su in (-1.0, 1.0):
        for sv in (-1.0, 1.0):
            spec.append((su * (L / 2 - 0.9), sv * (W / 2 - 0.12), z0, z0 + 2 * wr, 2 * wr,
                         0.24 * one, Material.TYRE, one))
            spec.append((su * (L / 2 + 0.005), sv * (W / 2 - 0.2), z0 + 0.6, z0 + 0.75,
                         0.01 * one, 0.3 * one, Material.LIGHT, one))
        spec.append((su * (L / 2 + 0.005), zero, z0 + 0.4, z0 + 0.52, 0.01 * one, 0.52 * one,
                     Material.PLATE, one))
    c, s = np.cos(yaw), np.sin(yaw)
    parts = [np.column_stack([x + c * u - s * v, y + s * u + c * v, (lo + hi) / 2, pl, pw,
                              hi - lo, yaw]) for u, v, lo, hi, pl, pw, _, _ in spec]
    out = np.stack(parts, axis=1).reshape(-1, 7)           # vehicle-major
    mats = np.tile([int(sp[6]) for sp in spec], k)
    scale = np.stack([sp[7] for sp in spec], axis=1).reshape(-1)
    owner = np.repeat(np.arange(k) + owner0, len(spec))
    return out, mats.astype(np.int64), scale, owner.astype(np.int64)


@dataclass
class PlaneGround:
    """z = a x + b y + c, one material (asphalt), for the per-object part."""

    a: float = 0.0
    b: float = 0.0
    c: float = 0.0

    def height(self, xy: np.ndarray) -> np.ndarray:
        return self.a * xy[:, 0] + self.b * xy[:, 1] + self.c

    def material(self, xy: np.ndarray) -> np.ndarray:
        return np.full(len(xy), int(Material.ASPHALT), dtype=np.int64)

    def normal(self, xy: np.ndarray) -> np.ndarray:
        n = np.array([-self.a, -self.b, 1.0]) / np.sqrt(self.a ** 2 + self.b ** 2 + 1.0)
        return np.broadcast_to(n, (len(xy), 3))


def _object_scene(sw: RealSweep, ground: PlaneGround, vehicle_cls: Sequence[str],
                  rng: np.random.Generator) -> Scene:
    is_veh = np.array([c in vehicle_cls or c in ("Van", "Truck", "Bus") for c in sw.classes],
                      dtype=bool)
    vb = sw.boxes[is_veh] if len(sw.boxes) else np.zeros((0, 7))
    p, m, sc, own = car_parts(vb, rng)
    other = sw.boxes[~is_veh] if len(sw.boxes) else np.zeros((0, 7))
    boxes = np.vstack([p, other])
    mats = np.concatenate([m, np.full(len(other), int(Material.CLOTHING))])
    scale = np.concatenate([sc, np.ones(len(other))])
    owner = np.concatenate([own, np.full(len(other), -1)])
    return Scene(boxes=boxes, box_refl=np.zeros(len(boxes)), box_mat=mats, box_refl_scale=scale,
                 box_owner=owner, ground=ground)


def fit_ground_plane(boxes: np.ndarray, fallback_z: float) -> PlaneGround:
    """Plane through the labelled boxes' bottom centres (least squares); flat if < 3 boxes."""
    if len(boxes) < 3:
        return PlaneGround(0.0, 0.0, fallback_z)
    A = np.column_stack([boxes[:, 0], boxes[:, 1], np.ones(len(boxes))])
    a, b, c = np.linalg.lstsq(A, boxes[:, 2] - boxes[:, 5] / 2, rcond=None)[0]
    return PlaneGround(float(a), float(b), float(c))


def object_measures(sweeps: Sequence[RealSweep], sensor: SensorModel, dataset: str,
                    *, flat_height: float | None, n_draws: int = 3, seed: int = 0
                    ) -> list[Measure]:
    """Per labelled vehicle: real vs. simulated points inside its box (+-35 %)."""
    vehicle_cls = VEHICLE_CLASSES[dataset]
    out = []
    rng = np.random.default_rng(seed)
    for sw in sweeps:
        sel = [i for i, c in enumerate(sw.classes) if c in vehicle_cls]
        if not sel:
            continue
        if flat_height is not None:
            ground = PlaneGround(0.0, 0.0, -flat_height)
        else:
            ground = fit_ground_plane(sw.boxes, ground_height(sw.points))
        real_in = points_in_boxes(sw.points[:, :3].astype(np.float64), sw.boxes[sel])
        counts = np.zeros(len(sel))
        for _ in range(n_draws):
            scene = _object_scene(sw, ground, vehicle_cls, rng)
            s = cast(sensor, np.eye(4), scene, rng)
            sim_in = points_in_boxes(s.points[:, :3].astype(np.float64), sw.boxes[sel])
            counts += np.bincount(sim_in[sim_in >= 0], minlength=len(sel))[:len(sel)]
        counts /= n_draws
        for j, i in enumerate(sel):
            b = sw.boxes[i]
            out.append(Measure(f"points on {sw.classes[i]} {sw.name}#{i} at "
                               f"{np.hypot(b[0], b[1]):.1f} m", float((real_in == j).sum()),
                               float(counts[j]), 0.35, relative=True))
    return out


def street_sweeps(sensor: SensorModel, n: int, seed0: int = 500, height: float | None = None
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` sweeps (points, vehicle boxes in the sensor frame) of generated street scenes."""
    from v2x_ahd_ros.sim.scenario import Scenario, ScenarioConfig

    out = []
    layouts = ("straight", "cross", "tjunction")
    for k in range(n):
        cfg = ScenarioConfig(seed=seed0 + k, layout=layouts[k % 3], n_frames=1, n_cavs=1,
                             vehicle_sensor=sensor,
                             vehicle_sensor_height=height or sensor.mount_height)
        sc = Scenario(cfg)
        rng = np.random.default_rng([seed0, k])
        scene, T, vboxes, ego_parts = street_scene(sc, rng)
        sw = cast(sensor, T, scene, rng, exclude_boxes=ego_parts)
        Ti = np.linalg.inv(T)
        vb = vboxes.copy()
        vb[:, :3] = vb[:, :3] @ Ti[:3, :3].T + Ti[:3, 3]
        vb[:, 6] = vb[:, 6] - np.arctan2(T[1, 0], T[0, 0])
        out.append((sw.points, vb))
    return out


@dataclass
class StreetGround:
    """Flat ground with materials from the road network: asphalt with edge lines, sidewalk
    bands beside the road, grass beyond."""

    road_rects: np.ndarray
    layout: str
    sidewalk: float = 3.0

    def height(self, xy: np.ndarray) -> np.ndarray:
        return np.zeros(len(xy))

    def normal(self, xy: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), (len(xy), 3))

    def material(self, xy: np.ndarray) -> np.ndarray:
        from v2x_ahd_ros.sim.roads import points_in_rects

        on_road = points_in_rects(xy, self.road_rects)
        near = points_in_rects(xy, self.road_rects, self.sidewalk)
        mat = np.where(on_road, int(Material.ASPHALT),
                       np.where(near, int(Material.SIDEWALK), int(Material.VEGETATION)))
        rects = self.road_rects[:-1] if self.layout != "straight" else self.road_rects
        for r in rects:   # a few road rectangles
            c, s = np.cos(r[4]), np.sin(r[4])
            dx, dy = xy[:, 0] - r[0], xy[:, 1] - r[1]
            u, v = c * dx + s * dy, np.abs(-s * dx + c * dy)
            line = (np.abs(u) <= r[2] / 2) & (v > r[3] / 2 - 0.35) & (v < r[3] / 2 - 0.2)
            mat = np.where(line, int(Material.LANE_MARKING), mat)
        return mat.astype(np.int64)


def street_scene(sc: object, rng: np.random.Generator
                 ) -> tuple[Scene, np.ndarray, np.ndarray, np.ndarray]:
    """The generator's world at its current time as a material scene, seen from the first
    agent: (scene, T_map_sensor, vehicle boxes (K,7) map frame, the ego's own part indices)."""
    from v2x_ahd_ros.sim.world import REFL

    tr, cl = sc.traffic, sc.clutter  # type: ignore[attr-defined]
    act = np.flatnonzero(tr.active)
    all_boxes = tr.boxes()
    vboxes = all_boxes[act]
    ego = sc.agents[0]  # type: ignore[attr-defined]
    T = sc.sensor_pose(ego, all_boxes)  # type: ignore[attr-defined]
    p, m, scl, own = car_parts(vboxes, rng)
    ego_k = int(np.flatnonzero(act == ego.vehicle)[0]) if ego.vehicle >= 0 else -1
    ego_parts = np.flatnonzero(own == ego_k)
    kinds = np.array(cl.box_kind + [""] * (len(cl.boxes) - len(cl.box_kind)))
    cb_mat = np.where(kinds == "wall", int(Material.CONCRETE), int(Material.BUILDING))
    cb_scale = cl.box_refl / np.where(kinds == "wall", REFL["wall"], REFL["building"])
    cyl = cl.cylinders
    if len(cl.spheres) and len(cyl):
        dist = np.hypot(cyl[:, None, 0] - cl.spheres[None, :, 0],
                        cyl[:, None, 1] - cl.spheres[None, :, 1]).min(axis=1)
        trunk = dist < 0.05
    else:
        trunk = np.zeros(len(cyl), dtype=bool)
    cy_mat = np.where(trunk, int(Material.BARK), int(Material.POLE))
    cy_scale = cl.cyl_refl / np.where(trunk, REFL["trunk"], REFL["pole"])
    scene = Scene(
        boxes=np.vstack([p, cl.boxes]), box_refl=np.zeros(len(p) + len(cl.boxes)),
        box_mat=np.concatenate([m, cb_mat]), box_refl_scale=np.concatenate([scl, cb_scale]),
        box_owner=np.concatenate([own, np.full(len(cl.boxes), -1)]),
        cylinders=cyl, cyl_refl=np.zeros(len(cyl)), cyl_mat=cy_mat,
        cyl_refl_scale=np.clip(cy_scale, 0.3, 3.0), cyl_owner=np.full(len(cyl), -1),
        spheres=cl.spheres, sph_refl=np.zeros(len(cl.spheres)),
        sph_mat=np.full(len(cl.spheres), int(Material.FOLIAGE)),
        sph_refl_scale=cl.sph_refl / REFL["foliage"], sph_owner=np.full(len(cl.spheres), -1),
        ground=StreetGround(sc.net.road_rects, sc.net.layout))  # type: ignore[attr-defined]
    return scene, T, vboxes, ego_parts


# -- real data -------------------------------------------------------------------------------
def load_real(root: str | Path) -> tuple[str, list[RealSweep]]:
    """A KITTI object folder (velodyne/, label_2/, calib/) or a SUSTechPOINTS folder."""
    root = Path(root)
    if (root / "velodyne").is_dir():
        from v2x_ahd_ros.importer import kitti

        sweeps = []
        for name in kitti.list_frames(root):
            f = kitti.read_frame(root, name)
            boxes = np.array([o.box for o in f.objects]).reshape(-1, 7)
            sweeps.append(RealSweep(name, f.points, boxes, [o.cls for o in f.objects]))
        return "kitti", sweeps
    if (root / "lidar").is_dir():
        from v2x_ahd_ros.importer import sustech

        sweeps = []
        for name in sustech.list_frames(root):
            f = sustech.read_frame(root, name)
            pts = f.points.copy()
            pts[:, 3] = pts[:, 3] / 255.0           # the sensor reports 0-255
            sweeps.append(RealSweep(name, pts, f.boxes, f.classes))
        return "sustech", sweeps
    raise ValueError(f"{root}: neither a KITTI folder (velodyne/) nor a SUSTechPOINTS one "
                     f"(lidar/)")


def report(root: str | Path, *, sensor: str | None = None, n_sim: int = 4,
           seed: int = 0) -> tuple[list[Measure], list[str]]:
    """All measures for one real folder; also the printable lines (last: the summary)."""
    dataset, sweeps = load_real(root)
    name = sensor or ("hdl64e" if dataset == "kitti" else "hesai40")
    if name not in PRESETS:
        raise ValueError(f"unknown sensor {name!r}; valid: {', '.join(sorted(PRESETS))}")
    sen = PRESETS[name]
    lines = [f"realism: {len(sweeps)} real {dataset} sweeps from {root}, preset {name} at "
             f"{sen.mount_height:.2f} m, {n_sim} simulated street sweeps"]
    ms = object_measures(sweeps, sen, dataset,
                         flat_height=sen.mount_height if dataset == "kitti" else None, seed=seed)
    real, sim = SweepStats(), SweepStats()
    vc = VEHICLE_CLASSES[dataset]
    for sw in sweeps:
        vb = sw.boxes[[c in vc for c in sw.classes]] if len(sw.boxes) else np.zeros((0, 7))
        real.add(sweep_stats(sw.points, vb))
    for pts, vb in street_sweeps(sen, n_sim, seed0=500 + seed):
        if dataset == "kitti":
            # KITTI labels only the camera's field of view: count vehicles there alike.
            vb = vb[(vb[:, 0] > 0) & (np.abs(np.arctan2(vb[:, 1], vb[:, 0])) < np.deg2rad(45))]
        sim.add(sweep_stats(pts, vb))
    ms += sweep_measures(real, sim)
    lines += [m.line() for m in ms]
    lines.append(f"realism: {sum(m.passed for m in ms)}/{len(ms)} within tolerance")
    return ms, lines
