"""Scenario configuration, the per-frame simulation loop, and writing a scenario to a bag.

Two generator versions (``ScenarioConfig.generator``): 1 is the generator the committed sample
bags and the shipped checkpoint were made with (solid-box vehicles on a flat plane; kept
bit-for-bit so those bags regenerate as they are); 2 (the default) builds vehicles from parts
with materials (sim/vehicles.py), sizes from published dataset statistics, parked vehicles
along the kerbs (parallel and 30-60 degree echelon), pedestrians and cyclists (sim/actors.py,
in the ground truth with their class), a ground with slopes, crown, kerbs, sidewalks and lane
markings (sim/ground.py), roadside units at any heading, and the new default sensors.

``Scenario(cfg)`` builds the world from one ``numpy.random.Generator`` seeded with ``cfg.seed``
(road network -> clutter -> traffic -> agents -> per-frame sweeps, always in that order), so a
seed fully determines the output. ``Scenario.frames()`` streams ``FrameData`` (pure numpy);
``write_scenario`` is the thin adapter to the bag writer.
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE, AGENT_VEHICLE, AgentInfo
from v2x_ahd_ros.sim.actors import Actors
from v2x_ahd_ros.sim.ground import Ground, build_ground, kerb_boxes
from v2x_ahd_ros.sim.lidar import PRESETS, Scene, SensorModel, cast
from v2x_ahd_ros.sim.materials import Material, props_array
from v2x_ahd_ros.sim.noise import NoiseConfig, perturb_pose
from v2x_ahd_ros.sim.roads import LAYOUTS, RoadNetwork, build_network, points_in_rects
from v2x_ahd_ros.sim.vehicles import VehicleParts, object_templates, place_parts
from v2x_ahd_ros.sim.world import (
    REFL,
    Clutter,
    Parked,
    Traffic,
    add_boundaries,
    build_clutter,
    park_vehicles,
)

GENERATORS = (1, 2)
# The cast grew material ids, per-primitive owners and a ground height field (sim/lidar.py,
# the sensor helper's side); until a build has them, generator 2 falls back to reflectivities
# per primitive and a flat ground (same world otherwise).
_SCENE_FIELDS = {f.name for f in fields(Scene)}
CAST_HAS_GROUND = "ground" in _SCENE_FIELDS
_MAT_MEAN = props_array("refl_mean")


def _default_sensors() -> tuple[SensorModel, SensorModel]:
    try:
        from v2x_ahd_ros.sim import sensors as _s  # the sensor helper's datasheet presets
        veh, rsu = _s.DEFAULT_VEHICLE_SENSOR, _s.DEFAULT_RSU_SENSOR
    except (ImportError, AttributeError):
        veh, rsu = "vehicle64", "rsu128"
    # the defaults are preset names (or models)
    return (PRESETS[veh] if isinstance(veh, str) else veh,
            PRESETS[rsu] if isinstance(rsu, str) else rsu)

__all__ = ["AgentSpec", "FrameData", "Scenario", "ScenarioConfig", "WorldScene",
           "write_scenario"]

FRAME_NS = 100_000_000           # 10 Hz
START_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True)
class ScenarioConfig:
    seed: int = 0
    layout: str = "cross"                     # straight | cross | tjunction
    n_frames: int = 100
    n_vehicles: int | None = None             # None: drawn from vehicles_range (moving ones)
    vehicles_range: tuple[int, int] | None = None   # None: (10, 60) generator 1, (20, 60) 2
    n_cavs: int = 3                           # 1-5 connected vehicles
    n_rsus: int = 0                           # 0-2 roadside units (junction layouts)
    # None: vehicle32 / rsu64 for generator 1, the datasheet defaults for generator 2
    vehicle_sensor: SensorModel | None = None
    rsu_sensor: SensorModel | None = None
    vehicle_sensor_height: float = 1.8
    rsu_height_range: tuple[float, float] = (4.0, 6.0)
    min_points: int = 1                       # GT: hit by >= min_points points of one agent
    clutter_density: float = 1.0
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    start_ns: int = START_NS
    generator: int = 2                        # 1: the sample bags' generator, 2: parts, ground
    pedestrians_range: tuple[int, int] = (6, 30)   # generator 2 only
    cyclists_range: tuple[int, int] = (2, 10)      # generator 2 only
    parking: bool = True                            # generator 2: parking strips along kerbs
    # Bag only: x, y, z rounded to a power-of-two step <= this (ScenarioWriter quantize_m);
    # None stores the points exactly. The committed samples use it to stay small.
    bag_quantize_m: float | None = None

    def __post_init__(self) -> None:
        if self.generator not in GENERATORS:
            raise ValueError(f"generator must be one of {GENERATORS}, got {self.generator}")
        veh, rsu = (PRESETS["vehicle32"], PRESETS["rsu64"]) if self.generator == 1 else (
            _default_sensors())
        if self.vehicle_sensor is None:
            object.__setattr__(self, "vehicle_sensor", veh)
        if self.rsu_sensor is None:
            object.__setattr__(self, "rsu_sensor", rsu)
        if self.vehicles_range is None:
            object.__setattr__(self, "vehicles_range", (10, 60) if self.generator == 1
                               else (20, 60))
        for nm in ("pedestrians_range", "cyclists_range"):
            lo_, hi_ = getattr(self, nm)
            if not 0 <= lo_ <= hi_:
                raise ValueError(f"bad {nm} {getattr(self, nm)}")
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


@dataclass
class WorldScene:
    """Generator 2's world at one instant (``Scenario.world_scene``).

    ``scene``: the Scene to cast into; ``objects`` (N, 7) every object (moving, parked,
    pedestrians, cyclists; z = centre); the first ``n_part_boxes`` scene boxes are object parts,
    part k of object ``part_object[k]`` and of candidate GT row ``part_row[k]``; ``gt_boxes``,
    ``gt_ids``, ``gt_classes``: the active objects (the ground-truth candidates)."""

    scene: Scene
    objects: np.ndarray
    part_object: np.ndarray
    n_part_boxes: int
    part_row: np.ndarray
    gt_boxes: np.ndarray
    gt_ids: np.ndarray
    gt_classes: list[str]

    def own_parts(self, vehicle: int) -> np.ndarray | None:
        """Scene box indices of object ``vehicle``'s parts (a sensor never sees its own car)."""
        return np.flatnonzero(self.part_object == vehicle) if vehicle >= 0 else None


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
        v2 = cfg.generator >= 2
        parking = 0.0
        if v2 and cfg.parking:   # no strip / parallel only / deep enough for echelon parking
            parking = float(rng.choice([0.0, 2.6, 5.4], p=[0.1, 0.25, 0.65]))
        # Generator 2: straight roads from residential (1 lane per direction) to arterial (3).
        self.net: RoadNetwork = build_network(cfg.layout, rng, parking=parking,
                                              straight_lanes=(1, 3) if v2 else (2, 3))
        self.ground: Ground | None = None
        if v2:
            self.ground = build_ground(self.net, rng, flat=not CAST_HAS_GROUND)
            walk = self.ground.sidewalk + self.ground.kerb_w + 0.3
            self.clutter: Clutter = build_clutter(self.net, rng, density=cfg.clutter_density,
                                                  sidewalk=walk)
            # Own stream (seeded from the seed): the rest of the world stays as it was drawn.
            self.clutter = add_boundaries(self.clutter, self.net,
                                          np.random.default_rng([cfg.seed, 0xB0DE]),
                                          sidewalk=walk, density=cfg.clutter_density)
        else:
            self.clutter = build_clutter(self.net, rng, density=cfg.clutter_density)
        n_veh = cfg.n_vehicles
        if n_veh is None:
            n_veh = int(rng.integers(cfg.vehicles_range[0], cfg.vehicles_range[1] + 1))
        n_veh = max(n_veh, cfg.n_cavs)
        self.traffic = Traffic(self.net, rng, n_veh, cfg.n_cavs,
                               horizon_s=(cfg.n_frames + cfg.noise.latency_frames) * 0.1,
                               generator=cfg.generator)
        if v2:
            self._init_v2()
        self.agents: list[AgentSpec] = []
        cav_idx = np.flatnonzero(self.traffic.cav)
        for k, vi in enumerate(cav_idx):
            self.agents.append(AgentSpec(f"cav_{k}", AGENT_VEHICLE, cfg.vehicle_sensor,
                                         cfg.vehicle_sensor_height, vehicle=int(vi)))
        self._place_rsus()

    # -- set-up -------------------------------------------------------------------------------
    def _init_v2(self) -> None:
        """Generator 2: parked vehicles, pedestrians and cyclists, parts, kerbs, seated clutter."""
        cfg, rng, tr, gr = self.cfg, self.rng, self.traffic, self.ground
        assert gr is not None
        self.parked: Parked = park_vehicles(self.net, rng)
        P = len(self.parked.classes)
        self.parked_ids = tr.next_id + np.arange(P, dtype=np.int64)
        tr.next_id += P
        n_ped = int(rng.integers(cfg.pedestrians_range[0], cfg.pedestrians_range[1] + 1))
        n_cyc = int(rng.integers(cfg.cyclists_range[0], cfg.cyclists_range[1] + 1))
        self.actors = Actors(gr, rng, n_ped, n_cyc, tr.next_id)
        tr.next_id += len(self.actors)
        pb = self.parked.boxes.copy()
        pb[:, 2] += gr.height(pb[:, :2])
        self.parked_boxes = pb
        nv = len(tr.s)
        t_mov = object_templates(tr.dims, tr.class_names(np.arange(nv)), rng)
        t_par = object_templates(pb[:, 3:6], self.parked.classes, rng)
        t_act = object_templates(self.actors.dims, self.actors.class_names(), rng)
        t_par.owner = t_par.owner + nv
        t_act.owner = t_act.owner + nv + P
        self.tmpl = VehicleParts(*(np.concatenate([getattr(t, f) for t in (t_mov, t_par, t_act)])
                                   for f in ("boxes", "mat", "refl_scale", "owner", "part")))
        self.kerbs = kerb_boxes(gr, rng)
        _seat_clutter(self.clutter, gr)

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
            z_g = 0.0
            if self.ground is not None:
                # A roadside unit's frame has no reason to follow the roads: any heading.
                yaw = float(rng.uniform(-np.pi, np.pi))
                z_g = float(self.ground.height(np.array([[x, y]]))[0])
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
                if len(cl.cyl_kind) == len(far):
                    cl.cyl_kind = [kd for kd, kp in zip(cl.cyl_kind, far, strict=True) if kp]
            if len(cl.spheres):
                far = np.hypot(cl.spheres[:, 0] - x, cl.spheres[:, 1] - y) > cl.spheres[:, 3] + 0.5
                cl.spheres, cl.sph_refl = cl.spheres[far], cl.sph_refl[far]
            z0 = z_g - 0.1 if self.ground is not None else 0.0
            cl.cylinders = np.vstack([cl.cylinders, [[x, y, 0.15, z0, z_g + h - 0.3]]])
            cl.cyl_refl = np.append(cl.cyl_refl, REFL["pole"])
            cl.cyl_kind = [*cl.cyl_kind, "mast"]
            self.agents.append(AgentSpec(f"rsu_{k}", AGENT_INFRASTRUCTURE, cfg.rsu_sensor, h,
                                         T_fixed=_se2(x, y, yaw, z_g + h)))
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
        if self.ground is not None:   # generator 2: boxes stand on the ground (z = centre)
            return _se2(b[0], b[1], b[6], b[2] - b[5] / 2 + agent.sensor_height)
        return _se2(b[0], b[1], b[6], agent.sensor_height)

    # -- simulation ---------------------------------------------------------------------------
    def _capture(self) -> tuple[dict, dict, np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """Sweeps of every agent at the current time; GT candidates (boxes, ids, classes) with
        per-agent hit counts."""
        if self.ground is not None:
            return self._capture_v2()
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
        return pts, poses, counts, vboxes, tr.ids[act], tr.class_names(act)

    def object_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Generator 2: boxes (N, 7) of every object (moving vehicles, parked vehicles,
        pedestrians and cyclists, in that order; z = centre over the ground) and their
        active mask (vehicles that left the map are inactive)."""
        tr, gr = self.traffic, self.ground
        assert gr is not None
        vb = tr.boxes()
        vb[:, 2] += gr.height(vb[:, :2])
        boxes = np.vstack([vb, self.parked_boxes, self.actors.boxes()])
        active = np.concatenate([tr.active, np.ones(len(boxes) - len(vb), dtype=bool)])
        return boxes, active

    def object_ids_classes(self) -> tuple[np.ndarray, list[str]]:
        tr = self.traffic
        ids = np.concatenate([tr.ids, self.parked_ids, self.actors.ids])
        return ids, [*tr.class_names(np.arange(len(tr.s))), *self.parked.classes,
                     *self.actors.class_names()]

    def world_scene(self) -> WorldScene:
        """Generator 2: the world at the current time as one material Scene (objects from
        parts with owners = candidate GT rows, kerbs, clutter, the ground), shared by every
        agent's cast. The realism report and tools may cast into it with ``sensor_pose``."""
        cl, gr = self.clutter, self.ground
        if gr is None:
            raise ValueError("world_scene needs generator 2 (this scenario is generator 1)")
        obj, active = self.object_boxes()
        ids_all, cls_all = self.object_ids_classes()
        cand = np.flatnonzero(active)
        row = np.full(len(obj), -1, dtype=np.int64)
        row[cand] = np.arange(len(cand))
        parts = place_parts(self.tmpl, obj).take(active[self.tmpl.owner])
        n_parts = len(parts)
        owner_row = row[parts.owner]
        kerb_m, n_k = int(Material.CONCRETE), len(self.kerbs)
        box_kind_mat = {"building": Material.BUILDING, "wall": Material.CONCRETE,
                        "hedge": Material.VEGETATION, "fence": Material.BARK}
        cl_mat = np.array([int(box_kind_mat.get(k, Material.BUILDING)) for k in cl.box_kind],
                          dtype=np.int64)
        cyl_kind_mat = {"trunk": Material.BARK, "pole": Material.POLE, "mast": Material.POLE}
        cyl_mat = np.array([int(cyl_kind_mat.get(k, Material.POLE)) for k in cl.cyl_kind],
                           dtype=np.int64).reshape(-1)
        if len(cyl_mat) != len(cl.cylinders):
            cyl_mat = np.full(len(cl.cylinders), int(Material.POLE), dtype=np.int64)
        mean = _MAT_MEAN
        boxes = np.vstack([parts.boxes, self.kerbs.reshape(-1, 7), cl.boxes])
        box_mat = np.concatenate([parts.mat, np.full(n_k, kerb_m), cl_mat]).astype(np.int64)
        cl_scale = cl.box_refl / np.maximum(mean[cl_mat], 1e-6) if len(cl_mat) else np.zeros(0)
        # Clutter keeps its per-object jitter (around the material's mean) as the scale.
        cl_scale = np.clip(cl_scale / np.maximum(cl_scale.mean() if len(cl_scale) else 1, 1e-6),
                           0.3, 3.0)
        box_scale = np.concatenate([parts.refl_scale, np.ones(n_k), cl_scale])
        box_owner = np.concatenate([owner_row, np.full(len(boxes) - n_parts, -1)])
        sph_mat = np.full(len(cl.spheres), int(Material.FOLIAGE), dtype=np.int64)
        scene = _scene(
            boxes=boxes, box_refl=np.clip(mean[box_mat] * box_scale, 0.0, 1.0),
            box_mat=box_mat, box_refl_scale=box_scale, box_owner=box_owner,
            cylinders=cl.cylinders, cyl_refl=mean[cyl_mat], cyl_mat=cyl_mat,
            cyl_owner=np.full(len(cl.cylinders), -1, dtype=np.int64),
            spheres=cl.spheres, sph_refl=mean[sph_mat], sph_mat=sph_mat,
            ground=gr if CAST_HAS_GROUND else None,
            ground_refl=lambda xy: mean[gr.material(xy)])
        return WorldScene(scene=scene, objects=obj, part_object=parts.owner,
                          n_part_boxes=n_parts, part_row=owner_row, gt_boxes=obj[cand],
                          gt_ids=ids_all[cand], gt_classes=[cls_all[i] for i in cand])

    def _capture_v2(self) -> tuple[dict, dict, np.ndarray, np.ndarray, np.ndarray, list[str]]:
        ws = self.world_scene()
        pts, poses = {}, {}
        counts = np.zeros((len(self.agents), len(ws.gt_ids)), dtype=np.int64)
        for k, a in enumerate(self.agents):   # a handful of agents
            T = self.sensor_pose(a, ws.objects)
            ex_c = np.array([a.mast]) if a.mast >= 0 else None
            sw = cast(a.sensor, T, ws.scene, self.rng_sensor,
                      exclude_boxes=ws.own_parts(a.vehicle), exclude_cylinders=ex_c)
            pts[a.name], poses[a.name] = sw.points, T
            h = sw.hit[(sw.hit >= 0) & (sw.hit < ws.n_part_boxes)]
            counts[k] = np.bincount(ws.part_row[h], minlength=len(ws.gt_ids))
        return pts, poses, counts, ws.gt_boxes, ws.gt_ids, ws.gt_classes

    def frames(self) -> Iterator[FrameData]:
        """Stream the scenario frame by frame (10 Hz)."""
        cfg, tr = self.cfg, self.traffic
        lat = cfg.noise.latency_frames
        history: dict[str, collections.deque] = {a.name: collections.deque(maxlen=lat + 1)
                                                 for a in self.agents}
        for f in range(-lat, cfg.n_frames):
            stamp = cfg.start_ns + f * FRAME_NS
            pts, poses, counts, cboxes, cids, ccls = self._capture()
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
                    gt_boxes=cboxes[sel].copy(), gt_ids=cids[sel].copy(),
                    gt_classes=[ccls[i] for i in sel],
                    gt_points=counts[:, sel].sum(axis=0), sweep_stamps=out_stamp)
            tr.step()
            if self.ground is not None:
                self.actors.step(tr.dt)


def _scene(**kw: object) -> Scene:
    """A Scene with the fields this build's cast knows (see CAST_HAS_GROUND)."""
    return Scene(**{k: v for k, v in kw.items() if k in _SCENE_FIELDS})  # type: ignore[arg-type]


def _seat_clutter(cl: Clutter, ground: Ground) -> None:
    """Put static clutter on the height field: a box reaches 0.3 m below the lowest ground
    under its corners, its top stays its height above the ground at its centre."""
    if len(cl.boxes):
        b = cl.boxes
        c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
        hx, hy = b[:, 3] / 2, b[:, 4] / 2
        corners = np.concatenate([np.column_stack([b[:, 0] + sx * c * hx - sy * s * hy,
                                                   b[:, 1] + sx * s * hx + sy * c * hy])
                                  for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1))])
        g_lo = ground.height(corners).reshape(4, -1).min(axis=0) - 0.3
        top = ground.height(b[:, :2]) + b[:, 5]
        cl.boxes = b.copy()
        cl.boxes[:, 2], cl.boxes[:, 5] = (g_lo + top) / 2, top - g_lo
    if len(cl.cylinders):
        g = ground.height(cl.cylinders[:, :2])
        cl.cylinders = cl.cylinders.copy()
        cl.cylinders[:, 3] += g - 0.1
        cl.cylinders[:, 4] += g
    if len(cl.spheres):
        cl.spheres = cl.spheres.copy()
        cl.spheres[:, 2] += ground.height(cl.spheres[:, :2])


def write_scenario(path: str | Path, scenario: Scenario,
                   frames: Iterator[FrameData] | None = None) -> dict[str, float]:
    """Write every frame of ``scenario`` through the project's bag writer; returns counters."""
    from v2x_ahd_ros.sim.bagio import open_writer

    frames = scenario.frames() if frames is None else frames
    n_frames = n_points = n_gt = 0
    with open_writer(path, scenario.agent_infos(), scenario.cfg.bag_quantize_m) as w:
        if scenario.cfg.generator >= 2:
            # metadata.yaml custom_data: which generator made the bag (absent = generator 1, so
            # regenerated sample bags stay byte-identical). The writer has no public hook yet.
            inner = getattr(w, "_writer", None)
            if inner is not None and hasattr(inner, "set_custom_data"):
                inner.set_custom_data("v2x_ahd_ros.generator", str(scenario.cfg.generator))
        w.write_agents()
        for fr in frames:
            for a in scenario.agents:
                w.write_sweep(a.name, fr.stamp_ns, fr.points[a.name], fr.poses[a.name])
                n_points += len(fr.points[a.name])
            w.write_ground_truth(fr.stamp_ns, fr.gt_boxes, fr.gt_ids, fr.gt_classes)
            n_frames += 1
            n_gt += len(fr.gt_ids)
    return {"frames": n_frames, "points": n_points, "gt_objects": n_gt}
