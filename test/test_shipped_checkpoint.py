"""The committed checkpoints: each stays small and has a model card that names it; the shipped
one (`checkpoints/compact.pt`) still detects on the held-out demo scene and cooperation helps
there (regression floors well below what it measured). Its config and card contents:
test_issue8_checkpoints.py."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from v2x_ahd_ros.eval.cli import checkpoint_frames
from v2x_ahd_ros.eval.evaluator import PEERS_GT_RANGE, evaluate
from v2x_ahd_ros.model.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
CKPTS = ROOT / "checkpoints"
CKPT = CKPTS / "compact.pt"
SAMPLE = ROOT / "bags" / "sample_test_000"

# Measured on bags/sample_test_000 (generator 2, seed 3151) when it was made for this checkpoint
# (MODEL_CARD.md, "On the demo scenario"), in this test's range: AP@0.5 per_frame 0.7198
# intermediate, 0.6834 ego alone. The floors leave room for float differences across machines,
# not for a broken model or a fusion that stops helping.
FLOOR_AP50_INTERMEDIATE = 0.65
MIN_GAIN_OVER_EGO_ALONE = 0.015


def _card(ckpt: Path) -> Path:
    return CKPTS / ("MODEL_CARD.md" if ckpt.stem == "compact" else f"MODEL_CARD_{ckpt.stem}.md")


@pytest.mark.parametrize("ckpt", sorted(CKPTS.glob("*.pt")), ids=lambda p: p.stem)
def test_every_committed_checkpoint_is_small_and_named_by_its_card(ckpt: Path) -> None:
    assert ckpt.stat().st_size <= 30 * 2**20
    _, _, info = load_checkpoint(ckpt)
    assert info["train_state"] is None, "optimizer state belongs in runs/, not in the repository"
    card = _card(ckpt).read_text()
    assert f"`checkpoints/{ckpt.name}`" in card.splitlines()[0]
    ids = re.findall(r"model id `([0-9a-f]{12})`", card)
    assert ids == [info["model_id"]], f"card names {ids}, checkpoint is {info['model_id']}"
    for needed in ("v2x-ahd-train", "AP@0.5", "AP@0.7", "per_frame"):
        assert needed in card, needed


def test_checkpoints_stay_under_30_mb_together() -> None:
    assert sum(p.stat().st_size for p in CKPTS.glob("*.pt")) <= 30 * 2**20


def test_checkpoint_detects_on_the_held_out_sample_bag_and_cooperation_helps() -> None:
    coop = evaluate(checkpoint_frames(CKPT, [SAMPLE], PEERS_GT_RANGE, "intermediate"))
    alone = evaluate(checkpoint_frames(CKPT, [SAMPLE], PEERS_GT_RANGE, "none"))
    assert coop.n_gt == alone.n_gt > 100
    assert coop.ap(0.5) >= FLOOR_AP50_INTERMEDIATE, coop.format_table()
    assert coop.ap(0.5) - alone.ap(0.5) >= MIN_GAIN_OVER_EGO_ALONE, (
        f"intermediate fusion {coop.ap(0.5):.4f} vs ego alone {alone.ap(0.5):.4f}")
