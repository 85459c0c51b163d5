"""Non-MSA fusion methods live: encoder nodes + the fusion node in separate processes over DDS
pick the method from the checkpoint's config and publish exactly the offline detections
(V2X-ViT reads the agent types and the stamps' delays; Where2comm sends sparse features)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_nodes import AGENTS, Rig, _canonical, _domain, _frames, offline

from v2x_ahd_ros.config import FusionConfig
from v2x_ahd_ros.convert.detections import detections_to_boxes
from v2x_ahd_ros.geometry import wrap_angle
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, tiny_config


def check_detections(rig, frames, ck, atol=1e-4):
    """Live detections of each frame == the offline ones (yaw compared modulo 2 pi: the message
    carries a quaternion, so +pi and -pi come back as either)."""
    n0 = len(rig.dets)
    for k, f in enumerate(frames):
        rig.send(f)
        rig.probe.spin_until(lambda k=k: len(rig.dets) >= n0 + k + 1, 60,
                             f"detections of frame {k}", tuple(rig.procs))
    for msg, f in zip(rig.dets[n0:], frames, strict=True):
        got = detections_to_boxes(msg)
        _, boxes, scores = offline(ck, f, [rig.info[a] for a in rig.agents], "intermediate")
        assert len(boxes) >= 3, "the random model should find some boxes"
        assert got.boxes.shape == boxes.shape
        gb, bb = (b.copy() for b in (got.boxes, boxes))
        gb[:, 6], bb[:, 6] = np.cos(gb[:, 6]), np.cos(bb[:, 6])   # order ignores the wrap
        o, p = _canonical(gb, got.scores), _canonical(bb, scores)
        np.testing.assert_allclose(got.boxes[o, :6], boxes[p, :6], atol=atol)
        np.testing.assert_allclose(wrap_angle(got.boxes[o, 6] - boxes[p, 6]), 0.0, atol=atol)
        np.testing.assert_allclose(got.scores[o], scores[p], atol=atol)


@pytest.mark.parametrize("method, params, offset", [
    ("v2xvit", {"dim": 16, "heads": 2, "windows": [4, 8]}, 11),
    ("where2comm", {"threshold": 0.5, "top_k_ratio": 0.25}, 12)])
def test_method_runs_live_and_equals_offline(tmp_path, method, params, offset):
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, fusion=FusionConfig.of(method, **params))
    ck = make_random_checkpoint(tmp_path / f"{method}.pt", cfg)
    if method == "where2comm":       # a generator that keeps only part of the cells
        import torch

        from v2x_ahd_ros.model.checkpoint import load_checkpoint, save_checkpoint
        model, cfg2, _ = load_checkpoint(ck)
        torch.manual_seed(3)
        with torch.no_grad():
            model.fusion.confidence.weight.normal_(0.0, 1.0)
            model.fusion.confidence.bias.zero_()
        save_checkpoint(ck, model, cfg2)
    frames = _frames(2)
    rig = Rig(tmp_path, ck, "intermediate", AGENTS, _domain(offset))
    try:
        rig.wait_ready()
        check_detections(rig, frames, ck)
        rig.probe.spin_until(lambda: len(rig.bytes) >= 2, 10, "bytes_received")
        dense = 3 * 4 * 16 * 32 * 2                      # 3 agents' fp16 wire maps
        if method == "where2comm":                       # sparse: only the shared cells
            assert all(b.data < dense for b in rig.bytes[-2:]), [b.data for b in rig.bytes]
        else:   # the whole map: auto encoding (dense or value bitmask) never beats one bit per
            # value, nor exceeds dense (+ per-message header, pose and signature bytes)
            assert all(dense // 16 < b.data <= dense + 3 * 1024 for b in rig.bytes[-2:]), [
                b.data for b in rig.bytes]
    finally:
        codes = rig.close()
    assert all(c == 0 for c in codes.values()), codes
