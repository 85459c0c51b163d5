"""The retrained checkpoint of issue 8 (`checkpoints/compact_v2.pt`): it loads with the model of
`config/compact_v2.yaml`, matches its model card, stays small, and still detects on a scene of
generator 2 made here from a test-split seed (never trained on): regression floors well below
what it measured there when it was committed (see the card)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from v2x_ahd_ros.config import load_config
from v2x_ahd_ros.eval.cli import checkpoint_frames
from v2x_ahd_ros.eval.evaluator import PROTOCOLS, evaluate
from v2x_ahd_ros.model.checkpoint import load_checkpoint, model_fingerprint
from v2x_ahd_ros.sim.cli import run_one
from v2x_ahd_ros.sim.recipes import split_configs

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints" / "compact_v2.pt"
CARD = ROOT / "checkpoints" / "MODEL_CARD_compact_v2.md"
N_FRAMES = 4

# Measured on this scene when the checkpoint was committed (the card's "regression scene"):
# AP@0.5 per_frame, protocol v2, intermediate 0.8201, ego alone 0.8233. On these 4 frames the
# fusion does not help (on the validation split it does, 12 of 12 scenarios: the card), so the
# test holds it to "no worse than alone" only. The floors leave room for float differences
# across machines, not for a broken model or a fusion that hurts.
FLOOR_AP50 = 0.72
MAX_LOSS_TO_EGO_ALONE = 0.05


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint(CKPT)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    # Test split, scenario 4: T-junction, 3 connected vehicles and 2 roadside units.
    name, cfg = split_configs("test", n_scenarios=5, recipe="v2")[4]
    out = tmp_path_factory.mktemp("v2_scene") / name
    run_one(name, dataclasses.replace(cfg, n_frames=N_FRAMES), out)
    return out


def test_checkpoint_is_small_and_has_the_compact_v2_model(shipped) -> None:
    assert CKPT.stat().st_size <= 30 * 2**20
    model, cfg, info = shipped
    want = load_config(ROOT / "config" / "compact_v2.yaml").to_dict()
    stored = cfg.to_dict()
    for section in want:
        if section != "train":            # the run may override schedule knobs, not the model
            assert stored[section] == want[section], section
    assert info["model_id"] == model_fingerprint(model)
    assert model.has_teacher, "the early-fusion mode needs the teacher"
    assert info["train_state"] is None, "optimizer state belongs in runs/, not in the repository"
    assert info["envelopes"] is not None, "the fusion node's plausibility checks need them"


def test_model_card_names_this_checkpoint(shipped) -> None:
    _, _, info = shipped
    card = CARD.read_text()
    ids = re.findall(r"model id `([0-9a-f]{12})`", card)
    assert ids == [info["model_id"]], f"card names {ids}, checkpoint is {info['model_id']}"
    for needed in ("v2x-ahd-train", "bench_targets.py", "bench_real.py", "bench_latency.py",
                   "AP@0.5", "AP@0.7", "per_frame", "NOT met"):
        assert needed in card, needed


def test_detects_on_a_held_out_v2_scene_and_fusion_does_not_hurt(scene: Path) -> None:
    rng = PROTOCOLS["v2"].eval_range
    coop = evaluate(checkpoint_frames(CKPT, [scene], rng, "intermediate", protocol="v2"),
                    protocol="v2")
    alone = evaluate(checkpoint_frames(CKPT, [scene], rng, "none", protocol="v2"),
                     protocol="v2")
    assert coop.n_gt == alone.n_gt > 50
    print(f"v2 scene: intermediate AP@0.5 {coop.ap(0.5):.4f}, none {alone.ap(0.5):.4f}, "
          f"on ego {coop.n_on_ego}/{alone.n_on_ego}")
    assert min(coop.ap(0.5), alone.ap(0.5)) >= FLOOR_AP50
    assert coop.ap(0.5) >= alone.ap(0.5) - MAX_LOSS_TO_EGO_ALONE
    assert coop.n_on_ego == alone.n_on_ego == 0          # never a box on the ego's own car
