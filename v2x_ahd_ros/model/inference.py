"""Detections for training-view samples under the four fusion strategies.

    intermediate  every agent encodes its own cloud; the ego decompresses, warps, fuses (model)
    early         the teacher on the fused cloud (all agents' points in the ego frame)
    late          each agent detects alone (its own feature through the same fusion + head,
                  fused with itself only); boxes move to the ego frame and go through NMS together
    none          the ego alone
Boxes are in the height-normalized ego frame, like the samples' GT.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import torch
from torch import Tensor

from .compression import wire_dtype
from .detector import V2XAHD
from .head import Detections, empty_detections

MODES = ("intermediate", "early", "late", "none")


def boxes_to_ego(boxes: Tensor, T_ego_agent: Tensor) -> Tensor:
    """(K, 7) boxes of one agent -> ego frame by the planar part of T (z kept: both frames are
    height-normalized to the same reference, see architecture.md)."""
    T = T_ego_agent.to(boxes.device, torch.float64)
    yaw = torch.atan2(T[1, 0], T[0, 0])
    c, s = torch.cos(yaw), torch.sin(yaw)
    out = boxes.double().clone()
    out[:, 0] = c * boxes[:, 0] - s * boxes[:, 1] + T[0, 3]
    out[:, 1] = s * boxes[:, 0] + c * boxes[:, 1] + T[1, 3]
    out[:, 6] = torch.atan2(torch.sin(boxes[:, 6] + yaw), torch.cos(boxes[:, 6] + yaw))
    return out.to(boxes.dtype)


def _on_wire(model: V2XAHD, points: Tensor, n_agents: int) -> Tensor:
    """The encoder output as the receiver decodes it: cast to the wire dtype and back, so that
    offline numbers equal what the live nodes compute from the messages."""
    return model.encode(points, n_agents).to(wire_dtype(model.cfg.compression)).float()


@torch.inference_mode()
def detect_batch(model: V2XAHD, batch: Any, mode: str = "intermediate") -> list[Detections]:
    """Detections per sample of a collated CoopBatch."""
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} is not one of {', '.join(MODES)}")
    dev = model.anchors.device
    record_len = batch.record_len.to(dev)
    bsz = int(record_len.numel())
    if mode == "early":
        return model.predict(model.detect_early(batch.fused_points.to(dev), bsz))
    points = batch.points.to(dev)
    n_agents = int(record_len.sum())
    if mode == "intermediate":
        wire = _on_wire(model, points, n_agents)
        return model.predict(model.decode_fuse_detect(wire, record_len, batch.T_ego_agent))
    start = torch.cumsum(record_len, 0) - record_len
    if mode == "none":
        # Re-index the egos' points 0..B-1 and run each ego as a one-agent sample.
        agent = points[:, 0].long()
        remap = torch.full((n_agents,), -1, dtype=torch.long, device=dev)
        remap[start] = torch.arange(bsz, device=dev)
        sel = remap[agent] >= 0
        pts = points[sel].clone()
        pts[:, 0] = remap[agent[sel]].to(pts.dtype)
        wire = _on_wire(model, pts, bsz)
        eye = torch.eye(4, device=dev).expand(bsz, 4, 4)
        return model.predict(model.decode_fuse_detect(wire, torch.ones_like(record_len), eye))
    # late
    wire = _on_wire(model, points, n_agents)
    eye = torch.eye(4, device=dev).expand(n_agents, 4, 4)
    per_agent = model.predict(model.decode_fuse_detect(wire, torch.ones(n_agents, dtype=torch.long,
                                                                        device=dev), eye))
    from ..eval.postprocess import postprocess

    out = []
    T = batch.T_ego_agent.to(dev)
    for b in range(bsz):
        s0, n = int(start[b]), int(record_len[b])
        dets = [(boxes_to_ego(per_agent[i].boxes, T[i]), per_agent[i].scores)
                for i in range(s0, s0 + n) if len(per_agent[i])]
        if not dets:
            out.append(empty_detections(dev))
            continue
        bx, sc = postprocess(torch.cat([d[0] for d in dets]), torch.cat([d[1] for d in dets]),
                             model.cfg.head, model.grid)
        out.append(Detections(torch.as_tensor(bx, dtype=torch.float32),
                              torch.as_tensor(sc, dtype=torch.float32)))
    return out


def predict_samples(model: V2XAHD, samples: Iterable[Any], mode: str = "intermediate",
                    device: str | torch.device = "cpu") -> Iterator[tuple[Any, Detections]]:
    """(sample, Detections) for each CoopSample, one sample at a time (streaming)."""
    from ..data.dataset import collate

    if mode not in MODES:
        raise ValueError(f"mode {mode!r} is not one of {', '.join(MODES)}")
    model.to(device).eval()
    for sample in samples:
        yield sample, detect_batch(model, collate([sample]), mode)[0]
