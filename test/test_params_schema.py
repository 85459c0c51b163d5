"""The parameter schema (runtime/params.py): one home for every default; the shipped params file
and the docs' tables are generated from it, and params files are checked against it."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from v2x_ahd_ros.runtime.encoder_core import EncoderParams
from v2x_ahd_ros.runtime.fusion_core import FusionParams
from v2x_ahd_ros.runtime.params import (
    SCHEMAS,
    EncoderNodeParams,
    FusionNodeParams,
    check_params_file,
    check_value,
    markdown_table,
    schema,
    write_generated,
)

REPO = Path(__file__).resolve().parents[1]


def test_shipped_params_file_matches_the_schema() -> None:
    assert check_params_file(REPO / "config" / "nodes.yaml") == []
    doc = yaml.safe_load((REPO / "config" / "nodes.yaml").read_text())
    for node, cls in SCHEMAS.items():
        values = doc[f"/**/{node}"]["ros__parameters"]
        # Every parameter is in the file, with the schema's default.
        assert list(values) == [s.name for s in schema(cls)]
        for s in schema(cls):
            got = [x for x in values[s.name] if x] if s.type == "string_array" else values[s.name]
            assert got == s.default, (node, s.name)


def test_generated_files_are_up_to_date() -> None:
    stale = write_generated(REPO, check=True)
    assert stale == [], f"run python -m v2x_ahd_ros.runtime.params --write ({stale})"
    out = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.runtime.params", "--check"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stdout + out.stderr
    docs = (REPO / "docs" / "nodes.md").read_text()
    for cls in SCHEMAS.values():
        assert markdown_table(cls) in docs


def test_check_detects_stale_docs(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "config").mkdir()
    text = (REPO / "docs" / "nodes.md").read_text()
    (tmp_path / "docs" / "nodes.md").write_text(text.replace("| `pose_wait_s` | double",
                                                             "| `pose_wait_s` | integer"))
    (tmp_path / "config" / "nodes.yaml").write_text((REPO / "config" / "nodes.yaml").read_text())
    assert write_generated(tmp_path, check=True) == [tmp_path / "docs" / "nodes.md"]
    write_generated(tmp_path)
    assert write_generated(tmp_path, check=True) == []


def test_core_defaults_live_in_the_cores() -> None:
    """A parameter the core also has takes the core's default: one place per default."""
    for cls, core in ((EncoderNodeParams, EncoderParams), (FusionNodeParams, FusionParams)):
        core_defaults = {f.name: f.default for f in dataclasses.fields(core)}
        shared = [s for s in schema(cls) if s.core_field]
        assert len(shared) >= 5
        for s in shared:
            core_default = core_defaults[s.core_field]
            if isinstance(core_default, tuple):
                core_default = list(core_default)
            assert s.default == core_default, s.name
        # A node-only parameter must not shadow a core field of the same name.
        for s in schema(cls):
            if s.name in core_defaults and core_defaults[s.name] is not dataclasses.MISSING:
                assert s.core_field == s.name, f"{s.name}: default duplicated from the core"


def test_every_parameter_is_described_and_its_default_valid() -> None:
    for cls in SCHEMAS.values():
        for s in schema(cls):
            assert len(s.description) > 10, s.name
            if not s.required:
                assert check_value(s, s.default) is None, s.name
    specs = {s.name: s for s in schema(EncoderNodeParams)}
    for name in ("agent_id", "mode", "checkpoint", "points_topic", "qos_depth", "sensor_frame"):
        assert specs[name].read_only, name          # unsafe to change while running
    for name in ("pose_tolerance_s", "pose_wait_s", "max_points"):
        assert not specs[name].read_only and specs[name].range is not None
    fspecs = {s.name: s for s in schema(FusionNodeParams)}
    assert fspecs["agents"].type == "string_array" and fspecs["max_agents"].type == "integer"


def test_bad_params_file_problems_are_all_reported(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({
        "/**/encoder_node": {"ros__parameters": {
            "agent_id": "cav_0", "pose_tolerence_s": 0.1,       # typo
            "pose_wait_s": 1,                                   # int for a double
            "mode": "hybrid", "qos_depth": 0, "max_points": 10.5}},
        "/cav_0/fusion_node": {"ros__parameters": {"comm_range": -5.0, "agents": ["cav_1"]}},
        "/**/planner_node": {"ros__parameters": {"x": 1}},
        "/**": {"ros__parameters": {"use_sim_time": True, "warn_period_s": 1.0,
                                    "colour": "red"}},
        "encoder_node": {"parameters": {}},
    }))
    errors = check_params_file(bad)
    text = "\n".join(errors)
    assert "unknown parameter 'pose_tolerence_s'" in text
    assert "'pose_wait_s' must be double, got int 1 (write it with a decimal point)" in text
    assert "'mode' = 'hybrid' is not one of early, intermediate, late, none" in text
    assert "'qos_depth' = 0 is outside [1, 10000]" in text
    assert "'max_points' must be integer, got float" in text
    assert "/cav_0/fusion_node: 'comm_range' = -5.0 is outside [0, 10000]" in text
    assert "unknown node 'planner_node'" in text
    assert "unknown parameter 'colour' (no node declares it)" in text
    assert "must hold exactly one key 'ros__parameters'" in text
    assert len(errors) == 9, errors
    out = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.runtime.params", "--check-file",
                          str(bad)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 1 and "9 problem(s)" in out.stdout


@pytest.mark.parametrize("text", ["- a\n- b\n", "::not yaml::\n  - ["])
def test_unreadable_params_file(tmp_path: Path, text: str) -> None:
    f = tmp_path / "x.yaml"
    f.write_text(text)
    (err,) = check_params_file(f)
    assert "x.yaml" in err


def test_schema_imports_without_rclpy_or_torch() -> None:
    code = ("import sys, v2x_ahd_ros.runtime.params; "
            "print('rclpy' in sys.modules, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]
