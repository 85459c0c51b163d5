"""OPV2V/V2XSet importer: PCD reading, CARLA -> REP 103, GT union, bad input, real scans."""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE, AGENT_VEHICLE
from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.importer.opv2v import (
    PcdError,
    carla_pose_to_matrix,
    import_root,
    import_scenario,
    load_yaml,
    read_pcd,
)

REPO = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout (CI), or beside the worktrees' parent (helpers' worktrees).
DATA = next((p for p in (REPO.parent / "shared" / "data", REPO.parents[1] / "shared" / "data")
             if p.is_dir()), REPO.parent / "shared" / "data")
REAL = DATA / "opv2v_pcd_sample"
SCEN = "2021_08_20_21_10_24"


# -- an independent CARLA model for the fixture (Unreal's rotator -> matrix, left-handed) ------
def _ue_rot(roll: float, yaw: float, pitch: float) -> np.ndarray:
    r, y, p = np.deg2rad([roll, yaw, pitch])
    cr, sr, cy, sy, cp, sp = np.cos(r), np.sin(r), np.cos(y), np.sin(y), np.cos(p), np.sin(p)
    return np.array([
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr],
        [sp, -cp * sr, cp * cr]])


def _carla_world_to_sensor(pose: list[float], pw: np.ndarray) -> np.ndarray:
    x, y, z, roll, yaw, pitch = pose
    R = _ue_rot(roll, yaw, pitch)
    return (pw - np.array([x, y, z])) @ R      # R^T (pw - t), row vectors


def _pack(intensity: np.ndarray) -> np.ndarray:
    """Intensity in [0, 1] -> the rgb float whose bits are 0x00RR0000 (as CARLA/OPV2V store it)."""
    r = np.round(intensity * 255).astype(np.uint32)
    return (r << 16).view(np.float32)


def _write_pcd(path: Path, xyz: np.ndarray, intensity: np.ndarray, binary: bool) -> None:
    n = len(xyz)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\n"
            "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n")
    rgb = _pack(intensity)
    if binary:
        arr = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
        arr["x"], arr["y"], arr["z"], arr["rgb"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], rgb
        path.write_bytes((head + "DATA binary\n").encode() + arr.tobytes())
    else:
        lines = [f"{a:.9g} {b:.9g} {c:.9g} {d:.9e}" for (a, b, c), d in zip(xyz, rgb, strict=False)]
        path.write_text(head + "DATA ascii\n" + "\n".join(lines) + "\n")


CAV_POSE = [10.0, 5.0, 1.9, 2.0, 30.0, -3.0]       # x, y, z, roll, yaw, pitch (CARLA, deg)
RSU_POSE = [0.0, -20.0, 5.5, 0.0, -90.0, 0.0]
CAR = {"location": [20.0, 10.0, 0.0], "angle": [0.0, 45.0, 0.0], "center": [0.1, 0.0, 0.75],
       "extent": [2.25, 0.9, 0.75], "speed": 20.0}
TRUCK = {"location": [-5.0, -30.0, 0.0], "angle": [0.0, 180.0, 0.0], "center": [0.0, 0.0, 1.6],
         "extent": [4.0, 1.25, 1.6]}
# REP 103 centre of CAR, worked by hand: y -> -y, yaw 45 -> -45 deg, the 0.1 m centre offset
# rotated by -45 deg.
CAR_BOX = np.array([20.0 + 0.1 * np.cos(np.pi / 4), -10.0 - 0.1 * np.sin(np.pi / 4), 0.75,
                    4.5, 1.8, 1.5, -np.pi / 4])


def _ground_ring(pose: list[float], n: int = 400) -> np.ndarray:
    """Points on the ground (z = 0 in the world) around the sensor, in CARLA world coords."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.repeat([6.0, 9.0, 12.0, 15.0], n // 4)
    return np.column_stack([pose[0] + r * np.cos(a), pose[1] + r * np.sin(a), np.zeros(n)])


def _frame_yaml(path: Path, pose: list[float], vehicles: dict, extra: str = "") -> None:
    text = yaml.safe_dump({"lidar_pose": pose, "true_ego_pos": pose, "ego_speed": 18.0,
                           "vehicles": vehicles})
    path.write_text(text + extra)


def _fixture(root: Path) -> Path:
    sc = root / "train" / SCEN
    cav, rsu = sc / "650", sc / "-1"
    cav.mkdir(parents=True)
    rsu.mkdir(parents=True)
    (sc / "data_protocal.yaml").write_text("note: not an agent\n")
    car_world = np.array(CAR["location"]) + _ue_rot(0, 45, 0) @ np.array(CAR["center"])
    for f in (68, 70):
        pts_w = np.vstack([car_world[None], _ground_ring(CAV_POSE)])
        p_cav = _carla_world_to_sensor(CAV_POSE, pts_w)
        inten = np.linspace(0.62, 0.99, len(p_cav))
        _write_pcd(cav / f"{f:06d}.pcd", p_cav, inten, binary=False)
        # A python tag as CARLA dumps write them: must load without executing anything.
        _frame_yaml(cav / f"{f:06d}.yaml", CAV_POSE, {42: CAR},
                    extra="camera0: !!python/tuple [1, 2]\n")
        p_rsu = _carla_world_to_sensor(RSU_POSE, np.vstack([car_world[None],
                                                            _ground_ring(RSU_POSE)]))
        _write_pcd(rsu / f"{f:06d}.pcd", p_rsu, np.full(len(p_rsu), 0.5), binary=True)
        _frame_yaml(rsu / f"{f:06d}.yaml", RSU_POSE, {42: CAR, 7: TRUCK})
    return sc


def test_pcd_ascii_and_binary_roundtrip(tmp_path: Path) -> None:
    xyz = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, -1.75]])
    inten = np.array([0.62, 0.99])
    for binary in (False, True):
        p = tmp_path / f"c{int(binary)}.pcd"
        _write_pcd(p, xyz, inten, binary)
        pts = read_pcd(p)
        assert pts.dtype == np.float32 and pts.shape == (2, 4)
        assert np.allclose(pts[:, :3], xyz)
        assert np.allclose(pts[:, 3], np.round(inten * 255) / 255)


def test_carla_pose_convention_matches_unreal() -> None:
    T = carla_pose_to_matrix(CAV_POSE)
    F = np.diag([1.0, -1.0, 1.0])
    R_c = _ue_rot(CAV_POSE[3], CAV_POSE[4], CAV_POSE[5])
    assert np.allclose(T[:3, :3], F @ R_c @ F, atol=1e-12)
    assert np.allclose(T[:3, 3], [10.0, -5.0, 1.9])
    # pure CARLA yaw +90 (clockwise from above, towards CARLA +y = right) is -90 deg in REP 103
    T90 = carla_pose_to_matrix([0, 0, 0, 0, 90, 0])
    assert np.allclose(T90[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)


def test_import_fixture_lands_in_rep103(tmp_path: Path) -> None:
    sc = _fixture(tmp_path)
    st = import_scenario(sc, tmp_path / "out" / SCEN)
    assert st.frames == 2 and st.sweeps == 4 and not st.skipped
    r = BagReader(tmp_path / "out" / SCEN)
    agents = {a.name: a for a in r.agents}
    assert set(agents) == {"cav_650", "rsu_1"}
    assert agents["rsu_1"].agent_type == AGENT_INFRASTRUCTURE
    assert agents["cav_650"].agent_type == AGENT_VEHICLE
    # sensor height from the ground ring (ground at world z = 0)
    assert agents["rsu_1"].sensor_height == pytest.approx(5.5, abs=0.15)
    frames = list(r.frames())
    assert len(frames) == 2
    assert frames[1].stamp_ns - frames[0].stamp_ns == 2 * 50_000_000
    for fr in frames:
        assert sorted(fr.gt_ids.tolist()) == [7, 42]          # union, de-duplicated
        car = fr.gt_boxes[list(fr.gt_ids).index(42)]
        assert np.allclose(car[:6], CAR_BOX[:6], atol=1e-4)
        assert np.isclose(np.cos(car[6] - CAR_BOX[6]), 1.0)
        truck = fr.gt_boxes[list(fr.gt_ids).index(7)]
        assert np.allclose(truck[:3], [-5.0, 30.0, 1.6], atol=1e-4)
        assert fr.gt_classes[list(fr.gt_ids).index(7)] == "truck"
        # the point placed on the car centre lands there through the recorded pose
        for agent in ("cav_650", "rsu_1"):
            p = fr.clouds[agent][0, :3].astype(np.float64)
            T = fr.poses[agent]
            assert np.allclose(T[:3, :3] @ p + T[:3, 3], CAR_BOX[:3], atol=2e-3)
        assert fr.clouds["cav_650"][:, 3].min() >= 0.61 and fr.clouds["cav_650"][:, 3].max() <= 1
    assert np.allclose(frames[0].poses["cav_650"][:3, 3], [10.0, -5.0, 1.9])


def test_bad_input_warns_skips_and_counts(tmp_path: Path, caplog: pytest.LogCaptureFixture
                                          ) -> None:
    sc = _fixture(tmp_path)
    cav, rsu = sc / "650", sc / "-1"
    # 1) a pcd without its yaml
    shutil.copy(cav / "000070.pcd", cav / "000072.pcd")
    # 2) a corrupt pcd
    (rsu / "000070.pcd").write_bytes(
        b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nDATA ascii\n1 2\n")
    # 3) a yaml without lidar_pose, 4) a vehicle missing its extent
    _frame_yaml(rsu / "000068.yaml", RSU_POSE, {})
    (rsu / "000068.yaml").write_text("vehicles: {}\n")
    bad_car = {k: v for k, v in CAR.items() if k != "extent"}
    _frame_yaml(cav / "000068.yaml", CAV_POSE, {42: CAR, 99: bad_car})
    with caplog.at_level(logging.WARNING, logger="v2x_ahd_ros.importer.opv2v"):
        st = import_scenario(sc, tmp_path / "out")
    assert st.skipped["missing_yaml"] == 1 and st.skipped["bad_pcd"] == 1
    assert st.skipped["missing_field"] == 1 and st.skipped["bad_object"] == 1
    text = caplog.text
    assert "000072.pcd" in text and "000072.yaml" in text
    assert "-1/000070.pcd" in text and "no field(s) ['z']" in text
    assert "-1/000068.yaml" in text and "lidar_pose" in text
    assert "vehicle 99" in text
    # the rest of the scenario is still there
    assert st.frames == 2 and st.sweeps == 2
    r = BagReader(tmp_path / "out")
    assert [f.gt_ids.tolist() for f in r.frames()] == [[42], [42]]


def test_root_reports_unusable_scenario_never_silently(tmp_path: Path) -> None:
    _fixture(tmp_path)
    empty = tmp_path / "train" / "2021_09_01_00_00_00" / "3"
    empty.mkdir(parents=True)
    (empty / "000001.pcd").write_text("garbage")
    (empty / "000001.yaml").write_text("lidar_pose: [0, 0, 0, 0, 0, 0]\n")
    done, failed = import_root(tmp_path / "train", tmp_path / "bags")
    assert list(done) == [SCEN]
    assert "2021_09_01_00_00_00" in failed and "no readable agent frame" in failed[
        "2021_09_01_00_00_00"]
    res = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.importer.opv2v",
                          str(tmp_path / "train"), "--out", str(tmp_path / "cli")],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 1
    assert "FAILED" in res.stderr and "2021_09_01_00_00_00" in res.stderr
    assert f"{SCEN}: 2 frames" in res.stdout


def test_yaml_python_tags_are_not_executed(tmp_path: Path) -> None:
    p = tmp_path / "a.yaml"
    p.write_text("lidar_pose: [1, 2, 3, 0, 0, 0]\nx: !!python/object/apply:os.system ['exit 3']\n"
                 "t: !!python/tuple [1, 2]\n")
    d = load_yaml(p)
    assert d["lidar_pose"] == [1, 2, 3, 0, 0, 0] and d["t"] == [1, 2]
    (tmp_path / "b.yaml").write_text("[1, 2")
    with pytest.raises(ValueError, match="b.yaml"):
        load_yaml(tmp_path / "b.yaml")


def test_real_opv2v_scans() -> None:
    files = sorted(REAL.glob("*.pcd"))
    assert len(files) == 2, f"real OPV2V samples expected in {REAL}"
    for f in files:
        p = read_pcd(f)
        assert 56_000 < len(p) < 57_000
        assert p[:, 3].min() == pytest.approx(0.62, abs=0.01)
        assert p[:, 3].max() == pytest.approx(0.99, abs=0.01)
        r = np.linalg.norm(p[:, :3], axis=1)
        assert 119.0 < r.max() <= 120.5


def test_real_scan_imported_with_y_flipped(tmp_path: Path) -> None:
    sc = tmp_path / "2021_08_23_12_00_00"
    (sc / "0").mkdir(parents=True)
    shutil.copy(REAL / "000070.pcd", sc / "0" / "000070.pcd")
    _frame_yaml(sc / "0" / "000070.yaml", [0.0, 0.0, 1.9, 0.0, 0.0, 0.0], {})
    st = import_scenario(sc, tmp_path / "bag")
    assert st.frames == 1
    fr = next(BagReader(tmp_path / "bag").frames())
    raw = read_pcd(REAL / "000070.pcd")
    got = fr.clouds["cav_0"]
    assert np.array_equal(got[:, 1], -raw[:, 1]) and np.array_equal(got[:, 0], raw[:, 0])
    assert BagReader(tmp_path / "bag").agents[0].sensor_height == pytest.approx(1.9, abs=0.2)


def test_pcd_errors_name_the_file(tmp_path: Path) -> None:
    p = tmp_path / "t.pcd"
    _write_pcd(p, np.zeros((10, 3)), np.zeros(10), binary=True)
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(PcdError, match="t.pcd: truncated binary"):
        read_pcd(p)
    with pytest.raises(PcdError, match="cannot read"):
        read_pcd(tmp_path / "nope.pcd")


def test_ascii_pcd_rgb_after_a_multi_count_field(tmp_path: Path) -> None:
    # The rgb column of an ASCII file comes after every element of the fields before it; the
    # reader used to re-read it at the field's index (here the first normal component).
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-20, 20, (12, 3))
    inten = rng.integers(0, 256, 12) / 255.0
    rgb = _pack(inten)
    normal = rng.uniform(-1, 1, (12, 3))
    head = ("VERSION 0.7\nFIELDS x y z normal rgb\nSIZE 4 4 4 4 4\nTYPE F F F F F\n"
            "COUNT 1 1 1 3 1\nWIDTH 12\nHEIGHT 1\nPOINTS 12\nDATA ascii\n")
    rows = [" ".join(f"{v:.9g}" for v in (*p, *nv)) + f" {c:.9e}"
            for p, nv, c in zip(xyz, normal, rgb, strict=True)]
    p = tmp_path / "n.pcd"
    p.write_text(head + "\n".join(rows) + "\n")
    got = read_pcd(p)
    np.testing.assert_allclose(got[:, :3], xyz, atol=1e-5)
    np.testing.assert_allclose(got[:, 3], inten, atol=1e-6)


def test_pcd_bad_point_count_is_a_named_error(tmp_path: Path) -> None:
    p = tmp_path / "neg.pcd"
    p.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS -3\nDATA binary\n")
    with pytest.raises(PcdError, match="neg.pcd: malformed header"):
        read_pcd(p)


def _in_lidar_frame(obj: dict, pose: list[float], **extra: object) -> dict:
    """A world (CARLA) object expressed in an agent's LiDAR frame, as V2V4Real stores it
    (yaw-only poses, so the relative rotator is a yaw difference)."""
    loc = _carla_world_to_sensor(pose, np.array([obj["location"]]))[0]
    ang = [0.0, obj["angle"][1] - pose[4], 0.0]
    return {**obj, "location": loc.tolist(), "angle": ang, **extra}


def test_v2v4real_objects_in_each_lidar_frame_join_by_ass_id(tmp_path: Path) -> None:
    sc = tmp_path / "v2v4real" / "testoutput_CAV_data_2022-03-15-09-54-40_0"
    poses = {0: [10.0, 5.0, 1.9, 0.0, 30.0, 0.0], 1: [40.0, -8.0, 2.1, 0.0, -120.0, 0.0]}
    car_world = np.array(CAR["location"]) + _ue_rot(0, 45, 0) @ np.array(CAR["center"])
    for aid, pose in poses.items():
        d = sc / str(aid)
        d.mkdir(parents=True)
        p = _carla_world_to_sensor(pose, np.vstack([car_world[None], _ground_ring(pose)]))
        _write_pcd(d / "000000.pcd", p, np.full(len(p), 0.7), binary=True)
        veh = {11 + aid: _in_lidar_frame(CAR, pose, ass_id=5, obj_type="Car")}
        if aid == 0:
            veh[3] = _in_lidar_frame(TRUCK, pose, ass_id=-1, obj_type="Truck")
        else:
            veh[8] = _in_lidar_frame({**CAR, "extent": [0.3, 0.3, 0.9]}, pose, ass_id=-1,
                                     obj_type="Pedestrian")
        _frame_yaml(d / "000000.yaml", pose, veh)
    st = import_scenario(sc, tmp_path / "bag", flavor="v2v4real", frame_dt_ns=100_000_000)
    assert st.frames == 1 and st.skipped["class_dropped"] == 1           # the pedestrian
    fr = next(BagReader(tmp_path / "bag").frames())
    assert sorted(fr.gt_ids.tolist()) == [5, 1_000_003]                 # one car, not two
    car = fr.gt_boxes[list(fr.gt_ids).index(5)]
    assert np.allclose(car[:6], CAR_BOX[:6], atol=1e-4)
    assert np.isclose(np.cos(car[6] - CAR_BOX[6]), 1.0)
    truck = fr.gt_boxes[list(fr.gt_ids).index(1_000_003)]
    assert np.allclose(truck[:3], [-5.0, 30.0, 1.6], atol=1e-4)
    assert fr.gt_classes[list(fr.gt_ids).index(1_000_003)] == "truck"
    for agent in ("cav_0", "cav_1"):
        p = fr.clouds[agent][0, :3].astype(np.float64)
        T = fr.poses[agent]
        assert np.allclose(T[:3, :3] @ p + T[:3, 3], CAR_BOX[:3], atol=2e-3)
    # read as OPV2V (objects taken as world coordinates) the two copies land apart: the
    # flavor matters
    st2 = import_scenario(sc, tmp_path / "bag2")
    fr2 = next(BagReader(tmp_path / "bag2").frames())
    assert st2.frames == 1 and not np.allclose(fr2.gt_boxes[:, :3], CAR_BOX[:3], atol=1.0)


def test_right_handed_folder_is_not_mirrored(tmp_path: Path) -> None:
    sc = tmp_path / "rh" / SCEN
    (sc / "0").mkdir(parents=True)
    pts = np.array([[5.0, 2.0, -1.0], [1.0, -3.0, 0.5]])
    _write_pcd(sc / "0" / "000000.pcd", pts, np.array([0.5, 0.5]), binary=True)
    _frame_yaml(sc / "0" / "000000.yaml", [1.0, 2.0, 1.8, 0.0, 90.0, 0.0], {})
    import_scenario(sc, tmp_path / "bag", right_handed=True)
    fr = next(BagReader(tmp_path / "bag").frames())
    np.testing.assert_allclose(fr.clouds["cav_0"][:, :3], pts, atol=1e-6)
    # yaw +90 in a right-handed frame turns x towards +y
    np.testing.assert_allclose(fr.poses["cav_0"][:3, 0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(fr.poses["cav_0"][:3, 3], [1.0, 2.0, 1.8])
