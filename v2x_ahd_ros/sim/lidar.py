"""Spinning LiDAR models and vectorized ray casting against a scene of simple primitives.

Rays are a (beam x azimuth) grid. For every primitive (oriented box, vertical cylinder, sphere)
the rays that can possibly hit it are found from its angular footprint seen from the sensor (a
window of azimuth columns x elevation rows), and all (ray, primitive) candidate pairs of a sweep
are intersected in one batch per primitive type. The nearest hit per ray wins (ground plane
included), so occlusion is exact: a ray stops at its first surface.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

__all__ = ["PRESETS", "Scene", "SensorModel", "Sweep", "cast"]

GROUND = -2
NONE = -1


@dataclass(frozen=True)
class SensorModel:
    """A spinning LiDAR. Beams uniform in elevation between ``fov_down_deg`` and ``fov_up_deg``."""

    name: str = "vehicle32"
    n_beams: int = 32
    fov_down_deg: float = -25.0
    fov_up_deg: float = 15.0
    azimuth_res_deg: float = 0.2
    max_range: float = 120.0
    min_range: float = 1.0
    range_noise_std: float = 0.02      # m, Gaussian along the ray
    dropout: float = 0.05              # probability that a return is lost
    intensity_noise_std: float = 0.03
    # Real sensors report quantized ranges (2-4 mm) and 8-bit intensity; quantizing also lets
    # the bag's zstd chunks compress about 2x. 0 disables.
    xyz_step: float = 1.0 / 256.0
    intensity_levels: int = 255

    def __post_init__(self) -> None:
        if self.n_beams < 1 or not self.fov_up_deg > self.fov_down_deg:
            raise ValueError(f"sensor {self.name}: need n_beams >= 1 and fov_up > fov_down")
        if not 0 < self.azimuth_res_deg <= 10 or not self.max_range > self.min_range >= 0:
            raise ValueError(f"sensor {self.name}: bad azimuth resolution or range limits")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"sensor {self.name}: dropout must be in [0, 1)")

    @property
    def n_azimuth(self) -> int:
        return int(round(360.0 / self.azimuth_res_deg))

    @property
    def n_rays(self) -> int:
        return self.n_beams * self.n_azimuth

    def elevations(self) -> np.ndarray:
        return np.deg2rad(np.linspace(self.fov_down_deg, self.fov_up_deg, self.n_beams))

    def azimuths(self) -> np.ndarray:
        res = np.deg2rad(self.azimuth_res_deg)
        return -np.pi + (np.arange(self.n_azimuth) + 0.5) * res


PRESETS: dict[str, SensorModel] = {
    "vehicle32": SensorModel("vehicle32", 32, -25.0, 15.0, 0.2, 120.0),
    "vehicle64": SensorModel("vehicle64", 64, -25.0, 15.0, 0.2, 120.0),
    "rsu64": SensorModel("rsu64", 64, -35.0, 10.0, 0.2, 120.0),
    "rsu128": SensorModel("rsu128", 128, -35.0, 10.0, 0.2, 120.0),
    # Lighter models for the committed sample bags and fast tests.
    "vehicle32_lite": SensorModel("vehicle32_lite", 32, -25.0, 15.0, 0.4, 100.0),
    "rsu64_lite": SensorModel("rsu64_lite", 64, -35.0, 10.0, 0.5, 100.0),
    "tiny": SensorModel("tiny", 16, -20.0, 10.0, 1.0, 80.0),
}


@lru_cache(maxsize=16)
def _directions(sensor: SensorModel) -> np.ndarray:
    """(n_beams * n_azimuth, 3) unit ray directions in the sensor frame, beam-major."""
    el = sensor.elevations()[:, None]
    az = sensor.azimuths()[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                     np.sin(el)), axis=-1)
    d = d.reshape(-1, 3)
    d.setflags(write=False)
    return d


@dataclass
class Scene:
    """Primitives in the map frame; the ground is the plane z = 0.

    ``ground_refl(xy) -> (N,)`` gives the reflectivity of ground hits (road vs. off-road)."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # x,y,z,l,w,h,yaw
    box_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cylinders: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # cx,cy,r,z0,z1
    cyl_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    spheres: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # cx,cy,cz,r
    sph_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sph_hit_prob: float = 0.6         # foliage: a ray passes a crown with probability 1 - p
    ground_refl: Callable[[np.ndarray], np.ndarray] | None = None

    @property
    def n_prims(self) -> int:
        return len(self.boxes) + len(self.cylinders) + len(self.spheres)


@dataclass
class Sweep:
    points: np.ndarray        # (N, 4) float32, sensor frame
    hit: np.ndarray           # (N,) int64: index into scene.boxes, NONE for other surfaces


def _windows(sensor: SensorModel, origin: np.ndarray, yaw: float, cxy: np.ndarray,
             rad: np.ndarray, z0: np.ndarray, z1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (ray, primitive) pairs from each primitive's bounding cylinder footprint."""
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
    j0 = np.floor((az - half + np.pi) / res).astype(np.int64) - 1
    ncol = np.minimum(np.ceil(2 * half / res).astype(np.int64) + 3, n_az)
    el = sensor.elevations()
    dmin, dmax = np.maximum(d - rad, 0.05), d + rad
    lo = np.minimum(np.arctan2(z0 - origin[2], dmin), np.arctan2(z0 - origin[2], dmax))
    hi = np.maximum(np.arctan2(z1 - origin[2], dmin), np.arctan2(z1 - origin[2], dmax))
    lo = np.where(inside, -np.pi, lo)
    hi = np.where(inside, np.pi, hi)
    step = (el[-1] - el[0]) / max(len(el) - 1, 1)
    b0 = np.searchsorted(el, lo - step)
    b1 = np.searchsorted(el, hi + step)
    nb = np.maximum(b1 - b0, 0)
    nb[d - rad > sensor.max_range] = 0
    cnt = ncol * nb
    total = int(cnt.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    prim = np.repeat(np.arange(k), cnt)
    q = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    col = (j0[prim] + q // nb[prim]) % n_az
    beam = b0[prim] + q % nb[prim]
    return beam * n_az + col, prim


def _hit_boxes(o: np.ndarray, dirs: np.ndarray, ray: np.ndarray, prim: np.ndarray,
               boxes: np.ndarray) -> np.ndarray:
    """Slab test in each box's frame; entry distance per pair (inf = miss)."""
    b = boxes[prim]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    d = dirs[ray]
    ox, oy, oz = o[0] - b[:, 0], o[1] - b[:, 1], o[2] - b[:, 2]
    lox, loy = c * ox + s * oy, -s * ox + c * oy
    ldx, ldy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        tmin = np.full(len(ray), -np.inf)
        tmax = np.full(len(ray), np.inf)
        for lo_, ld, h in ((lox, ldx, b[:, 3]), (loy, ldy, b[:, 4]), (oz, d[:, 2], b[:, 5])):
            inv = 1.0 / ld
            t1 = (-h / 2 - lo_) * inv
            t2 = (h / 2 - lo_) * inv
            tmin = np.maximum(tmin, np.minimum(t1, t2))
            tmax = np.minimum(tmax, np.maximum(t1, t2))
        ok = (tmax >= tmin) & (tmin > 1e-6)
    return np.where(ok, tmin, np.inf)


def _hit_cylinders(o: np.ndarray, dirs: np.ndarray, ray: np.ndarray, prim: np.ndarray,
                   cyl: np.ndarray) -> np.ndarray:
    cy = cyl[prim]
    d = dirs[ray]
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
    return np.minimum(np.where(side, t_side, np.inf), np.where(cap, t_cap, np.inf))


def _hit_spheres(o: np.ndarray, dirs: np.ndarray, ray: np.ndarray, prim: np.ndarray,
                 sph: np.ndarray) -> np.ndarray:
    sp = sph[prim]
    d = dirs[ray]
    oc = o[None, :] - sp[:, :3]
    b = (oc * d).sum(1)
    c = (oc ** 2).sum(1) - sp[:, 3] ** 2
    disc = b ** 2 - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


def cast(sensor: SensorModel, T_map_sensor: np.ndarray, scene: Scene, rng: np.random.Generator,
         *, exclude_boxes: np.ndarray | None = None,
         exclude_cylinders: np.ndarray | None = None) -> Sweep:
    """One sweep of ``sensor`` at pose ``T_map_sensor`` (rotation about z only) into ``scene``.

    ``exclude_*``: indices of primitives the sensor cannot see (its own vehicle or mast).
    Returns points (N, 4) float32 in the sensor frame and, per point, the box index it hit.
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
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -o[2] / dirs[:, 2], np.inf)
    best = t_ground.copy()
    owner = np.where(np.isfinite(t_ground), GROUND, NONE).astype(np.int64)

    nb, nc = len(scene.boxes), len(scene.cylinders)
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
        ts.append(_hit_boxes(o, dirs, r, p, bx))
        gids.append(p)
    if nc:
        cy = scene.cylinders
        r, p = _windows(sensor, o, yaw, cy[:, :2], cy[:, 2], cy[:, 3], cy[:, 4])
        if exclude_cylinders is not None and len(exclude_cylinders):
            keep = ~np.isin(p, exclude_cylinders)
            r, p = r[keep], p[keep]
        rays.append(r)
        ts.append(_hit_cylinders(o, dirs, r, p, cy))
        gids.append(p + nb)
    if len(scene.spheres):
        sp = scene.spheres
        r, p = _windows(sensor, o, yaw, sp[:, :2], sp[:, 3], sp[:, 2] - sp[:, 3],
                        sp[:, 2] + sp[:, 3])
        t = _hit_spheres(o, dirs, r, p, sp)
        # Foliage is porous: some rays pass through a crown.
        t = np.where(rng.random(len(t)) < scene.sph_hit_prob, t, np.inf)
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

    # Sensor effects: range limits, dropout, Gaussian range noise.
    valid = np.isfinite(best) & (best <= sensor.max_range) & (best >= sensor.min_range)
    valid &= rng.random(n) >= sensor.dropout
    idx = np.flatnonzero(valid)
    t = best[idx]
    g = owner[idx]
    t_noisy = t + rng.normal(0.0, sensor.range_noise_std, len(idx))
    pts = d_s[idx] * t_noisy[:, None]

    refl = np.empty(len(idx))
    is_g = g == GROUND
    if is_g.any():
        hit_xy = o[None, :2] + dirs[idx[is_g], :2] * t[is_g, None]
        refl[is_g] = scene.ground_refl(hit_xy) if scene.ground_refl is not None else 0.2
    all_refl = np.concatenate([scene.box_refl, scene.cyl_refl, scene.sph_refl])
    refl[~is_g] = all_refl[g[~is_g]] if len(all_refl) else 0.0
    # Mild range fall-off plus noise, as real sensors report it.
    inten = refl * (1.0 - 0.35 * t / sensor.max_range) + rng.normal(
        0.0, sensor.intensity_noise_std, len(idx))
    inten = np.clip(inten, 0.0, 1.0)
    if sensor.xyz_step > 0:
        pts = np.round(pts / sensor.xyz_step) * sensor.xyz_step
    if sensor.intensity_levels > 0:
        inten = np.round(inten * sensor.intensity_levels) / sensor.intensity_levels
    out = np.empty((len(idx), 4), dtype=np.float32)
    out[:, :3] = pts
    out[:, 3] = inten
    hit = np.where((g >= 0) & (g < nb), g, NONE)
    return Sweep(points=out, hit=hit)
