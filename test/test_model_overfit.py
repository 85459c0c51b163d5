"""Overfit a few synthetic frames (point clusters on box surfaces, two agents per frame): the
loss falls and the decoded, post-processed boxes match the ground truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from test_model_detector import se2, tiny_config

from v2x_ahd_ros.data.dataset import collate
from v2x_ahd_ros.data.view import CoopSample
from v2x_ahd_ros.model.detector import V2XAHD
from v2x_ahd_ros.model.inference import detect_batch
from v2x_ahd_ros.model.iou import pairwise_iou


def box_surface_points(box: np.ndarray, rng: np.random.Generator, n: int = 150) -> np.ndarray:
    """Points on the four sides and the roof of a box (x, y, z, l, w, h, yaw)."""
    x, y, z, l, w, h, yaw = box
    u = rng.uniform(-0.5, 0.5, (n, 3)) * [l, w, h]
    side = rng.integers(0, 5, n)
    u[side == 0, 0], u[side == 1, 0] = l / 2, -l / 2
    u[side == 2, 1], u[side == 3, 1] = w / 2, -w / 2
    u[side == 4, 2] = h / 2
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([x + c * u[:, 0] - s * u[:, 1], y + s * u[:, 0] + c * u[:, 1],
                            z + u[:, 2], rng.uniform(0.2, 0.8, n)])


def synthetic_sample(seed: int) -> CoopSample:
    rng = np.random.default_rng(seed)
    boxes = []
    for x, y in ((-7.0, -2.5), (1.0, 2.5), (7.5, -1.5)):
        yaw = float(rng.choice([0.0, np.pi / 2, 0.3, -2.8]))
        boxes.append([x + rng.uniform(-1, 1), y + rng.uniform(-0.5, 0.5), -1.0,
                      rng.uniform(3.8, 4.6), rng.uniform(1.7, 2.0), 1.5, yaw])
    gt = np.array(boxes)
    ground = np.column_stack([rng.uniform(-12.8, 12.8, 800), rng.uniform(-6.4, 6.4, 800),
                              np.full(800, -1.75), rng.uniform(0, 0.3, 800)])
    world = np.concatenate([ground] + [box_surface_points(b, rng) for b in gt]).astype(np.float32)
    T = np.stack([np.eye(4), se2(3.0, -1.0, 0.4)])                # agent 1 seen from its frame
    inv = np.linalg.inv(T[1])
    own = world.copy()
    own[:, :3] = world[:, :3] @ inv[:3, :3].T + inv[:3, 3]
    half = len(world) // 2                                         # each agent sees half
    clouds = [world[:half], own[half:]]
    fused = np.concatenate([world[:half], world[half:]])
    return CoopSample(scenario=f"synthetic{seed}", stamp_ns=seed, ego="cav_0",
                      agents=["cav_0", "cav_1"], agent_types=[0, 0], clouds=clouds,
                      T_ego_agent=T, fused=fused, gt_boxes=gt, gt_ids=np.arange(3))


def test_overfit_few_frames():
    torch.manual_seed(0)
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, score_threshold=0.2))
    model = V2XAHD(cfg)
    samples = [synthetic_sample(s) for s in range(4)]
    batches = [collate(samples[:2]), collate(samples[2:])]
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    model.train()
    for step in range(160):
        out = model.forward_train(batches[step % 2])
        opt.zero_grad()
        out.total.backward()
        opt.step()
        losses.append(float(out.losses["student_det"].detach()))
    assert np.mean(losses[-10:]) < 0.25 * np.mean(losses[:10]), (losses[:10], losses[-10:])
    model.eval()
    matched = total = 0
    for b in batches:
        for dets, gt in zip(detect_batch(model, b), b.gt_boxes, strict=True):
            total += len(gt)
            if len(dets):
                iou = pairwise_iou(dets.boxes.numpy().astype(np.float64),
                                   gt.numpy().astype(np.float64))
                matched += int((iou.max(axis=0) >= 0.5).sum())
            assert len(dets) <= 2 * len(gt)                          # few false positives
    assert matched >= 0.9 * total, (matched, total)
