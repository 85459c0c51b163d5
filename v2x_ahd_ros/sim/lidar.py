"""Spinning LiDAR ray casting against a scene of simple primitives and a ground height field.

Rays are a (beam x azimuth) grid (beams from the sensor's elevation table, each with its azimuth
offset). For every primitive (oriented box, vertical cylinder, sphere) the rays that can possibly
hit it are found from its angular footprint seen from the sensor (a window of azimuth columns x
elevation rows; beams that fire at an azimuth offset get the window shifted by their offset),
and all (ray, primitive) candidate pairs of a sweep are intersected in one batch per primitive
type. The nearest hit per ray wins (ground included), so occlusion is exact: a ray
stops at its first surface, except where a material lets it pass (glass, foliage: ``pass_prob``
per ray and surface; the ray then goes on to the next surface).

Scene model (all new fields optional; the defaults reproduce the legacy behaviour):
- ``box_mat / cyl_mat / sph_mat``: a :class:`~v2x_ahd_ros.sim.materials.Material` per primitive
  (-1 = legacy: the ``*_refl`` value is the reflectance and nothing passes through); with a
  material the normal-incidence reflectance is ``MATERIALS[m].refl_mean * *_refl_scale``.
- ``box_owner / cyl_owner / sph_owner``: the object (GT row) a primitive belongs to, -1 static; a
  multi-part vehicle is several boxes with one owner. ``Sweep.owner`` reports it per point
  (without owners: the box index for boxes, as ``Sweep.hit``).
- Wheels are small boxes (material TYRE): the cast has no horizontal cylinders; a box of the
  wheel's diameter x width is within a few centimetres of a wheel at LiDAR resolution.
- ``ground``: a :class:`Ground`-like object with ``height(xy) -> (N,)`` and ``material(xy) ->
  (N,) int`` (and optionally ``normal(xy) -> (N,3)``); None = the plane z = 0 with
  ``ground_refl``. Rays are intersected with the height field by secant steps on
  ``f(t) = o_z + d_z t - height(o_xy + d_xy t)`` from the flat-plane guess (slopes and crowns are
  gentle; kerbs are boxes). Normals come from finite differences where ``normal`` is absent.

Sensor effects are the sensor model's (sim/sensors.py): legacy presets keep today's constant noise,
uniform dropout and linear intensity fall-off bit for bit; datasheet presets use range-growing
noise, signal-based drop, calibrated intensity with an offset (zero-intensity returns) and
quantized range / intensity.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Protocol

import numpy as np

from v2x_ahd_ros.sim.materials import MAX_REFL, Material, props_array
from v2x_ahd_ros.sim.sensors import DEFAULT_RSU_SENSOR, DEFAULT_VEHICLE_SENSOR, PRESETS, SensorModel

__all__ = ["DEFAULT_RSU_SENSOR", "DEFAULT_VEHICLE_SENSOR", "GROUND", "NONE", "PRESETS", "Ground",
           "Scene", "SensorModel", "Sweep", "cast"]

GROUND = -2
NONE = -1

_REFL_MEAN = props_array("refl_mean")
_TEXTURE = props_array("texture_std")
_INC_EXP = props_array("incidence_exp")
_PASS = props_array("pass_prob")
_DROP = props_array("drop_prob")
_DET_EXP = props_array("detect_exp")


class Ground(Protocol):
    def height(self, xy: np.ndarray) -> np.ndarray: ...

    def material(self, xy: np.ndarray) -> np.ndarray: ...


@lru_cache(maxsize=32)
def _directions(sensor: SensorModel) -> np.ndarray:
    """(n_beams * n_azimuth, 3) unit ray directions in the sensor frame, beam-major."""
    el = sensor.elevations()[:, None]
    az = sensor.azimuths()[None, :]
    if sensor.elevation_table is not None:
        az = az + sensor.beam_azimuth_offsets()[:, None]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                     np.sin(el)), axis=-1)
    d = d.reshape(-1, 3)
    d.setflags(write=False)
    return d


@lru_cache(maxsize=32)
def _fire_times(sensor: SensorModel) -> np.ndarray:
    """(n_rays,) firing time within the sweep: clockwise from the rear (azimuth +180 deg)."""
    az = sensor.azimuths()[None, :] + sensor.beam_azimuth_offsets()[:, None]
    frac = np.mod(np.pi - az, 2 * np.pi) / (2 * np.pi)
    t = (frac / sensor.rotation_hz).reshape(-1)
    t.setflags(write=False)
    return t


@dataclass
class Scene:
    """Primitives in the map frame; the ground is ``ground`` or the plane z = 0.

    ``ground_refl(xy) -> (N,)`` gives the reflectivity of flat-ground hits (road vs. off-road)."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # x,y,z,l,w,h,yaw
    box_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cylinders: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # cx,cy,r,z0,z1
    cyl_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    spheres: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # cx,cy,cz,r
    sph_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sph_hit_prob: float = 0.6         # legacy foliage: a ray passes a crown with 1 - p
    ground_refl: Callable[[np.ndarray], np.ndarray] | None = None
    box_mat: np.ndarray | None = None
    cyl_mat: np.ndarray | None = None
    sph_mat: np.ndarray | None = None
    box_refl_scale: np.ndarray | None = None
    cyl_refl_scale: np.ndarray | None = None
    sph_refl_scale: np.ndarray | None = None
    box_owner: np.ndarray | None = None
    cyl_owner: np.ndarray | None = None
    sph_owner: np.ndarray | None = None
    ground: Ground | None = None

    @property
    def n_prims(self) -> int:
        return len(self.boxes) + len(self.cylinders) + len(self.spheres)

    def _per_prim(self, name: str, n: int, fill: float, dtype: type) -> np.ndarray:
        v = getattr(self, name)
        if v is None:
            return np.full(n, fill, dtype=dtype)
        v = np.asarray(v, dtype=dtype).reshape(-1)
        if len(v) != n:
            raise ValueError(f"scene: {name} has {len(v)} entries for {n} primitives")
        return v

    def prim_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per primitive (boxes, cylinders, spheres concatenated): material (-1 legacy),
        reflectance at normal incidence, owner, legacy-refl flag."""
        nb, nc, ns = len(self.boxes), len(self.cylinders), len(self.spheres)
        mats, refl, own = [], [], []
        for pre, n, r in (("box", nb, self.box_refl), ("cyl", nc, self.cyl_refl),
                          ("sph", ns, self.sph_refl)):
            m = self._per_prim(f"{pre}_mat", n, -1, np.int64)
            if m.size and (m.max() >= len(Material) or m.min() < -1):
                raise ValueError(f"scene: {pre}_mat has unknown material ids")
            sc = self._per_prim(f"{pre}_refl_scale", n, 1.0, np.float64)
            base = np.asarray(r, dtype=np.float64).reshape(-1)
            if len(base) != n:
                base = np.zeros(n) if len(base) == 0 else base
                if len(base) != n:
                    raise ValueError(f"scene: {pre}_refl has {len(base)} entries for {n}")
            mats.append(m)
            refl.append(np.where(m >= 0, _REFL_MEAN[np.maximum(m, 0)] * sc, base))
            own.append(self._per_prim(f"{pre}_owner", n, -1, np.int64))
        m = np.concatenate(mats)
        return m, np.concatenate(refl), np.concatenate(own), m < 0


@dataclass
class Sweep:
    points: np.ndarray        # (N, 4) float32, sensor frame
    hit: np.ndarray           # (N,) int64: index into scene.boxes, NONE for other surfaces
    owner: np.ndarray | None = None     # (N,) int64: object of the primitive hit, -1 static
    material: np.ndarray | None = None  # (N,) int64: Material (-1: legacy primitive/ground)
    time: np.ndarray | None = None      # (N,) float32 s since the sweep's start
    ring: np.ndarray | None = None      # (N,) int64 beam index (0 = lowest)
    ground: np.ndarray | None = None    # (N,) bool: return from the ground


def _windows(sensor: SensorModel, origin: np.ndarray, yaw: float, cxy: np.ndarray,
             rad: np.ndarray, z0: np.ndarray, z1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (ray, primitive) pairs from each primitive's bounding cylinder footprint
    (the elevation window covers every laser's origin height, ``sensor.beam_z()``)."""
    k = len(cxy)
    if k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n_az = sensor.n_azimuth
    res = np.deg2rad(sensor.azimuth_res_deg)
    rel = cxy - origin[None, :2]
    d = np.hypot(rel[:, 0], rel[:, 1])
    inside = d <= rad + 0.05
    az = np.arctan2(rel[:, 1], rel[:, 0]) - yaw
    half = np.where(inside, np.pi, np.arcsin(np.clip(rad / np.maximum(d, 1e-9), 0, 1)))
    ncol = np.minimum(np.ceil(2 * half / res).astype(np.int64) + 3, n_az)
    el = sensor.elevations()
    dmin, dmax = np.maximum(d - rad, 0.05), d + rad
    lo = np.minimum(np.arctan2(z0 - origin[2], dmin), np.arctan2(z0 - origin[2], dmax))
    hi = np.maximum(np.arctan2(z1 - origin[2], dmin), np.arctan2(z1 - origin[2], dmax))
    bz = sensor.beam_z()
    if bz.any():     # lasers above the frame origin see a primitive lower
        zlo, zhi = origin[2] + bz.min(), origin[2] + bz.max()
        lo = np.minimum(lo, np.minimum(np.arctan2(z0 - zhi, dmin), np.arctan2(z0 - zhi, dmax)))
        hi = np.maximum(hi, np.maximum(np.arctan2(z1 - zlo, dmin), np.arctan2(z1 - zlo, dmax)))
    lo = np.where(inside, -np.pi, lo)
    hi = np.where(inside, np.pi, hi)
    if sensor.elevation_table is None:
        step = (el[-1] - el[0]) / max(len(el) - 1, 1)
        b0 = np.searchsorted(el, lo - step)
        b1 = np.searchsorted(el, hi + step)
    else:   # non-uniform table: one beam of margin on each side
        b0 = np.maximum(np.searchsorted(el, lo) - 1, 0)
        b1 = np.minimum(np.searchsorted(el, hi, side="right") + 1, len(el))
    far = d - rad > sensor.max_range
    rays, prims = [], []
    # Beams with an azimuth offset fire ahead of / behind their column: each group of beams
    # sharing an offset gets the primitive's column window shifted by that offset (rather than
    # every beam scanning a window widened by the largest offset).
    for off, beams in _beam_groups(sensor):
        j0 = np.floor((az - off - half + np.pi) / res).astype(np.int64) - 1
        g0 = np.searchsorted(beams, b0)
        nb = np.maximum(np.searchsorted(beams, b1) - g0, 0)
        nb[far] = 0
        cnt = ncol * nb
        total = int(cnt.sum())
        if total == 0:
            continue
        prim = np.repeat(np.arange(k), cnt)
        q = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        col = (j0[prim] + q // nb[prim]) % n_az
        beam = beams[g0[prim] + q % nb[prim]]
        rays.append(beam * n_az + col)
        prims.append(prim)
    if not rays:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(rays) == 1:
        return rays[0], prims[0]
    return np.concatenate(rays), np.concatenate(prims)


@lru_cache(maxsize=32)
def _beam_groups(sensor: SensorModel) -> tuple[tuple[float, np.ndarray], ...]:
    """(azimuth offset in rad, ring indices ascending) per distinct beam offset."""
    offs = sensor.beam_azimuth_offsets()
    out = []
    for off in np.unique(offs):
        beams = np.flatnonzero(offs == off).astype(np.int64)
        beams.setflags(write=False)
        out.append((float(off), beams))
    return tuple(out)


def _box_local(o: np.ndarray, d: np.ndarray, b: np.ndarray
               ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    ox, oy, oz = o[0] - b[:, 0], o[1] - b[:, 1], o[2] - b[:, 2]
    lox, loy = c * ox + s * oy, -s * ox + c * oy
    ldx, ldy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return [lox, loy, oz], [ldx, ldy, d[:, 2]], [b[:, 3], b[:, 4], b[:, 5]]


def _hit_boxes(o: np.ndarray, dirs: np.ndarray, ray: np.ndarray, prim: np.ndarray,
               boxes: np.ndarray, exit_: bool = False
               ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Slab test in each box's frame; entry distance per pair (inf = miss); with ``exit_``
    also the exit distance."""
    los, lds, hs = _box_local(o, dirs[ray], boxes[prim])
    with np.errstate(divide="ignore", invalid="ignore"):
        tmin = np.full(len(ray), -np.inf)
        tmax = np.full(len(ray), np.inf)
        for lo_, ld, h in zip(los, lds, hs, strict=True):
            inv = 1.0 / ld
            t1 = (-h / 2 - lo_) * inv
            t2 = (h / 2 - lo_) * inv
            tmin = np.maximum(tmin, np.minimum(t1, t2))
            tmax = np.minimum(tmax, np.maximum(t1, t2))
        ok = (tmax >= tmin) & (tmin > 1e-6)
    if exit_:
        return np.where(ok, tmin, np.inf), np.where(ok, tmax, np.inf)
    return np.where(ok, tmin, np.inf)


def _box_cos(o: np.ndarray, d: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|cos(incidence)| on the face a ray enters (the slab with the latest entry)."""
    los, lds, hs = _box_local(o, d, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        ent = np.stack([np.minimum((-h / 2 - lo_) / ld, (h / 2 - lo_) / ld)
                        for lo_, ld, h in zip(los, lds, hs, strict=True)], axis=1)
    ent = np.nan_to_num(ent, nan=-np.inf)
    axis = np.argmax(ent, axis=1)
    return np.abs(np.stack(lds, axis=1)[np.arange(len(d)), axis])


def _hit_cylinders(o: np.ndarray, dirs: np.ndarray, ray: np.ndarray, prim: np.ndarray,
                   cyl: np.ndarray) -> np.ndarray:
    t_side, t_cap = _cyl_parts(o, dirs[ray], cyl[prim])
    return np.minimum(t_side, t_cap)


def _cyl_parts(o: np.ndarray, d: np.ndarray, cy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ox, oy = o[0] - cy[:, 0], o[1] - cy[:, 1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    bq = 2 * (ox * d[:, 0] + oy * d[:, 1])
    cq = ox ** 2 + oy ** 2 - cy[:, 2] ** 2
    disc = bq ** 2 - 4 * a * cq
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-bq - np.sqrt(disc)) / (2 * a)
        z = o[2] + t_side * d[:, 2]
        side = (disc >= 0) & (t_side > 1e-6) & (z >= cy[:, 3]) & (z <= cy[:, 4])
        t_cap = (cy[:, 4] - o[2]) / d[:, 2]
        px, py = ox + t_cap * d[:, 0], oy + t_cap * d[:, 1]
        cap = (o[2] > cy[:, 4]) & (d[:, 2] < 0) & (px ** 2 + py ** 2 <= cy[:, 2] ** 2)
    return np.where(side, t_side, np.inf), np.where(cap, t_cap, np.inf)


def _cyl_cos(o: np.ndarray, d: np.ndarray, cy: np.ndarray, t: np.ndarray) -> np.ndarray:
    t_side, t_cap = _cyl_parts(o, d, cy)
    px = o[0] + t * d[:, 0] - cy[:, 0]
    py = o[1] + t * d[:, 1] - cy[:, 1]
    rn = np.maximum(np.hypot(px, py), 1e-9)
    side_cos = np.abs(px * d[:, 0] + py * d[:, 1]) / rn
    return np.where(t_cap < t_side, np.abs(d[:, 2]), side_cos)


def _hit_spheres(o: np.ndarray, dirs: np.ndarray, ray: np.ndarray, prim: np.ndarray,
                 sph: np.ndarray) -> np.ndarray:
    sp = sph[prim]
    d = dirs[ray]
    oc = np.stack([o[0] - sp[:, 0], o[1] - sp[:, 1], o[2] - sp[:, 2]], axis=1)
    b = (oc * d).sum(1)
    c = (oc ** 2).sum(1) - sp[:, 3] ** 2
    disc = b ** 2 - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


def _hit_heightfield(o: np.ndarray, dirs: np.ndarray, ground: Ground, t_max: float,
                     ray_dz: np.ndarray | None = None) -> np.ndarray:
    """Distance to the height field along each ray (inf = none within ``t_max``); ``ray_dz``:
    per ray, its laser's origin height above ``o``."""
    out = np.full(len(dirs), np.inf)
    cand = np.flatnonzero(dirs[:, 2] < -1e-4)
    if len(cand) == 0:
        return out
    d = dirs[cand]
    dz = d[:, 2]
    h0 = float(np.asarray(ground.height(o[None, :2]), dtype=np.float64).reshape(-1)[0])
    cap = 2.0 * t_max
    oz = o[2] if ray_dz is None else o[2] + ray_dz[cand]

    def f(t: np.ndarray) -> np.ndarray:
        xy = o[None, :2] + d[:, :2] * t[:, None]
        return oz + dz * t - np.asarray(ground.height(xy), dtype=np.float64).reshape(-1)

    ta = np.clip((oz - h0) / -dz, 0.0, cap)
    fa = f(ta)
    tb = np.clip(ta - fa / dz, 0.0, cap)          # one fixed-point step (ignores the slope)
    fb = f(tb)
    for _ in range(4):                            # secant steps: gentle slopes converge fast
        den = fb - fa
        safe = np.abs(den) > 1e-12
        tc = np.where(safe, tb - fb * (tb - ta) / np.where(safe, den, 1.0), tb)
        tc = np.clip(tc, 0.0, cap)
        ta, fa = tb, fb
        tb, fb = tc, f(tc)
    ok = (np.abs(fb) < 0.02) & (tb > 1e-3) & (tb < cap)
    out[cand[ok]] = tb[ok]
    return out


def _ground_cos(ground: Ground, xy: np.ndarray, d: np.ndarray) -> np.ndarray:
    if hasattr(ground, "normal"):
        n = np.asarray(ground.normal(xy), dtype=np.float64).reshape(-1, 3)
    else:
        e = 0.1
        ex, ey = np.array([e, 0.0]), np.array([0.0, e])
        gx = (ground.height(xy + ex) - ground.height(xy - ex)) / (2 * e)
        gy = (ground.height(xy + ey) - ground.height(xy - ey)) / (2 * e)
        n = np.column_stack([-gx, -gy, np.ones(len(xy))])
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return np.abs((n * d).sum(1))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def cast(sensor: SensorModel, T_map_sensor: np.ndarray, scene: Scene, rng: np.random.Generator,
         *, exclude_boxes: np.ndarray | None = None,
         exclude_cylinders: np.ndarray | None = None,
         motion: tuple[float, float, float] | None = None) -> Sweep:
    """One sweep of ``sensor`` at pose ``T_map_sensor`` (rotation about z only) into ``scene``.

    ``exclude_*``: indices of primitives the sensor cannot see (its own vehicle or mast).
    Returns points (N, 4) float32 in the sensor frame and, per point, the box index it hit, the
    owner, material, firing time, ring and a ground flag.

    ``motion = (vx, vy, yaw_rate)`` (m/s, rad/s, in the sensor frame): the sensor moves during
    the sweep. ``T_map_sensor`` is its pose at mid-sweep (when it faces forward); a point fired
    at time t is reported in the frame the sensor had at t, as a real driver does before any
    de-skew (the rays themselves are cast from the mid-sweep pose: an approximation within
    v * 0.05 s of the exact origin).
    """
    T = np.asarray(T_map_sensor, dtype=np.float64)
    o = T[:3, 3]
    yaw = float(np.arctan2(T[1, 0], T[0, 0]))
    d_s = _directions(sensor)
    cz, sz = np.cos(yaw), np.sin(yaw)
    dirs = np.empty_like(d_s)
    dirs[:, 0] = cz * d_s[:, 0] - sz * d_s[:, 1]
    dirs[:, 1] = sz * d_s[:, 0] + cz * d_s[:, 1]
    dirs[:, 2] = d_s[:, 2]
    n = len(dirs)
    bz = sensor.beam_z()
    # Per-laser origins (lasers above the frame origin): every ray's origin height, used
    # wherever a ray meets a surface; None keeps the single-origin path (legacy, bit for bit).
    ray_dz = np.repeat(bz, sensor.n_azimuth) if bz.any() else None

    def org(r: np.ndarray) -> np.ndarray | tuple:
        """The origin of rays ``r``: ``o`` or (x, y, z per ray)."""
        return o if ray_dz is None else (o[0], o[1], o[2] + ray_dz[r])

    if scene.ground is None:
        oz = o[2] if ray_dz is None else o[2] + ray_dz
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = np.where(dirs[:, 2] < 0, -oz / dirs[:, 2], np.inf)
    else:
        t_ground = _hit_heightfield(o, dirs, scene.ground, sensor.max_range, ray_dz)
    best = t_ground.copy()
    owner = np.where(np.isfinite(t_ground), GROUND, NONE).astype(np.int64)

    mats, prim_refl, prim_owner, _ = scene.prim_arrays()
    nb, nc = len(scene.boxes), len(scene.cylinders)

    def passes(t: np.ndarray, gid: np.ndarray) -> np.ndarray:
        """Glass/foliage primitives with a material let some rays through (drawn per pair)."""
        m = mats[gid]
        pp = np.where(m >= 0, _PASS[np.maximum(m, 0)], 0.0)
        if not (pp > 0).any():
            return t
        return np.where(rng.random(len(t)) < pp, np.inf, t)

    rays, ts, gids = [], [], []
    if nb:
        bx = scene.boxes
        rad = 0.5 * np.hypot(bx[:, 3], bx[:, 4])
        r, p = _windows(sensor, o, yaw, bx[:, :2], rad, bx[:, 2] - bx[:, 5] / 2,
                        bx[:, 2] + bx[:, 5] / 2)
        if exclude_boxes is not None and len(exclude_boxes):
            keep = ~np.isin(p, exclude_boxes)
            r, p = r[keep], p[keep]
        rays.append(r)
        gl = mats[p] == int(Material.GLASS)
        if gl.any():
            # A glazed cabin is crossed through two panes: a ray that passes the first may
            # still return from (or drop at) the far one when it leaves through a side (a
            # window, not the box's floor on the body or its top under the roof).
            t_in, t_out = _hit_boxes(org(r), dirs, r, p, bx, exit_=True)
            t = passes(t_in, p)
            far = np.flatnonzero(gl & ~np.isfinite(t) & np.isfinite(t_in))
            oz = o[2] if ray_dz is None else o[2] + ray_dz[r[far]]
            zx = oz + dirs[r[far], 2] * t_out[far] - bx[p[far], 2]
            side = np.abs(zx) < bx[p[far], 5] / 2 - 0.01
            stop = side & (rng.random(len(far)) >= _PASS[int(Material.GLASS)])
            t[far[stop]] = t_out[far[stop]]
            ts.append(t)
        else:
            ts.append(passes(_hit_boxes(org(r), dirs, r, p, bx), p))
        gids.append(p)
    if nc:
        cy = scene.cylinders
        r, p = _windows(sensor, o, yaw, cy[:, :2], cy[:, 2], cy[:, 3], cy[:, 4])
        if exclude_cylinders is not None and len(exclude_cylinders):
            keep = ~np.isin(p, exclude_cylinders)
            r, p = r[keep], p[keep]
        rays.append(r)
        ts.append(passes(_hit_cylinders(org(r), dirs, r, p, cy), p + nb))
        gids.append(p + nb)
    if len(scene.spheres):
        sp = scene.spheres
        r, p = _windows(sensor, o, yaw, sp[:, :2], sp[:, 3], sp[:, 2] - sp[:, 3],
                        sp[:, 2] + sp[:, 3])
        t = _hit_spheres(org(r), dirs, r, p, sp)
        # Foliage is porous: some rays pass through a crown (legacy: sph_hit_prob).
        m = mats[p + nb + nc]
        u = rng.random(len(t))
        keep = np.where(m < 0, u < scene.sph_hit_prob, u >= _PASS[np.maximum(m, 0)])
        t = np.where(keep, t, np.inf)
        rays.append(r)
        ts.append(t)
        gids.append(p + nb + nc)
    if rays:
        ray = np.concatenate(rays)
        t = np.concatenate(ts)
        gid = np.concatenate(gids)
        fin = np.isfinite(t)
        ray, t, gid = ray[fin], t[fin], gid[fin]
        np.minimum.at(best, ray, t)
        win = t <= best[ray]
        owner[ray[win]] = gid[win]

    valid = np.isfinite(best) & (best <= sensor.max_range) & (best >= sensor.min_range)
    if not sensor.physics:
        valid &= rng.random(n) >= sensor.dropout
    idx = np.flatnonzero(valid)
    t = best[idx]
    g = owner[idx]
    is_g = g == GROUND
    gi = np.maximum(g, 0)
    mat = np.where(is_g, -1, mats[gi] if len(mats) else -1).astype(np.int64)
    refl = np.empty(len(idx))
    hit_xy = o[None, :2] + dirs[idx[is_g], :2] * t[is_g, None]
    if is_g.any():
        if scene.ground is not None:
            gm = np.asarray(scene.ground.material(hit_xy), dtype=np.int64).reshape(-1)
            mat[is_g] = gm
            refl[is_g] = _REFL_MEAN[gm]
        else:
            refl[is_g] = scene.ground_refl(hit_xy) if scene.ground_refl is not None else 0.2
    refl[~is_g] = prim_refl[g[~is_g]] if len(prim_refl) else 0.0

    if not sensor.physics:
        pts, inten, keep = _legacy_effects(sensor, d_s, idx, t, refl, mat, rng)
    else:
        cos = np.empty(len(idx))
        cos[is_g] = (_ground_cos(scene.ground, hit_xy, dirs[idx[is_g]])
                     if scene.ground is not None else np.abs(dirs[idx[is_g], 2]))
        for lo, hi, kind in ((0, nb, "box"), (nb, nb + nc, "cyl"),
                             (nb + nc, len(mats), "sph")):
            sel = np.flatnonzero((g >= lo) & (g < hi))
            if len(sel) == 0:
                continue
            d = dirs[idx[sel]]
            os_ = org(idx[sel])
            if kind == "box":
                cos[sel] = _box_cos(os_, d, scene.boxes[g[sel]])
            elif kind == "cyl":
                cos[sel] = _cyl_cos(os_, d, scene.cylinders[g[sel] - nb], t[sel])
            else:
                c = scene.spheres[g[sel] - nb - nc]
                hp = np.asarray(os_, dtype=np.float64) if ray_dz is None else np.column_stack(
                    np.broadcast_arrays(*os_))
                hp = hp + d * t[sel, None] - c[:, :3]
                cos[sel] = np.abs((hp * d).sum(1)) / np.maximum(c[:, 3], 1e-9)
        pts, inten, keep = _physics_effects(sensor, d_s, idx, t, refl, mat, cos, rng)

    if sensor.xyz_step > 0:
        pts = np.round(pts / sensor.xyz_step) * sensor.xyz_step
    if sensor.intensity_levels > 0:
        inten = np.round(inten * sensor.intensity_levels) / sensor.intensity_levels
    out = np.empty((int(keep.sum()), 4), dtype=np.float32)
    g, idx, mat = g[keep], idx[keep], mat[keep]
    pts = pts[keep]
    if motion is not None:
        pts = _skew(pts, _fire_times(sensor)[idx] - 0.5 / sensor.rotation_hz, motion)
    out[:, :3] = pts
    out[:, 3] = inten[keep]
    hit = np.where((g >= 0) & (g < nb), g, NONE)
    if scene.box_owner is None and scene.cyl_owner is None and scene.sph_owner is None:
        own = hit.copy()
    else:
        own = np.where(g >= 0, prim_owner[np.maximum(g, 0)] if len(prim_owner) else -1, NONE)
    return Sweep(points=out, hit=hit, owner=own.astype(np.int64), material=mat,
                 time=_fire_times(sensor)[idx].astype(np.float32),
                 ring=idx // sensor.n_azimuth, ground=g == GROUND)


def _skew(pts: np.ndarray, dt: np.ndarray, motion: tuple[float, float, float]) -> np.ndarray:
    """Points seen from the mid-sweep frame -> each in the frame the sensor had ``dt`` later."""
    vx, vy, w = (float(x) for x in motion)
    th = w * dt
    x = pts[:, 0] - vx * dt
    y = pts[:, 1] - vy * dt
    c, s = np.cos(th), np.sin(th)
    out = pts.copy()
    out[:, 0] = c * x + s * y
    out[:, 1] = -s * x + c * y
    return out


def _legacy_effects(sensor: SensorModel, d_s: np.ndarray, idx: np.ndarray, t: np.ndarray,
                    refl: np.ndarray, mat: np.ndarray, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Today's model: constant Gaussian range noise, linear intensity fall-off."""
    t_noisy = t + rng.normal(0.0, sensor.range_noise_std, len(idx))
    pts = d_s[idx] * t_noisy[:, None]
    inten = refl * (1.0 - 0.35 * t / sensor.max_range) + rng.normal(
        0.0, sensor.intensity_noise_std, len(idx))
    inten = np.clip(inten, 0.0, 1.0)
    keep = np.ones(len(idx), dtype=bool)
    if (mat >= 0).any():   # material drop (glass, chrome) also for legacy sensors
        keep = rng.random(len(idx)) >= np.where(mat >= 0, _DROP[np.maximum(mat, 0)], 0.0)
    return pts, inten, keep


def _physics_effects(sensor: SensorModel, d_s: np.ndarray, idx: np.ndarray, t: np.ndarray,
                     refl: np.ndarray, mat: np.ndarray, cos: np.ndarray,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Datasheet model: signal-based drop, range-growing noise, calibrated intensity."""
    m = np.maximum(mat, 0)
    has = mat >= 0
    k = np.where(has, _INC_EXP[m], 1.0)
    tex = np.where(has, _TEXTURE[m], 0.1)
    # Per-return texture: multiplicative (reflectance stays positive).
    refl = np.clip(refl * np.exp(tex * rng.standard_normal(len(idx)) - 0.5 * tex ** 2), 0.0,
                   MAX_REFL)
    cos = np.clip(cos, 1e-3, 1.0)
    cosk = cos ** k                                   # reported intensity's angle dependence
    signal = refl * cos ** np.where(has, _DET_EXP[m], 1.0) / np.maximum(t, 0.1) ** 2
    s50 = 0.1 / sensor.range_10pct ** 2
    with np.errstate(divide="ignore"):
        lnr = np.log(np.maximum(signal, 1e-30) / s50)
    p_det = _sigmoid(lnr / sensor.detect_width) * (1.0 - sensor.dropout)
    p_det = p_det * (1.0 - np.where(has, _DROP[m], 0.0))
    keep = rng.random(len(idx)) < p_det
    # Weak returns are noisier (timing jitter ~ 1/sqrt(SNR)), capped at 3x.
    snr_fac = np.minimum(1.0 + 0.5 / np.sqrt(np.maximum(signal / s50, 1e-6)), 3.0)
    sigma = (sensor.range_noise_std + sensor.range_noise_per_m * t) * snr_fac
    r = t + rng.standard_normal(len(idx)) * sigma
    if sensor.range_res > 0:
        r = np.round(r / sensor.range_res) * sensor.range_res
    pts = d_s[idx] * r[:, None]
    bz = sensor.beam_z()
    if bz.any():                                      # each laser's own origin
        pts[:, 2] += bz[idx // sensor.n_azimuth]
    comp = np.minimum(1.0, (sensor.intensity_range_comp / np.maximum(t, 0.1)) ** 2)
    gain = sensor.intensity_gain * sensor.beam_gains()[idx // sensor.n_azimuth]
    inten = gain * refl * cosk * comp - sensor.intensity_offset
    inten = inten + rng.normal(0.0, sensor.intensity_noise_std, len(idx))
    inten = np.where(inten < sensor.intensity_floor, 0.0, inten)
    return pts, np.clip(inten, 0.0, 1.0), keep
