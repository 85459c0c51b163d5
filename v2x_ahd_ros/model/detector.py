"""V2X-AHD: student encoder + compression + pose warp + fusion + head, and the teacher.

Run-time stages (declared here, executed only by :func:`model.stages.run_stages`):
    agent_stages(n)  pillars -> encoder -> compress [-> select]   points -> AgentState (wire)
                     (``select``: the cells an agent shares; its own map, as the ego, stays whole)
    ego_stages()     decode -> warp -> fuse -> head -> postprocess EgoInput -> [Detections]
                     (``warp`` is part of ``fuse`` for a method that overrides ``forward``)
    early_stages(b)  early_encoder -> early_head -> postprocess   fused points -> [Detections]
``encode`` / ``decode_fuse_detect`` / ``detect_early`` / ``predict`` run prefixes of these.
Training (``forward_train``): the student sees every agent's own cloud, the teacher the
early-fused cloud of each ego; L = lambda_det * (L_det student + L_det teacher) + lambda_kd * L_KD,
with L_KD between the teacher's neck feature and the ego's own (uncompressed) student feature.
With ``train.teacher_mode`` "off" there is no teacher: L = lambda_det * L_det student.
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
from .fusion import FusionBase, FusionInput, build_fusion, fused_map
from .head import AnchorHead, Detections, HeadOutput, empty_detections
from .losses import detection_loss
from .pillars import Pillars
from .postprocess import postprocess
from .stages import AgentState, EgoInput, Stage, Warped, run_stages
from .targets import (
    Targets,
    apply_anchor_direction,
    apply_direction,
    assign_targets,
    decode_boxes,
)

if TYPE_CHECKING:
    from ..data.dataset import CoopBatch

__all__ = ["AGENT_STAGES", "EARLY_STAGES", "EGO_STAGES", "Detections", "HeadOutput",
           "TrainOutput", "V2XAHD"]

AGENT_STAGES = ("pillars", "encoder", "compress", "select")
EGO_STAGES = ("decode", "warp", "fuse", "head", "postprocess")
EARLY_STAGES = ("early_encoder", "early_head", "postprocess")


@dataclass
class TrainOutput:
    total: Tensor                      # scalar to back-propagate
    losses: dict[str, Tensor]          # named scalar parts (student_*, teacher_*, kd, det)
    num_pos: int                       # positive anchors in the batch (for logging)


class V2XAHD(nn.Module):
    """Built from a Config alone. ``with_teacher=False`` builds the test-time model only;
    None (the default) builds the teacher unless ``cfg.train.teacher_mode`` is "off"."""

    def __init__(self, cfg: Config, with_teacher: bool | None = None) -> None:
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
        if with_teacher is None:
            with_teacher = cfg.train.teacher_mode != "off"
        self.has_teacher = bool(with_teacher)
        if with_teacher:
            self.teacher = build_encoder(cfg.teacher, cfg.pillars, cfg.grid)
            t_stride, t_ch = int(self.teacher.stride), int(self.teacher.out_channels)
            if t_stride != self.stride or t_ch != channels:
                raise ValueError("teacher and student encoders must share stride and channels")
            self.teacher_head = AnchorHead(channels, n_anchors, cfg.head)
        self.teacher_frozen = cfg.train.teacher_mode == "frozen"
        anchors = make_anchors(cfg.grid, self.stride, cfg.anchors).view(-1, 7)
        self.register_buffer("anchors", anchors, persistent=False)

    # ------------------------------------------------------------------ run-time stages
    @property
    def wire_channels(self) -> int:
        return int(self.compressor.wire_channels)

    @property
    def wire_shape(self) -> tuple[int, int, int]:
        """(C/ratio, H, W) of one agent's wire map: from the config, no probe run."""
        return (self.wire_channels, *self.grid.feature_shape(self.stride))

    @property
    def shares_selectively(self) -> bool:
        """True when the fusion method selects the cells an agent shares (``agent_select``)."""
        return callable(getattr(self.fusion, "agent_select", None))

    def _pillars(self, points: Tensor, n_agents: int) -> Pillars:
        return self.student.pillarize(points.to(self.anchors.device), n_agents)

    def _encoder(self, p: Pillars) -> Tensor:
        # The neck's map stays in its (channels-last) layout: compress reads either, and a
        # copy to the standard layout would cost more than the compression itself.
        enc = self.student
        return enc.neck(enc.backbone(enc.backbone_input(p, enc.pfn(p))))

    def _compress(self, feature: Tensor) -> AgentState:
        return AgentState(feature=feature, wire=self.compressor.compress(feature))

    def _select(self, st: AgentState, own: Tensor | None = None) -> AgentState:
        """The fusion method's agent-side choice of shared cells; unshared wire cells are 0.

        ``own`` ((n,) bool): rows that are their agent's own map (the ego of their sample, a
        single-agent detection), which keep every cell: an agent never holds back its own
        cells from itself; only what the others receive is selected."""
        shared = self.fusion.agent_select(st.feature).to(torch.bool)
        if own is not None:
            shared = shared | own.to(shared.device, torch.bool).view(-1, 1, 1, 1)
        return AgentState(st.feature, st.wire * shared.to(st.wire.dtype), shared)

    def agent_stages(self, n_agents: int, own: Tensor | None = None) -> list[Stage]:
        """(N, 5) [agent index, x, y, z, i] height-normalized -> AgentState of n_agents
        (``own``: (n_agents,) bool, the rows that keep their whole map, see ``_select``)."""
        stages = [Stage("pillars", lambda pts: self._pillars(pts, n_agents)),
                  Stage("encoder", self._encoder), Stage("compress", self._compress)]
        if self.shares_selectively:
            stages.append(Stage("select", lambda st: self._select(st, own)))
        return stages

    @staticmethod
    def ego_rows(record_len: Tensor) -> Tensor:
        """(sum A,) bool: True for the first agent (the ego) of each sample."""
        rl = record_len.to(torch.long)
        out = torch.zeros(int(rl.sum()), dtype=torch.bool, device=rl.device)
        out[torch.cumsum(rl, 0) - rl] = True
        return out

    def fusion_input(self, inp: EgoInput, feature: Tensor) -> FusionInput:
        return FusionInput.build(feature, inp.record_len, inp.T_ego_agent, self.grid,
                                 self.stride, inp.agent_types, inp.time_delay)

    def _decode_stage(self, inp: EgoInput) -> FusionInput:
        feature = self.compressor.decompress(inp.wire.to(self.anchors.device, torch.float32))
        return self.fusion_input(inp, feature)

    def _fuse_warped(self, w: Warped) -> Tensor:
        return self.fusion.fuse(w.x, w.mask)

    def _fuse_whole(self, inp: FusionInput) -> Tensor:
        return fused_map(self.fusion(inp))[0]

    @property
    def splits_warp(self) -> bool:
        """The method uses the shared warp + ``fuse`` (no own ``forward``): warp is a stage."""
        return type(self.fusion).forward is FusionBase.forward

    def ego_stages(self, *, with_postprocess: bool = True,
                   stats: dict[str, int] | None = None) -> list[Stage]:
        """EgoInput -> list[Detections] (or HeadOutput without post-processing).

        Post-processing skips the ego-footprint filter for a roadside-unit ego (its
        ``EgoInput.agent_types``) and counts the boxes it drops in ``stats`` (when given).
        """
        ego: list[Any] = [None, None]   # set by "decode" for "postprocess": types, footprints

        def decode(inp: EgoInput) -> FusionInput:
            ego[:] = [inp.ego_vehicle(), inp.ego_footprints]
            return self._decode_stage(inp)

        if self.splits_warp:
            stages = [Stage("decode", decode),
                      Stage("warp", lambda fi: Warped(*self.fusion.warp_and_regroup(fi))),
                      Stage("fuse", self._fuse_warped)]
        else:
            stages = [Stage("decode", decode), Stage("fuse", self._fuse_whole)]
        stages.append(Stage("head", self.head))
        if with_postprocess:
            stages.append(Stage("postprocess",
                                lambda h: self.predict(h, ego[0], stats, ego[1])))
        return stages

    def require_teacher(self, what: str = "detect_early") -> None:
        """Raise RuntimeError saying why there is no teacher (early fusion's detector)."""
        if self.has_teacher:
            return
        why = ("its config has train.teacher_mode 'off': it was trained without a teacher; "
               "early fusion needs a model trained with teacher_mode 'joint', e.g. "
               "config/methods/early.yaml" if self.cfg.train.teacher_mode == "off" else
               "a test-time (stripped) checkpoint; use the training checkpoint")
        raise RuntimeError(f"{what}: this model was built/loaded without its teacher (the "
                           f"early-fusion detector has no weights here): {why}")

    def _early_encoder(self, pts_bsz: tuple[Tensor, int]) -> Tensor:
        self.require_teacher()
        pts, bsz = pts_bsz
        return self.teacher(pts.to(self.anchors.device), bsz).feature

    def early_stages(self, *, with_postprocess: bool = True, ego_vehicle: Any = None,
                     stats: dict[str, int] | None = None,
                     footprints: Any = None) -> list[Stage]:
        """(fused points (Q, 5), batch size) -> list[Detections]: the teacher (early fusion).

        ``ego_vehicle``, ``footprints``: per sample, as in :meth:`predict`."""
        stages = [Stage("early_encoder", self._early_encoder),
                  Stage("early_head", self.teacher_head if self.has_teacher else self._no_head)]
        if with_postprocess:
            stages.append(Stage("postprocess",
                                lambda h: self.predict(h, ego_vehicle, stats, footprints)))
        return stages

    def _no_head(self, x: Tensor) -> HeadOutput:  # pragma: no cover - guarded by the encoder
        self.require_teacher()
        raise AssertionError("unreachable")

    # Conveniences over the stages (same executor, no timings).
    def encode(self, points: Tensor, n_agents: int, own: Tensor | None = None) -> Tensor:
        """(N, 5) [agent index, x, y, z, i] -> (n_agents, C/ratio, H, W) float32 wire tensor."""
        return run_stages(self.agent_stages(n_agents, own), points).wire

    def decode_fuse_detect(self, compressed: Tensor, record_len: Tensor, T_ego_agent: Tensor,
                           agent_types: Tensor | None = None,
                           time_delay: Tensor | None = None) -> HeadOutput:
        """Wire tensors of all agents (ego first per sample) -> head maps of each ego."""
        inp = EgoInput(compressed, record_len, T_ego_agent, agent_types, time_delay)
        return run_stages(self.ego_stages(with_postprocess=False), inp)

    def detect_early(self, fused_points: Tensor, batch_size: int) -> HeadOutput:
        """Early fusion: the teacher encoder + teacher head on the fused cloud of each sample."""
        return run_stages(self.early_stages(with_postprocess=False), (fused_points, batch_size))

    def decode(self, head_out: HeadOutput) -> tuple[Tensor, Tensor]:
        """All anchors decoded: boxes (B, M, 7) with direction-corrected yaw, scores (B, M)."""
        cls, reg, dr = head_out.flat()
        boxes = decode_boxes(reg.float(), self.anchors)
        if dr is not None:
            if self.cfg.head.dir_target == "anchor":
                boxes[..., 6] = apply_anchor_direction(boxes[..., 6], dr.argmax(dim=-1),
                                                       self.anchors[..., 6])
            else:
                boxes[..., 6] = apply_direction(boxes[..., 6], dr.argmax(dim=-1),
                                                self.cfg.head.dir_offset)
        return boxes, torch.sigmoid(cls.float())

    @torch.no_grad()
    def predict(self, head_out: HeadOutput, ego_vehicle: Any = None,
                stats: dict[str, int] | None = None,
                footprints: Any = None) -> list[Detections]:
        """Decode + post-process (score filter, extent filter, rotated NMS) per sample.

        ``ego_vehicle`` (one bool per sample; None = all vehicles): False for a roadside-unit
        ego skips the ego-footprint filter; ``stats["on_ego_footprint"]`` counts its drops.
        ``footprints`` (one (1, 7) box or None per sample; None = all configured): the ego's
        own vehicle as recorded, in place of the configured footprint.
        """
        boxes, scores = self.decode(head_out)
        out = []
        for b in range(boxes.shape[0]):
            keep = scores[b] > self.cfg.head.score_threshold   # cheap pre-filter before NMS
            if not bool(keep.any()):
                out.append(empty_detections(boxes.device))
                continue
            veh = True if ego_vehicle is None else bool(ego_vehicle[b])
            bx, sc = postprocess(boxes[b][keep], scores[b][keep], self.cfg.head, self.grid,
                                 ego_vehicle=veh, stats=stats,
                                 footprint=None if footprints is None else footprints[b])
            out.append(Detections(torch.as_tensor(bx, dtype=torch.float32),
                                  torch.as_tensor(sc, dtype=torch.float32)))
        return out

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
                              self.cfg.anchors, self.cfg.head.dir_offset,
                              self.cfg.head.dir_target)

    def forward_train(self, batch: CoopBatch) -> TrainOutput:
        cfg = self.cfg
        dev = self.anchors.device
        record_len = batch.record_len.to(dev)
        n_agents = int(record_len.sum())
        bsz = int(record_len.numel())
        s_out = self.student(batch.points.to(dev), n_agents)
        state = self._compress(s_out.feature)
        if self.shares_selectively:
            # Training sees what the agents would share; each ego keeps its own whole map.
            state = self._select(state, self.ego_rows(record_len))
        wire = state.wire
        # Round-trip through the wire dtype so training sees the quantization the message applies.
        wire = wire + (wire.to(wire_dtype(cfg.compression)).to(wire.dtype) - wire).detach()
        agent_types = getattr(batch, "agent_types", None)
        # Time delays: None (0) unless train.latency_ms took the others from earlier frames.
        inp = self.fusion_input(EgoInput(wire, record_len, batch.T_ego_agent, agent_types,
                                         getattr(batch, "time_delay", None)),
                                self.compressor.decompress(wire))
        fused, aux = fused_map(self.fusion(inp))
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
        for name, value in aux.items():        # the fusion method's own losses, weight 1.0
            losses[f"fusion_{name}"] = value
            total = total + value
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
