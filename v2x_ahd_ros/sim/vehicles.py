"""Road users built from several box parts, with a material per part, and their sizes.

A vehicle is a set of oriented boxes in its own frame (x forward, y left, z up from the ground
contact): lower body, cabin glass (``Material.GLASS``: most rays pass or drop, and then hit the
interior or the far side), roof, seats, wheels (``TYRE``, small boxes: the cast's cylinders are
vertical), licence plates (``PLATE``) and lamps (``LIGHT``); trucks add a cab, chassis and cargo
box, buses a window band with pillars. Pedestrians (legs, torso, head) and cyclists (wheels,
frame, rider) are built the same way. Every part lies inside the object's box, so a point on a
part is a point in the ground-truth box.

Public entry points:

- :func:`draw_size` -- one (l, w, h) per class from published dataset statistics;
- :func:`object_templates` -- the parts of N objects in their own frames (drawn once per object:
  paint and proportions stay fixed while it moves);
- :func:`place_parts` -- those parts at the objects' current boxes (vectorized, per frame);
- :func:`vehicle_primitives` -- both at once: GT boxes (N, 7) + class names -> scene primitives
  (what the realism report uses to cast real KITTI labels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from v2x_ahd_ros.sim.materials import MATERIALS, Material, draw_object_reflectance

__all__ = ["OBJECT_CLASSES", "SIZE_STATS", "VehicleParts", "draw_size", "object_templates",
           "place_parts", "vehicle_primitives"]

OBJECT_CLASSES = ("car", "van", "truck", "bus", "pedestrian", "cyclist")

# Class size statistics (l, w, h in metres) from published dataset statistics:
# - KITTI object training labels, per-class means as computed for Frustum PointNets
#   (Qi et al., CVPR 2018, ``g_type_mean_size`` in frustum-pointnets/models/model_util.py):
#   Car 3.88/1.63/1.53, Van 5.06/1.90/2.21, Truck 10.14/2.59/3.25, Pedestrian 0.84/0.66/1.76,
#   Cyclist 1.76/0.60/1.74.
# - nuScenes trainval per-class means, as published with detectors' size priors (e.g.
#   autoware.universe's shape estimator ``g_type_mean_size`` and the nuScenes size clusters of
#   Waymo/nuScenes binning code): car 4.63/1.96/1.74, truck 6.94/2.52/2.85, bus 11.19/2.95/3.49,
#   pedestrian 0.73/0.66/1.76.
# Those sources give means only; the standard deviations below are our estimates (a few % of
# the mean for car widths and heights, more for lengths and for trucks), and every draw is
# clipped to the range a real vehicle of that class has (buses up to 13 m, trucks up to 4 m).
# Each object picks one source (KITTI or nuScenes, where both have the class) and then a
# Gaussian around that source's mean, so the mixture covers European and US fleets.
# class -> list of (mean (l, w, h), std (l, w, h)), clip low (l, w, h), clip high (l, w, h)
SIZE_STATS: dict[str, tuple[list[tuple[tuple[float, float, float], tuple[float, float, float]]],
                            tuple[float, float, float], tuple[float, float, float]]] = {
    "car": ([((3.88, 1.63, 1.53), (0.40, 0.10, 0.13)),      # KITTI Car
             ((4.63, 1.96, 1.74), (0.45, 0.12, 0.16))],     # nuScenes car
            (3.2, 1.45, 1.30), (5.6, 2.15, 2.05)),
    "van": ([((5.06, 1.90, 2.21), (0.50, 0.10, 0.22))],     # KITTI Van
            (4.2, 1.70, 1.80), (6.4, 2.20, 2.80)),
    "truck": ([((10.14, 2.59, 3.25), (1.60, 0.12, 0.35)),   # KITTI Truck
               ((6.94, 2.52, 2.85), (1.30, 0.15, 0.40))],   # nuScenes truck
              (5.0, 2.20, 2.40), (12.5, 2.60, 4.00)),
    "bus": ([((11.19, 2.95, 3.49), (1.00, 0.10, 0.20))],    # nuScenes bus (rigid)
            (8.5, 2.45, 2.90), (13.0, 2.95, 4.00)),
    "pedestrian": ([((0.84, 0.66, 1.76), (0.15, 0.08, 0.09)),  # KITTI Pedestrian
                    ((0.73, 0.67, 1.76), (0.15, 0.08, 0.09))],  # nuScenes pedestrian
                   (0.45, 0.45, 1.45), (1.10, 0.85, 2.00)),
    "cyclist": ([((1.76, 0.60, 1.74), (0.12, 0.06, 0.07))],  # KITTI Cyclist (bike + rider)
                (1.50, 0.50, 1.55), (2.00, 0.75, 1.95)),
}

# Part kinds (VehicleParts.part): what each box is, for tests and debugging.
PART_NAMES = ("body", "glass", "roof", "interior", "wheel", "plate", "light", "cab", "cargo",
              "chassis", "pillar", "frame", "torso", "legs", "head")
_P = {n: i for i, n in enumerate(PART_NAMES)}

_PAINT = {Material.CAR_PAINT, Material.METAL}
# Seats and dashboards are dark upholstery and plastics, and are seen through glass twice
# (tinted side windows pass ~50-80 % each way): ~0.3x clothing's reflectance as the sensor sees
# them. Far cars show it: KITTI returns almost nothing above the belt line beyond ~40 m.
_SEATS = 0.3


@dataclass
class VehicleParts:
    """Box primitives of several objects: ``boxes`` (M, 7) x, y, z (centre), l, w, h, yaw;
    ``mat`` (M,) Material ids; ``refl_scale`` (M,) reflectance multiplier (one paint per
    object, ~1 on average); ``owner`` (M,) int64 row of the object's box; ``part`` (M,) index
    into ``PART_NAMES``. In a template (``object_templates``) boxes are in the object frame with
    z measured from the ground contact."""

    boxes: np.ndarray
    mat: np.ndarray
    refl_scale: np.ndarray
    owner: np.ndarray
    part: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)

    def take(self, mask: np.ndarray) -> VehicleParts:
        return VehicleParts(self.boxes[mask], self.mat[mask], self.refl_scale[mask],
                            self.owner[mask], self.part[mask])

    @property
    def refl(self) -> np.ndarray:
        """Normal-incidence reflectance per part (material mean x scale), for casts that take
        one reflectivity per primitive."""
        mean = np.array([MATERIALS[Material(m)].refl_mean for m in range(len(Material))])
        return np.clip(mean[self.mat] * self.refl_scale, 0.0, 1.0)


def draw_size(cls: str, rng: np.random.Generator) -> np.ndarray:
    """(l, w, h) of one object of class ``cls`` drawn from ``SIZE_STATS`` (clipped)."""
    if cls not in SIZE_STATS:
        raise ValueError(f"unknown object class {cls!r}; valid: {', '.join(SIZE_STATS)}")
    sources, lo, hi = SIZE_STATS[cls]
    mean, std = sources[int(rng.integers(len(sources)))]
    return np.clip(rng.normal(mean, std), lo, hi)


class _Builder:
    """Collects the parts of one object (a few dozen objects at most: a Python loop is fine)."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def add(self, part: str, mat: Material, x0: float, x1: float, y0: float, y1: float,
            z0: float, z1: float, scale: float = 1.0) -> None:
        if x1 - x0 <= 1e-3 or y1 - y0 <= 1e-3 or z1 - z0 <= 1e-3:
            return
        self.rows.append([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, x1 - x0, y1 - y0,
                          z1 - z0, 0.0, float(int(mat)), scale, float(_P[part])])

    def mirror_y(self, part: str, mat: Material, x0: float, x1: float, yc: float, w: float,
                 z0: float, z1: float, scale: float = 1.0) -> None:
        for s in (-1.0, 1.0):
            self.add(part, mat, x0, x1, s * yc - w / 2, s * yc + w / 2, z0, z1, scale)


def _ends(b: _Builder, L: float, W: float, z_plate_f: float, z_plate_r: float, z_lamp: float,
          lamp_w: float, lamp_h: float) -> None:
    """Plates and lamps standing 2 cm proud of a body that stops 2 cm inside the box ends."""
    for sgn, zp in ((1.0, z_plate_f), (-1.0, z_plate_r)):
        xo, xi = sgn * L / 2, sgn * (L / 2 - 0.03)
        x0, x1 = min(xo, xi), max(xo, xi)
        b.add("plate", Material.PLATE, x0, x1, -0.26, 0.26, zp - 0.055, zp + 0.055)
        b.mirror_y("light", Material.LIGHT, x0, x1, W / 2 - 0.1 - lamp_w / 2, lamp_w,
                   z_lamp - lamp_h / 2, z_lamp + lamp_h / 2)


def _wheels(b: _Builder, xs: Sequence[float], W: float, r: float, tw: float) -> None:
    for x in xs:
        b.mirror_y("wheel", Material.TYRE, x - r, x + r, W / 2 - tw / 2, tw, 0.0, 2 * r)


def _car(b: _Builder, L: float, W: float, H: float, rng: np.random.Generator, paint: float,
         van: bool) -> None:
    gc = float(rng.uniform(0.14, 0.22))
    r = float(np.clip(0.17 * L / 2.4, 0.29, 0.36))
    fo, ro = float(rng.uniform(0.18, 0.22)) * L, float(rng.uniform(0.18, 0.24)) * L
    _wheels(b, (L / 2 - fo, -L / 2 + ro), W, r, 0.22)
    hb = H * (float(rng.uniform(0.42, 0.48)) if van else float(rng.uniform(0.53, 0.6)))
    Lb, Wb = L / 2 - 0.02, W / 2 - 0.02          # body inset: wheels, plates, lamps stand proud
    b.add("body", Material.CAR_PAINT, -Lb, Lb, -Wb, Wb, gc, hb, paint)
    if van:
        # Cargo van: painted box over most of the length, glazed cab at the front.
        x_split = L / 2 - float(rng.uniform(1.25, 1.5))
        b.add("cargo", Material.CAR_PAINT, -Lb, x_split, -Wb, Wb, hb, H, paint)
        b.add("glass", Material.GLASS, x_split, L / 2 - 0.55, -Wb + 0.05, Wb - 0.05, hb,
              H - 0.12)
        b.add("roof", Material.CAR_PAINT, x_split, L / 2 - 0.75, -Wb + 0.05, Wb - 0.05, H - 0.12,
              H, paint)
        b.add("interior", Material.CLOTHING, x_split + 0.1, L / 2 - 0.8, -Wb + 0.25, Wb - 0.25,
              hb - 0.05, hb + 0.4, _SEATS)
    else:
        cl = L * float(rng.uniform(0.46, 0.54))
        cx = -L * float(rng.uniform(0.0, 0.06))
        b.add("glass", Material.GLASS, cx - cl / 2, cx + cl / 2, -Wb + 0.06, Wb - 0.06, hb,
              H - 0.06)
        b.add("roof", Material.CAR_PAINT, cx - cl / 2 + 0.2, cx + cl / 2 - 0.25, -Wb + 0.12,
              Wb - 0.12, H - 0.06, H, paint)
        b.add("interior", Material.CLOTHING, cx - cl / 2 + 0.25, cx + cl / 2 - 0.3, -Wb + 0.25,
              Wb - 0.25, hb - 0.05, hb + 0.32, _SEATS)
        # Door panels rise above the bonnet to the belt line (the side windows start higher
        # than the bonnet: real side views return paint up to ~0.65 H).
        belt = 0.08 * H      # no extra draw: the scene streams stay as they were
        b.mirror_y("body", Material.CAR_PAINT, cx - cl / 2, cx + cl / 2, Wb - 0.03, 0.06, hb,
                   hb + belt, paint)
    # Under the sills: floor pan, exhaust, tank and suspension (dark, dirty) fill most of the gap
    # between the axles, so rays below the body do not all reach the far side.
    b.add("body", Material.TYRE, -L / 2 + ro, L / 2 - fo, -Wb + 0.15, Wb - 0.15, 0.08, gc)
    # Lamp clusters (head / tail lamps with their reflex reflectors) are 0.4-0.6 m wide and
    # 0.15-0.25 m tall on today's cars: the bright returns of a car's ends.
    _ends(b, L, W, gc + 0.3, hb - 0.25, hb - 0.1, float(rng.uniform(0.4, 0.6)),
          float(rng.uniform(0.15, 0.25)))


def _truck(b: _Builder, L: float, W: float, H: float, rng: np.random.Generator,
           paint: float) -> None:
    # Light trucks (under 7.5 m) run on 16-17.5 inch wheels, heavy ones on 22.5 inch.
    r = float(rng.uniform(0.36, 0.42) if L < 7.5 else rng.uniform(0.47, 0.53))
    lc = float(rng.uniform(1.9, 2.4))                  # cab length
    hc = min(H, float(rng.uniform(2.6, 3.1)))          # cab height
    axles = [L / 2 - 1.25, -L / 2 + 1.6] + ([-L / 2 + 2.95] if L > 8.0 else [])
    _wheels(b, axles, W, r, 0.3)
    Lb, Wb = L / 2 - 0.02, W / 2 - 0.02
    x_cab = L / 2 - lc
    b.add("cab", Material.CAR_PAINT, x_cab, Lb, -Wb, Wb, 0.45, 1.75, paint)
    b.add("glass", Material.GLASS, x_cab + 0.15, Lb - 0.05, -Wb + 0.04, Wb - 0.04, 1.75,
          hc - 0.3)
    b.add("roof", Material.CAR_PAINT, x_cab + 0.1, Lb - 0.1, -Wb + 0.04, Wb - 0.04, hc - 0.3, hc,
          paint)
    b.add("interior", Material.CLOTHING, x_cab + 0.25, Lb - 0.5, -Wb + 0.3, Wb - 0.3, 1.6, 2.05,
          _SEATS)
    cargo_paint = float(np.clip(paint * rng.uniform(0.8, 2.5), 0.2, 4.0))
    # Many trucks carry no box: flatbeds, drop-side and tipper bodies, pickups (most light
    # trucks, fewer heavy ones). Their load bed is a floor with low side boards, open above.
    if rng.random() < (0.6 if L < 7.5 else 0.3):
        z_bed, z_side = 1.05, 1.05 + float(rng.uniform(0.3, 0.6))
        x0, x1 = -Lb, x_cab - 0.2
        b.add("cargo", Material.METAL, x0, x1, -Wb, Wb, z_bed - 0.08, z_bed, cargo_paint)
        b.mirror_y("cargo", Material.METAL, x0, x1, Wb - 0.025, 0.05, z_bed, z_side, cargo_paint)
        b.add("cargo", Material.METAL, x0, x0 + 0.05, -Wb, Wb, z_bed, z_side, cargo_paint)
        b.add("cargo", Material.METAL, x1 - 0.05, x1, -Wb, Wb, z_bed, H - 0.3, cargo_paint)
    else:
        b.add("cargo", Material.METAL, -Lb, x_cab - 0.2, -Wb, Wb, 1.05, H, cargo_paint)
    b.add("chassis", Material.METAL, -Lb + 0.3, x_cab, -Wb + 0.35, Wb - 0.35, 0.55, 1.05)
    # Retro-reflective contour tape along the load bed's sides and rear (required on trucks in
    # the EU (ECE R48) and China (GB 7258)): a 5 cm band standing proud of the body.
    b.mirror_y("light", Material.PLATE, -Lb + 0.1, x_cab - 0.3, Wb + 0.01, 0.02, 1.08, 1.13)
    b.add("light", Material.PLATE, -L / 2, -Lb, -Wb + 0.1, Wb - 0.1, 1.08, 1.13)
    _ends(b, L, W, 0.55, 0.75, 0.9, 0.25, 0.15)


def _bus(b: _Builder, L: float, W: float, H: float, rng: np.random.Generator,
         paint: float) -> None:
    r = float(rng.uniform(0.48, 0.52))
    _wheels(b, (L / 2 - 2.6, -L / 2 + 3.0), W, r, 0.3)
    Lb, Wb = L / 2 - 0.02, W / 2 - 0.02
    z_win, z_roof = float(rng.uniform(1.0, 1.2)), H - float(rng.uniform(0.35, 0.5))
    b.add("body", Material.CAR_PAINT, -Lb, Lb, -Wb, Wb, 0.3, z_win, paint)
    b.add("glass", Material.GLASS, -Lb + 0.02, Lb - 0.02, -Wb + 0.03, Wb - 0.03, z_win, z_roof)
    b.add("roof", Material.METAL, -Lb, Lb, -Wb, Wb, z_roof, H, paint)
    b.add("interior", Material.CLOTHING, -Lb + 1.5, Lb - 1.5, -Wb + 0.35, Wb - 0.35, z_win - 0.2,
          z_win + 0.5, _SEATS)
    n_p = max(2, int(L // 2.6))                       # window pillars
    for x in np.linspace(-Lb + 0.1, Lb - 0.1, n_p):
        b.add("pillar", Material.CAR_PAINT, x - 0.07, x + 0.07, -Wb + 0.01, Wb - 0.01, z_win,
              z_roof, paint)
    _ends(b, L, W, 0.55, 0.9, 0.75, 0.3, 0.2)


def _pedestrian(b: _Builder, L: float, W: float, H: float, rng: np.random.Generator) -> None:
    stride = float(rng.uniform(0.0, 0.35)) * min(L, 0.9)
    hl, ht = 0.47 * H, 0.83 * H
    cloth = float(rng.uniform(0.5, 1.6))
    for x in (stride / 2, -stride / 2):
        b.add("legs", Material.CLOTHING, x - 0.08, x + 0.08, -0.17, 0.17, 0.0, hl, cloth)
    tw = min(W, 0.46) / 2
    b.add("torso", Material.CLOTHING, -0.13, 0.13, -tw, tw, hl, ht, cloth)
    b.add("head", Material.SKIN, -0.1, 0.1, -0.085, 0.085, ht + 0.01, H)


def _cyclist(b: _Builder, L: float, W: float, H: float, rng: np.random.Generator) -> None:
    r = min(0.34, L / 5)
    for x in (L / 2 - r, -L / 2 + r):
        b.add("wheel", Material.TYRE, x - r, x + r, -0.025, 0.025, 0.0, 2 * r)
    b.add("frame", Material.METAL, -L / 2 + r, L / 2 - r, -0.03, 0.03, r, 2 * r + 0.1)
    cloth = float(rng.uniform(0.5, 1.6))
    b.add("legs", Material.CLOTHING, -0.25, 0.1, -0.17, 0.17, 2 * r, 0.56 * H, cloth)
    tw = min(W, 0.46) / 2
    b.add("torso", Material.CLOTHING, -0.2, 0.15, -tw, tw, 0.56 * H, 0.86 * H, cloth)
    b.add("head", Material.SKIN, -0.02, 0.18, -0.09, 0.09, 0.87 * H, H)


def _paint_scale(rng: np.random.Generator) -> float:
    # One paint per vehicle, relative to the material's mean (log-normal: most dark, few white).
    mean = MATERIALS[Material.CAR_PAINT].refl_mean
    refl = draw_object_reflectance(np.array([int(Material.CAR_PAINT)]), rng)[0]
    return float(refl / mean)


def object_templates(dims: np.ndarray, classes: Sequence[str],
                     rng: np.random.Generator) -> VehicleParts:
    """Parts of N objects in their own frames (z from the ground contact); ``owner`` = row.

    ``dims`` (N, 3) l, w, h; ``classes`` one of ``OBJECT_CLASSES`` per row (case-insensitive).
    Proportions and paint are drawn from ``rng`` once per object."""
    dims = np.asarray(dims, dtype=np.float64).reshape(-1, 3)
    if len(classes) != len(dims):
        raise ValueError(f"{len(dims)} boxes but {len(classes)} classes")
    rows: list[np.ndarray] = []
    for i, (d, c) in enumerate(zip(dims, classes, strict=True)):   # a few dozen objects
        cls = str(c).lower()
        L, W, H = (float(v) for v in d)
        if not (L > 0 and W > 0 and H > 0):
            raise ValueError(f"object {i}: sizes must be > 0, got {d.tolist()}")
        b = _Builder()
        if cls in ("car", "van"):
            _car(b, L, W, H, rng, _paint_scale(rng), van=cls == "van")
        elif cls == "truck":
            _truck(b, L, W, H, rng, _paint_scale(rng))
        elif cls == "bus":
            _bus(b, L, W, H, rng, _paint_scale(rng))
        elif cls == "pedestrian":
            _pedestrian(b, L, W, H, rng)
        elif cls == "cyclist":
            _cyclist(b, L, W, H, rng)
        else:
            raise ValueError(f"object {i}: unknown class {c!r}; valid: {', '.join(OBJECT_CLASSES)}")
        a = np.asarray(b.rows, dtype=np.float64)
        # Parts never leave the object's box (small objects: clip the few that would).
        half = np.array([L, W, H]) / 2
        lo = np.maximum(a[:, :3] - a[:, 3:6] / 2, [-half[0], -half[1], 0.0])
        hi = np.minimum(a[:, :3] + a[:, 3:6] / 2, [half[0], half[1], H])
        a[:, :3], a[:, 3:6] = (lo + hi) / 2, np.maximum(hi - lo, 1e-3)
        rows.append(np.column_stack([a, np.full(len(a), i)]))
    if not rows:
        z = np.zeros(0)
        return VehicleParts(np.zeros((0, 7)), z.astype(np.int64), z, z.astype(np.int64),
                            z.astype(np.int64))
    allr = np.vstack(rows)
    return VehicleParts(boxes=allr[:, :7].copy(), mat=allr[:, 7].astype(np.int64),
                        refl_scale=allr[:, 8].copy(), owner=allr[:, 10].astype(np.int64),
                        part=allr[:, 9].astype(np.int64))


def place_parts(tmpl: VehicleParts, boxes: np.ndarray) -> VehicleParts:
    """Parts of ``tmpl`` moved to the objects' boxes (N, 7) (z = box centre): vectorized.

    ``boxes`` row k is the pose of template owner k."""
    boxes = np.asarray(boxes, dtype=np.float64)
    b = boxes[tmpl.owner]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    loc = tmpl.boxes
    out = loc.copy()
    out[:, 0] = b[:, 0] + c * loc[:, 0] - s * loc[:, 1]
    out[:, 1] = b[:, 1] + s * loc[:, 0] + c * loc[:, 1]
    out[:, 2] = b[:, 2] - b[:, 5] / 2 + loc[:, 2]
    out[:, 6] = b[:, 6] + loc[:, 6]
    return VehicleParts(out, tmpl.mat, tmpl.refl_scale, tmpl.owner, tmpl.part)


def vehicle_primitives(boxes: np.ndarray, classes: Sequence[str],
                       rng: np.random.Generator) -> VehicleParts:
    """Scene primitives for ground-truth boxes: (N, 7) x, y, z (box centre), l, w, h, yaw and a
    class per row (``car``, ``van``, ``truck``, ``bus``, ``pedestrian``, ``cyclist``; case does
    not matter, so KITTI's ``Car``/``Van``/``Truck``/``Pedestrian``/``Cyclist`` work as they are).

    Returns :class:`VehicleParts` in the boxes' frame: feed ``boxes``, ``mat``, ``refl_scale``
    and ``owner`` to ``Scene(box_mat=..., box_refl_scale=..., box_owner=...)``; ``owner[k]`` is
    the row of ``boxes`` that part k belongs to, so a hit's owner is the labelled object.
    Raises ValueError for an unknown class, a non-positive size or mismatched lengths."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes must be (N, 7), got {boxes.shape}")
    return place_parts(object_templates(boxes[:, 3:6], classes, rng), boxes)
