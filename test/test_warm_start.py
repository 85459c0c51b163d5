"""``train.init_from`` / ``model.checkpoint.warm_start``: what a run takes from its sources.

The benchmark (issue 9) starts every run of its tables from the single-agent and early-fusion
detectors; these tests pin what such a start copies, what it leaves, and what it refuses.
"""

from __future__ import annotations

import pytest
import torch

from v2x_ahd_ros.model.checkpoint import read_checkpoint, warm_start
from v2x_ahd_ros.model.detector import V2XAHD
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, tiny_config


def _equal(model: torch.nn.Module, sd: dict[str, torch.Tensor], prefix: str) -> bool:
    own = model.state_dict()
    keys = [k for k in own if k.startswith(prefix)]
    assert keys, prefix
    return all(torch.equal(own[k].float(), sd[k].float()) for k in keys)


def test_first_source_wins_and_unmatched_weights_keep_their_init(tmp_path):
    # Source 1: a single-agent detector without teacher (max fusion: no fusion weights).
    single = make_random_checkpoint(tmp_path / "single.pt", tiny_config(fusion={"method": "max"}),
                                    seed=1, with_teacher=False)
    # Source 2: another detector with a teacher; its student must not win over source 1's.
    early = make_random_checkpoint(tmp_path / "early.pt", tiny_config(fusion={"method": "max"}),
                                   seed=2)
    cfg = tiny_config()                          # MSA fusion: weights no source has
    torch.manual_seed(3)
    model = V2XAHD(cfg)
    fusion_before = {k: v.clone() for k, v in model.state_dict().items()
                     if k.startswith("fusion.")}
    got = warm_start(model, [single, early])
    s1 = read_checkpoint(single)["state_dict"]
    s2 = read_checkpoint(early)["state_dict"]
    assert _equal(model, s1, "student.") and _equal(model, s1, "compressor.")
    assert not _equal(model, s2, "student.")
    assert _equal(model, s2, "teacher.")             # only source 2 has a teacher
    assert all(torch.equal(model.state_dict()[k], v) for k, v in fusion_before.items())
    # kept: MSA's weights (and the head behind it where MSA narrows the channels)
    assert any(m.startswith("fusion.") for m in got["kept"])
    assert all(m.startswith(("fusion.", "head.")) for m in got["kept"]), got["kept"]
    assert got["loaded"]["student.backbone"] > 0 and got["loaded"]["teacher.backbone"] > 0
    assert got["sources"][str(single)] > 0 and got["sources"][str(early)] > 0


def test_a_source_of_another_architecture_or_not_a_checkpoint_is_refused(tmp_path):
    blob = read_checkpoint(make_random_checkpoint(tmp_path / "src.pt"))
    # Same format, no name in common: what a checkpoint of another model looks like here.
    blob["state_dict"] = {f"other.{k}": v for k, v in blob["state_dict"].items()}
    other = tmp_path / "other.pt"
    torch.save(blob, other)
    model = V2XAHD(tiny_config())
    with pytest.raises(ValueError, match="no weight of this model's names and shapes"):
        warm_start(model, [other])
    junk = tmp_path / "junk.pt"
    torch.save({"weights": 1}, junk)
    with pytest.raises(ValueError, match="not a v2x_ahd/1 checkpoint"):
        warm_start(model, [junk])
    with pytest.raises(FileNotFoundError):
        warm_start(model, [tmp_path / "missing.pt"])
