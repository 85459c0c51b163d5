"""The ground of a generator-2 scene: a smooth height field with a material per point, and kerbs.

Height = a gentle plane (grade up to ~1.5 %) + long undulations (wavelength >= 120 m, up to
0.3 m) + a road crown (the carriageway is ~2 % higher on its axis than at the kerb, a parabola
across each arm). The field is continuous and its slopes stay below ~4 %, so a cast can intersect
it with a few fixed-point steps per ray. Kerbs are not part of the field: they are short
CONCRETE boxes along the road edges (:func:`kerb_boxes`), each seated on the local height.

Materials (``Material``): ASPHALT on the paved surface with LANE_MARKING paint (edge lines,
dashed lane dividers, centre line or median edges, stop lines), SIDEWALK in a band beside each
kerb, and VEGETATION (verges, rural) or CONCRETE (urban plazas) beyond.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v2x_ahd_ros.sim.materials import Material
from v2x_ahd_ros.sim.roads import RoadNetwork

__all__ = ["Ground", "build_ground", "kerb_boxes"]

MARK_W = 0.15          # painted line width (m)


@dataclass(frozen=True)
class Ground:
    """Height field and materials of the ground (map frame, metres)."""

    net: RoadNetwork
    grade: np.ndarray                 # (2,) dz/dx, dz/dy of the base plane
    waves: np.ndarray                 # (K, 4) amplitude, kx, ky, phase of the undulations
    crown: float                      # crown height on a road axis above its edges (m)
    sidewalk: float                   # sidewalk width beside each kerb (m)
    kerb_w: float                     # kerb width (its boxes sit just outside the paved edge)
    offroad: int                      # Material beyond the sidewalks

    def _arms(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, N) along-arm coordinate u (from the centre), lateral v, and the arm mask."""
        ang = self.net.arm_angles
        u = (xy @ np.stack([np.cos(ang), np.sin(ang)])).T
        v = (xy @ np.stack([-np.sin(ang), np.cos(ang)])).T
        return u, v, u >= 0

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) ground height (m)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        h = xy @ self.grade
        if len(self.waves):
            w = self.waves
            h += np.sin(xy @ w[:, 1:3].T + w[:, 3]) @ w[:, 0]
        if self.crown == 0:
            return h
        # Parabolic crown across every arm, tapered to zero behind the centre so that arms
        # meet continuously in the junction; the highest arm wins. (N, A) matrix products keep
        # this cheap: the cast evaluates it a few times per ray.
        inv = 1.0 / self.net.road_half_width
        ang = self.net.arm_angles
        taper = np.clip(xy @ (np.stack([np.cos(ang), np.sin(ang)]) * inv) + 1.0, 0.0, 1.0)
        q = xy @ (np.stack([-np.sin(ang), np.cos(ang)]) * inv)
        cr = np.clip(1.0 - q * q, 0.0, None) * taper
        return h + self.crown * cr.max(axis=1)

    def normal(self, xy: np.ndarray, eps: float = 0.05) -> np.ndarray:
        """(N, 2) -> (N, 3) unit normals (central differences of ``height``)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        dx = (self.height(xy + [eps, 0.0]) - self.height(xy - [eps, 0.0])) / (2 * eps)
        dy = (self.height(xy + [0.0, eps]) - self.height(xy - [0.0, eps])) / (2 * eps)
        n = np.column_stack([-dx, -dy, np.ones(len(xy))])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def material(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) int Material of the ground surface."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        net = self.net
        half, lh = net.road_half_width, net.lanes_half
        u, v, fwd = self._arms(xy)
        av = np.abs(v)
        arm_len = net.arm_length
        jh = net.junction_half
        on_arm = fwd & (av <= half) & (u <= arm_len)
        paved = on_arm.any(axis=0)
        if net.layout != "straight":
            jr = net.road_rects[-1]
            c, s = np.cos(jr[4]), np.sin(jr[4])
            dx, dy = xy[:, 0] - jr[0], xy[:, 1] - jr[1]
            paved |= (np.abs(c * dx + s * dy) <= jr[2] / 2) & (np.abs(-s * dx + c * dy)
                                                               <= jr[3] / 2)
        walk = (fwd & (av > half) & (av <= half + self.kerb_w + self.sidewalk)
                & (u <= arm_len)).any(axis=0) & ~paved
        out = np.full(len(xy), self.offroad, dtype=np.int64)
        out[walk] = int(Material.SIDEWALK)
        out[paved] = int(Material.ASPHALT)
        # Paint, only on the arms outside the junction box.
        beyond = on_arm & (u > jh)
        lane = np.zeros_like(beyond)
        lane |= np.abs(av - (lh - MARK_W)) < MARK_W / 2                      # edge lines
        if net.median > 0:
            lane |= np.abs(av - net.median / 2) < MARK_W / 2                 # median edges
        else:
            lane |= av < MARK_W / 2                                          # centre line
        dash = (u % 9.0) < 3.0
        for k in range(1, net.lanes_per_dir):                                # dashed dividers
            lane |= (np.abs(av - (net.median / 2 + k * net.lane_width)) < MARK_W / 2) & dash
        if net.layout != "straight":                                         # stop lines
            lane |= (u > jh - 0.45) & (u < jh) & (av < lh)
            beyond = on_arm & (u > jh - 0.45)
        if net.parking > 0:                                                  # bay edge lines
            lane |= np.abs(av - (half - 0.3)) < MARK_W / 2
        paint = (beyond & lane & (av < half)).any(axis=0)
        out[paint] = int(Material.LANE_MARKING)
        return out


def build_ground(net: RoadNetwork, rng: np.random.Generator, *, sidewalk: float = 4.5,
                 flat: bool = False) -> Ground:
    """Draw a ground for ``net`` (``flat``: the plane z = 0 with the same materials)."""
    grade_mag = rng.uniform(0.0, 0.015)
    grade_dir = rng.uniform(-np.pi, np.pi)
    grade = grade_mag * np.array([np.cos(grade_dir), np.sin(grade_dir)])
    k = 2
    amp = rng.uniform(0.05, 0.3, k)
    lam = rng.uniform(120.0, 260.0, k)
    d = rng.uniform(-np.pi, np.pi, k)
    waves = np.column_stack([amp, 2 * np.pi / lam * np.cos(d), 2 * np.pi / lam * np.sin(d),
                             rng.uniform(-np.pi, np.pi, k)])
    crown = float(rng.uniform(0.05, 0.02 * net.road_half_width + 0.02))
    kerb_w = float(rng.uniform(0.15, 0.3))
    offroad = int(Material.VEGETATION if rng.uniform() < 0.5 else Material.CONCRETE)
    if flat:
        grade, waves, crown = np.zeros(2), np.zeros((0, 4)), 0.0
    return Ground(net, grade, waves, crown, sidewalk, kerb_w, offroad)


def kerb_boxes(ground: Ground, rng: np.random.Generator, *, seg: float = 4.0,
               max_dist: float = 125.0) -> np.ndarray:
    """(K, 7) CONCRETE kerb boxes along both edges of every arm (just outside the paved
    surface), ``seg`` m long, from the junction corner to ``max_dist`` from the centre (kerbs
    further out are too low to be hit). Each box reaches 5 cm below the lowest ground under it,
    so no gap opens on a slope."""
    net = ground.net
    half = net.road_half_width
    h_k = float(rng.uniform(0.12, 0.18))
    start = net.junction_half + 1.0 if net.layout != "straight" else -max_dist
    if net.layout != "straight":
        # Skip the corner where the neighbouring arm's paved edge runs.
        start = max(start, half + 1.0)
    n = max(int((max_dist - start) // seg), 0)
    if n == 0:
        return np.zeros((0, 7))
    d = start + (np.arange(n) + 0.5) * seg
    arms = net.arm_angles if net.layout != "straight" else net.arm_angles[:1]
    out = []
    for ang in arms:                                  # a few arms
        uvec = np.array([np.cos(ang), np.sin(ang)])
        nvec = np.array([-uvec[1], uvec[0]])
        for side in (-1.0, 1.0):
            c = d[:, None] * uvec + side * (half + ground.kerb_w / 2) * nvec
            ends = np.concatenate([c - uvec * seg / 2, c + uvec * seg / 2])
            hz = ground.height(ends).reshape(2, -1)
            z0, z1 = hz.min(axis=0) - 0.05, hz.mean(axis=0) + h_k
            out.append(np.column_stack([c, (z0 + z1) / 2, np.full(n, seg - 0.02),
                                        np.full(n, ground.kerb_w), z1 - z0, np.full(n, ang)]))
    return np.vstack(out)
