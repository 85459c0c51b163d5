"""Scenario configuration, the per-frame simulation loop, and writing a scenario to a bag.

``Scenario(cfg)`` builds the world from one ``numpy.random.Generator`` seeded with ``cfg.seed``
(road network -> clutter -> traffic -> agents -> per-frame sweeps, always in that order), so a
seed fully determines the output. ``Scenario.frames()`` streams ``FrameData`` (pure numpy);
``write_scenario`` is the thin adapter to the bag writer.
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE, AGENT_VEHICLE, AgentInfo
from v2x_ahd_ros.sim.lidar import PRESETS, Scene, SensorModel, cast
from v2x_ahd_ros.sim.noise import NoiseConfig, perturb_pose
from v2x_ahd_ros.sim.roads import LAYOUTS, RoadNetwork, build_network, points_in_rects
from v2x_ahd_ros.sim.world import REFL, Clutter, Traffic, build_clutter

__all__ = ["AgentSpec", "FrameData", "Scenario", "ScenarioConfig", "write_scenario"]

FRAME_NS = 100_000_000           # 10 Hz
START_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True)
class ScenarioConfig:
    seed: int = 0
    layout: str = "cross"                     # straight | cross | tjunction
    n_frames: int = 100
    n_vehicles: int | None = None             # None: drawn from vehicles_range
    vehicles_range: tuple[int, int] = (10, 60)
    n_cavs: int = 3                           # 1-5 connected vehicles
    n_rsus: int = 0                           # 0-2 roadside units (junction layouts)
    vehicle_sensor: SensorModel = PRESETS["vehicle32"]
    rsu_sensor: SensorModel = PRESETS["rsu64"]
    vehicle_sensor_height: float = 1.8
    rsu_height_range: tuple[float, float] = (4.0, 6.0)
    min_points: int = 1                       # GT: hit by >= min_points points of one agent
    clutter_density: float = 1.0
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    start_ns: int = START_NS

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout {self.layout!r} unknown; valid: {', '.join(LAYOUTS)}")
        if not 1 <= self.n_cavs <= 5:
            raise ValueError(f"n_cavs must be 1-5, got {self.n_cavs}")
        if not 0 <= self.n_rsus <= 2:
            raise ValueError(f"n_rsus must be 0-2, got {self.n_rsus}")
        if self.n_frames < 1 or self.min_points < 1:
            raise ValueError("n_frames and min_points must be >= 1")
        lo, hi = self.vehicles_range
        if self.n_vehicles is not None and self.n_vehicles < self.n_cavs:
            raise ValueError(f"n_vehicles ({self.n_vehicles}) < n_cavs ({self.n_cavs})")
        if not 1 <= lo <= hi:
            raise ValueError(f"bad vehicles_range {self.vehicles_range}")


@dataclass(frozen=True)
class AgentSpec:
    name: str
    agent_type: int
    sensor: SensorModel
    sensor_height: float
    vehicle: int = -1                 # index in Traffic (connected vehicle), -1 for an RSU
    T_fixed: np.ndarray | None = None  # pose of a roadside unit
    mast: int = -1                    # cylinder index of an RSU's own mast

    def info(self) -> AgentInfo:
        return AgentInfo(name=self.name, agent_type=self.agent_type,
                         sensor_height=float(self.sensor_height))


@dataclass
class FrameData:
    stamp_ns: int
    points: dict[str, np.ndarray]        # agent -> (N, 4) float32, sensor frame
    poses: dict[str, np.ndarray]         # agent -> recorded T_map_sensor (noise applied)
    true_poses: dict[str, np.ndarray]    # agent -> true T_map_sensor at capture time
    gt_boxes: np.ndarray                 # (K, 7) map frame, z = box centre
    gt_ids: np.ndarray                   # (K,) int64, stable per vehicle
    gt_classes: list[str]
    gt_points: np.ndarray                # (K,) points on each object, all agents together
    sweep_stamps: dict[str, int] = field(default_factory=dict)   # capture time per agent


def _se2(x: float, y: float, yaw: float, z: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


class Scenario:
    """One simulated scenario (deterministic by ``cfg.seed``)."""

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        # One seed, three independent streams: the world (roads, clutter, traffic), the sensors
        # (dropout, noise, foliage) and the pose noise. Changing a sensor model or the noise
        # therefore never changes the traffic of a seed.
        self.rng, self.rng_sensor, self.rng_noise = np.random.default_rng(cfg.seed).spawn(3)
        rng = self.rng
        self.net: RoadNetwork = build_network(cfg.layout, rng)
        self.clutter: Clutter = build_clutter(self.net, rng, density=cfg.clutter_density)
        n_veh = cfg.n_vehicles
        if n_veh is None:
            n_veh = int(rng.integers(cfg.vehicles_range[0], cfg.vehicles_range[1] + 1))
        n_veh = max(n_veh, cfg.n_cavs)
        self.traffic = Traffic(self.net, rng, n_veh, cfg.n_cavs,
                               horizon_s=(cfg.n_frames + cfg.noise.latency_frames) * 0.1)
        self.agents: list[AgentSpec] = []
        cav_idx = np.flatnonzero(self.traffic.cav)
        for k, vi in enumerate(cav_idx):
            self.agents.append(AgentSpec(f"cav_{k}", AGENT_VEHICLE, cfg.vehicle_sensor,
                                         cfg.vehicle_sensor_height, vehicle=int(vi)))
        self._place_rsus()

    # -- set-up -------------------------------------------------------------------------------
    def _place_rsus(self) -> None:
        cfg, net, rng, cl = self.cfg, self.net, self.rng, self.clutter
        half = net.road_half_width
        spots: list[tuple[float, float, float]] = []
        if net.layout == "straight":
            for side in (-1.0, 1.0):
                x = float(rng.uniform(-30.0, 30.0))
                spots.append((x, side * (half + 2.0), 0.0 if side < 0 else np.pi))
        else:
            ang = np.sort(net.arm_angles % (2 * np.pi))
            gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
            for a, g in zip(ang, gaps, strict=False):
                if g >= np.pi - 1e-6:      # the open side of a T-junction: no corner there
                    continue
                bis = a + g / 2
                dist = (half + 2.0) / np.sin(g / 2)
                spots.append((float(np.cos(bis) * dist), float(np.sin(bis) * dist), bis + np.pi))
        order = rng.permutation(len(spots))
        # Diagonally opposite corners first when there are two RSUs.
        if len(spots) == 4:
            order = np.array([order[0], (order[0] + 2) % 4])
        for k in range(cfg.n_rsus):
            x, y, yaw = spots[int(order[k % len(order)])]
            h = float(rng.uniform(*cfg.rsu_height_range))
            xy = np.array([[x, y]])
            # Clear the spot: no building or tree may enclose the mast.
            if len(cl.boxes):
                inside = np.array([points_in_rects(xy, b[None, [0, 1, 3, 4, 6]], 1.0)[0]
                                   for b in cl.boxes], dtype=bool)
                keep = ~inside
                cl.boxes, cl.box_refl = cl.boxes[keep], cl.box_refl[keep]
                cl.box_kind = [kd for kd, kp in zip(cl.box_kind, keep, strict=False) if kp]
            if len(cl.cylinders):
                far = np.hypot(cl.cylinders[:, 0] - x, cl.cylinders[:, 1] - y) > 1.0
                cl.cylinders, cl.cyl_refl = cl.cylinders[far], cl.cyl_refl[far]
            if len(cl.spheres):
                far = np.hypot(cl.spheres[:, 0] - x, cl.spheres[:, 1] - y) > cl.spheres[:, 3] + 0.5
                cl.spheres, cl.sph_refl = cl.spheres[far], cl.sph_refl[far]
            cl.cylinders = np.vstack([cl.cylinders, [[x, y, 0.15, 0.0, h - 0.3]]])
            cl.cyl_refl = np.append(cl.cyl_refl, REFL["pole"])
            self.agents.append(AgentSpec(f"rsu_{k}", AGENT_INFRASTRUCTURE, cfg.rsu_sensor, h,
                                         T_fixed=_se2(x, y, yaw, h)))
        # mast indices are only final once every RSU is placed (clearing shifts indices)
        n_cyl = len(cl.cylinders)
        rsus = [a for a in self.agents if a.vehicle < 0]
        for k, a in enumerate(rsus):
            i = self.agents.index(a)
            self.agents[i] = replace(a, mast=n_cyl - len(rsus) + k)

    def agent_infos(self) -> list[AgentInfo]:
        return [a.info() for a in self.agents]

    def _ground_refl(self, xy: np.ndarray) -> np.ndarray:
        on_road = points_in_rects(xy, self.net.road_rects)
        refl = np.where(on_road, REFL["road"], REFL["offroad"])
        # Painted road-edge lines are bright.
        for r in self.net.road_rects[:-1] if self.net.layout != "straight" else self.net.road_rects:
            c, s = np.cos(r[4]), np.sin(r[4])
            dx, dy = xy[:, 0] - r[0], xy[:, 1] - r[1]
            u, v = c * dx + s * dy, np.abs(-s * dx + c * dy)
            line = (np.abs(u) <= r[2] / 2) & (v > r[3] / 2 - 0.35) & (v < r[3] / 2 - 0.2)
            refl = np.where(line, 0.6, refl)
        return refl

    def sensor_pose(self, agent: AgentSpec, boxes: np.ndarray) -> np.ndarray:
        if agent.vehicle < 0:
            return np.array(agent.T_fixed, dtype=np.float64)
        b = boxes[agent.vehicle]
        return _se2(b[0], b[1], b[6], agent.sensor_height)

    # -- simulation ---------------------------------------------------------------------------
    def _capture(self) -> tuple[dict, dict, np.ndarray, np.ndarray, np.ndarray]:
        """Sweeps of every agent at the current time; GT candidates with per-agent hit counts."""
        tr, cl = self.traffic, self.clutter
        act = np.flatnonzero(tr.active)
        vboxes_all = tr.boxes()
        vboxes = vboxes_all[act]
        scene = Scene(boxes=np.vstack([vboxes, cl.boxes]),
                      box_refl=np.concatenate([tr.refl[act], cl.box_refl]),
                      cylinders=cl.cylinders, cyl_refl=cl.cyl_refl,
                      spheres=cl.spheres, sph_refl=cl.sph_refl, ground_refl=self._ground_refl)
        pts, poses = {}, {}
        counts = np.zeros((len(self.agents), len(act)), dtype=np.int64)
        pos_in_act = np.full(len(vboxes_all), -1)
        pos_in_act[act] = np.arange(len(act))
        for k, a in enumerate(self.agents):   # a handful of agents
            T = self.sensor_pose(a, vboxes_all)
            ex_b = np.array([pos_in_act[a.vehicle]]) if a.vehicle >= 0 else None
            ex_c = np.array([a.mast]) if a.mast >= 0 else None
            sw = cast(a.sensor, T, scene, self.rng_sensor, exclude_boxes=ex_b,
                      exclude_cylinders=ex_c)
            pts[a.name], poses[a.name] = sw.points, T
            h = sw.hit[(sw.hit >= 0) & (sw.hit < len(act))]
            counts[k] = np.bincount(h, minlength=len(act))
        return pts, poses, counts, act, vboxes

    def frames(self) -> Iterator[FrameData]:
        """Stream the scenario frame by frame (10 Hz)."""
        cfg, tr = self.cfg, self.traffic
        lat = cfg.noise.latency_frames
        history: dict[str, collections.deque] = {a.name: collections.deque(maxlen=lat + 1)
                                                 for a in self.agents}
        for f in range(-lat, cfg.n_frames):
            stamp = cfg.start_ns + f * FRAME_NS
            pts, poses, counts, act, vboxes = self._capture()
            for a in self.agents:
                history[a.name].append((stamp, pts[a.name], poses[a.name]))
            if f >= 0:
                seen = (counts >= cfg.min_points).any(axis=0)
                sel = np.flatnonzero(seen)
                out_pts, out_pose, out_true, out_stamp = {}, {}, {}, {}
                for k, a in enumerate(self.agents):
                    # first agent is the ego: never delayed
                    cap = history[a.name][0] if (lat and k > 0) else history[a.name][-1]
                    out_stamp[a.name], out_pts[a.name], out_true[a.name] = cap
                    out_pose[a.name] = perturb_pose(cap[2], cfg.noise, self.rng_noise)
                yield FrameData(
                    stamp_ns=stamp, points=out_pts, poses=out_pose, true_poses=out_true,
                    gt_boxes=vboxes[sel].copy(), gt_ids=tr.ids[act[sel]].copy(),
                    gt_classes=tr.class_names(act[sel]),
                    gt_points=counts[:, sel].sum(axis=0), sweep_stamps=out_stamp)
            tr.step()


def write_scenario(path: str | Path, scenario: Scenario,
                   frames: Iterator[FrameData] | None = None) -> dict[str, float]:
    """Write every frame of ``scenario`` through the project's bag writer; returns counters."""
    from v2x_ahd_ros.sim.bagio import open_writer

    frames = scenario.frames() if frames is None else frames
    n_frames = n_points = n_gt = 0
    with open_writer(path, scenario.agent_infos()) as w:
        w.write_agents()
        for fr in frames:
            for a in scenario.agents:
                w.write_sweep(a.name, fr.stamp_ns, fr.points[a.name], fr.poses[a.name])
                n_points += len(fr.points[a.name])
            w.write_ground_truth(fr.stamp_ns, fr.gt_boxes, fr.gt_ids, fr.gt_classes)
            n_frames += 1
            n_gt += len(fr.gt_ids)
    return {"frames": n_frames, "points": n_points, "gt_objects": n_gt}
