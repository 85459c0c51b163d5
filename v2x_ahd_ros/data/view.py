"""Training view of scenario bags (numpy only, streaming): per frame and ego, a CoopSample.

For each frame and chosen ego: the agents within the communication range (ego first, then by
distance, at most ``max_agents``), each agent's own cloud in its own sensor frame (student input),
the fused cloud of those agents in the ego frame (teacher input, early fusion), the GT boxes in the
ego frame whose centre lies inside the grid's x/y range, and the transforms T_ego_agent.

Sensor-height normalization (docs/architecture.md): an agent's points get
``z += sensor_height - grid.ref_sensor_height``; the fused cloud and the GT boxes, being in the
ego frame, get the ego's shift. ``T_ego_agent`` are the true (unshifted) rigid transforms.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from v2x_ahd_ros.bag.layout import AgentInfo
from v2x_ahd_ros.bag.reader import BagReader, SceneFrame
from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.geometry import inv_se3, points_in_boxes, transform_boxes

__all__ = ["CoopSample", "EgoSpec", "FrameIndex", "FrameKey", "build_sample", "iter_samples",
           "select_egos"]

log = logging.getLogger(__name__)

EgoSpec = str | Sequence[str]   # "vehicles" | "first" | explicit agent names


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


def select_egos(agents: Sequence[AgentInfo], present: Iterable[str], egos: EgoSpec) -> list[str]:
    """Egos for one frame among the agents ``present`` (with a sweep and a pose).

    ``"vehicles"``: every present vehicle; ``"first"``: the first present vehicle of the agent
    list (the first present agent when there is no vehicle); a list: those names, when present.
    """
    present = set(present)
    order = [a for a in agents if a.name in present]
    if isinstance(egos, str):
        if egos == "vehicles":
            return [a.name for a in order if a.is_vehicle]
        if egos == "first":
            veh = [a.name for a in order if a.is_vehicle]
            return veh[:1] if veh else [a.name for a in order[:1]]
        raise ValueError(f"egos must be 'vehicles', 'first' or a list of agent names, got {egos!r}")
    return [n for n in egos if n in present]


def build_sample(frame: SceneFrame, agents: Sequence[AgentInfo], ego: str, grid: GridSpec,
                 comm_range: float = 70.0, max_agents: int = 5, scenario: str = "",
                 min_box_points: int = 0) -> CoopSample | None:
    """One CoopSample, or None when the ego has no pose in ``frame`` (a missing ego cloud
    becomes an empty one).

    The bag's GT already holds the objects hit by any agent. ``min_box_points`` > 0 further
    keeps only boxes with that many points of the fused cloud (of the agents in range) inside.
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
    boxes = frame.gt_boxes.reshape(-1, 7)
    ids = frame.gt_ids.reshape(-1)
    if boxes.shape[0]:
        b = transform_boxes(inv_se3(T_map[0]), boxes.astype(np.float64))
        b[:, 2] += float(ego_shift)
        inside = ((b[:, 0] >= grid.x_range[0]) & (b[:, 0] < grid.x_range[1])
                  & (b[:, 1] >= grid.y_range[0]) & (b[:, 1] < grid.y_range[1]))
        boxes, ids = b[inside], ids[inside]
        if min_box_points > 0 and boxes.shape[0]:
            hit = points_in_boxes(fused, boxes) >= min_box_points
            boxes, ids = boxes[hit], ids[hit]
    else:
        boxes = np.zeros((0, 7))
    return CoopSample(scenario=scenario, stamp_ns=int(frame.stamp_ns), ego=ego, agents=names,
                      agent_types=[int(info[n].agent_type) for n in names], clouds=clouds,
                      T_ego_agent=T_ego_agent, fused=fused, gt_boxes=boxes,
                      gt_ids=ids.astype(np.int64))


def iter_samples(bag_paths: Iterable[str | Path] | str | Path, grid: GridSpec,
                 comm_range: float = 70.0, egos: EgoSpec = "vehicles", max_agents: int = 5,
                 *, strict: bool = False, min_box_points: int = 0) -> Iterator[CoopSample]:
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
                                 min_box_points)
                if s is not None:
                    n += 1
                    yield s
        if n == 0:
            log.warning("%s: no training sample (egos=%r; reader problems: %s)", path, egos,
                        reader.stats.skipped())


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
