"""Feature value envelopes: recorded by the trainer, stored in checkpoints, and strict enough to
refuse extreme maps while real held-out maps pass (real training steps, real bags)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from v2x_ahd_ros.data.dataset import CoopDataset, collate
from v2x_ahd_ros.features import wire_roundtrip
from v2x_ahd_ros.model.checkpoint import load_checkpoint, strip_checkpoint
from v2x_ahd_ros.runtime.testing import make_random_checkpoint
from v2x_ahd_ros.security import FeatureEnvelope, PlausibilityError
from v2x_ahd_ros.train.cli import main as train_main

ROOT = Path(__file__).resolve().parents[1]
TRAIN_BAG = ROOT / "bags" / "sample_train_000"
TEST_BAG = ROOT / "bags" / "sample_test_000"


def _maps(model, cfg, bag, n=4):
    """The model's wire maps (after the wire cast) of ``n`` evenly spaced samples of ``bag``."""
    ds = CoopDataset([str(bag)], cfg.grid, comm_range=cfg.data.comm_range,
                     max_agents=cfg.data.max_agents, egos="first")
    out = []
    for i in np.linspace(0, len(ds) - 1, n).astype(int):
        b = collate([ds[int(i)]])
        with torch.no_grad():
            x = model.encode(b.points, int(b.record_len.sum())).numpy()
        out += [wire_roundtrip(m) for m in x]
    return out


def test_trainer_records_envelopes_that_refuse_extreme_maps(tmp_path, capsys):
    torch.set_num_threads(1)
    from test_train import tiny_yaml  # the suite's tiny config (its validation cap is unused here)

    cfg_path = tiny_yaml(tmp_path)
    out = tmp_path / "run"
    assert train_main(["--config", str(cfg_path), "--data", str(TRAIN_BAG), "--out", str(out),
                       "--max-iters", "1", "--no-progress", "--device", "cpu"]) == 0
    model, cfg, info = load_checkpoint(out / "last.pt")
    env = info["envelopes"]
    assert env["format"] == "v2x_ahd_envelope/1" and env["samples"] >= 8
    c = 24 // 4
    assert env["channels"] == c and len(env["min"]) == len(env["max"]) == c
    assert all(lo <= hi for lo, hi in zip(env["min"], env["max"], strict=True))
    assert all(lo <= q for lo, q in zip(env["min"], env["q_lo"], strict=True))
    check = FeatureEnvelope.from_dict(env)
    for m in _maps(model, cfg, TEST_BAG, 3):          # held-out scenes pass
        check.check(m)
    real = _maps(model, cfg, TRAIN_BAG, 1)[0]
    for bad in (np.full_like(real, 65504.0), real * 1000.0):
        with pytest.raises(PlausibilityError) as ei:
            check.check(bad)
        assert ei.value.reason == "envelope"
    # strip_checkpoint (how the shipped file is made) keeps them; weights/model id unchanged
    strip_checkpoint(out / "last.pt", tmp_path / "stripped.pt")
    _, _, info2 = load_checkpoint(tmp_path / "stripped.pt")
    assert info2["envelopes"] == env and info2["model_id"] == info["model_id"]
    capsys.readouterr()


def test_checkpoint_without_envelopes_reads_as_none(tmp_path):
    ck = make_random_checkpoint(tmp_path / "r.pt")
    assert load_checkpoint(ck)[2]["envelopes"] is None


def test_shipped_checkpoint_envelopes_pass_real_held_out_maps():
    torch.set_num_threads(1)
    model, cfg, info = load_checkpoint(ROOT / "checkpoints" / "compact.pt")
    check = FeatureEnvelope.from_dict(info["envelopes"])
    maps = _maps(model, cfg, TEST_BAG, 4)
    for m in maps:
        check.check(m)
    with pytest.raises(PlausibilityError):
        check.check(maps[0] * 1000.0)


def test_add_envelopes_rewrites_a_checkpoint_and_keeps_its_weights(tmp_path):
    import shutil

    from v2x_ahd_ros.model.checkpoint import add_envelopes

    torch.set_num_threads(1)
    ck = tmp_path / "c.pt"
    shutil.copy(ROOT / "checkpoints" / "compact.pt", ck)
    env = add_envelopes(ck, (p for p in [TRAIN_BAG]), max_samples=2)     # any iterable
    _, cfg, info = load_checkpoint(ck)
    assert info["envelopes"] == env and env["samples"] == 2
    assert env["channels"] == len(env["min"]) == len(env["max"]) > 0
    assert all(lo <= hi for lo, hi in zip(env["min"], env["max"], strict=True))
    assert info["model_id"] == load_checkpoint(ROOT / "checkpoints" / "compact.pt")[2]["model_id"]
    FeatureEnvelope.from_dict(env)                  # the receivers' format
