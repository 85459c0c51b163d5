"""Late fusion: every agent detects alone (its own feature through the same fusion + head, with
itself only) and shares its boxes; the ego moves all boxes into its frame and runs the model's
post-processing (score and extent filters, rotated NMS, range) on the union.

:func:`merge_boxes` is the one implementation of the ego side, used live and offline."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from v2x_ahd_ros.geometry import transform_boxes

from .base import (
    AgentSweep,
    Contribution,
    Payload,
    Shared,
    Strategy,
    recorded_footprints,
    register_strategy,
)
from .intermediate import all_own, encode_batch, fuse_batch


def merge_boxes(dets: Sequence[tuple[np.ndarray, np.ndarray]], T_ego_agent: np.ndarray,
                head_cfg: Any, grid: Any, z_shift: float = 0.0, *, ego_vehicle: bool = True,
                footprint: np.ndarray | None = None,
                stats: dict[str, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each agent's (boxes (K, 7), scores (K,)) in its own frame -> moved by its T_ego_agent
    (A, 4, 4), shifted by ``z_shift`` into the height-normalized ego frame (post-processing's
    z-range test lives there), post-processed together, shifted back. float64 numpy out.
    ``ego_vehicle`` False (a roadside-unit ego) skips the ego-footprint filter; ``stats`` gets
    ``on_ego_footprint`` += the boxes it dropped; ``footprint`` (1, 7): the ego's own vehicle
    as recorded, in the post-processing's (height-normalized) frame, in place of the
    configured one."""
    from v2x_ahd_ros.model.postprocess import postprocess

    moved = [transform_boxes(T, np.asarray(b, np.float64).reshape(-1, 7))
             for T, (b, _) in zip(T_ego_agent, dets, strict=True)]
    boxes = np.concatenate(moved) if moved else np.zeros((0, 7))
    scores = np.concatenate([np.asarray(s, np.float64).reshape(-1) for _, s in dets]) \
        if dets else np.zeros(0)
    if len(boxes) == 0:
        return boxes.reshape(0, 7), scores.reshape(0)
    boxes[:, 2] += z_shift
    boxes, scores = postprocess(boxes, scores, head_cfg, grid, ego_vehicle=ego_vehicle,
                                footprint=footprint, stats=stats)
    boxes = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    boxes[:, 2] -= z_shift
    return boxes, np.asarray(scores, dtype=np.float64).reshape(-1)


@register_strategy
class LateStrategy(Strategy):
    name = "late"
    payload = Payload("detections", "vision_msgs/msg/Detection3DArray", "detections_local", True)
    ego_needs_model = False
    agent_warmup = ("encode", "fuse")
    ego_warmup = ()

    def share(self, runner: Any, sweep: AgentSweep, spec: Any, timings: Any = None) -> Shared:
        boxes, scores = runner.detect_local(sweep.points, sweep.sensor_height, timings,
                                            agent_type=sweep.agent_type)
        return Shared(boxes=boxes, scores=scores)

    def combine(self, runner: Any, cfg: Any, group: Sequence[Contribution], T_ego: np.ndarray,
                ego_sensor_height: float, timings: Any = None) -> tuple[np.ndarray, np.ndarray]:
        # Shared boxes are in each agent's true sensor frame: the full relative pose moves them.
        return merge_boxes([c.payload for c in group], T_ego, cfg.head, cfg.grid,
                           ego_sensor_height - cfg.grid.ref_sensor_height,
                           ego_vehicle=int(group[0].agent_type) != 1,
                           stats=None if timings is None else timings.counts)

    def detect_batch(self, model: Any, batch: Any) -> list[Any]:
        import torch

        from v2x_ahd_ros.model.head import Detections

        dev = model.anchors.device
        rl = batch.record_len.to(dev)
        n = int(rl.sum())
        types = getattr(batch, "agent_types", None)
        # Each agent detects on its own whole map (nothing is held back from itself).
        per_agent = fuse_batch(model, encode_batch(model, batch.points, n, all_own(n, dev)),
                               torch.ones(n, dtype=torch.long, device=dev),
                               torch.eye(4, device=dev).expand(n, 4, 4), types)
        # Offline boxes are in each agent's height-normalized frame and the view's frames share
        # one reference height: only the planar part of the pose moves them (z translation 0).
        T = batch.T_ego_agent.detach().cpu().double().numpy().copy()
        T[:, 2, 3] = 0.0
        ego_types = [0] * len(rl) if types is None else \
            types.cpu()[torch.cumsum(rl, 0).cpu() - rl.cpu()].tolist()
        fps = recorded_footprints(batch) or [None] * len(ego_types)
        out, s0 = [], 0
        for k, ego_type, fp in zip(rl.tolist(), ego_types, fps, strict=True):
            dets = [(d.boxes.detach().cpu().double().numpy(), d.scores.detach().cpu().numpy())
                    for d in per_agent[s0:s0 + k]]
            bx, sc = merge_boxes(dets, T[s0:s0 + k], model.cfg.head, model.grid,
                                 ego_vehicle=int(ego_type) != 1, footprint=fp)
            out.append(Detections(torch.as_tensor(bx, dtype=torch.float32, device=dev),
                                  torch.as_tensor(sc, dtype=torch.float32, device=dev)))
            s0 += k
        return out
