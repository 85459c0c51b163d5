"""v2x-ahd-import-dair: a DAIR-V2X-C folder (written here in the dataset's published layout from
the sample scenario) -> one bag per segment; poses, system error offset, labels, bad input; the
imported bag trains one step and evaluates."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import legacy_demo_bag

from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.geometry import boxes_to_corners, inv_se3, rpy_to_rot, se3, transform_boxes
from v2x_ahd_ros.importer.dair import DairError, calib_to_matrix, import_dair, world_label_boxes

ROOT = Path(__file__).resolve().parents[1]
WORLD = np.array([3390.0, 2087.0, 20.0])             # DAIR's world is a large local map frame
T_NOV_LIDAR = np.eye(4)
T_NOV_LIDAR[:3, :3] = rpy_to_rot(0.0, 0.01, 1.5708)
T_NOV_LIDAR[:3, 3] = (0.4, 0.0, 1.2)
OFFSET = (0.35, -0.2)                                 # system_error_offset of every pair


def _calib(T: np.ndarray, nested: bool = False, extra: dict | None = None) -> dict:
    c = {"rotation": T[:3, :3].tolist(), "translation": T[:3, 3].reshape(3, 1).tolist()}
    c = {"transform": c} if nested else c
    return {**c, **(extra or {})}


def _pcd(path: Path, pts: np.ndarray, scale: float) -> None:
    n = len(pts)
    a = np.ascontiguousarray(pts[:, :4], dtype="<f4").copy()
    a[:, 3] *= scale
    path.write_bytes((f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
                      f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
                      f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n").encode() + a.tobytes())


def write_dair(root: Path, n_frames: int = 3, batches: tuple[str, ...] = ("7",)) -> list:
    """The published DAIR-V2X-C layout, vehicle = cav_0 and infrastructure = rsu_0."""
    for side, subs in (("vehicle-side", ("velodyne", "calib/lidar_to_novatel",
                                         "calib/novatel_to_world", "label/lidar")),
                       ("infrastructure-side", ("velodyne", "calib/virtuallidar_to_world",
                                                "label/virtuallidar")),
                       ("cooperative", ("label_world",))):
        for s in subs:
            (root / side / s).mkdir(parents=True, exist_ok=True)
    frames = []
    for k, fr in enumerate(BagReader(legacy_demo_bag(6)).frames()):
        if k >= n_frames * len(batches):
            break
        frames.append(fr)
    veh_info, inf_info, coop_info = [], [], []
    for k, fr in enumerate(frames):
        vid, iid = f"{15000 + k:06d}", f"{9 + 2 * k:06d}"
        us = fr.stamp_ns // 1000
        T_v = se3(WORLD) @ fr.poses["cav_0"]
        T_i = se3(WORLD) @ fr.poses["rsu_0"]
        _pcd(root / "vehicle-side" / "velodyne" / f"{vid}.pcd", fr.clouds["cav_0"], 255.0)
        _pcd(root / "infrastructure-side" / "velodyne" / f"{iid}.pcd", fr.clouds["rsu_0"], 1.0)
        (root / "vehicle-side/calib/lidar_to_novatel" / f"{vid}.json").write_text(
            json.dumps(_calib(T_NOV_LIDAR, nested=True)))
        (root / "vehicle-side/calib/novatel_to_world" / f"{vid}.json").write_text(
            json.dumps(_calib(T_v @ inv_se3(T_NOV_LIDAR))))
        T_i_pub = T_i.copy()
        T_i_pub[:2, 3] -= OFFSET                     # published pose + offset = the truth
        (root / "infrastructure-side/calib/virtuallidar_to_world" / f"{iid}.json").write_text(
            json.dumps(_calib(T_i_pub, extra={"relative_error": {"delta_x": OFFSET[0],
                                                                  "delta_y": OFFSET[1]}})))
        world = se3(WORLD) @ np.eye(4)
        boxes = transform_boxes(world, fr.gt_boxes)
        corners = boxes_to_corners(boxes)
        objs = [{"type": c.capitalize(), "world_8_points": cr.tolist(),
                 "3d_dimensions": {"l": b[3], "w": b[4], "h": b[5]},
                 "3d_location": {"x": b[0], "y": b[1], "z": b[2]}}
                for b, cr, c in zip(boxes, corners, fr.gt_classes, strict=True)]
        objs.append({**objs[0], "type": "Pedestrian"})
        (root / "cooperative" / "label_world" / f"{vid}.json").write_text(json.dumps(objs))
        vl = transform_boxes(inv_se3(T_v), boxes)
        (root / "vehicle-side/label/lidar" / f"{vid}.json").write_text(json.dumps(
            [{"type": c.capitalize(), "3d_dimensions": {"l": b[3], "w": b[4], "h": b[5]},
              "3d_location": {"x": b[0], "y": b[1], "z": b[2]}, "rotation": b[6]}
             for b, c in zip(vl, fr.gt_classes, strict=True)]))
        batch = batches[k // n_frames]
        veh_info.append({"image_path": f"image/{vid}.jpg", "pointcloud_path":
                         f"velodyne/{vid}.pcd", "pointcloud_timestamp": str(us),
                         "image_timestamp": str(us + 40_000),
                         "calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{vid}.json",
                         "calib_novatel_to_world_path": f"calib/novatel_to_world/{vid}.json",
                         "label_lidar_std_path": f"label/lidar/{vid}.json",
                         "batch_id": batch, "intersection_loc": "yizhuang06"})
        inf_info.append({"pointcloud_path": f"velodyne/{iid}.pcd",
                         "pointcloud_timestamp": str(us + 30_000),
                         "calib_virtuallidar_to_world_path":
                             f"calib/virtuallidar_to_world/{iid}.json",
                         "label_lidar_std_path": f"label/virtuallidar/{iid}.json",
                         "batch_id": batch})
        coop_info.append({"infrastructure_pointcloud_path":
                          f"infrastructure-side/velodyne/{iid}.pcd",
                          "vehicle_pointcloud_path": f"vehicle-side/velodyne/{vid}.pcd",
                          "cooperative_label_path": f"cooperative/label_world/{vid}.json",
                          "system_error_offset": {"delta_x": OFFSET[0], "delta_y": OFFSET[1]}})
    for side, info in (("vehicle-side", veh_info), ("infrastructure-side", inf_info),
                       ("cooperative", coop_info[::-1])):       # pairs listed out of order
        (root / side / "data_info.json").write_text(json.dumps(info))
    return frames


def _yaw_mod_pi(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (np.asarray(a) - np.asarray(b)) % np.pi
    return np.minimum(d, np.pi - d)


def test_cooperative_folder_imports_poses_offset_and_world_labels(tmp_path: Path) -> None:
    ref = write_dair(tmp_path / "coop", n_frames=3, batches=("7", "8"))
    done = import_dair(tmp_path / "coop", tmp_path / "out")
    assert sorted(done) == ["7", "8"]
    assert [done[b].frames for b in ("7", "8")] == [3, 3]
    assert done["7"].skipped["label_class_dropped"] == 3            # the pedestrians
    r = BagReader(tmp_path / "out" / "dair_7")
    cav, rsu = r.agents
    assert (cav.name, cav.agent_type, rsu.name, rsu.agent_type) == ("cav_0", 0, "rsu_0", 1)
    assert rsu.sensor_height == pytest.approx(4.91, abs=0.15)
    got = list(r.frames())
    assert [f.stamp_ns for f in got] == [f.stamp_ns // 1000 * 1000 for f in ref[:3]]
    for g, f in zip(got, ref[:3], strict=True):
        np.testing.assert_allclose(g.poses["cav_0"], se3(WORLD) @ f.poses["cav_0"], atol=1e-6)
        np.testing.assert_allclose(g.poses["rsu_0"], se3(WORLD) @ f.poses["rsu_0"], atol=1e-6)
        np.testing.assert_array_equal(g.clouds["rsu_0"], f.clouds["rsu_0"])
        np.testing.assert_array_equal(g.clouds["cav_0"][:, :3], f.clouds["cav_0"][:, :3])
        np.testing.assert_allclose(g.clouds["cav_0"][:, 3], f.clouds["cav_0"][:, 3], atol=1e-6)
        want = transform_boxes(se3(WORLD), f.gt_boxes)
        np.testing.assert_allclose(g.gt_boxes[:, :6], want[:, :6], atol=1e-6)
        assert _yaw_mod_pi(g.gt_boxes[:, 6], want[:, 6]).max() < 1e-6
        assert g.gt_classes == f.gt_classes


def test_vehicle_side_labels_keep_the_heading(tmp_path: Path) -> None:
    ref = write_dair(tmp_path / "coop", n_frames=2)
    import_dair(tmp_path / "coop", tmp_path / "out", labels="vehicle")
    got = list(BagReader(tmp_path / "out" / "dair_7").frames())
    want = transform_boxes(se3(WORLD), ref[1].gt_boxes)
    np.testing.assert_allclose(got[1].gt_boxes, want, atol=1e-6)


def test_broken_files_skip_their_pair_with_a_named_warning(tmp_path: Path) -> None:
    write_dair(tmp_path / "coop", n_frames=3)
    (tmp_path / "coop/vehicle-side/calib/novatel_to_world/015001.json").write_text("{]")
    (tmp_path / "coop/cooperative/label_world/015002.json").write_text(
        json.dumps([{"type": "Car"}]))
    st = import_dair(tmp_path / "coop", tmp_path / "out")["7"]
    assert st.frames == 2 and st.skipped["bad_file"] == 1 and st.skipped["bad_label"] == 1
    text = " ".join(st.warnings)
    assert "015001.json: unreadable JSON" in text and "015002.json: object 0" in text
    with pytest.raises(DairError, match="no vehicle-side/data_info.json"):
        import_dair(tmp_path / "nowhere", tmp_path / "o2")
    bad = np.eye(4)
    bad[0, 0] = -1.0                                           # a mirror, not a rotation
    with pytest.raises(DairError, match="not a proper rotation"):
        calib_to_matrix(_calib(bad), "x")
    with pytest.raises(DairError, match="object 0: missing/invalid field"):
        world_label_boxes([{"type": "Car", "3d_location": {}}], "l.json")


def test_imported_dair_trains_one_step_and_evaluates(tmp_path: Path) -> None:
    """import-dair (CLI) -> one real training step (tiny config) -> v2x-ahd-eval."""
    from test_import_bag import train_one_step_and_evaluate

    write_dair(tmp_path / "coop", n_frames=3)
    r = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.importer.dair", str(tmp_path / "coop"),
                        "--out", str(tmp_path / "bags")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "segment 7: 3 frames, 6 sweeps" in r.stdout
    bag = tmp_path / "bags" / "dair_7"
    train_one_step_and_evaluate(tmp_path, bag)
