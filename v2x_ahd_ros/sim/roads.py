"""Procedural road networks: straight multi-lane roads, 4-way intersections and T-junctions.

A network is a set of *routes*: polylines a vehicle follows from the edge of the map through the
junction (straight, left or right) to another edge. Right-hand traffic, REP 103 map frame (x east,
y north, yaw about +z). All routes are packed into one array with arc-length offsets so that the
poses of every vehicle come from one vectorized ``np.interp`` call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LAYOUTS", "RoadNetwork", "Route", "build_network", "rects_overlap", "points_in_rects"]

LAYOUTS = ("straight", "cross", "tjunction")

_GAP = 1000.0  # arc-length gap between packed routes, so interpolation never crosses routes


@dataclass(frozen=True)
class Route:
    xy: np.ndarray          # (M, 2) polyline vertices
    s: np.ndarray           # (M,) arc length at each vertex
    heading: np.ndarray     # (M,) unwrapped heading of the path at each vertex
    arm_in: int             # index (into arm_angles) of the arm it enters from; -1: none
    s_stop: float           # arc length of the stop line (inf: none)
    turn: str               # "lane" (straight road), "straight", "left", "right"
    slow: tuple[float, float, float]  # (s0, s1, v_max) speed limit zone of a turn

    @property
    def length(self) -> float:
        return float(self.s[-1])


@dataclass(frozen=True)
class RoadNetwork:
    layout: str
    routes: list[Route]
    lane_width: float
    lanes_per_dir: int
    arm_angles: np.ndarray      # (A,) outward direction of each arm (rad); straight: (0, pi)
    arm_length: float
    junction_half: float        # half size of the junction box (0 for a straight road)
    road_rects: np.ndarray      # (R, 5) cx, cy, length, width, yaw of the paved surface
    centre: np.ndarray          # (2,) junction centre (origin)
    parking: float = 0.0        # width of the parking strip along each kerb (generator 2)
    median: float = 0.0         # width of the median between the two directions

    @property
    def lanes_half(self) -> float:
        """Half width of the driven lanes (median included, parking strips excluded)."""
        return float(self.lanes_per_dir * self.lane_width + self.median / 2)

    def __post_init__(self) -> None:
        offs, s_all, x_all, y_all, h_all = [], [], [], [], []
        base = 0.0
        for r in self.routes:
            offs.append(base)
            s_all.append(r.s + base)
            x_all.append(r.xy[:, 0])
            y_all.append(r.xy[:, 1])
            h_all.append(r.heading)
            base += r.length + _GAP
        object.__setattr__(self, "_offset", np.asarray(offs))
        object.__setattr__(self, "_s", np.concatenate(s_all))
        object.__setattr__(self, "_x", np.concatenate(x_all))
        object.__setattr__(self, "_y", np.concatenate(y_all))
        object.__setattr__(self, "_h", np.concatenate(h_all))
        object.__setattr__(self, "lengths", np.array([r.length for r in self.routes]))
        object.__setattr__(self, "s_stop", np.array([r.s_stop for r in self.routes]))
        object.__setattr__(self, "arm_in", np.array([r.arm_in for r in self.routes]))
        object.__setattr__(self, "slow", np.array([r.slow for r in self.routes]))

    @property
    def road_half_width(self) -> float:
        return float(self.road_rects[0, 3] / 2)

    def pose(self, route: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) of vehicles at arc length ``s`` on ``route``."""
        route = np.asarray(route, dtype=np.int64)
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.lengths[route])
        g = self._offset[route] + s
        xy = np.stack([np.interp(g, self._s, self._x), np.interp(g, self._s, self._y)], axis=-1)
        h = np.interp(g, self._s, self._h)
        return xy, (h + np.pi) % (2 * np.pi) - np.pi

    def distance_to_routes(self, xy: np.ndarray) -> np.ndarray:
        """Distance of points (N, 2) to the nearest route vertex (routes are densely sampled)."""
        v = np.stack([self._x, self._y], axis=-1)
        d2 = ((xy[:, None, :] - v[None, :, :]) ** 2).sum(-1)
        return np.sqrt(d2.min(axis=1))


def _polyline(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    seg = np.diff(xy, axis=0)
    ln = np.linalg.norm(seg, axis=1)
    s = np.concatenate([[0.0], np.cumsum(ln)])
    h = np.arctan2(seg[:, 1], seg[:, 0])
    h = np.unwrap(np.concatenate([h, h[-1:]]))
    return s, h


def _line(p0: np.ndarray, p1: np.ndarray, step: float = 2.0) -> np.ndarray:
    n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / step)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return p0[None] * (1 - t) + p1[None] * t


def _bezier(p0: np.ndarray, h0: np.ndarray, p1: np.ndarray, h1: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(p1 - p0) / 2.5
    c0, c1 = p0 + h0 * d, p1 - h1 * d
    n = max(4, int(np.ceil(np.linalg.norm(p1 - p0) / 0.5)))
    t = np.linspace(0.0, 1.0, n)[:, None]
    u = 1 - t
    return u ** 3 * p0 + 3 * u ** 2 * t * c0 + 3 * u * t ** 2 * c1 + t ** 3 * p1


def _unit(a: float) -> np.ndarray:
    return np.array([np.cos(a), np.sin(a)])


def _route(parts: list[np.ndarray], arm_in: int, s_stop: float, turn: str,
           slow: tuple[float, float, float]) -> Route:
    # drop the duplicated joint vertex between consecutive parts
    pts = [parts[0]] + [p[1:] if np.allclose(p[0], q[-1]) else p
                        for q, p in zip(parts[:-1], parts[1:], strict=True)]
    xy = np.concatenate(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
    xy = xy[keep]
    s, h = _polyline(xy)
    return Route(xy=xy, s=s, heading=h, arm_in=arm_in, s_stop=s_stop, turn=turn, slow=slow)


def build_network(layout: str, rng: np.random.Generator, *,
                  arm_length: float = 170.0, parking: float = 0.0,
                  straight_lanes: tuple[int, int] = (2, 3)) -> RoadNetwork:
    """Draw a road network of the given layout type (geometry drawn from ``rng``).

    ``parking`` (m) widens the paved surface by a parking strip along each kerb; it draws
    nothing from ``rng``, so a seed's lanes and routes are the same with or without it.
    ``straight_lanes``: lanes per direction of a straight road (min, max; one draw either way).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; valid: {', '.join(LAYOUTS)}")
    lane_w = float(rng.uniform(3.2, 3.75))
    n = int(rng.integers(1, 3))            # lanes per direction
    median = float(rng.choice([0.0, 0.0, 1.0, 2.0]))
    road_w = 2 * n * lane_w + median
    off = median / 2 + (np.arange(n) + 0.5) * lane_w   # lateral offset of lane k from the axis
    if layout == "straight":
        n = int(rng.integers(straight_lanes[0], straight_lanes[1] + 1))   # lanes per direction
        off = median / 2 + (np.arange(n) + 0.5) * lane_w
        road_w = 2 * n * lane_w + median
        L = arm_length
        routes = []
        for k in range(n):
            routes.append(_route([_line(np.array([-L, -off[k]]), np.array([L, -off[k]]))],
                                 -1, np.inf, "lane", (0.0, 0.0, np.inf)))
            routes.append(_route([_line(np.array([L, off[k]]), np.array([-L, off[k]]))],
                                 -1, np.inf, "lane", (0.0, 0.0, np.inf)))
        rects = np.array([[0.0, 0.0, 2 * L, road_w + 2 * parking, 0.0]])
        return RoadNetwork(layout, routes, lane_w, n, np.array([0.0, np.pi]), L, 0.0, rects,
                           np.zeros(2), parking, median)

    jitter = np.deg2rad(rng.uniform(-8.0, 8.0, size=4))
    angles = np.deg2rad([0.0, 90.0, 180.0, 270.0]) + jitter + rng.uniform(-np.pi, np.pi)
    arms = [0, 1, 2, 3]
    if layout == "tjunction":
        arms.remove(int(rng.integers(0, 4)))
    H = n * lane_w + median / 2 + 3.0      # junction half size (stop lines)
    L = arm_length
    routes = []
    for a in arms:
        ua = _unit(angles[a])
        na = np.array([-ua[1], ua[0]])
        for b in arms:
            if b == a:
                continue
            rel = (b - a) % 4
            turn = {1: "right", 2: "straight", 3: "left"}[rel]
            ub = _unit(angles[b])
            nb = np.array([-ub[1], ub[0]])
            for k in range(n):
                allowed = (n == 1 or turn == "straight" or (turn == "right" and k == n - 1)
                           or (turn == "left" and k == 0))
                if not allowed:
                    continue
                p_in0 = ua * L + na * off[k]
                p_in1 = ua * H + na * off[k]
                p_out0 = ub * H - nb * off[k]
                p_out1 = ub * L - nb * off[k]
                inbound = _line(p_in0, p_in1)
                conn = _bezier(p_in1, -ua, p_out0, ub)
                outbound = _line(p_out0, p_out1)
                s_stop = float(np.linalg.norm(p_in1 - p_in0))
                s_conn = s_stop + float(np.linalg.norm(np.diff(conn, axis=0), axis=1).sum())
                v_turn = {"right": 4.5, "left": 6.5, "straight": np.inf}[turn]
                routes.append(_route([inbound, conn, outbound], arms.index(a), s_stop, turn,
                                     (s_stop - 15.0, s_conn, v_turn)))
    rects = [[*(_unit(angles[a]) * (H + L) / 2), L - H, road_w + 2 * parking, angles[a]]
             for a in arms]
    rects.append([0.0, 0.0, 2 * H + 2.0, 2 * H + 2.0, angles[0]])
    return RoadNetwork(layout, routes, lane_w, n, angles[arms], L, H, np.asarray(rects),
                       np.zeros(2), parking, median)


def _rect_corners(r: np.ndarray) -> np.ndarray:
    """(K, 5) rects -> (K, 4, 2) corners."""
    c, s = np.cos(r[:, 4]), np.sin(r[:, 4])
    hx, hy = r[:, 2] / 2, r[:, 3] / 2
    lx = np.stack([hx, -hx, -hx, hx], axis=1)
    ly = np.stack([hy, hy, -hy, -hy], axis=1)
    return np.stack([r[:, None, 0] + c[:, None] * lx - s[:, None] * ly,
                     r[:, None, 1] + s[:, None] * lx + c[:, None] * ly], axis=-1)


def rects_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of oriented rectangles: (K,5) x (M,5) -> (K, M) bool (touching = no)."""
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    ca, cb = _rect_corners(a), _rect_corners(b)                     # (K,4,2), (M,4,2)
    axes = []
    for r in (a, b):
        axes.append(np.stack([np.cos(r[:, 4]), np.sin(r[:, 4])], -1))
        axes.append(np.stack([-np.sin(r[:, 4]), np.cos(r[:, 4])], -1))
    sep = np.zeros((len(a), len(b)), dtype=bool)
    for i, ax in enumerate(axes):
        # axis belongs to a (i < 2) -> shape (K,1,2); to b -> (1,M,2)
        axb = ax[:, None, :] if i < 2 else ax[None, :, :]
        pa = (ca[:, None, :, :] * axb[:, :, None, :]).sum(-1)       # (K,M,4)
        pb = (cb[None, :, :, :] * axb[:, :, None, :]).sum(-1)
        sep |= (pa.max(-1) <= pb.min(-1)) | (pb.max(-1) <= pa.min(-1))
    return ~sep


def points_in_rects(xy: np.ndarray, rects: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(N, 2) points inside any of the (R, 5) rects grown by ``margin`` -> (N,) bool."""
    out = np.zeros(len(xy), dtype=bool)
    for r in rects:   # a handful of road rectangles
        c, s = np.cos(r[4]), np.sin(r[4])
        dx, dy = xy[:, 0] - r[0], xy[:, 1] - r[1]
        u, v = c * dx + s * dy, -s * dx + c * dy
        out |= (np.abs(u) <= r[2] / 2 + margin) & (np.abs(v) <= r[3] / 2 + margin)
    return out
