"""``v2x-ahd-export-opv2v``: a real sample bag -> OPV2V folders -> the importer -> the same
clouds, poses, stamps and ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.geometry import wrap_angle
from v2x_ahd_ros.importer.export_opv2v import agent_ids, main, matrix_to_carla_pose
from v2x_ahd_ros.importer.opv2v import carla_pose_to_matrix, import_scenario, read_pcd

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags/sample_test_000"           # 2 vehicles + 1 roadside unit


def frames_of(path: Path) -> list:
    return list(BagReader(path).frames())


def test_pose_conversion_is_the_importers_inverse():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = [*rng.uniform(-100, 100, 3), *rng.uniform(-30, 30, 1), *rng.uniform(-180, 180, 1),
                *rng.uniform(-30, 30, 1)]
        T = carla_pose_to_matrix(pose)
        assert np.allclose(carla_pose_to_matrix(matrix_to_carla_pose(T)), T, atol=1e-9)


def test_agent_ids_follow_opv2v_and_v2xset():
    assert agent_ids(["cav_0", "cav_3", "rsu_0", "rsu_1", "truck"]) == {
        "cav_0": 0, "cav_3": 3, "rsu_0": -1, "rsu_1": -2, "truck": 4}


def test_round_trip_through_the_importer(tmp_path, capsys):
    out = tmp_path / "opv2v"
    assert main([str(BAG), "--out", str(out)]) == 0
    assert "frames" in capsys.readouterr().out
    scen = out / BAG.name
    assert sorted(p.name for p in scen.iterdir()) == ["-1", "0", "1"]
    files = sorted((scen / "0").iterdir())
    assert files[0].name == "000000.pcd" and files[1].name == "000000.yaml"
    assert files[2].name == "000002.pcd"              # 100 ms sweeps = 2 OPV2V frame numbers
    meta = yaml.safe_load((scen / "0" / "000000.yaml").read_text())
    assert len(meta["lidar_pose"]) == 6 and isinstance(meta["vehicles"], dict)
    v = next(iter(meta["vehicles"].values()))
    assert set(v) == {"location", "angle", "extent", "center"}
    # The importer reads it back (fresh bag).
    back = tmp_path / "back"
    stats = import_scenario(scen, back)
    assert not stats.skipped, stats.warnings[:3]
    orig, got = frames_of(BAG), frames_of(back)
    assert len(orig) == len(got) == stats.frames
    names = {"cav_0": "cav_0", "cav_1": "cav_1", "rsu_0": "rsu_1"}    # -1 imports as rsu_1
    agents = {a.name: a for a in BagReader(back).agents}
    for a in BagReader(BAG).agents:
        b = agents[names[a.name]]
        assert b.agent_type == a.agent_type
        assert abs(b.sensor_height - a.sensor_height) < 0.3        # estimated from the ground
    t0o, t0g = orig[0].stamp_ns, got[0].stamp_ns
    for fo, fg in zip(orig, got, strict=True):
        assert fo.stamp_ns - t0o == fg.stamp_ns - t0g
        for n, cloud in fo.clouds.items():
            assert np.array_equal(fg.clouds[names[n]], cloud)
            assert np.allclose(fg.poses[names[n]], fo.poses[n], atol=1e-9)
        oi, gi = np.argsort(fo.gt_ids), np.argsort(fg.gt_ids)
        assert np.array_equal(fo.gt_ids[oi], fg.gt_ids[gi])
        bo, bg = fo.gt_boxes[oi], fg.gt_boxes[gi]
        assert np.allclose(bo[:, :6], bg[:, :6], atol=1e-6)
        assert np.allclose(wrap_angle(bo[:, 6] - bg[:, 6]), 0.0, atol=1e-6)
        assert fg.gt_classes  # the importer classifies by size
    # PCDs are real binary PCDs the importer's reader parses: y is CARLA's (flipped).
    pts = read_pcd(scen / "0" / "000000.pcd")
    assert np.array_equal(pts[:, 1], -orig[0].clouds["cav_0"][:, 1])


def test_own_vehicle_is_left_to_the_other_agents(tmp_path):
    out = tmp_path / "opv2v"
    assert main([str(BAG), "--out", str(out)]) == 0
    f0 = frames_of(BAG)[0]
    metas = {d.name: yaml.safe_load((d / "000000.yaml").read_text())
             for d in (out / BAG.name).iterdir()}
    pos = f0.poses["cav_0"][:2, 3]
    d = np.linalg.norm(f0.gt_boxes[:, :2] - pos, axis=1)
    own = int(f0.gt_ids[np.argmin(d)])
    assert d.min() < 1.5
    assert own not in metas["0"]["vehicles"] and own in metas["1"]["vehicles"]


def test_errors_name_the_problem(tmp_path, capsys):
    assert main([str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "not a bag directory" in capsys.readouterr().err
    assert main([str(BAG), "--out", str(tmp_path / "o")]) == 0
    assert main([str(BAG), "--out", str(tmp_path / "o")]) == 1          # exists, no --force
    assert "exists" in capsys.readouterr().err
    assert main([str(BAG), "--out", str(tmp_path / "o"), "--force"]) == 0


def test_bag_without_frames_is_refused(tmp_path):
    from v2x_ahd_ros.bag.layout import AgentInfo
    from v2x_ahd_ros.bag.writer import ScenarioWriter
    from v2x_ahd_ros.importer.export_opv2v import export_bag

    empty = tmp_path / "empty"
    with ScenarioWriter(empty, [AgentInfo(name="cav_0")]) as w:
        w.write_agents()
    with pytest.raises(ValueError, match="no frame"):
        export_bag(empty, tmp_path / "o")
