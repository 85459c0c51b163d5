"""Checkpoint round trip: same outputs after save/load, stable model_id, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_detector import random_sample, tiny_config

from v2x_ahd_ros.data.dataset import collate
from v2x_ahd_ros.model.checkpoint import (
    load_checkpoint,
    model_fingerprint,
    save_checkpoint,
    strip_checkpoint,
)
from v2x_ahd_ros.model.detector import V2XAHD


def test_round_trip_same_outputs_and_stable_id(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config()
    model = V2XAHD(cfg)
    # Non-trivial BN statistics, so buffers must travel too.
    batch = collate([random_sample(np.random.default_rng(0), 2, (10, 5))])
    model.train()
    model.forward_train(batch)
    model.eval()
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, cfg, metrics={"val": {"ap@0.5": 0.5}}, train_state=None)
    loaded, cfg2, info = load_checkpoint(path)
    assert cfg2 == cfg and not loaded.training
    assert info["metrics"]["val"]["ap@0.5"] == 0.5
    assert info["model_id"] == model_fingerprint(model) == model_fingerprint(loaded)
    assert len(info["model_id"]) == 12
    with torch.inference_mode():
        w1 = model.encode(batch.points, 2)
        w2 = loaded.encode(batch.points, 2)
        assert torch.equal(w1, w2)
        h1 = model.decode_fuse_detect(w1, batch.record_len, batch.T_ego_agent)
        h2 = loaded.decode_fuse_detect(w2, batch.record_len, batch.T_ego_agent)
        assert torch.equal(h1.cls, h2.cls) and torch.equal(h1.reg, h2.reg)
        assert torch.equal(model.detect_early(batch.fused_points, 1).cls,
                           loaded.detect_early(batch.fused_points, 1).cls)
    # Saving again gives the same id; changing one weight changes it.
    save_checkpoint(tmp_path / "m2.pt", loaded, cfg2)
    assert load_checkpoint(tmp_path / "m2.pt")[2]["model_id"] == info["model_id"]
    with torch.no_grad():
        next(loaded.head.parameters()).add_(1e-3)
    assert model_fingerprint(loaded) != info["model_id"]


def test_stripped_checkpoint_has_no_teacher(tmp_path):
    cfg = tiny_config()
    model = V2XAHD(cfg)
    save_checkpoint(tmp_path / "full.pt", model, cfg, train_state={"epoch": 1})
    size = strip_checkpoint(tmp_path / "full.pt", tmp_path / "test.pt", keep_teacher=False)
    assert size == (tmp_path / "test.pt").stat().st_size
    small, _, info = load_checkpoint(tmp_path / "test.pt")
    assert not small.has_teacher and info["train_state"] is None
    with pytest.raises(RuntimeError, match="without its teacher"):
        small.detect_early(torch.zeros(0, 5), 1)
    # Student weights identical.
    pairs = zip(model.student.state_dict().items(), small.student.state_dict().items(), strict=True)
    for (k, a), (_, b) in pairs:
        assert torch.equal(a, b), k


def test_teacher_off_checkpoint_has_no_teacher_and_early_fusion_says_why(tmp_path):
    import dataclasses
    import warnings
    from pathlib import Path

    from v2x_ahd_ros.model.inference import predict_samples

    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, lambda_kd=0.0),
                              train=dataclasses.replace(cfg.train, teacher_mode="off"))
    save_checkpoint(tmp_path / "off.pt", V2XAHD(cfg), cfg)
    sd = torch.load(tmp_path / "off.pt", weights_only=True)["state_dict"]
    assert sd and not any(k.startswith("teacher") for k in sd)
    model, cfg2, _ = load_checkpoint(tmp_path / "off.pt")
    assert cfg2.train.teacher_mode == "off" and not model.has_teacher
    sample = random_sample(np.random.default_rng(1), 2, (10, 5))
    assert len(list(predict_samples(model, [sample], "intermediate"))) == 1
    with pytest.raises(RuntimeError, match="without its teacher.*teacher_mode 'off'"):
        list(predict_samples(model, [sample], "early"))
    # A checkpoint written before teacher_mode "off" existed still loads with its teacher.
    with warnings.catch_warnings():         # its stored config has since-dropped fusion keys
        warnings.simplefilter("ignore", UserWarning)
        shipped, _, _ = load_checkpoint(Path(__file__).resolve().parents[1]
                                        / "checkpoints/compact.pt")
    assert shipped.has_teacher and shipped.cfg.train.teacher_mode == "joint"


def test_bad_checkpoint_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="v2x_ahd/1"):
        load_checkpoint(tmp_path / "other.pt")
