"""Training view of scenario bags (numpy only, streaming): per frame and ego, a CoopSample.

For each frame and chosen ego: the agents within the communication range (ego first, then by
distance, at most ``max_agents``), each agent's own cloud in its own sensor frame (student input),
the fused cloud of those agents in the ego frame (teacher input, early fusion), the GT boxes in the
ego frame whose centre lies inside the grid's x/y range, and the transforms T_ego_agent.

Ground truth of a sample (decided here, once, for training and evaluation alike):
- vehicles (every class but ``NON_VEHICLE_CLASSES``: car, van, truck, bus, ...) are the targets,
  with their class kept in ``gt_classes`` (the evaluator reports recall per class);
- pedestrians and cyclists (``NON_VEHICLE_CLASSES``) are never targets; they go to
  ``dontcare_boxes``: background for training, "don't care" for the evaluator (a detection on
  one is neither a TP nor a FP);
- a vehicle ego's own vehicle: the GT box that contains the ego sensor's BEV position (the
  sensor sits on its vehicle) is ``ego_box`` (the scenes list every vehicle an agent sees, the
  egos' own cars included). With ``keep_ego_box=False`` (``DataConfig.keep_ego_box``, false in
  the v2 config) it is removed from the GT: never a target, never a TP for that ego. The
  default True keeps the old GT, with which the shipped checkpoint was trained and measured.
  The agent list carries no vehicle size, so this is the route to the footprint in recorded
  data; a live node uses ``HeadConfig.ego_footprint_lw`` (model/ego_footprint.py).

Sensor-height normalization (docs/architecture.md): an agent's points get
``z += sensor_height - grid.ref_sensor_height``; the fused cloud and the GT boxes, being in the
ego frame, get the ego's shift. ``T_ego_agent`` are the true (unshifted) rigid transforms.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from v2x_ahd_ros.bag.layout import AgentInfo
from v2x_ahd_ros.bag.reader import BagReader, SceneFrame
from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.geometry import inv_se3, points_in_boxes, transform_boxes
from v2x_ahd_ros.model.ego_footprint import ego_box_index

__all__ = ["NON_VEHICLE_CLASSES", "CoopSample", "EgoSpec", "FrameIndex", "FrameKey",
           "build_sample", "delayed_frame", "ego_box_index", "every_kth_frame", "iter_samples",
           "select_egos"]

log = logging.getLogger(__name__)
T = TypeVar("T")

EgoSpec = str | Sequence[str]   # "vehicles" | "all" | "first" | explicit agent names
# Classes the model does not detect (never targets; "don't care" in evaluation).
NON_VEHICLE_CLASSES = frozenset({"pedestrian", "cyclist"})


@dataclass
class CoopSample:
    scenario: str
    stamp_ns: int
    ego: str
    agents: list[str]                     # ego first, then others within comm range
    agent_types: list[int]
    clouds: list[np.ndarray]              # own sensor frame, z-shift applied, (N_a, 4) float32
    T_ego_agent: np.ndarray               # (A, 4, 4) float64, ego -> identity
    fused: np.ndarray                     # (M, 4) float32 ego frame, ego z-shift applied
    gt_boxes: np.ndarray                  # (K, 7) ego frame, z-shift applied, inside grid range
    gt_ids: np.ndarray                    # (K,) int64
    gt_classes: list[str] = field(default_factory=list)   # (K,) class of each GT box
    # (D, 7) pedestrians/cyclists in the ego frame (z-shift applied): never targets
    dontcare_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    # (1, 7) the ego's own vehicle (in gt_boxes unless keep_ego_box=False), (0, 7) if unknown
    ego_box: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    # GT covers the grid and, when > 0, every box centred within this radius of the ego (set
    # for rotation augmentation, which crops to the grid only after rotating; see augment.py)
    label_radius: float = 0.0
    # (A,) float32 s, ego stamp - stamp of each agent's data (0 for the ego): set when the
    # agents' clouds come from earlier frames (simulated latency, data/latency.py); None = 0
    time_delay: np.ndarray | None = None


def select_egos(agents: Sequence[AgentInfo], present: Iterable[str], egos: EgoSpec) -> list[str]:
    """Egos for one frame among the agents ``present`` (with a sweep and a pose).

    ``"vehicles"``: every present vehicle; ``"all"``: every present agent, roadside units
    included; ``"first"``: the first present vehicle of the agent list (the first present agent
    when there is no vehicle); a list: those names, when present.
    """
    present = set(present)
    order = [a for a in agents if a.name in present]
    if isinstance(egos, str):
        if egos == "vehicles":
            return [a.name for a in order if a.is_vehicle]
        if egos == "all":
            return [a.name for a in order]
        if egos == "first":
            veh = [a.name for a in order if a.is_vehicle]
            return veh[:1] if veh else [a.name for a in order[:1]]
        raise ValueError(
            f"egos must be 'vehicles', 'all', 'first' or a list of agent names, got {egos!r}")
    return [n for n in egos if n in present]


def delayed_frame(frame: SceneFrame, ego: str, sources: Mapping[str, SceneFrame]) -> SceneFrame:
    """``frame`` as the ego receives it late: the ego's cloud, pose and the GT from ``frame``,
    every other agent's cloud and pose from its entry of ``sources`` (the earlier frame its
    data is from); an agent without an entry is not heard. The stamp stays the ego's."""
    clouds = {n: f.clouds[n] for n, f in sources.items() if n != ego and n in f.clouds}
    poses = {n: f.poses[n] for n, f in sources.items() if n != ego and n in f.poses}
    if ego in frame.clouds:
        clouds[ego] = frame.clouds[ego]
    if ego in frame.poses:
        poses[ego] = frame.poses[ego]
    return SceneFrame(frame.stamp_ns, clouds, poses, frame.gt_boxes, frame.gt_ids,
                      frame.gt_classes)


def build_sample(frame: SceneFrame, agents: Sequence[AgentInfo], ego: str, grid: GridSpec,
                 comm_range: float = 70.0, max_agents: int = 5, scenario: str = "",
                 min_box_points: int = 0, label_radius: float = 0.0,
                 keep_ego_box: bool = True) -> CoopSample | None:
    """One CoopSample, or None when the ego has no pose in ``frame`` (a missing ego cloud
    becomes an empty one).

    The bag's GT already holds the objects hit by any agent. ``min_box_points`` > 0 further
    keeps only boxes with that many points of the fused cloud (of the agents in range) inside.
    ``label_radius`` > 0 also keeps boxes centred within that distance of the ego, outside the
    grid (for rotation augmentation; the augmenter crops to the grid after rotating).
    ``keep_ego_box=False`` removes the ego's own vehicle from the GT (module docstring).
    """
    info = {a.name: a for a in agents}
    if ego not in frame.poses or ego not in info:
        return None
    usable = [n for n in frame.poses if n in info and (n in frame.clouds or n == ego)]
    others = [n for n in usable if n != ego]
    names = [ego] + others
    T_map = np.stack([frame.poses[n] for n in names])                    # (A, 4, 4)
    dist = np.linalg.norm(T_map[:, :2, 3] - T_map[0, :2, 3], axis=1)     # planar, as the peers
    keep = np.flatnonzero(dist <= comm_range)
    keep = keep[np.argsort(dist[keep], kind="stable")][:max(1, max_agents)]  # ego (d=0) first
    if keep[0] != 0:
        keep = np.concatenate([[0], keep[keep != 0]])[:max(1, max_agents)]
    names = [names[i] for i in keep]
    T_ego_agent = inv_se3(T_map[0]) @ T_map[keep]
    T_ego_agent[0] = np.eye(4)
    ref = grid.ref_sensor_height
    ego_shift = np.float32(info[ego].sensor_height - ref)
    clouds, fused_parts = [], []
    for n, T in zip(names, T_ego_agent, strict=True):  # loop over agents, not points
        pts = frame.clouds.get(n, np.zeros((0, 4), np.float32))
        own = pts.astype(np.float32, copy=True)
        own[:, 2] += np.float32(info[n].sensor_height - ref)
        clouds.append(own)
        f = pts.astype(np.float32, copy=True)
        f[:, :3] = (pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        fused_parts.append(f)
    fused = np.concatenate(fused_parts) if fused_parts else np.zeros((0, 4), np.float32)
    fused[:, 2] += ego_shift
    boxes = frame.gt_boxes.reshape(-1, 7).astype(np.float64)
    ids = frame.gt_ids.reshape(-1)
    classes = np.asarray(list(frame.gt_classes) if frame.gt_classes is not None else [],
                         dtype=object)
    if classes.shape[0] != boxes.shape[0]:      # a reader without classes: all vehicles
        classes = np.full(boxes.shape[0], "vehicle", dtype=object)
    b = (transform_boxes(inv_se3(T_map[0]), boxes) if boxes.shape[0] else np.zeros((0, 7)))
    b[:, 2] += float(ego_shift)
    inside = ((b[:, 0] >= grid.x_range[0]) & (b[:, 0] < grid.x_range[1])
              & (b[:, 1] >= grid.y_range[0]) & (b[:, 1] < grid.y_range[1]))
    if label_radius > 0:
        inside |= np.hypot(b[:, 0], b[:, 1]) <= label_radius
    b, ids, classes = b[inside], ids[inside], classes[inside]
    vehicle = ~np.isin(classes.astype(str), sorted(NON_VEHICLE_CLASSES))
    dontcare = b[~vehicle]
    b, ids, classes = b[vehicle], ids[vehicle], classes[vehicle]
    ego_box = np.zeros((0, 7))
    if info[ego].is_vehicle and b.shape[0]:
        own = ego_box_index(b)
        if own is not None:
            ego_box = b[own:own + 1]
            if not keep_ego_box:
                rest = np.arange(b.shape[0]) != own
                b, ids, classes = b[rest], ids[rest], classes[rest]
    if min_box_points > 0 and b.shape[0]:
        hit = points_in_boxes(fused, b) >= min_box_points
        b, ids, classes = b[hit], ids[hit], classes[hit]
    boxes = b
    return CoopSample(scenario=scenario, stamp_ns=int(frame.stamp_ns), ego=ego, agents=names,
                      agent_types=[int(info[n].agent_type) for n in names], clouds=clouds,
                      T_ego_agent=T_ego_agent, fused=fused, gt_boxes=boxes,
                      gt_ids=ids.astype(np.int64), gt_classes=[str(c) for c in classes],
                      dontcare_boxes=dontcare, ego_box=ego_box, label_radius=float(label_radius))



def iter_samples(bag_paths: Iterable[str | Path] | str | Path, grid: GridSpec,
                 comm_range: float = 70.0, egos: EgoSpec = "vehicles", max_agents: int = 5,
                 *, strict: bool = False, min_box_points: int = 0,
                 label_radius: float = 0.0, keep_ego_box: bool = True) -> Iterator[CoopSample]:
    """Stream CoopSamples of every frame of every bag, one per chosen ego."""
    if isinstance(bag_paths, (str, Path)):
        bag_paths = [bag_paths]
    for path in bag_paths:
        reader = BagReader(path, strict=strict)
        agents = reader.agents
        n = 0
        for frame in reader.frames():
            present = [a for a in frame.clouds if a in frame.poses]
            for ego in select_egos(agents, present, egos):
                s = build_sample(frame, agents, ego, grid, comm_range, max_agents, reader.name,
                                 min_box_points, label_radius, keep_ego_box)
                if s is not None:
                    n += 1
                    yield s
        if n == 0:
            log.warning("%s: no training sample (egos=%r; reader problems: %s)", path, egos,
                        reader.stats.skipped())


def every_kth_frame(items: Iterable[T], k: int,
                    key: Callable[[T], CoopSample] | None = None) -> Iterator[T]:
    """Items of every k-th frame (distinct stamp) of each scenario, every ego of a kept frame,
    in stream order; the first frame is kept. ``key`` picks the sample of an item (e.g. of a
    (sample, delays) pair)."""
    if k < 1:
        raise ValueError(f"frame stride {k} must be >= 1")
    seen: dict[str, tuple[int, int]] = {}          # scenario -> (last stamp, frames before it)
    for item in items:
        s = key(item) if key is not None else item
        last, n = seen.get(s.scenario, (None, -1))
        if last != s.stamp_ns:
            last, n = s.stamp_ns, n + 1
            seen[s.scenario] = (last, n)
        if n % k == 0:
            yield item


@dataclass(frozen=True)
class FrameKey:
    bag: str
    stamp_ns: int
    ego: str
    log_range: tuple[int, int]


class FrameIndex:
    """(bag, stamp, ego) triples of a set of bags, built without decoding clouds."""

    def __init__(self, keys: Sequence[FrameKey]) -> None:
        self.keys = list(keys)

    @classmethod
    def build(cls, bag_paths: Iterable[str | Path] | str | Path, egos: EgoSpec = "vehicles",
              *, strict: bool = False) -> FrameIndex:
        if isinstance(bag_paths, (str, Path)):
            bag_paths = [bag_paths]
        keys = []
        for path in bag_paths:
            reader = BagReader(path, strict=strict)
            for fi in reader.scan():
                for ego in select_egos(reader.agents, fi.sweeps, egos):
                    keys.append(FrameKey(str(path), fi.stamp_ns, ego, fi.log_range))
        return cls(keys)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> FrameKey:
        return self.keys[i]

    def __iter__(self) -> Iterator[FrameKey]:
        return iter(self.keys)

    def bags(self) -> list[str]:
        return sorted({k.bag for k in self.keys})

    def save(self, path: str | Path) -> None:
        rows = [[k.bag, k.stamp_ns, k.ego, list(k.log_range)] for k in self.keys]
        Path(path).write_text(json.dumps({"format": "v2x_ahd_frame_index/1", "keys": rows}))

    @classmethod
    def load(cls, path: str | Path) -> FrameIndex:
        d = json.loads(Path(path).read_text())
        if d.get("format") != "v2x_ahd_frame_index/1":
            raise ValueError(f"{path}: not a frame index (format {d.get('format')!r})")
        return cls([FrameKey(b, int(s), e, (int(lr[0]), int(lr[1]))) for b, s, e, lr in d["keys"]])
