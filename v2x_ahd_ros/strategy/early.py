"""Early fusion: every agent shares its cleaned cloud (+ pose); the ego moves all clouds into
its frame, concatenates them (ego first) and runs the early-fusion detector (the teacher)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from v2x_ahd_ros.geometry import transform_points

from .base import (
    AgentSweep,
    Contribution,
    Payload,
    Shared,
    Strategy,
    recorded_footprints,
    register_strategy,
)


@register_strategy
class EarlyStrategy(Strategy):
    name = "early"
    payload = Payload("points", "sensor_msgs/msg/PointCloud2", "shared_points", True)
    agent_needs_model = False
    needs_teacher = True
    ego_warmup = ("early",)

    def share(self, runner: Any, sweep: AgentSweep, spec: Any, timings: Any = None) -> Shared:
        return Shared(points=sweep.points)

    def combine(self, runner: Any, cfg: Any, group: Sequence[Contribution], T_ego: np.ndarray,
                ego_sensor_height: float, timings: Any = None) -> tuple[np.ndarray, np.ndarray]:
        pts = np.concatenate([transform_points(T, c.payload)
                              for T, c in zip(T_ego, group, strict=True)])
        return runner.detect_early(pts, ego_sensor_height, timings,
                                   ego_vehicle=int(group[0].agent_type) != 1)

    def detect_batch(self, model: Any, batch: Any) -> list[Any]:
        import torch

        from v2x_ahd_ros.model.stages import run_stages

        rl = batch.record_len
        types = getattr(batch, "agent_types", None)
        # The fused cloud is in the ego's frame: a roadside-unit ego has no footprint to drop.
        ego_vehicle = None if types is None else \
            (types.cpu()[torch.cumsum(rl, 0).cpu() - rl.cpu()] != 1).tolist()
        return run_stages(model.early_stages(ego_vehicle=ego_vehicle,
                                             footprints=recorded_footprints(batch)),
                          (batch.fused_points, int(rl.numel())))
