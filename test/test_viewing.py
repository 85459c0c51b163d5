"""Viewing: the demo's one mcap (clouds, /tf, ground truth, detections, markers, in bag time),
read back with the mcap tools and decoded with the schemas it carries; the shipped Foxglove layout
and rviz2 config reference topics that exist in it, with the types their panels need; marker
lifetimes cover the gap between frames in bag time; the summary links the PR-curve PNG."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml

from v2x_ahd_ros.runtime.markers import lifetime_for_period, marker_dicts, sweep_period_s
from v2x_ahd_ros.tools import ros_environment

REPO = Path(__file__).resolve().parents[1]
NS = 1_000_000_000
N_FRAMES = 3
EGO = "cav_0"
AGENTS = ("cav_0", "cav_1", "rsu_0")
EXPECTED_TYPES = {
    **{f"/{a}/lidar/points": "sensor_msgs/msg/PointCloud2" for a in AGENTS},
    "/tf": "tf2_msgs/msg/TFMessage",
    "/ground_truth/objects": "vision_msgs/msg/Detection3DArray",
    "/ground_truth/markers": "visualization_msgs/msg/MarkerArray",
    f"/{EGO}/detections": "vision_msgs/msg/Detection3DArray",
    f"/{EGO}/markers": "visualization_msgs/msg/MarkerArray",
    f"/{EGO}/fusion_node/latency_ms": "std_msgs/msg/Float64",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from v2x_ahd_ros.runtime.testing import make_random_checkpoint
    from v2x_ahd_ros.sim import PRESETS, Scenario, ScenarioConfig, write_scenario

    d = tmp_path_factory.mktemp("viewing")
    cfg = ScenarioConfig(seed=5, layout="cross", n_frames=N_FRAMES, n_vehicles=8, n_cavs=2,
                         n_rsus=1, vehicle_sensor=PRESETS["tiny"], rsu_sensor=PRESETS["tiny"],
                         clutter_density=0.3)
    write_scenario(d / "scenario", Scenario(cfg))
    ck = make_random_checkpoint(d / "tiny.pt")
    env = ros_environment(for_child=True)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["MPLBACKEND"] = "Agg"
    out = d / "out"
    p = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.tools.demo", "--bag",
                        str(d / "scenario"), "--checkpoint", str(ck), "--out", str(out),
                        "--pictures", "1", "--frame-timeout", "20",
                        "--domain-id", str(120 + (os.getpid() * 7 + 41) % 100)],
                       env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
    (out / "stdout.txt").write_text(p.stdout)
    return out


def _read_mcap(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, object]]]]:
    """topic -> schema name, topic -> [(log_time, decoded message)], via the mcap tools."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    types: dict[str, str] = {}
    msgs: dict[str, list[tuple[int, object]]] = defaultdict(list)
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            types[channel.topic] = schema.name
            msgs[channel.topic].append((message.log_time, decoded))
    return types, msgs


def _stamp(header: object) -> int:
    return header.stamp.sec * NS + header.stamp.nanosec


def test_recording_holds_every_topic_in_bag_time(demo_out: Path) -> None:
    summary = json.loads((demo_out / "summary.json").read_text())
    rec = summary["recording"]
    mcap = Path(rec["mcap"])
    assert mcap.parent == demo_out / "recording" and mcap.suffix == ".mcap"
    assert (demo_out / "recording" / "metadata.yaml").is_file()
    assert len(list((demo_out / "recording").glob("*.mcap"))) == 1
    types, msgs = _read_mcap(mcap)            # every message decodes with its own schema
    for topic, t in EXPECTED_TYPES.items():
        assert types.get(topic) == t, (topic, types.get(topic))
    # Clouds and GT of exactly the played sweeps, logged at their header stamps.
    played = {_stamp(m.header) for _t, m in msgs[f"/{EGO}/lidar/points"]}
    assert len(played) == N_FRAMES
    for topic in [*(f"/{a}/lidar/points" for a in AGENTS), "/ground_truth/objects",
                  f"/{EGO}/detections"]:
        assert len(msgs[topic]) == N_FRAMES, topic
        for log_time, m in msgs[topic]:
            assert log_time == _stamp(m.header) and log_time in played, topic
    # /tf places every agent's sensor in map at every sweep.
    tf = {(tr.header.frame_id, tr.child_frame_id, _stamp(tr.header))
          for _t, m in msgs["/tf"] for tr in m.transforms}
    assert {("map", f"{a}/lidar", s) for a in AGENTS for s in played} <= tf
    # Headerless / wall-clock topics were moved onto bag time too: the whole file spans the
    # played sweeps (plus the processing time after the last one), not the wall clock.
    lo, hi = min(played), max(played)
    for topic, items in msgs.items():
        for log_time, _m in items:
            assert lo <= log_time <= hi + 60 * NS, (topic, log_time - lo)
    assert len(msgs[f"/{EGO}/fusion_node/latency_ms"]) == N_FRAMES
    assert rec["span_ns"][0] == lo
    # Markers: DELETEALL first, in the detections' frame, at the sweep stamp.
    for topic, frame in ((f"/{EGO}/markers", f"{EGO}/lidar"), ("/ground_truth/markers", "map")):
        assert len(msgs[topic]) == N_FRAMES, topic
        for log_time, m in msgs[topic]:
            assert m.markers[0].action == 3                          # DELETEALL
            assert {mk.header.frame_id for mk in m.markers} == {frame}
            assert {_stamp(mk.header) for mk in m.markers} == {log_time}
    gt_boxes = sum(len(m.detections) for _t, m in msgs["/ground_truth/objects"])
    gt_lines = sum(1 for _t, m in msgs["/ground_truth/markers"] for mk in m.markers
                   if mk.type == 5 and mk.action == 0)
    assert gt_boxes > 0 and gt_lines == sum(1 for _t, m in msgs["/ground_truth/objects"]
                                           if len(m.detections))


def test_marker_lifetimes_are_valid_in_bag_time(demo_out: Path) -> None:
    summary = json.loads((demo_out / "summary.json").read_text())
    _types, msgs = _read_mcap(Path(summary["recording"]["mcap"]))
    lifetime = summary["marker_lifetime_s"]
    for topic in (f"/{EGO}/markers", "/ground_truth/markers"):
        times = [t for t, _m in msgs[topic]]
        gaps = np.diff(times) / NS
        for _t, m in msgs[topic]:
            for mk in m.markers:
                life = mk.lifetime.sec + mk.lifetime.nanosec / NS
                assert life == pytest.approx(lifetime, abs=1e-9), topic
        # Each frame's boxes last until the next frame replaces them (never blank between
        # frames), and not much longer (3 periods: no pile-up when a DELETEALL is lost).
        assert (gaps <= lifetime).all() and lifetime <= 3.0 * gaps.max() + 1e-9, (gaps, lifetime)


def test_layout_and_rviz_reference_recorded_topics(demo_out: Path) -> None:
    summary = json.loads((demo_out / "summary.json").read_text())
    types, msgs = _read_mcap(Path(summary["recording"]["mcap"]))
    frames = {tr.header.frame_id for _t, m in msgs["/tf"] for tr in m.transforms}

    layout = json.loads((REPO / "config" / "foxglove_layout.json").read_text())
    assert {"configById", "layout", "globalVariables", "userNodes"} <= set(layout)

    def leaves(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100
        return leaves(node["first"]) + leaves(node["second"])

    panels = leaves(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"])      # every panel placed, none dangling
    kinds = {pid.split("!")[0]: cfg for pid, cfg in layout["configById"].items()}
    assert {"3D", "Plot", "DiagnosticSummary"} <= set(kinds)
    scene = kinds["3D"]
    assert scene["followTf"] in frames
    renderable = {"sensor_msgs/msg/PointCloud2", "visualization_msgs/msg/MarkerArray"}
    shown = [t for t, c in scene["topics"].items() if c.get("visible")]
    assert {f"/{a}/lidar/points" for a in AGENTS} | {f"/{EGO}/markers",
                                                     "/ground_truth/markers"} <= set(shown)
    for topic in shown:
        assert types.get(topic) in renderable, topic
    for path in kinds["Plot"]["paths"]:
        topic, field = path["value"].rsplit(".", 1)
        assert topic in types and field == "data", path
        assert hasattr(msgs[topic][0][1], field)
    assert types[kinds["DiagnosticSummary"]["topicToRender"]] == \
        "diagnostic_msgs/msg/DiagnosticArray"

    rviz = yaml.safe_load((REPO / "config" / "v2x_ahd.rviz").read_text())
    vm = rviz["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "map" and "map" in frames
    by_class = defaultdict(list)
    for d in vm["Displays"]:
        by_class[d["Class"]].append(d)
    assert by_class["rviz_default_plugins/TF"] and by_class["rviz_default_plugins/Grid"]
    need = {"rviz_default_plugins/PointCloud2": "sensor_msgs/msg/PointCloud2",
            "rviz_default_plugins/MarkerArray": "visualization_msgs/msg/MarkerArray"}
    for cls, msgtype in need.items():
        assert by_class[cls], cls
        for d in by_class[cls]:
            assert types.get(d["Topic"]["Value"]) == msgtype, d["Name"]
    clouds = {d["Topic"]["Value"] for d in by_class["rviz_default_plugins/PointCloud2"]}
    assert clouds == {f"/{a}/lidar/points" for a in AGENTS}
    # Live from the player the clouds are best effort: the display must not ask for reliable.
    assert {d["Topic"]["Reliability Policy"] for d in
            by_class["rviz_default_plugins/PointCloud2"]} == {"Best Effort"}


def test_summary_links_the_pr_curves(demo_out: Path) -> None:
    summary = json.loads((demo_out / "summary.json").read_text())
    (png,) = [Path(p) for p in summary["pr_curves"]]
    assert png == demo_out / "pr_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    text = (demo_out / "summary.txt").read_text()
    assert f"PR curves             {png}" in text
    assert "recording (mcap)" in text and summary["recording"]["mcap"] in text


def test_marker_lifetime_helpers() -> None:
    stamps = [0, 100_000_000, 200_000_000, 300_000_000, 500_000_000]
    assert sweep_period_s(stamps) == pytest.approx(0.1)
    assert lifetime_for_period(0.1) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="two sweep stamps"):
        sweep_period_s([5])
    with pytest.raises(ValueError, match="period must be > 0"):
        lifetime_for_period(0.0)
    with pytest.raises(ValueError, match="lifetime must be > 0"):
        marker_dicts(np.zeros((1, 7)), np.ones(1), frame_id="map", stamp_ns=0, lifetime_s=0.0)
    ms = marker_dicts(np.array([[1, 2, 0, 4, 2, 1.5, 0]]), np.ones(1), frame_id="map",
                      stamp_ns=0, labels=["car"])
    assert ms[-1]["text"] == "car"
