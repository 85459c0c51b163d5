"""No cooperation: the ego alone. It encodes and detects on its own sweep through the same
stages as intermediate fusion (its feature, fused with itself only); other agents are ignored."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .base import AgentSweep, Contribution, Shared, recorded_footprints, register_strategy
from .intermediate import IntermediateStrategy, all_own, encode_batch, feature_fields, fuse_batch


@register_strategy
class NoneStrategy(IntermediateStrategy):
    name = "none"
    ego_only = True

    def own_topic(self, agent: str, model: Any) -> str | None:
        return None           # only the agent's own ego reads its feature: it is sent whole

    def share(self, runner: Any, sweep: AgentSweep, spec: Any, timings: Any = None) -> Shared:
        fmap = runner.encode(sweep.points, sweep.sensor_height, timings, own=True)
        return Shared(feature=feature_fields(fmap, sweep, spec))

    def combine(self, runner: Any, cfg: Any, group: Sequence[Contribution], T_ego: np.ndarray,
                ego_sensor_height: float, timings: Any = None) -> tuple[np.ndarray, np.ndarray]:
        return super().combine(runner, cfg, group[:1], T_ego[:1], ego_sensor_height, timings)

    def detect_batch(self, model: Any, batch: Any) -> list[Any]:
        import torch

        dev = model.anchors.device
        rl = batch.record_len.to(dev)
        bsz, n_agents = int(rl.numel()), int(rl.sum())
        start = torch.cumsum(rl, 0) - rl
        # Re-index the egos' points 0..B-1 and run each ego as a one-agent sample.
        points = batch.points.to(dev)
        agent = points[:, 0].long()
        remap = torch.full((n_agents,), -1, dtype=torch.long, device=dev)
        remap[start] = torch.arange(bsz, device=dev)
        sel = remap[agent] >= 0
        pts = points[sel].clone()
        pts[:, 0] = remap[agent[sel]].to(pts.dtype)
        types = getattr(batch, "agent_types", None)
        return fuse_batch(model, encode_batch(model, pts, bsz, all_own(bsz, dev)),
                          torch.ones_like(rl),
                          torch.eye(4, device=dev).expand(bsz, 4, 4),
                          None if types is None else types.to(dev)[start],
                          footprints=recorded_footprints(batch))
