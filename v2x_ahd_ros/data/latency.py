"""Simulated latency for training samples (``train.latency_ms``; numpy only).

Live, the ego fuses what the others sent some time ago: their clouds and poses are older than
its own sweep, and the fusion input's time delays say by how much (V2X-ViT encodes them). A
training sample with latency gets the same: for each non-ego agent a delay is drawn uniformly
in [lo, hi] ms, rounded to whole frame periods of its bag (the median stamp step, 100 ms for
the simulator's bags) and clamped at the scenario start; the agent's cloud and pose come from
that earlier frame (``data.view.delayed_frame``) and its time delay is the true stamp
difference. An agent not yet in the scene at that frame comes from its first frame after it
(the clamp, per agent). The ego's sweep, pose and the GT stay the current frame's: the boxes
are what the ego must detect now. The fused cloud (the teacher's input) is built from the same
delayed data, as an early-fusion ego would receive it.

The draw is a function of (seed, epoch, scenario, stamp, ego) alone, like the augmentation
(train/augment.py), so a run is reproducible whatever the worker count or sample order.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from v2x_ahd_ros.bag.scenes import FrameInfo

__all__ = ["LatencySim", "frame_period_ns", "source_frames"]

DEFAULT_PERIOD_NS = 100_000_000     # a bag of one frame: the simulator's 10 Hz


class LatencySim:
    """Per-agent frame delays of training samples; ``set_epoch`` each epoch."""

    def __init__(self, latency_ms: Sequence[float], seed: int = 0) -> None:
        lo, hi = (float(v) for v in latency_ms)
        if not 0.0 <= lo <= hi:
            raise ValueError(f"latency_ms: need 0 <= low <= high, got {tuple(latency_ms)}")
        self.lo_ms, self.hi_ms, self.seed, self.epoch = lo, hi, int(seed), 0

    @property
    def active(self) -> bool:
        return self.hi_ms > 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rng_for(self, scenario: str, stamp_ns: int, ego: str) -> np.random.Generator:
        # The augmenter's key plus a tag, so the two draws are independent.
        key = [self.seed, self.epoch, zlib.crc32(str(scenario).encode()),
               int(stamp_ns) % (1 << 32), int(stamp_ns) >> 32 & 0xFFFFFFFF,
               zlib.crc32(str(ego).encode()), 0x1A7E]
        return np.random.default_rng(key)

    def frames_back(self, rng: np.random.Generator, agents: Sequence[str],
                    period_ns: float) -> dict[str, int]:
        """Frames each agent lags (drawn in name order: the same whatever order they come)."""
        names = sorted(agents)
        ms = (rng.uniform(self.lo_ms, self.hi_ms, len(names)) if self.hi_ms > self.lo_ms
              else np.full(len(names), self.lo_ms))
        k = np.rint(ms * 1e6 / float(period_ns)).astype(np.int64)
        return dict(zip(names, k.tolist(), strict=True))


def frame_period_ns(infos: Sequence[FrameInfo]) -> float:
    """Median stamp step of a bag's (stamp-sorted) frames."""
    if len(infos) < 2:
        return float(DEFAULT_PERIOD_NS)
    return float(np.median(np.diff([fi.stamp_ns for fi in infos])))


def source_frames(infos: Sequence[FrameInfo], i: int, back: dict[str, int]) -> dict[str, int]:
    """Index (into ``infos``) of the frame each agent's data comes from, for the frame ``i``:
    ``i - back[agent]`` clamped at 0, moved forward to the agent's first frame with a sweep and
    a pose (it may have entered the scene later); ``i`` itself at the latest."""
    out = {}
    for name, k in back.items():          # a handful of agents, a few frames each
        j = max(0, i - max(0, int(k)))
        while j < i and not (name in infos[j].sweeps and name in infos[j].poses):
            j += 1
        out[name] = j
    return out
