"""Pedestrians and cyclists (generator 2): in the scene and in the ground truth, class-labelled.

They move along straight paths on the sidewalks beside every arm, turning back at the ends of
their path: pedestrians near the building line (0.8-1.6 m/s, a quarter of them standing still,
facing any direction), cyclists on a cycle track nearer the kerb (3-6 m/s). Their paths stay
clear of the lanes and parking strips, so they never interact with the traffic. The detector
does not detect them; the training view and the evaluator filter them by class.
"""

from __future__ import annotations

import numpy as np

from v2x_ahd_ros.sim.ground import Ground
from v2x_ahd_ros.sim.vehicles import draw_size

__all__ = ["ACTOR_CLASSES", "Actors"]

ACTOR_CLASSES = ("pedestrian", "cyclist")


class Actors:
    """All pedestrians and cyclists: path start, direction, length, position, speed, size."""

    def __init__(self, ground: Ground, rng: np.random.Generator, n_ped: int, n_cyc: int,
                 id0: int, *, reach: float = 110.0) -> None:
        net = ground.net
        half = net.road_half_width + ground.kerb_w
        n = n_ped + n_cyc
        self.cls = np.array([0] * n_ped + [1] * n_cyc, dtype=np.int64)
        self.dims = np.array([draw_size(ACTOR_CLASSES[c], rng) for c in self.cls]).reshape(-1, 3)
        arm = rng.integers(len(net.arm_angles), size=n)
        side = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
        # Lateral offset from the road axis: cyclists ~1.3 m inside the sidewalk's outer half,
        # pedestrians along the building line.
        sw = ground.sidewalk
        lat = np.where(self.cls == 1, half + sw - rng.uniform(1.2, 1.5, n),
                       half + sw - rng.uniform(0.35, 0.6, n))
        if net.layout == "straight":
            u0 = np.full(n, -reach)
            u1 = np.full(n, reach)
        else:
            u0 = np.full(n, net.junction_half + half + 1.0)
            u1 = np.full(n, min(reach, net.arm_length - 5.0))
        ang = net.arm_angles[arm]
        u_dir = np.column_stack([np.cos(ang), np.sin(ang)])
        n_dir = np.column_stack([-u_dir[:, 1], u_dir[:, 0]])
        self.p0 = u_dir * u0[:, None] + n_dir * (side * lat)[:, None]
        self.dir = u_dir
        self.length = np.maximum(u1 - u0, 1.0)
        self.s = rng.uniform(0.0, 1.0, n) * self.length
        speed = np.where(self.cls == 1, rng.uniform(3.0, 6.0, n), rng.uniform(0.8, 1.6, n))
        standing = (self.cls == 0) & (rng.uniform(size=n) < 0.25)
        speed = np.where(standing, 0.0, speed)
        self.v = speed * np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
        self.stand_yaw = rng.uniform(-np.pi, np.pi, n)
        self.standing = standing
        self.ids = id0 + np.arange(n, dtype=np.int64)
        self.ground = ground

    def __len__(self) -> int:
        return len(self.cls)

    def class_names(self) -> list[str]:
        return [ACTOR_CLASSES[int(c)] for c in self.cls]

    def step(self, dt: float) -> None:
        """Advance every actor; one that reaches a path end turns back."""
        s = self.s + self.v * dt
        over = (s < 0) | (s > self.length)
        self.v = np.where(over, -self.v, self.v)
        self.s = np.clip(s, 0.0, self.length)

    def boxes(self) -> np.ndarray:
        """(N, 7) boxes standing on the ground (z = centre), heading along the motion."""
        xy = self.p0 + self.dir * self.s[:, None]
        yaw = np.arctan2(self.dir[:, 1], self.dir[:, 0]) + np.where(self.v < 0, np.pi, 0.0)
        yaw = np.where(self.standing, self.stand_yaw, yaw)
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
        z = self.ground.height(xy) + self.dims[:, 2] / 2
        return np.column_stack([xy, z, self.dims, yaw])
