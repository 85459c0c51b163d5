"""The committed checkpoint: it loads, fits the compact config, matches its model card, stays small,
and still detects on the held-out sample bag (a regression floor well below what it measured)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from v2x_ahd_ros.config import load_config
from v2x_ahd_ros.eval.cli import checkpoint_frames
from v2x_ahd_ros.eval.evaluator import PEERS_GT_RANGE, evaluate
from v2x_ahd_ros.model.checkpoint import load_checkpoint, model_fingerprint

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints" / "compact.pt"
CARD = ROOT / "checkpoints" / "MODEL_CARD.md"
SAMPLE = ROOT / "bags" / "sample_test_000"

# Measured on bags/sample_test_000 when the checkpoint was committed (MODEL_CARD.md): AP@0.5
# per_frame 0.6328 intermediate, 0.5198 ego alone. The floors leave room for float differences
# across machines, not for a broken model or a fusion that stops helping.
FLOOR_AP50_INTERMEDIATE = 0.55
MIN_GAIN_OVER_EGO_ALONE = 0.05


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint(CKPT)


def test_checkpoint_is_small_and_loads_with_the_compact_config(shipped) -> None:
    assert CKPT.stat().st_size <= 30 * 2**20
    model, cfg, info = shipped
    compact = load_config(ROOT / "config" / "compact.yaml").to_dict()
    stored = cfg.to_dict()
    # The run may override training knobs (epochs, schedule); the model must be compact.yaml's.
    for section in compact:
        if section != "train":
            assert stored[section] == compact[section], section
    assert info["model_id"] == model_fingerprint(model)
    assert model.has_teacher, "the early-fusion mode of the demo needs the teacher"
    assert info["train_state"] is None, "optimizer state belongs in runs/, not in the repository"


def test_model_card_names_this_checkpoint(shipped) -> None:
    _, _, info = shipped
    card = CARD.read_text()
    ids = re.findall(r"model id `([0-9a-f]{12})`", card)
    assert ids == [info["model_id"]], f"card names {ids}, checkpoint is {info['model_id']}"
    for needed in ("v2x-ahd-train", "v2x-ahd-eval", "AP@0.5", "AP@0.7", "per_frame",
                   "global_sort"):
        assert needed in card, needed


def test_checkpoint_detects_on_the_held_out_sample_bag_and_cooperation_helps() -> None:
    coop = evaluate(checkpoint_frames(CKPT, [SAMPLE], PEERS_GT_RANGE, "intermediate"))
    alone = evaluate(checkpoint_frames(CKPT, [SAMPLE], PEERS_GT_RANGE, "none"))
    assert coop.n_gt == alone.n_gt > 100
    assert coop.ap(0.5) >= FLOOR_AP50_INTERMEDIATE, coop.format_table()
    assert coop.ap(0.5) - alone.ap(0.5) >= MIN_GAIN_OVER_EGO_ALONE, (
        f"intermediate fusion {coop.ap(0.5):.4f} vs ego alone {alone.ap(0.5):.4f}")
