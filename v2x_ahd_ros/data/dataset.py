"""PyTorch map-style Dataset over a FrameIndex, and collate into a typed CoopBatch.

Items are read lazily: each ``__getitem__`` reads one frame through the bag's chunk index (only
the chunks of that frame), with a small LRU of BagReader objects; whole bags are never loaded.
Grid clipping of points is left to the pillarizer.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from v2x_ahd_ros.bag.reader import BagReader, SceneFrame
from v2x_ahd_ros.bag.scenes import FrameInfo
from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.data.latency import LatencySim, frame_period_ns, source_frames
from v2x_ahd_ros.data.view import (
    CoopSample,
    EgoSpec,
    FrameIndex,
    FrameKey,
    build_sample,
    delayed_frame,
)

__all__ = ["CoopBatch", "CoopDataset", "collate"]

log = logging.getLogger(__name__)


@dataclass
class CoopBatch:
    points: torch.Tensor                 # (P, 5) float32: flattened batch-agent index, x, y, z, i
    record_len: torch.Tensor             # (B,) int64: agents per sample
    T_ego_agent: torch.Tensor            # (sum A, 4, 4) float32
    fused_points: torch.Tensor           # (Q, 5) float32: batch index, x, y, z, i
    gt_boxes: list[torch.Tensor]         # B x (K_b, 7) float32, ego frame
    gt_ids: list[torch.Tensor]           # B x (K_b,) int64
    agent_types: torch.Tensor            # (sum A,) int64
    scenario: list[str] = field(default_factory=list)
    stamp_ns: list[int] = field(default_factory=list)
    ego: list[str] = field(default_factory=list)
    agents: list[list[str]] = field(default_factory=list)
    gt_classes: list[list[str]] = field(default_factory=list)     # B x (K_b,) class names
    dontcare_boxes: list[torch.Tensor] = field(default_factory=list)  # B x (D_b, 7) float32
    ego_boxes: list[torch.Tensor] = field(default_factory=list)   # B x (0 or 1, 7) own vehicle
    # (sum A,) float32 s, ego stamp - each agent's data stamp; None = 0 (no simulated latency)
    time_delay: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.record_len.shape[0])

    def to(self, device: torch.device | str) -> CoopBatch:
        return CoopBatch(
            points=self.points.to(device), record_len=self.record_len.to(device),
            T_ego_agent=self.T_ego_agent.to(device), fused_points=self.fused_points.to(device),
            gt_boxes=[b.to(device) for b in self.gt_boxes],
            gt_ids=[i.to(device) for i in self.gt_ids],
            agent_types=self.agent_types.to(device), scenario=self.scenario,
            stamp_ns=self.stamp_ns, ego=self.ego, agents=self.agents,
            gt_classes=self.gt_classes,
            dontcare_boxes=[b.to(device) for b in self.dontcare_boxes],
            ego_boxes=[b.to(device) for b in self.ego_boxes],
            time_delay=None if self.time_delay is None else self.time_delay.to(device))


def _with_index(parts: Sequence[np.ndarray]) -> torch.Tensor:
    """Concatenate (N_k, 4) arrays into (sum N_k, 5) with k in column 0 (vectorized)."""
    if not parts:
        return torch.zeros((0, 5), dtype=torch.float32)
    sizes = np.array([p.shape[0] for p in parts])
    out = np.empty((int(sizes.sum()), 5), dtype=np.float32)
    out[:, 0] = np.repeat(np.arange(len(parts), dtype=np.float32), sizes)
    out[:, 1:] = np.concatenate([np.asarray(p, np.float32).reshape(-1, 4) for p in parts])
    return torch.from_numpy(out)


def collate(samples: Sequence[CoopSample | None]) -> CoopBatch:
    """CoopSamples -> CoopBatch. ``None`` items (unreadable frames) are dropped with a warning."""
    good = [s for s in samples if s is not None]
    if len(good) < len(samples):
        log.warning("collate: dropped %d unreadable sample(s) of %d", len(samples) - len(good),
                    len(samples))
    if not good:
        raise ValueError("collate: no readable sample in the batch")
    clouds = [c for s in good for c in s.clouds]
    return CoopBatch(
        points=_with_index(clouds),
        record_len=torch.tensor([len(s.agents) for s in good], dtype=torch.int64),
        T_ego_agent=torch.from_numpy(
            np.concatenate([s.T_ego_agent for s in good]).astype(np.float32)),
        fused_points=_with_index([s.fused for s in good]),
        gt_boxes=[torch.from_numpy(np.asarray(s.gt_boxes, np.float32).reshape(-1, 7))
                  for s in good],
        gt_ids=[torch.from_numpy(np.asarray(s.gt_ids, np.int64).reshape(-1)) for s in good],
        agent_types=torch.tensor([t for s in good for t in s.agent_types], dtype=torch.int64),
        scenario=[s.scenario for s in good], stamp_ns=[int(s.stamp_ns) for s in good],
        ego=[s.ego for s in good], agents=[list(s.agents) for s in good],
        gt_classes=[_classes(s) for s in good],
        dontcare_boxes=[_boxes(s.dontcare_boxes) for s in good],
        ego_boxes=[_boxes(s.ego_box) for s in good],
        time_delay=_delays(good))


def _delays(good: Sequence[CoopSample]) -> torch.Tensor | None:
    """The samples' time delays, flattened like the agents; None when no sample has any."""
    delays = [getattr(s, "time_delay", None) for s in good]
    if all(d is None for d in delays):
        return None
    return torch.from_numpy(np.concatenate([
        np.zeros(len(s.agents), np.float32) if d is None else np.asarray(d, np.float32)
        for s, d in zip(good, delays, strict=True)]))


def _classes(s: CoopSample) -> list[str]:
    """The sample's GT classes; a sample built without them (by hand) holds vehicles only."""
    n = np.asarray(s.gt_boxes).reshape(-1, 7).shape[0]
    classes = list(getattr(s, "gt_classes", None) or [])
    return classes if len(classes) == n else ["vehicle"] * n


def _boxes(b: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(b, np.float32).reshape(-1, 7))


class CoopDataset(Dataset):
    """Map-style dataset of CoopSamples, one per (bag, stamp, ego) of a FrameIndex.

    ``index`` may be a FrameIndex or bag paths (indexed here with ``egos``). ``transform`` is an
    optional callable CoopSample -> CoopSample (augmentation), applied after reading.
    ``label_radius`` > 0 labels boxes centred within that radius of the ego too (rotation
    augmentation crops to the grid after rotating; ``train.augment.label_radius``);
    ``keep_ego_box=False`` drops the ego's own vehicle from the GT (data/view.py).
    ``latency`` (a :class:`~v2x_ahd_ros.data.latency.LatencySim`, training only): every non-ego
    agent's cloud and pose from an earlier frame, with its time delay in the sample.
    """

    def __init__(self, index: FrameIndex | Sequence[str | Path] | str | Path, grid: GridSpec,
                 comm_range: float = 70.0, max_agents: int = 5, egos: EgoSpec = "vehicles",
                 transform: Callable[[CoopSample], CoopSample] | None = None,
                 max_open: int = 64, min_box_points: int = 0,
                 label_radius: float = 0.0, keep_ego_box: bool = True,
                 latency: LatencySim | None = None) -> None:
        self.index = index if isinstance(index, FrameIndex) else FrameIndex.build(index, egos)
        self.grid = grid
        self.comm_range = float(comm_range)
        self.max_agents = int(max_agents)
        self.transform = transform
        self.max_open = max(1, int(max_open))
        self.min_box_points = int(min_box_points)
        self.label_radius = float(label_radius)     # see build_sample / train/augment.py
        self.keep_ego_box = bool(keep_ego_box)      # see data/view.py
        self.latency = latency if latency is not None and latency.active else None
        self._readers: OrderedDict[str, BagReader] = OrderedDict()
        # bag -> (frames sorted by stamp, stamp -> position, frame period ns), for latency
        self._scans: dict[str, tuple[list[FrameInfo], dict[int, int], float]] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _reader(self, bag: str) -> BagReader:
        r = self._readers.get(bag)
        if r is None:
            r = BagReader(bag)
            self._readers[bag] = r
            while len(self._readers) > self.max_open:
                self._readers.popitem(last=False)
        else:
            self._readers.move_to_end(bag)
        return r

    def __getitem__(self, i: int) -> CoopSample | None:
        key = self.index[i]
        reader = self._reader(key.bag)
        frame = reader.frame_at(key.stamp_ns, key.log_range)
        sample = None
        stamps: dict[str, int] | None = None
        if frame is not None and self.latency is not None:
            frame, stamps = self._delayed(reader, key, frame)
        if frame is not None:
            sample = build_sample(frame, reader.agents, key.ego, self.grid, self.comm_range,
                                  self.max_agents, reader.name, self.min_box_points,
                                  self.label_radius, self.keep_ego_box)
        if sample is not None and stamps is not None:
            sample.time_delay = np.array([(sample.stamp_ns - stamps.get(n, sample.stamp_ns))
                                          * 1e-9 for n in sample.agents], np.float32)
        if sample is None:
            log.warning("%s: stamp %d ego %s: frame unreadable now (it was indexed); item %d "
                        "yields None (collate drops it)", key.bag, key.stamp_ns, key.ego, i)
            return None
        return self.transform(sample) if self.transform is not None else sample

    def _scan(self, bag: str, reader: BagReader) -> tuple[list[FrameInfo], dict[int, int], float]:
        if bag not in self._scans:
            infos = sorted(reader.scan(), key=lambda fi: fi.stamp_ns)
            self._scans[bag] = (infos, {fi.stamp_ns: i for i, fi in enumerate(infos)},
                                frame_period_ns(infos))
        return self._scans[bag]

    def _delayed(self, reader: BagReader, key: FrameKey, frame: SceneFrame
                 ) -> tuple[SceneFrame, dict[str, int]]:
        """The frame with every other agent's data from its earlier frame (data/latency.py),
        and the stamp each agent's data has."""
        assert self.latency is not None
        infos, pos, period = self._scan(key.bag, reader)
        i = pos.get(int(frame.stamp_ns))
        others = [n for n in frame.clouds if n in frame.poses and n != key.ego]
        if i is None or not others:
            return frame, {}
        rng = self.latency.rng_for(reader.name, frame.stamp_ns, key.ego)
        src = source_frames(infos, i, self.latency.frames_back(rng, others, period))
        read = {i: frame}
        for j in sorted(set(src.values()) - {i}):       # each earlier frame read once
            read[j] = reader.frame_at(infos[j].stamp_ns, infos[j].log_range)
        sources = {}
        for n, j in src.items():
            f = read[j]
            # An unreadable earlier frame (or one missing this agent): its current data.
            sources[n] = f if f is not None and n in f.clouds and n in f.poses else frame
        return (delayed_frame(frame, key.ego, sources),
                {n: int(f.stamp_ns) for n, f in sources.items()})

    def __getstate__(self) -> dict[str, Any]:
        # DataLoader workers get a fresh reader cache (readers hold per-process state).
        d = self.__dict__.copy()
        d["_readers"] = OrderedDict()
        return d
