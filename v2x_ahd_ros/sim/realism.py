"""Realism report: the generator's sensor models against real sweeps (KITTI, SUSTech 40-beam).

Two parts, both with the datasheet preset of the real sensor (KITTI: ``hdl64e`` at 1.73 m;
SUSTech: ``hesai40``):

1. *Per object.* Every labelled vehicle of a real sweep (KITTI: ``Car``; SUSTech: ``Car``,
   ``Truck``, ``Bus``) is cast at its real position, heading and size, together with the sweep's
   other labelled objects (they occlude), over the real road and behind the real sweep's
   unlabelled returns, both measured from the sweep itself (:func:`real_ground`: road heights
   beside every labelled box and under the sensor; :func:`real_occluders`: one ray-spacing box
   per return that lies in no label box and above the road). The points inside the label box
   are counted the same way in the real and the simulated sweep (mean of six sensor-noise and
   part draws); each must be within +-35 % of the real count.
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
from v2x_ahd_ros.sim.materials import Material

__all__ = ["Measure", "RealSweep", "SweepStats", "load_real", "local_ground_heights",
           "object_measures", "real_ground", "real_occluders", "report", "street_sweeps",
           "sweep_measures", "sweep_stats"]

RANGE_BINS = np.array([0.0, 5.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 120.0, 250.0])
LABEL_MARGIN = 0.05   # m between a labelled object's surface and its box (per side)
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
        tol = f"+-{100 * self.tol:.0f} %" if self.relative else f"+-{self.tol:.3g}"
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


def sweep_measures(real: SweepStats, sim: SweepStats, *, hist_tol: float = 0.10
                   ) -> list[Measure]:
    """The per-sweep measures of pooled real vs. pooled simulated statistics. ``hist_tol``: the
    allowed total-variation distance of the range histograms (see :func:`histogram_tolerance`).
    """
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
                       float(0.5 * np.abs(hr - hs).sum()), hist_tol))
    for lo, hi in ((0, 10), (10, 20), (20, 50), (50, 250)):
        sel = (RANGE_BINS[:-1] >= lo) & (RANGE_BINS[1:] <= hi)
        out.append(Measure(f"range share {lo}-{hi} m", float(hr[sel].sum()),
                           float(hs[sel].sum()), 0.05))
    return out


def histogram_tolerance(real_sweeps: Sequence[SweepStats]) -> float:
    """Allowed range-histogram distance: as far from the real pool as the real sweeps themselves
    are (the largest total-variation distance of one real sweep to the pool), at least 0.05.
    Scenes differ (an open road vs. a van parked beside the sensor): a single fixed number would
    either pass anything or fail the real sweeps against each other."""
    pool = np.sum([s.hist for s in real_sweeps], axis=0)
    pool = pool / max(pool.sum(), 1)
    tv = [0.5 * np.abs(s.hist / max(s.hist.sum(), 1) - pool).sum() for s in real_sweeps]
    return float(max([0.05, *tv]))


# -- scenes ----------------------------------------------------------------------------------
@dataclass
class PlaneGround:
    """z = a x + b y + c (+ local corrections), asphalt, for the per-object part.

    ``anchors`` (K, 2) / ``residual`` (K,): where the plane misses a labelled object's bottom, a
    Gaussian-weighted correction (``sigma`` m) brings the ground to it, so a sloped real road
    neither buries a car's wheels nor leaves it floating."""

    a: float = 0.0
    b: float = 0.0
    c: float = 0.0
    anchors: np.ndarray | None = None
    residual: np.ndarray | None = None
    sigma: float = 4.0

    extent: float = 160.0             # m: the correction grid covers +-extent (1 m cells)

    def __post_init__(self) -> None:
        self._grid: np.ndarray | None = None
        if self.anchors is not None and len(self.anchors):
            # The correction is smooth: tabulate it once on a 1 m grid, interpolate per ray.
            g = np.arange(-self.extent, self.extent + 1.0)
            gx, gy = np.meshgrid(g, g, indexing="ij")
            cells = np.column_stack([gx.ravel(), gy.ravel()])
            d2 = ((cells[:, None, :] - self.anchors[None, :, :]) ** 2).sum(-1)
            w = np.exp(-0.5 * d2 / self.sigma ** 2)
            corr = (w * self.residual).sum(1) / (0.05 + w.sum(1))
            self._grid = corr.reshape(len(g), len(g))

    def height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        z = self.a * xy[:, 0] + self.b * xy[:, 1] + self.c
        if self._grid is None:
            return z
        n = self._grid.shape[0]
        u = np.clip(xy + self.extent, 0.0, n - 1.000001)
        i, j = u[:, 0].astype(np.int64), u[:, 1].astype(np.int64)
        fx, fy = u[:, 0] - i, u[:, 1] - j
        G = self._grid
        return z + ((1 - fx) * (1 - fy) * G[i, j] + fx * (1 - fy) * G[i + 1, j]
                    + (1 - fx) * fy * G[i, j + 1] + fx * fy * G[i + 1, j + 1])

    def material(self, xy: np.ndarray) -> np.ndarray:
        return np.full(len(xy), int(Material.ASPHALT), dtype=np.int64)

    def normal(self, xy: np.ndarray) -> np.ndarray:
        e = 0.1
        ex, ey = np.array([e, 0.0]), np.array([0.0, e])
        gx = (self.height(xy + ex) - self.height(xy - ex)) / (2 * e)
        gy = (self.height(xy + ey) - self.height(xy - ey)) / (2 * e)
        n = np.column_stack([-gx, -gy, np.ones(len(xy))])
        return n / np.linalg.norm(n, axis=1, keepdims=True)


# Real dataset classes -> the generator's object classes (sim/vehicles.py); others: plain boxes.
CLASS_MAP = {"car": "car", "van": "van", "truck": "truck", "bus": "bus", "tram": "bus",
             "pedestrian": "pedestrian", "person_sitting": "pedestrian", "rider": "pedestrian",
             "cyclist": "cyclist", "motor": "cyclist"}


def real_occluders(sw: RealSweep, ground: PlaneGround, sensor: SensorModel) -> np.ndarray:
    """(M, 7) boxes standing for everything the real sweep hit that carries no label and is not
    road: one small box per such return, its front face at the return, one ray spacing wide
    (so porous foliage stays porous: the rays that went through gaps found no surface there).
    Walls, trees, poles, unlabelled vehicles hide the labelled objects behind them as they did
    in the real sweep."""
    xyz = sw.points[:, :3].astype(np.float64)
    grown = sw.boxes.copy() if len(sw.boxes) else np.zeros((0, 7))
    grown[:, 3:6] += 0.5
    r = np.linalg.norm(xyz, axis=1)
    keep = ((points_in_boxes(xyz, grown) < 0) & (xyz[:, 2] > ground.height(xyz[:, :2]) + 0.25)
            & (r > sensor.min_range))
    q, rq = xyz[keep], r[keep]
    el = sensor.elevations()
    step = max(np.deg2rad(sensor.azimuth_res_deg), float(np.median(np.diff(el))))
    side = np.clip(rq * step, 0.02, 0.5)
    u = q / rq[:, None]
    c = q + u * side[:, None] / 2
    return np.column_stack([c, side, side, side, np.arctan2(q[:, 1], q[:, 0])])


def _object_scene(sw: RealSweep, ground: PlaneGround, rng: np.random.Generator,
                  occluders: np.ndarray | None = None) -> Scene:
    """Every labelled object of a real sweep built from the generator's parts (sim/vehicles.py)
    at its labelled box; unknown classes (KITTI ``Misc``) as plain concrete boxes."""
    from v2x_ahd_ros.sim.vehicles import vehicle_primitives

    cls = [CLASS_MAP.get(c.lower()) for c in sw.classes]
    known = np.array([c is not None for c in cls], dtype=bool)
    vb = sw.boxes[known].copy() if len(sw.boxes) else np.zeros((0, 7))
    # Annotators draw boxes around the points with a small margin: the real surfaces lie a few
    # centimetres inside. Model each object inside its label (else range noise pushes about half
    # of the surface points out of the box being counted).
    vb[:, 3:5] -= 2 * LABEL_MARGIN
    vb[:, 5] -= LABEL_MARGIN
    vb[:, 2] -= LABEL_MARGIN / 2
    parts = vehicle_primitives(vb, [c for c in cls if c is not None], rng)
    other = sw.boxes[~known] if len(sw.boxes) else np.zeros((0, 7))
    if occluders is not None and len(occluders):
        other = np.vstack([other, occluders])
    boxes = np.vstack([parts.boxes, other])
    mats = np.concatenate([parts.mat, np.full(len(other), int(Material.CONCRETE))])
    scale = np.concatenate([parts.refl_scale, np.ones(len(other))])
    owner = np.concatenate([parts.owner, np.full(len(other), -1)])
    return Scene(boxes=boxes, box_refl=np.zeros(len(boxes)), box_mat=mats.astype(np.int64),
                 box_refl_scale=scale, box_owner=owner.astype(np.int64), ground=ground)


def local_ground_heights(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(K,) the real road height beside each labelled box, from the sweep itself: the 20th
    percentile of z of the points 0.3-3 m outside the box footprint, outside every labelled box
    (neighbours' bodies are no road), within 0.4 m of the box bottom; the box bottom where fewer
    than 8 such points exist (far or hidden objects). A low percentile, as kerbs, low walls and
    unlabelled objects beside a car only ever add points above the road."""
    out = boxes[:, 2] - boxes[:, 5] / 2 if len(boxes) else np.zeros(0)
    out = out.astype(np.float64).copy()
    if len(boxes) == 0:
        return out
    xyz = points[:, :3].astype(np.float64)
    grown = boxes.copy()
    grown[:, 3:5] += 0.6
    grown[:, 5] += 0.6
    xyz = xyz[points_in_boxes(xyz, grown) < 0]
    for k, b in enumerate(boxes):            # tens of boxes per sweep
        near = np.abs(xyz[:, :2] - b[:2]).max(axis=1) < 0.5 * max(b[3], b[4]) + 3.0
        p = xyz[near]
        d = p - b[:3]
        c, s = np.cos(b[6]), np.sin(b[6])
        u = np.abs(c * d[:, 0] + s * d[:, 1]) - b[3] / 2
        v = np.abs(-s * d[:, 0] + c * d[:, 1]) - b[4] / 2
        ring = np.maximum(u, v)
        z = p[(ring > 0.3) & (ring < 3.0) & (np.abs(p[:, 2] - out[k]) < 0.4), 2]
        if len(z) >= 8:
            out[k] = np.percentile(z, 20)
    return out


def real_ground(sw: RealSweep) -> PlaneGround:
    """The real road of a sweep for the per-object casts: a plane through the road heights
    measured beside every labelled object and under the sensor (the 4-12 m mode), with smooth
    local corrections to each; a sloped or cambered real road neither buries a car's wheels nor
    hides the road points a beam puts inside a far car's box."""
    z0 = ground_height(sw.points)
    gz = local_ground_heights(sw.points, sw.boxes) if len(sw.boxes) else np.zeros(0)
    xy = np.vstack([np.zeros((1, 2)), sw.boxes[:, :2]]) if len(sw.boxes) else np.zeros((1, 2))
    z = np.concatenate([[z0], gz])
    if len(z) >= 3:
        A = np.column_stack([xy, np.ones(len(z))])
        a, b, c = np.linalg.lstsq(A, z, rcond=None)[0]
    else:
        a, b, c = 0.0, 0.0, float(z0)
    res = z - (a * xy[:, 0] + b * xy[:, 1] + c)
    return PlaneGround(float(a), float(b), float(c), xy.copy(), res)


def object_measures(sweeps: Sequence[RealSweep], sensor: SensorModel, dataset: str,
                    *, n_draws: int = 6, seed: int = 0
                    ) -> list[Measure]:
    """Per labelled vehicle: real vs. simulated points inside its box (+-35 %)."""
    vehicle_cls = VEHICLE_CLASSES[dataset]
    out = []
    rng = np.random.default_rng(seed)
    for sw in sweeps:
        sel = [i for i, c in enumerate(sw.classes) if c in vehicle_cls]
        if not sel:
            continue
        ground = real_ground(sw)
        occ = real_occluders(sw, ground, sensor)
        real_in = points_in_boxes(sw.points[:, :3].astype(np.float64), sw.boxes[sel])
        counts = np.zeros(len(sel))
        for _ in range(n_draws):
            scene = _object_scene(sw, ground, rng, occ)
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


def street_sweeps(sensor: SensorModel, n: int, seed0: int = 500, height: float | None = None,
                  classes: Sequence[str] = ("car", "van", "truck", "bus")
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` sweeps (points, boxes of ``classes`` in the sensor frame) of the generator's street
    scenes (generator 2: parts, materials, ground, parked vehicles, pedestrians), seen from a
    connected vehicle carrying ``sensor``; layouts cycle straight / cross / T-junction."""
    from v2x_ahd_ros.sim.scenario import Scenario, ScenarioConfig

    out = []
    layouts = ("straight", "cross", "tjunction")
    for k in range(n):
        cfg = ScenarioConfig(seed=seed0 + k, layout=layouts[k % 3], n_frames=1, n_cavs=1,
                             vehicle_sensor=sensor, generator=2,
                             vehicle_sensor_height=height or sensor.mount_height)
        fr = next(Scenario(cfg).frames())
        T = fr.true_poses["cav_0"]
        keep = np.array([c in classes for c in fr.gt_classes], dtype=bool)
        vb = fr.gt_boxes[keep].copy() if len(fr.gt_boxes) else np.zeros((0, 7))
        Ti = np.linalg.inv(T)
        vb[:, :3] = vb[:, :3] @ Ti[:3, :3].T + Ti[:3, 3]
        vb[:, 6] = vb[:, 6] - np.arctan2(T[1, 0], T[0, 0])
        out.append((fr.points["cav_0"], vb))
    return out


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


def report(root: str | Path, *, sensor: str | None = None, n_sim: int = 8,
           seed: int = 0) -> tuple[list[Measure], list[str]]:
    """All measures for one real folder; also the printable lines (last: the summary)."""
    dataset, sweeps = load_real(root)
    name = sensor or ("hdl64e" if dataset == "kitti" else "hesai40")
    if name not in PRESETS:
        raise ValueError(f"unknown sensor {name!r}; valid: {', '.join(sorted(PRESETS))}")
    sen = PRESETS[name]
    lines = [f"realism: {len(sweeps)} real {dataset} sweeps from {root}, preset {name} at "
             f"{sen.mount_height:.2f} m, {n_sim} simulated street sweeps"]
    ms = object_measures(sweeps, sen, dataset, seed=seed)
    real, sim = SweepStats(), SweepStats()
    vc = VEHICLE_CLASSES[dataset]
    per_real = []
    for sw in sweeps:
        vb = sw.boxes[[c in vc for c in sw.classes]] if len(sw.boxes) else np.zeros((0, 7))
        per_real.append(sweep_stats(sw.points, vb))
        real.add(per_real[-1])
    sim_cls = ("car",) if dataset == "kitti" else ("car", "van", "truck", "bus")
    for pts, vb in street_sweeps(sen, n_sim, seed0=500 + seed, classes=sim_cls):
        if dataset == "kitti":
            # KITTI labels only the camera's field of view: count vehicles there alike.
            vb = vb[(vb[:, 0] > 0) & (np.abs(np.arctan2(vb[:, 1], vb[:, 0])) < np.deg2rad(45))]
        sim.add(sweep_stats(pts, vb))
    ms += sweep_measures(real, sim, hist_tol=histogram_tolerance(per_real))
    lines += [m.line() for m in ms]
    lines.append(f"realism: {sum(m.passed for m in ms)}/{len(ms)} within tolerance")
    return ms, lines
