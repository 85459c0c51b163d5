"""V2X-AHD: student encoder + compression + pose warp + fusion + head, and the teacher.

Run-time split (what the ROS nodes call):
    encode(points, n_agents)                       on each agent: BEV feature -> wire tensor
    decode_fuse_detect(compressed, record_len, T)  on the ego: decompress, warp, fuse, head
    predict(head_out)                              decode + post-process -> Detections per sample
Training (``forward_train``): the student sees every agent's own cloud, the teacher the
early-fused cloud of each ego; L = lambda_det * (L_det student + L_det teacher) + lambda_kd * L_KD,
with L_KD between the teacher's neck feature and the ego's own (uncompressed) student feature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from ..config import Config
from .anchors import make_anchors
from .compression import Compressor, wire_dtype
from .distill import kd_loss, region_mask
from .encoder import build_encoder
from .fusion import build_fusion
from .head import AnchorHead, Detections, HeadOutput, empty_detections
from .losses import detection_loss
from .targets import Targets, apply_direction, assign_targets, decode_boxes

if TYPE_CHECKING:
    from ..data.dataset import CoopBatch

__all__ = ["Detections", "HeadOutput", "TrainOutput", "V2XAHD"]


@dataclass
class TrainOutput:
    total: Tensor                      # scalar to back-propagate
    losses: dict[str, Tensor]          # named scalar parts (student_*, teacher_*, kd, det)
    num_pos: int                       # positive anchors in the batch (for logging)


class V2XAHD(nn.Module):
    """Built from a Config alone. ``with_teacher=False`` builds the test-time model only."""

    def __init__(self, cfg: Config, with_teacher: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        self.student = build_encoder(cfg.student, cfg.pillars, cfg.grid)
        self.stride = int(self.student.stride)
        channels = int(self.student.out_channels)
        if self.grid.feature_shape(self.stride) != cfg.feature_hw:
            raise ValueError(f"encoder stride {self.stride} disagrees with student.neck_stride "
                             f"{cfg.student.neck_stride}")
        self.compressor = Compressor(channels, cfg.compression)
        self.fusion = build_fusion(cfg.fusion, channels)
        n_anchors = cfg.anchors.num_anchors
        self.head = AnchorHead(self.fusion.out_channels, n_anchors, cfg.head)
        self.has_teacher = with_teacher
        if with_teacher:
            self.teacher = build_encoder(cfg.teacher, cfg.pillars, cfg.grid)
            t_stride, t_ch = int(self.teacher.stride), int(self.teacher.out_channels)
            if t_stride != self.stride or t_ch != channels:
                raise ValueError("teacher and student encoders must share stride and channels")
            self.teacher_head = AnchorHead(channels, n_anchors, cfg.head)
        self.teacher_frozen = cfg.train.teacher_mode == "frozen"
        anchors = make_anchors(cfg.grid, self.stride, cfg.anchors).view(-1, 7)
        self.register_buffer("anchors", anchors, persistent=False)

    # ------------------------------------------------------------------ run-time split
    def encode(self, points: Tensor, n_agents: int) -> Tensor:
        """(N, 5) [agent index, x, y, z, i] -> (n_agents, C/ratio, H, W) float32 wire tensor."""
        feature = self.student(points, n_agents).feature
        return self.compressor.compress(feature)

    def decode_fuse_detect(self, compressed: Tensor, record_len: Tensor,
                           T_ego_agent: Tensor) -> HeadOutput:
        """Wire tensors of all agents (ego first per sample) -> head maps of each ego."""
        dev = self.anchors.device
        feature = self.compressor.decompress(compressed.to(dev))
        fused = self.fusion(feature, record_len.to(dev), T_ego_agent.to(dev, torch.float32),
                            self.grid, self.stride)
        return self.head(fused)

    def detect_early(self, fused_points: Tensor, batch_size: int) -> HeadOutput:
        """Early fusion: the teacher encoder + teacher head on the fused cloud of each sample."""
        if not self.has_teacher:
            raise RuntimeError("detect_early: this model was built/loaded without its teacher")
        enc = self.teacher(fused_points.to(self.anchors.device), batch_size)
        return self.teacher_head(enc.feature)

    def decode(self, head_out: HeadOutput) -> tuple[Tensor, Tensor]:
        """All anchors decoded: boxes (B, M, 7) with direction-corrected yaw, scores (B, M)."""
        cls, reg, dr = head_out.flat()
        boxes = decode_boxes(reg.float(), self.anchors)
        if dr is not None:
            boxes[..., 6] = apply_direction(boxes[..., 6], dr.argmax(dim=-1),
                                            self.cfg.head.dir_offset)
        return boxes, torch.sigmoid(cls.float())

    @torch.no_grad()
    def predict(self, head_out: HeadOutput) -> list[Detections]:
        """Decode + post-process (score filter, extent filter, rotated NMS) per sample."""
        from ..eval.postprocess import postprocess

        boxes, scores = self.decode(head_out)
        out = []
        for b in range(boxes.shape[0]):
            keep = scores[b] > self.cfg.head.score_threshold   # cheap pre-filter before NMS
            if not bool(keep.any()):
                out.append(empty_detections(boxes.device))
                continue
            bx, sc = postprocess(boxes[b][keep], scores[b][keep], self.cfg.head, self.grid)
            out.append(Detections(torch.as_tensor(bx, dtype=torch.float32),
                                  torch.as_tensor(sc, dtype=torch.float32)))
        return out

    def postprocess(self, head_out: HeadOutput) -> list[Detections]:
        """Alias of ``predict`` (the name docs/architecture.md uses)."""
        return self.predict(head_out)

    # ------------------------------------------------------------------ training
    def train(self, mode: bool = True) -> V2XAHD:
        super().train(mode)
        if self.has_teacher and self.teacher_frozen:
            self.teacher.eval()       # frozen teacher: BatchNorm statistics stay as loaded
            self.teacher_head.eval()
        return self

    def freeze_teacher(self) -> None:
        """Pre-trained teacher mode: no gradient and no BN-statistics updates."""
        if not self.has_teacher:
            raise RuntimeError("freeze_teacher: no teacher in this model")
        self.teacher_frozen = True
        for p in list(self.teacher.parameters()) + list(self.teacher_head.parameters()):
            p.requires_grad_(False)
        self.train(self.training)

    def targets(self, gt_boxes: list[Tensor]) -> Targets:
        return assign_targets(self.anchors, [g.to(self.anchors.device) for g in gt_boxes],
                              self.cfg.anchors, self.cfg.head.dir_offset)

    def forward_train(self, batch: CoopBatch) -> TrainOutput:
        cfg = self.cfg
        dev = self.anchors.device
        record_len = batch.record_len.to(dev)
        n_agents = int(record_len.sum())
        bsz = int(record_len.numel())
        s_out = self.student(batch.points.to(dev), n_agents)
        wire = self.compressor.compress(s_out.feature)
        # Round-trip through the wire dtype so training sees the quantization the message applies.
        wire = wire + (wire.to(wire_dtype(cfg.compression)).to(wire.dtype) - wire).detach()
        feature = self.compressor.decompress(wire)
        fused = self.fusion(feature, record_len, batch.T_ego_agent.to(dev, torch.float32),
                            self.grid, self.stride)
        head_out = self.head(fused)
        targets = self.targets(list(batch.gt_boxes))
        losses: dict[str, Tensor] = {}
        s_det = detection_loss(head_out, targets, cfg.loss)
        losses.update({f"student_{k}": v for k, v in s_det.items()})
        det = s_det["det"]
        if self.has_teacher and (cfg.loss.lambda_kd > 0 or not self.teacher_frozen):
            fused_points = batch.fused_points.to(dev)
            if self.teacher_frozen:
                with torch.no_grad():
                    t_out = self.teacher(fused_points, bsz)
            else:
                t_out = self.teacher(fused_points, bsz)
                t_det = detection_loss(self.teacher_head(t_out.feature), targets, cfg.loss)
                losses.update({f"teacher_{k}": v for k, v in t_det.items()})
                det = det + t_det["det"]
            ego_index = torch.cumsum(record_len, 0) - record_len
            positive_cells = (targets.labels == 1).view(bsz, *cfg.feature_hw, -1).any(-1)
            region = region_mask(cfg.loss.kd_region, t_out.occupancy, positive_cells)
            kd = kd_loss(s_out.feature[ego_index], t_out.feature, cfg.loss.kd_temperature,
                         region, detach_teacher=cfg.loss.kd_detach_teacher)
        else:
            kd = det.new_zeros(())
        losses["det"] = det
        losses["kd"] = kd
        total = cfg.loss.lambda_det * det + cfg.loss.lambda_kd * kd
        return TrainOutput(total=total, losses=losses, num_pos=int(targets.num_pos.sum()))

    def forward(self, batch: CoopBatch) -> TrainOutput:  # DDP calls forward()
        return self.forward_train(batch)

    # ------------------------------------------------------------------ introspection
    def test_time_modules(self) -> dict[str, nn.Module]:
        return {"student": self.student, "compressor": self.compressor,
                "fusion": self.fusion, "head": self.head}

    def train_time_modules(self) -> dict[str, nn.Module]:
        mods: dict[str, Any] = dict(self.test_time_modules())
        if self.has_teacher:
            mods.update(teacher=self.teacher, teacher_head=self.teacher_head)
        return mods
