"""Config schema: YAML inheritance, the shipped configs, and bad configs named by key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from v2x_ahd_ros.config import Config, ConfigError, config_from_dict, load_config
from v2x_ahd_ros.model.fusion import fusion_config_class

ROOT = Path(__file__).resolve().parents[1]


def test_paper_config_matches_table_1():
    cfg = load_config(ROOT / "config/paper.yaml")
    assert cfg.grid.shape_hw == (192, 704)
    assert cfg.feature_hw == (48, 176)
    assert cfg.student.neck_channels == cfg.teacher.neck_channels == 384
    assert cfg.student.stage_layers == (2, 1, 1, 1) and cfg.teacher.stage_layers == (2, 2, 2, 2)
    assert cfg.student.dense_layers == 2 and cfg.teacher.dense_layers == 3
    assert cfg.compression.ratio == 32
    assert (cfg.fusion.dim, cfg.fusion.heads, cfg.fusion.resolved_head_dim) == (256, 3, 85)
    assert cfg.loss.kd_temperature == 10.0
    assert (cfg.train.epochs, cfg.train.lr, cfg.train.lr_step_epochs) == (60, 1e-3, 20)


def test_compact_v3_fine_tunes_compact_v2_whole():
    """compact_v3 changes only how targets are assigned: every weight of the shipped
    compact_v2 checkpoint it warm-starts from has its name and shape (none left random)."""
    from v2x_ahd_ros.model.checkpoint import warm_start
    from v2x_ahd_ros.model.detector import V2XAHD

    v3 = load_config(ROOT / "config/compact_v3.yaml")
    assert (v3.anchors.matching, v3.head.dir_target) == ("rotated", "anchor")
    assert v3.train.init_from == ("checkpoints/compact_v2.pt",)
    model = V2XAHD(v3)
    report = warm_start(model, [ROOT / v3.train.init_from[0]])
    assert report["kept"] == {}
    assert sum(report["loaded"].values()) == len(model.state_dict())


def test_compact_inherits_from_paper(tmp_path):
    compact = load_config(ROOT / "config/compact.yaml")
    paper = load_config(ROOT / "config/paper.yaml")
    assert compact.name == "compact"
    assert compact.grid.x_range == (-51.2, 51.2) and compact.grid.y_range == (-25.6, 25.6)
    # Untouched keys come from the base file / schema.
    assert compact.anchors == paper.anchors
    assert compact.loss == paper.loss
    assert compact.grid.z_range == paper.grid.z_range
    # A three-line child config overrides one key and keeps the rest.
    child = tmp_path / "child.yaml"
    child.write_text(f"base: {ROOT / 'config/compact.yaml'}\nfusion:\n  method: max\n")
    c = load_config(child)
    # Another method starts from its own defaults: msa's dim/heads do not leak into max.
    assert c.fusion.method == "max" and c.fusion.params == fusion_config_class("max")()
    assert c.grid == compact.grid and c.student == compact.student
    # Same method: the child's key overrides, the base's other keys stay.
    child.write_text(f"base: {ROOT / 'config/compact.yaml'}\nfusion:\n  heads: 4\n")
    c = load_config(child)
    assert (c.fusion.method, c.fusion.heads, c.fusion.dim) == ("msa", 4, compact.fusion.dim)
    # A base without `method` means the schema's default (msa): naming msa keeps its keys,
    # naming another method (file or dotted override) drops them.
    base = tmp_path / "base.yaml"
    base.write_text("fusion:\n  dim: 32\n")
    child.write_text(f"base: {base}\nfusion:\n  method: msa\n  heads: 4\n")
    assert load_config(child).fusion.params == fusion_config_class("msa")(dim=32, heads=4)
    c = load_config(base, {"fusion.method": "max"})
    assert c.fusion.method == "max" and c.fusion.params == fusion_config_class("max")()


def test_round_trip_through_plain_dict():
    cfg = load_config(ROOT / "config/compact.yaml")
    assert config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("yaml_text, key", [
    ("fusion:\n  hedas: 3\n", "fusion.hedas"),
    ("trian:\n  lr: 0.1\n", "trian"),
    ("fusion:\n  heads: 0\n", "fusion.heads"),
    ("train:\n  lr: fast\n", "train.lr"),
    ("train:\n  teacher_mode: warm\n", "train.teacher_mode"),
    ("loss:\n  kd_region: everywhere\n", "loss.kd_region"),
    ("loss:\n  kd_temperature: -1\n", "loss.kd_temperature"),
    ("anchors:\n  pos_iou: 0.3\n", "anchors.pos_iou"),
    ("grid:\n  x_range: [10, -10]\n", "grid.x_range"),
    ("teacher:\n  neck_channels: 128\n", "teacher.neck_channels"),
    ("compression:\n  ratio: 7\n", "compression.ratio"),
    ("student:\n  backbone: resnet\n", "student.backbone"),
    ("train:\n  teacher_mode: frozen\n", "train.teacher_checkpoint"),
    ('train:\n  teacher_mode: "off"\n', "train.teacher_mode"),      # paper.yaml distills
    ("loss:\n  lambda_kd: 0\ntrain:\n  teacher_mode: off\n", 'quote it, "off"'),
    ("student:\n  stage_layers: [1, 1]\n", "student.stage_layers"),
])
def test_bad_config_names_the_key(tmp_path, yaml_text, key):
    path = tmp_path / "bad.yaml"
    path.write_text(f"base: {ROOT / 'config/paper.yaml'}\n{yaml_text}")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert key in str(err.value), str(err.value)


def test_missing_file_and_circular_base(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("base: b.yaml\n")
    b.write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(a)


def test_dotted_overrides():
    cfg = load_config(ROOT / "config/compact.yaml", {"train.epochs": 3, "fusion.method": "max"})
    assert cfg.train.epochs == 3 and cfg.fusion.method == "max"
    assert dataclasses.replace(cfg, name="x").name == "x"
    assert isinstance(cfg, Config)


def test_exponent_without_a_dot_is_a_number(tmp_path):
    # YAML 1.1 (PyYAML) reads 3e-4 as the string "3e-4"; a user writing it means the number.
    path = tmp_path / "lr.yaml"
    path.write_text(f"base: {ROOT / 'config/compact.yaml'}\ntrain:\n  lr: 3e-4\n")
    assert load_config(path).train.lr == pytest.approx(3e-4)
    cfg = load_config(ROOT / "config/compact.yaml", {"train.lr": "1E-3", "loss.dir_weight": "2e0"})
    assert cfg.train.lr == pytest.approx(1e-3) and cfg.loss.dir_weight == 2.0
    with pytest.raises(ConfigError, match="train.lr"):
        load_config(ROOT / "config/compact.yaml", {"train.lr": "3e-4x"})
