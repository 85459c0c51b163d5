"""V2XAHD end to end: shapes at every stage for both shipped configs, the run-time split,
inference modes, frozen-teacher gradients, and the parameter report."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from v2x_ahd_ros.config import Config, load_config
from v2x_ahd_ros.data.dataset import collate
from v2x_ahd_ros.data.view import CoopSample
from v2x_ahd_ros.geometry import transform_boxes
from v2x_ahd_ros.model.detector import V2XAHD, Detections
from v2x_ahd_ros.model.fusion import FusionInput
from v2x_ahd_ros.model.inference import detect_batch
from v2x_ahd_ros.model.params import main as params_main
from v2x_ahd_ros.model.params import parameter_report

ROOT = Path(__file__).resolve().parents[1]


def tiny_config(**train: object) -> Config:
    cfg = load_config(ROOT / "config/compact.yaml", {
        "grid.x_range": [-12.8, 12.8], "grid.y_range": [-6.4, 6.4], "grid.voxel": [0.4, 0.4],
        "student.stage_channels": [8, 8, 16, 16], "teacher.stage_channels": [8, 8, 16, 16],
        "student.dense_channels": 16, "teacher.dense_channels": 16,
        "student.neck_channels": 24, "teacher.neck_channels": 24, "compression.ratio": 4,
        "fusion.dim": 16, "pillars.pfn_channels": 16, "train.num_workers": 0})
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **train))


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def random_sample(rng: np.random.Generator, n_agents: int, extent: tuple[float, float],
                  name: str = "s") -> CoopSample:
    T = np.stack([np.eye(4)] + [se2(*rng.uniform(-3, 3, 2), rng.uniform(-0.5, 0.5))
                                for _ in range(n_agents - 1)])
    clouds = []
    for _ in range(n_agents):
        n = int(rng.integers(300, 600))
        pts = np.column_stack([rng.uniform(-extent[0], extent[0], n),
                               rng.uniform(-extent[1], extent[1], n),
                               rng.uniform(-1.8, 0.5, n), rng.uniform(0, 1, n)])
        clouds.append(pts.astype(np.float32))
    fused = np.concatenate([np.column_stack([c[:, :3] @ t[:3, :3].T + t[:3, 3], c[:, 3]])
                            for c, t in zip(clouds, T, strict=True)]).astype(np.float32)
    gt = np.array([[2.0, 1.0, -1.0, 4.0, 1.8, 1.5, 0.2]])
    return CoopSample(scenario=name, stamp_ns=1, ego="cav_0",
                      agents=[f"cav_{i}" for i in range(n_agents)], agent_types=[0] * n_agents,
                      clouds=clouds, T_ego_agent=T, fused=fused, gt_boxes=gt,
                      gt_ids=np.array([7]))


@pytest.mark.parametrize("which", ["compact", "paper"])
def test_shapes_at_every_stage(which):
    torch.manual_seed(0)
    cfg = load_config(ROOT / f"config/{which}.yaml")
    model = V2XAHD(cfg).eval()
    rng = np.random.default_rng(0)
    ext = (min(20.0, cfg.grid.x_range[1]), min(10.0, cfg.grid.y_range[1]))
    # Paper grid: one sample of two agents (kept small: the full grid is 704 x 192).
    samples = ([random_sample(rng, 2, ext)] if which == "paper"
               else [random_sample(rng, 3, ext), random_sample(rng, 1, ext)])
    batch = collate(samples)
    bsz = len(samples)
    h, w = cfg.feature_hw
    c = cfg.student.neck_channels
    n = int(batch.record_len.sum())
    with torch.inference_mode():
        enc = model.student(batch.points, n)
        assert enc.feature.shape == (n, c, h, w) and enc.occupancy.shape == (n, 1, h, w)
        wire = model.encode(batch.points, n)
        assert wire.shape == (n, c // cfg.compression.ratio, h, w) and wire.dtype == torch.float32
        dec = model.compressor.decompress(wire.half())                # what the node sends
        assert dec.shape == (n, c, h, w) and dec.dtype == torch.float32
        fused = model.fusion(FusionInput.build(dec, batch.record_len, batch.T_ego_agent,
                                               cfg.grid, model.stride, batch.agent_types))
        assert fused.shape == (bsz, cfg.fusion.dim, h, w)
        out = model.decode_fuse_detect(wire, batch.record_len, batch.T_ego_agent)
        assert out.cls.shape == (bsz, 2, h, w) and out.reg.shape == (bsz, 14, h, w)
        assert out.dir is not None and out.dir.shape == (bsz, 4, h, w)
        early = model.detect_early(batch.fused_points, bsz)
        assert early.cls.shape == (bsz, 2, h, w)
        boxes, scores = model.decode(out)
        assert boxes.shape == (bsz, h * w * 2, 7) and scores.shape == (bsz, h * w * 2)
    if which == "paper":
        assert (h, w) == (48, 176) and c == 384 and wire.shape[1] == 12


def test_inference_modes_and_late_fusion_frames():
    torch.manual_seed(0)
    cfg = tiny_config()
    # Every anchor passes the score filter; NMS sees the top 64 (keeps the test fast).
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, score_threshold=0.0,
                                                            pre_nms_top_k=64))
    model = V2XAHD(cfg).eval()
    rng = np.random.default_rng(1)
    batch = collate([random_sample(rng, 3, (10, 5)), random_sample(rng, 2, (10, 5))])
    for mode in ("intermediate", "early", "late", "none"):
        dets = detect_batch(model, batch, mode)
        assert len(dets) == 2 and all(isinstance(d, Detections) for d in dets)
        for d in dets:
            assert d.boxes.shape[1:] == (7,) and d.scores.shape == d.boxes.shape[:1]
            assert len(d) <= cfg.head.max_detections
    with pytest.raises(ValueError, match="mode"):
        detect_batch(model, batch, "mid")
    # Late fusion moves boxes with the agent's planar pose.
    b = np.array([[1.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]])
    moved = transform_boxes(se2(10.0, 5.0, np.pi / 2), b)
    assert moved[0, [0, 1, 2, 6]].tolist() == pytest.approx([10.0, 6.0, -1.0, np.pi / 2], abs=1e-5)


def test_ego_alone_equals_none_mode_and_wire_round_trip():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = V2XAHD(cfg).eval()
    rng = np.random.default_rng(2)
    sample = random_sample(rng, 3, (10, 5))
    alone = dataclasses.replace(sample, agents=sample.agents[:1], agent_types=[0],
                                clouds=sample.clouds[:1], T_ego_agent=sample.T_ego_agent[:1])
    with torch.inference_mode():
        b_all, b_one = collate([sample]), collate([alone])
        w_all = model.encode(b_all.points, 3)
        w_one = model.encode(b_one.points, 1)
        assert torch.allclose(w_all[:1], w_one, atol=1e-5)          # per-agent encoding
        h1 = model.decode_fuse_detect(w_one, b_one.record_len, b_one.T_ego_agent)
        sl = slice(0, 1)
        h2 = model.decode_fuse_detect(w_all[sl], torch.tensor([1]), b_all.T_ego_agent[sl])
        assert torch.allclose(h1.cls, h2.cls, atol=1e-5)


def test_frozen_teacher_gets_no_gradient_joint_teacher_does(tmp_path):
    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    batch = collate([random_sample(rng, 2, (10, 5)), random_sample(rng, 1, (10, 5))])
    joint = V2XAHD(tiny_config()).train()
    out = joint.forward_train(batch)
    assert {"student_det", "teacher_det", "kd", "det"} <= set(out.losses)
    out.total.backward()
    assert all(p.grad is not None for p in joint.teacher.parameters() if p.requires_grad)
    assert any(float(p.grad.abs().sum()) > 0 for p in joint.teacher_head.parameters())
    assert all(p.grad is not None for p in joint.student.parameters())

    frozen = V2XAHD(tiny_config(teacher_mode="frozen", teacher_checkpoint="unused.pt"))
    frozen.teacher.load_state_dict(joint.teacher.state_dict())
    frozen.freeze_teacher()
    frozen.train()
    assert not frozen.teacher.training                              # BN statistics stay put
    before = {k: v.clone() for k, v in frozen.teacher.state_dict().items()}
    out = frozen.forward_train(batch)
    assert "teacher_det" not in out.losses and float(out.losses["kd"].detach()) > 0
    out.total.backward()
    assert all(p.grad is None for p in frozen.teacher.parameters())
    assert all(p.grad is None for p in frozen.teacher_head.parameters())
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0
               for p in frozen.student.parameters())
    for k, v in frozen.teacher.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_teacher_off_builds_and_runs_no_teacher():
    """train.teacher_mode "off": no teacher module, no teacher loss, the step is the student's
    alone (the same student loss as a model with the teacher and the same student weights)."""
    torch.manual_seed(0)
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, lambda_kd=0.0))
    off_cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, teacher_mode="off"))
    joint, off = V2XAHD(cfg), V2XAHD(off_cfg)
    assert joint.has_teacher and not off.has_teacher and not hasattr(off, "teacher")
    assert V2XAHD(off_cfg, with_teacher=True).has_teacher        # an explicit choice wins
    n = sum(p.numel() for p in off.parameters())
    assert n == sum(p.numel() for p in joint.parameters()) - sum(
        p.numel() for m in (joint.teacher, joint.teacher_head) for p in m.parameters())
    assert parameter_report(off)["train_time"] == parameter_report(off)["test_time"] == n
    off.load_state_dict({k: v for k, v in joint.state_dict().items()
                         if not k.startswith("teacher")})
    rng = np.random.default_rng(3)
    batch = collate([random_sample(rng, 2, (10, 5)), random_sample(rng, 1, (10, 5))])
    out_j, out_o = joint.train().forward_train(batch), off.train().forward_train(batch)
    assert "teacher_det" in out_j.losses and not any(k.startswith("teacher") for k in out_o.losses)
    assert torch.allclose(out_o.losses["student_det"], out_j.losses["student_det"])
    assert torch.allclose(out_o.total, cfg.loss.lambda_det * out_o.losses["student_det"])
    assert float(out_o.losses["kd"]) == 0.0
    out_o.total.backward()
    assert all(p.grad is not None for p in off.student.parameters())
    with pytest.raises(RuntimeError, match="teacher_mode 'off'.*early.yaml"):
        detect_batch(off.eval(), batch, "early")


def test_parameter_report(capsys):
    model = V2XAHD(tiny_config())
    rep = parameter_report(model)
    total = sum(p.numel() for p in model.parameters())
    assert rep["train_time"] == total
    assert rep["test_time"] == total - sum(
        p.numel() for m in (model.teacher, model.teacher_head) for p in m.parameters())
    assert params_main(["--config", str(ROOT / "config/compact.yaml")]) == 0
    out = capsys.readouterr().out
    assert "test-time total" in out and "teacher" in out and "fusion" in out
