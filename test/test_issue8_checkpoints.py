"""The retrained checkpoints of issue 8: `checkpoints/compact_v2.pt`, and the shipped
`checkpoints/compact.pt` (trained as compact_v3: compact_v2 fine-tuned with rotated matching and
the anchor-relative direction target). Each loads with the model of its config, matches its
model card, stays small, and still detects on a scene of generator 2 made here from a test-split
seed (never trained on): regression floors well below what it measured there when it was
committed (see the cards)."""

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
CKPTS = ROOT / "checkpoints"
N_FRAMES = 4

# checkpoint -> (its card, its config, AP@0.5 floor per_frame, protocol v2, on the regression
# scene). Measured there when each checkpoint was committed (its card's "regression scene"):
# compact_v2 intermediate 0.8201, ego alone 0.8233; compact (as compact_v3) intermediate 0.8570,
# ego alone 0.8540. On these 4 frames the fusion hardly moves AP (on the validation split it
# helps: the cards), so the test holds it to "no worse than alone" only. The floors leave room
# for float differences across machines, not for a broken model or a fusion that hurts.
CHECKPOINTS = {"compact_v2": ("MODEL_CARD_compact_v2.md", "compact_v2.yaml", 0.72),
               "compact": ("MODEL_CARD.md", "compact_v3.yaml", 0.75)}
MAX_LOSS_TO_EGO_ALONE = 0.05


@pytest.fixture(scope="module", params=sorted(CHECKPOINTS))
def name(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def shipped(name: str):
    return load_checkpoint(CKPTS / f"{name}.pt")


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    # Test split, scenario 4: T-junction, 3 connected vehicles and 2 roadside units.
    name, cfg = split_configs("test", n_scenarios=5, recipe="v2")[4]
    out = tmp_path_factory.mktemp("v2_scene") / name
    run_one(name, dataclasses.replace(cfg, n_frames=N_FRAMES), out)
    return out


def test_checkpoint_is_small_and_has_its_config_model(name: str, shipped) -> None:
    assert (CKPTS / f"{name}.pt").stat().st_size <= 30 * 2**20
    model, cfg, info = shipped
    want = load_config(ROOT / "config" / CHECKPOINTS[name][1]).to_dict()
    stored = cfg.to_dict()
    for section in want:
        if section != "train":            # the run may override schedule knobs, not the model
            assert stored[section] == want[section], section
    assert info["model_id"] == model_fingerprint(model)
    assert model.has_teacher, "the early-fusion mode needs the teacher"
    assert info["train_state"] is None, "optimizer state belongs in runs/, not in the repository"
    assert info["envelopes"] is not None, "the fusion node's plausibility checks need them"


def test_model_card_names_this_checkpoint(name: str, shipped) -> None:
    _, _, info = shipped
    card = (CKPTS / CHECKPOINTS[name][0]).read_text()
    ids = re.findall(r"model id `([0-9a-f]{12})`", card)
    assert ids == [info["model_id"]], f"card names {ids}, checkpoint is {info['model_id']}"
    for needed in ("v2x-ahd-train", "bench_targets.py", "bench_real.py", "bench_latency.py",
                   "AP@0.5", "AP@0.7", "per_frame", "NOT met"):
        assert needed in card, needed


def test_detects_on_a_held_out_v2_scene_and_fusion_does_not_hurt(name: str, scene: Path) -> None:
    ckpt = CKPTS / f"{name}.pt"
    rng = PROTOCOLS["v2"].eval_range
    coop = evaluate(checkpoint_frames(ckpt, [scene], rng, "intermediate", protocol="v2"),
                    protocol="v2")
    alone = evaluate(checkpoint_frames(ckpt, [scene], rng, "none", protocol="v2"),
                     protocol="v2")
    assert coop.n_gt == alone.n_gt > 50
    print(f"{name} v2 scene: intermediate AP@0.5 {coop.ap(0.5):.4f}, none {alone.ap(0.5):.4f}, "
          f"on ego {coop.n_on_ego}/{alone.n_on_ego}")
    assert min(coop.ap(0.5), alone.ap(0.5)) >= CHECKPOINTS[name][2]
    assert coop.ap(0.5) >= alone.ap(0.5) - MAX_LOSS_TO_EGO_ALONE
    assert coop.n_on_ego == alone.n_on_ego == 0          # never a box on the ego's own car
