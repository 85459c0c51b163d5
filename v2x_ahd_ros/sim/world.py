"""The simulated world: static clutter (buildings, walls, trees, poles) and traffic on the lanes.

Vehicles follow their route at 10 Hz with a simple car-following rule (keep a gap to whatever is
in front, inside the own lane band), slow down in turns and stop at red lights. The rule works
on the whole fleet at once (N x N matrices; N <= a few dozen). Vehicles that leave the map are
respawned at a map edge with a new id; connected vehicles (agents) never leave: they stop at the
end of their route.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from v2x_ahd_ros.sim.roads import RoadNetwork, points_in_rects, rects_overlap
from v2x_ahd_ros.sim.vehicles import draw_size

__all__ = ["CLASSES", "Clutter", "Parked", "Traffic", "add_boundaries", "build_clutter",
           "park_vehicles", "vehicle_boxes"]

# class -> (l range, w range, h range, share, desired speed range m/s)
CLASSES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float], float,
                         tuple[float, float]]] = {
    "car": ((3.8, 5.0), (1.7, 2.0), (1.4, 1.7), 0.70, (8.0, 15.0)),
    "van": ((4.8, 5.9), (1.9, 2.1), (1.9, 2.6), 0.12, (8.0, 13.0)),
    "truck": ((6.5, 10.0), (2.3, 2.55), (2.8, 3.8), 0.10, (6.0, 11.0)),
    "bus": ((10.5, 12.5), (2.5, 2.55), (3.0, 3.4), 0.08, (6.0, 10.0)),
}
CLASS_NAMES = list(CLASSES)

# Reflectivity (intensity before range fall-off) per material.
REFL = {"building": 0.35, "wall": 0.45, "trunk": 0.3, "foliage": 0.5, "pole": 0.65,
        "road": 0.12, "offroad": 0.3}


@dataclass
class Clutter:
    """Static obstacles. Boxes (x, y, z, l, w, h, yaw; z = centre), vertical cylinders
    (cx, cy, r, z0, z1) and spheres (cx, cy, cz, r), each with a reflectivity."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    box_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_kind: list[str] = field(default_factory=list)
    cylinders: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    cyl_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    spheres: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    sph_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_kind: list[str] = field(default_factory=list)    # "trunk" | "pole" | "mast"


def _box_rect(b: np.ndarray) -> np.ndarray:
    return np.array([b[0], b[1], b[3], b[4], b[6]])


def build_clutter(net: RoadNetwork, rng: np.random.Generator, *, density: float = 1.0,
                  sidewalk: float = 3.0) -> Clutter:
    """Buildings and walls behind the sidewalks, trees and street lights along the curbs."""
    half = net.road_half_width
    grown = net.road_rects.copy()
    grown[:, 3] += 2 * sidewalk
    grown[:, 2] += 2 * sidewalk
    boxes, kinds, refl = [], [], []
    cyl, cyl_refl, sph, sph_refl = [], [], [], []
    cyl_kind: list[str] = []
    rects: list[np.ndarray] = []

    def free(rect: np.ndarray) -> bool:
        if rects_overlap(rect, grown).any():
            return False
        return not (rects and rects_overlap(rect, np.asarray(rects)).any())

    arms = net.arm_angles
    start = net.junction_half + sidewalk + 1.0 if net.layout != "straight" else 0.0
    for ang in arms:
        u = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([-u[1], u[0]])
        for side in (-1.0, 1.0):
            d = start + rng.uniform(0.0, 6.0)
            while d < net.arm_length - 5.0:   # a few dozen objects per arm side
                r = rng.uniform()
                front = rng.uniform(8.0, 35.0)
                if r < 0.6 * density:
                    depth = rng.uniform(8.0, 25.0)
                    h = rng.uniform(4.0, 25.0)
                    lat = half + sidewalk + rng.uniform(0.5, 8.0) + depth / 2
                    kind, rf = "building", REFL["building"] * rng.uniform(0.6, 1.5)
                elif r < 0.8 * density:
                    depth, h = rng.uniform(0.2, 0.4), rng.uniform(1.0, 2.6)
                    lat = half + sidewalk + rng.uniform(0.3, 4.0)
                    kind, rf = "wall", REFL["wall"] * rng.uniform(0.6, 1.4)
                else:
                    d += front
                    continue
                c = u * (d + front / 2) + n * side * lat
                box = np.array([c[0], c[1], h / 2, front, depth, h, ang])
                if free(_box_rect(box)):
                    boxes.append(box)
                    kinds.append(kind)
                    refl.append(rf)
                    rects.append(_box_rect(box))
                d += front + rng.uniform(1.0, 12.0)
            # trees on the sidewalk, street lights at the curb
            d = start + rng.uniform(0.0, 8.0)
            while d < net.arm_length - 3.0:
                c = u * d + n * side * (half + rng.uniform(1.2, 2.4))
                if rng.uniform() < 0.7 * density and not points_in_rects(c[None], net.road_rects,
                                                                         0.5)[0]:
                    r_tr, h_tr = rng.uniform(0.12, 0.3), rng.uniform(1.8, 3.5)
                    r_cr = rng.uniform(1.5, 3.5)
                    cyl.append([c[0], c[1], r_tr, 0.0, h_tr + r_cr * 0.5])
                    cyl_refl.append(REFL["trunk"] * rng.uniform(0.7, 1.3))
                    cyl_kind.append("trunk")
                    sph.append([c[0], c[1], h_tr + r_cr, r_cr])
                    sph_refl.append(REFL["foliage"] * rng.uniform(0.7, 1.3))
                d += rng.uniform(7.0, 16.0)
            d = start + rng.uniform(0.0, 20.0)
            while d < net.arm_length:
                c = u * d + n * side * (half + 0.5)
                if not points_in_rects(c[None], net.road_rects, 0.2)[0]:
                    cyl.append([c[0], c[1], rng.uniform(0.08, 0.18), 0.0, rng.uniform(5.0, 9.0)])
                    cyl_refl.append(REFL["pole"] * rng.uniform(0.8, 1.3))
                    cyl_kind.append("pole")
                d += rng.uniform(25.0, 40.0)
    # Buildings at the junction corners block the view across it (the classic V2X case).
    if net.layout != "straight":
        for ang in arms:
            bis = ang + np.deg2rad(45.0)
            for _ in range(2):
                dist = net.junction_half + sidewalk + rng.uniform(8.0, 20.0)
                c = np.array([np.cos(bis), np.sin(bis)]) * dist * np.sqrt(2)
                size = rng.uniform(10.0, 24.0, size=2)
                h = rng.uniform(6.0, 30.0)
                box = np.array([c[0], c[1], h / 2, size[0], size[1], h, ang])
                if rng.uniform() < 0.75 * density and free(_box_rect(box)):
                    boxes.append(box)
                    kinds.append("building")
                    refl.append(REFL["building"] * rng.uniform(0.6, 1.5))
                    rects.append(_box_rect(box))
    return Clutter(
        boxes=np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
        box_refl=np.clip(np.asarray(refl, dtype=np.float64), 0.0, 1.0),
        box_kind=kinds,
        cylinders=np.asarray(cyl, dtype=np.float64).reshape(-1, 5),
        cyl_refl=np.clip(np.asarray(cyl_refl, dtype=np.float64), 0.0, 1.0),
        spheres=np.asarray(sph, dtype=np.float64).reshape(-1, 4),
        sph_refl=np.clip(np.asarray(sph_refl, dtype=np.float64), 0.0, 1.0),
        cyl_kind=cyl_kind,
    )


def add_boundaries(cl: Clutter, net: RoadNetwork, rng: np.random.Generator, *,
                   sidewalk: float = 3.0, density: float = 1.0) -> Clutter:
    """Generator 2: property boundaries right behind the sidewalks -- hedges, garden walls and
    fences in runs of 3-20 m with gaps (driveways, gates, open lots) -- added to ``cl``.

    Real streets are lined with such low vertical structure a few metres from the kerb; it
    hides the road beyond it from a car's LiDAR (KITTI: about half of a sweep's returns are
    ground, where an open street gives two thirds)."""
    half = net.road_half_width
    grown = net.road_rects.copy()
    grown[:, 3] += 2 * sidewalk
    grown[:, 2] += 2 * sidewalk
    start = net.junction_half + sidewalk + 0.5 if net.layout != "straight" else 0.0
    boxes, kinds, refl = [], [], []
    for ang in net.arm_angles:
        u = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([-u[1], u[0]])
        for side in (-1.0, 1.0):
            d = start + rng.uniform(0.0, 4.0)
            while d < net.arm_length - 3.0:       # a few dozen runs per arm side
                run = rng.uniform(3.0, 20.0)
                r = rng.uniform()
                if r < 0.45 * density:            # hedge: dense foliage
                    depth, h, kind, rf = rng.uniform(0.6, 1.4), rng.uniform(0.8, 2.2), \
                        "hedge", REFL["foliage"] * rng.uniform(0.7, 1.3)
                elif r < 0.7 * density:           # garden wall
                    depth, h, kind, rf = rng.uniform(0.2, 0.4), rng.uniform(0.5, 1.8), \
                        "wall", REFL["wall"] * rng.uniform(0.6, 1.4)
                elif r < 0.8 * density:           # fence panel (boarded)
                    depth, h, kind, rf = 0.05, rng.uniform(1.0, 2.0), "fence", \
                        REFL["wall"] * rng.uniform(0.5, 1.2)
                else:
                    d += run
                    continue
                lat = half + sidewalk + rng.uniform(0.05, 1.0) + depth / 2
                c = u * (d + run / 2) + n * side * lat
                box = np.array([c[0], c[1], h / 2, run, depth, h, ang])
                if not rects_overlap(_box_rect(box), grown).any():
                    boxes.append(box)
                    kinds.append(kind)
                    refl.append(rf)
                d += run + rng.uniform(0.5, 6.0)
    if not boxes:
        return cl
    return Clutter(boxes=np.vstack([cl.boxes, np.asarray(boxes)]),
                   box_refl=np.concatenate([cl.box_refl, np.clip(refl, 0.0, 1.0)]),
                   box_kind=[*cl.box_kind, *kinds], cylinders=cl.cylinders,
                   cyl_refl=cl.cyl_refl, spheres=cl.spheres, sph_refl=cl.sph_refl,
                   cyl_kind=cl.cyl_kind)


def _draw_dims(rng: np.random.Generator, cls: str,
               generator: int = 1) -> tuple[np.ndarray, float, float]:
    lr, wr, hr, _, vr = CLASSES[cls]
    if generator >= 2:
        # Sizes from published dataset statistics (sim/vehicles.py); the reflectivity is the
        # paint scale drawn with the parts, so the third value is unused there.
        dims = draw_size(cls, rng)
        return dims, float(rng.uniform(*vr)), 1.0
    dims = np.array([rng.uniform(*lr), rng.uniform(*wr), rng.uniform(*hr)])
    return dims, float(rng.uniform(*vr)), float(rng.uniform(0.15, 0.9))


def vehicle_boxes(xy: np.ndarray, yaw: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """(N,2) centres, (N,) yaw, (N,3) l,w,h -> (N,7) boxes on the ground (z = h / 2)."""
    return np.column_stack([xy, dims[:, 2] / 2, dims, yaw])


class Traffic:
    """All vehicles: route, arc length, speed, size, class, id; stepped at ``dt``."""

    def __init__(self, net: RoadNetwork, rng: np.random.Generator, n_vehicles: int,
                 n_cavs: int, *, dt: float = 0.1, horizon_s: float = 10.0,
                 light_cycle_s: float = 20.0, generator: int = 1) -> None:
        self.net, self.rng, self.dt = net, rng, dt
        self.generator = generator
        self.t = 0.0
        self.light_cycle = light_cycle_s
        self.light_offset = float(rng.uniform(0.0, light_cycle_s))
        self.next_id = 1
        cols: dict[str, list] = {k: [] for k in ("route", "s", "v", "vdes", "dims", "refl",
                                                 "cls", "id", "cav")}
        self._cols = cols
        # Connected vehicles first: cars on an inbound stretch 10-50 m before the junction, so
        # they meet near the centre (within the 70 m communication range); on a straight road
        # within +-35 m of the origin.
        for _ in range(n_cavs):
            for attempt in range(400):
                r = int(rng.integers(len(net.routes)))
                if np.isfinite(net.s_stop[r]):
                    s = float(net.s_stop[r] - rng.uniform(10.0, 50.0))
                else:
                    s = float(net.lengths[r] / 2 + rng.uniform(-35.0, 35.0))
                # Long scenarios: after 200 tries accept a CAV that reaches its route's end
                # (it then waits there) rather than drop it.
                hz = horizon_s if attempt < 200 else 0.0
                if self._try_add(r, s, "car", cav=True, horizon_s=hz):
                    break
            else:
                raise RuntimeError(f"could not place connected vehicle {len(self._cols['s'])}")
        names = CLASS_NAMES
        share = np.array([CLASSES[c][3] for c in names])
        added, tries = 0, 0
        while added < n_vehicles - n_cavs and tries < 50 * n_vehicles:
            tries += 1
            cls = names[int(rng.choice(len(names), p=share / share.sum()))]
            r = int(rng.integers(len(net.routes)))
            s = float(rng.uniform(0.0, net.lengths[r] - 15.0))
            # Nobody starts inside the junction box, where crossing paths could deadlock.
            if net.s_stop[r] - 3.0 < s < net.slow[r, 1] + 3.0:
                continue
            added += int(self._try_add(r, s, cls))
        self._pack()

    # -- state as arrays ---------------------------------------------------------------------
    def _pack(self) -> None:
        c = self._cols
        self.route = np.asarray(c["route"], dtype=np.int64)
        self.s = np.asarray(c["s"], dtype=np.float64)
        self.v = np.asarray(c["v"], dtype=np.float64)
        self.vdes = np.asarray(c["vdes"], dtype=np.float64)
        self.dims = np.asarray(c["dims"], dtype=np.float64).reshape(-1, 3)
        self.refl = np.asarray(c["refl"], dtype=np.float64)
        self.cls = np.asarray(c["cls"], dtype=np.int64)
        self.ids = np.asarray(c["id"], dtype=np.int64)
        self.cav = np.asarray(c["cav"], dtype=bool)
        self.active = np.ones(len(self.s), dtype=bool)

    def _boxes_of(self, route: np.ndarray, s: np.ndarray, dims: np.ndarray) -> np.ndarray:
        xy, yaw = self.net.pose(route, s)
        return vehicle_boxes(xy, yaw, dims)

    def _clear(self, box: np.ndarray, others: np.ndarray) -> bool:
        if len(others) == 0:
            return True
        grown = box.copy()
        grown[3] += 6.0      # keep a gap ahead/behind when spawning
        grown[4] += 0.3
        ob = others[:, [0, 1, 3, 4, 6]]
        return not rects_overlap(grown[[0, 1, 3, 4, 6]], ob).any()

    def _try_add(self, r: int, s: float, cls: str, *, cav: bool = False,
                 horizon_s: float = 0.0) -> bool:
        net, rng, c = self.net, self.rng, self._cols
        dims, vdes, refl = _draw_dims(rng, cls, self.generator)
        if cav and net.lengths[r] - s < vdes * horizon_s + 10.0:
            return False
        if s < 0 or s > net.lengths[r] - 5.0:
            return False
        box = self._boxes_of(np.array([r]), np.array([s]), dims[None])[0]
        if c["route"]:
            others = self._boxes_of(np.asarray(c["route"]), np.asarray(c["s"]),
                                    np.asarray(c["dims"]))
            if not self._clear(box, others):
                return False
        c["route"].append(r)
        c["s"].append(s)
        c["v"].append(vdes * rng.uniform(0.6, 1.0))
        c["vdes"].append(vdes)
        c["dims"].append(dims)
        c["refl"].append(refl)
        c["cls"].append(CLASS_NAMES.index(cls))
        c["id"].append(self.next_id)
        c["cav"].append(cav)
        self.next_id += 1
        return True

    # -- queries ---------------------------------------------------------------------------
    def boxes(self) -> np.ndarray:
        """(N, 7) boxes of all vehicles (inactive ones included; mask with ``active``)."""
        return self._boxes_of(self.route, self.s, self.dims)

    def class_names(self, idx: np.ndarray) -> list[str]:
        return [CLASS_NAMES[int(k)] for k in self.cls[idx]]

    def green(self, arm: np.ndarray) -> np.ndarray:
        """Green per inbound arm: opposite arms share a phase (T-junction: one each)."""
        phase = ((self.t + self.light_offset) % self.light_cycle) / self.light_cycle
        n_groups = 3 if self.net.layout == "tjunction" else 2
        group = arm % n_groups
        slot = phase * n_groups
        active = np.floor(slot)
        in_slot = slot - active
        return (group == active) & (in_slot < 0.85)

    # -- dynamics --------------------------------------------------------------------------
    def step(self) -> None:
        net, dt = self.net, self.dt
        xy, yaw = net.pose(self.route, self.s)
        L, W = self.dims[:, 0], self.dims[:, 1]
        c, s = np.cos(yaw), np.sin(yaw)
        rel = xy[None, :, :] - xy[:, None, :]                      # rel[i, j] = j - i
        lon = rel[..., 0] * c[:, None] + rel[..., 1] * s[:, None]
        lat = -rel[..., 0] * s[:, None] + rel[..., 1] * c[:, None]
        dyaw = yaw[None, :] - yaw[:, None]
        lon_ext = 0.5 * (L[None] * np.abs(np.cos(dyaw)) + W[None] * np.abs(np.sin(dyaw)))
        lat_ext = 0.5 * (L[None] * np.abs(np.sin(dyaw)) + W[None] * np.abs(np.cos(dyaw)))
        gap = lon - L[:, None] / 2 - lon_ext                       # bumper-to-bumper gap
        ahead = (lon > 0) & (np.abs(lat) < W[:, None] / 2 + lat_ext + 0.4)
        ahead &= self.active[None, :] & self.active[:, None]
        np.fill_diagonal(ahead, False)
        # Two vehicles that each see the other ahead (crossing paths) would wait forever: the one
        # already standing in the other's path goes on (it clears that path), the other waits.
        mutual = ahead & ahead.T
        ahead &= ~(mutual & (np.abs(lat.T) < np.abs(lat)))
        v_safe = np.where(ahead, np.maximum(gap - 2.0, 0.0) / 1.2, np.inf).min(axis=1)
        # Red light: stop the front bumper 1 m before the stop line, if it can still stop.
        to_stop = net.s_stop[self.route] - (self.s + L / 2)
        red = ~self.green(net.arm_in[self.route]) & np.isfinite(to_stop)
        red &= to_stop > np.minimum(self.v, 12.0) * 0.6
        v_light = np.where(red, np.maximum(to_stop - 1.0, 0.0) / 1.0, np.inf)
        sl = net.slow[self.route]
        in_slow = (self.s >= sl[:, 0]) & (self.s <= sl[:, 1])
        v_turn = np.where(in_slow, sl[:, 2], np.inf)
        v = np.maximum(np.minimum.reduce([self.v + 2.5 * dt, self.vdes, v_safe, v_light, v_turn]),
                       0.0)
        self.v = self._guard(v)
        self.s = self.s + self.v * dt
        self.t += dt
        self._respawn()

    def _guard(self, v: np.ndarray) -> np.ndarray:
        """Stop every vehicle whose next box would touch another vehicle (boxes never overlap).

        A vehicle may move into free space only; where two moving vehicles would meet, the lower
        index moves first. Each pass stops at least one vehicle, so this ends in <= N passes."""
        act = self.active
        cur = self.boxes()[:, [0, 1, 3, 4, 6]]
        cur[:, 2] += 0.6
        cur[:, 3] += 0.2
        n = len(v)
        idx = np.arange(n)
        pair = act[:, None] & act[None, :] & (idx[:, None] != idx[None, :])
        for _ in range(n):
            moving = v > 0
            if not moving.any():
                break
            new = self._boxes_of(self.route, self.s + v * self.dt, self.dims)[:, [0, 1, 3, 4, 6]]
            new[:, 2] += 0.6
            new[:, 3] += 0.2
            hit_cur = rects_overlap(new, cur) & pair            # i's next box vs j's box now
            hit_new = rects_overlap(new, new) & pair
            prio = moving[None, :] & (idx[None, :] < idx[:, None])
            stop = moving & ((hit_cur & ~moving[None, :]) | (hit_new & prio)).any(axis=1)
            if not stop.any():
                # remaining conflicts involve only moving vehicles entering each other's current
                # place: let the lower index go, stop the rest of each conflicting pair
                stop = moving & (hit_cur & prio).any(axis=1)
                if not stop.any():
                    break
            v = np.where(stop, 0.0, v)
        return v

    def _respawn(self) -> None:
        net, rng = self.net, self.rng
        end = self.s >= net.lengths[self.route] - 0.5
        self.s[end & self.cav] = net.lengths[self.route][end & self.cav] - 0.5
        self.v[end & self.cav] = 0.0
        gone = np.flatnonzero((end | ~self.active) & ~self.cav)
        if len(gone) == 0:
            return
        boxes = self.boxes()
        for i in gone:   # a few vehicles per step at most
            r = int(rng.integers(len(net.routes)))
            box = self._boxes_of(np.array([r]), np.array([0.0]), self.dims[i][None])[0]
            others = boxes[self.active & (np.arange(len(boxes)) != i)]
            if self._clear(box, others):
                self.route[i], self.s[i] = r, 0.0
                self.v[i] = self.vdes[i] * 0.8
                self.ids[i] = self.next_id
                self.next_id += 1
                self.active[i] = True
                boxes[i] = box
            else:
                self.active[i] = False


@dataclass
class Parked:
    """Parked vehicles (static): boxes (P, 7) with z = h / 2 over flat ground, class names."""

    boxes: np.ndarray
    classes: list[str]


def park_vehicles(net: RoadNetwork, rng: np.random.Generator, *, reach: float = 85.0,
                  occupancy: tuple[float, float] = (0.2, 0.65)) -> Parked:
    """Fill the parking strips (``net.parking`` wide) along the kerbs of every arm, from the
    junction corner out to ``reach`` m: parallel parking, or echelon parking at 20-70 degrees
    where the strip is deep enough. Each kerb side draws its own style and occupancy. Boxes
    never touch the driven lanes nor each other."""
    if net.parking <= 0:
        return Parked(np.zeros((0, 7)), [])
    lh, half = net.lanes_half, net.road_half_width
    lanes = net.road_rects[:, [0, 1, 2, 3, 4]].copy()
    lanes[:, 3] = np.minimum(lanes[:, 3], 2 * lh + 0.6)     # the driven lanes, plus margin
    start = net.junction_half + half + 2.0 if net.layout != "straight" else -reach
    arms = net.arm_angles if net.layout != "straight" else net.arm_angles[:1]
    boxes: list[np.ndarray] = []
    classes: list[str] = []
    for ang in arms:                        # a few arms x two kerbs, a few dozen cars each
        u = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([-u[1], u[0]])
        for side in (-1.0, 1.0):
            angled = net.parking >= 4.5 and rng.uniform() < 0.7
            theta = np.deg2rad(rng.uniform(20.0, 70.0)) if angled else 0.0
            occ = rng.uniform(*occupancy)
            d = start + rng.uniform(0.0, 4.0)
            while d < reach:
                cls = "van" if rng.uniform() < 0.15 else "car"
                dims = draw_size(cls, rng)
                L, W = dims[0], dims[1]
                if angled:
                    step = (W + rng.uniform(0.5, 0.9)) / np.sin(theta)
                    depth = L * np.sin(theta) + W * np.cos(theta)
                    # Front towards the traffic direction of the kerb side's lane.
                    yaw = ang + side * theta + (np.pi if side < 0 else 0.0)
                else:
                    step = L + rng.uniform(0.8, 2.5)
                    depth = W
                    yaw = ang + (0.0 if side < 0 else np.pi) + rng.normal(0.0, 0.03)
                if depth > net.parking - 0.3:
                    d += step
                    continue
                if rng.uniform() < occ:
                    lat = half - 0.25 - depth / 2
                    c = u * (d + step / 2) + n * side * lat
                    box = np.array([c[0], c[1], dims[2] / 2, L, W, dims[2], yaw])
                    rect = box[[0, 1, 3, 4, 6]]
                    free = not rects_overlap(rect, lanes).any()
                    if free and boxes:
                        others = np.asarray(boxes)[:, [0, 1, 3, 4, 6]]
                        free = not rects_overlap(rect, others).any()
                    if free:
                        boxes.append(box)
                        classes.append(cls)
                d += step
    return Parked(np.asarray(boxes, dtype=np.float64).reshape(-1, 7), classes)
