"""Full-circle rotation of whole samples (poses, clouds, GT agree); roadside units as egos."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.bag.layout import AgentInfo
from v2x_ahd_ros.bag.reader import SceneFrame
from v2x_ahd_ros.bag.writer import ScenarioWriter
from v2x_ahd_ros.config import GridSpec, TrainConfig, load_config
from v2x_ahd_ros.data.view import build_sample, ego_box_index
from v2x_ahd_ros.geometry import is_rigid_transform, points_in_boxes, se3, yaw_to_quat
from v2x_ahd_ros.train.augment import Augmenter, label_radius
from v2x_ahd_ros.train.trainer import make_dataset

ROOT = Path(__file__).resolve().parents[1]
GRID = GridSpec(x_range=(-40.0, 40.0), y_range=(-16.0, 16.0), z_range=(-3.0, 3.0))
AGENTS = [AgentInfo("cav_0", 0, 1.8), AgentInfo("rsu_0", 1, 5.0), AgentInfo("cav_1", 0, 1.8)]
POSES = {   # ego at the origin facing +x; an RSU and a second car nearby, at odd headings
    "cav_0": se3([0.0, 0.0, 1.8], yaw_to_quat(0.0)),
    "rsu_0": se3([12.0, 9.0, 5.0], yaw_to_quat(2.3)),
    "cav_1": se3([-15.0, -6.0, 1.8], yaw_to_quat(-0.7)),
}
# map boxes: the ego's own car, one in the grid, one 30 m to the side (outside the 16 m
# half-width, inside the half-diagonal: a 90-degree rotation brings it into the grid), a bus,
# and a pedestrian. z: centre above the ground at 0.
BOXES = np.array([
    [0.0, 0.0, 0.75, 4.6, 1.9, 1.5, 0.0],
    [20.0, 3.0, 0.75, 4.4, 1.8, 1.5, 0.4],
    [0.0, 30.0, 0.75, 4.4, 1.8, 1.5, 1.2],
    [-25.0, 8.0, 1.6, 12.5, 2.55, 3.2, 2.0],
    [6.0, -8.0, 0.9, 0.6, 0.6, 1.8, 0.0],
])
CLASSES = ["car", "car", "car", "bus", "pedestrian"]
T0 = 5_000_000_000


def _box_points(box: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    u = rng.uniform(-0.45, 0.45, (n, 3)) * box[3:6]
    c, s = math.cos(box[6]), math.sin(box[6])
    return np.column_stack([box[0] + c * u[:, 0] - s * u[:, 1], box[1] + s * u[:, 0] + c * u[:, 1],
                            box[2] + u[:, 2]])


def _frame() -> SceneFrame:
    """Every agent sees points on every box except its own car (as the generator casts)."""
    rng = np.random.default_rng(0)
    world = {k: _box_points(b, 40, rng) for k, b in enumerate(BOXES)}
    own = {"cav_0": 0}
    clouds = {}
    for name, T in POSES.items():
        pts = np.concatenate([p for k, p in world.items() if own.get(name) != k])
        local = (pts - T[:3, 3]) @ T[:3, :3]
        clouds[name] = np.column_stack([local, np.full(len(local), 0.5)]).astype(np.float32)
    return SceneFrame(stamp_ns=T0, clouds=clouds, poses=dict(POSES), gt_boxes=BOXES.copy(),
                      gt_ids=np.arange(len(BOXES), dtype=np.int64), gt_classes=list(CLASSES))


def _inside_counts(sample, boxes: np.ndarray) -> np.ndarray:
    return points_in_boxes(sample.fused, boxes)


@pytest.mark.parametrize("theta, flip", [(math.pi / 2, False), (math.radians(135), True),
                                         (-math.pi, False)])
def test_rotated_sample_keeps_poses_clouds_and_gt_consistent(theta: float, flip: bool) -> None:
    tc = TrainConfig(augment_rotation_deg=180.0, augment_full_scene=True,
                     augment_scale=(1.0, 1.0))
    radius = label_radius(GRID, tc)
    assert radius == pytest.approx(math.hypot(40.0, 16.0))
    s = build_sample(_frame(), AGENTS, "cav_0", GRID, comm_range=70.0, label_radius=radius,
                     keep_ego_box=False)
    assert s.gt_ids.tolist() == [1, 2, 3]          # 2 is labelled for the rotation only
    aug = Augmenter(tc, GRID).apply(s, theta, flip, 1.0)
    # (1) every agent's cloud, moved by its augmented pose, is the augmented fused cloud
    T = aug.T_ego_agent
    assert np.allclose(T[0], np.eye(4)) and all(is_rigid_transform(t) for t in T)
    ref = GRID.ref_sensor_height
    parts = []
    for cloud, t, name in zip(aug.clouds, T, aug.agents, strict=True):
        p = cloud[:, :3].astype(np.float64).copy()
        p[:, 2] -= {a.name: a.sensor_height for a in AGENTS}[name] - ref     # undo own shift
        parts.append(p @ t[:3, :3].T + t[:3, 3])
    moved = np.concatenate(parts)
    moved[:, 2] += 0.0                                       # the ego's shift is 0 (1.8 m)
    np.testing.assert_allclose(np.sort(moved, axis=0), np.sort(aug.fused[:, :3], axis=0),
                               atol=2e-4)
    # (2) the GT moved with the points: each kept box holds its 40 points x 3 agents
    counts = _inside_counts(aug, aug.gt_boxes)
    assert np.all(counts == 120), counts
    # (3) which boxes stay: a 90-degree turn brings box 2 (30 m to the side) into the grid
    # and pushes boxes 1 and 3 (20 m ahead, 25 m behind) out of the 16 m half-width
    if abs(abs(theta) - math.pi / 2) < 1e-9:
        assert aug.gt_ids.tolist() == [2]
    # (4) the pedestrian (don't care) and the ego's own car rotate too
    assert points_in_boxes(aug.fused, aug.dontcare_boxes).tolist() == [120]
    np.testing.assert_allclose(aug.ego_box[0, :2], [0.0, 0.0], atol=1e-9)
    expect_yaw = (-BOXES[0, 6] if flip else BOXES[0, 6]) + theta
    assert math.cos(aug.ego_box[0, 6] - expect_yaw) == pytest.approx(1.0)
    assert aug.gt_classes == [CLASSES[i] for i in aug.gt_ids]


def test_old_grid_only_crop_when_full_scene_is_off() -> None:
    tc = TrainConfig(augment_rotation_deg=180.0, augment_scale=(1.0, 1.0))
    assert label_radius(GRID, tc) == 0.0
    s = build_sample(_frame(), AGENTS, "cav_0", GRID)
    assert 2 not in s.gt_ids.tolist()
    aug = Augmenter(tc, GRID).apply(s, math.pi / 2, False, 1.0)
    # box 2's points were outside the grid and are cropped: no unlabelled object appears
    box2 = BOXES[2:3].copy()
    box2[0, :3] = [-30.0, 0.0, 0.75 - 1.8]
    assert points_in_boxes(aug.fused, box2).tolist() == [0]


def test_roadside_unit_as_ego() -> None:
    s = build_sample(_frame(), AGENTS, "rsu_0", GRID, keep_ego_box=False)
    assert s.ego == "rsu_0" and s.agent_types[0] == 1 and s.agents[0] == "rsu_0"
    assert s.ego_box.shape == (0, 7)          # an RSU has no own vehicle to drop
    assert 0 in s.gt_ids.tolist()             # cav_0's car is a target for the RSU
    # its own cloud is height-normalized by its 5 m mast: ground at -1.8 like a car's
    ground = s.clouds[0][:, 2].min()
    assert -1.9 < ground < -1.7


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("aug") / "scene"
    fr = _frame()
    with ScenarioWriter(path, AGENTS) as w:
        w.write_agents()
        for k in range(2):
            for name in POSES:
                w.write_sweep(name, T0 + k * 100_000_000, fr.clouds[name], fr.poses[name])
            w.write_ground_truth(T0 + k * 100_000_000, fr.gt_boxes, fr.gt_ids, fr.gt_classes)
    return path


def test_v2_training_set_has_rsu_egos_rotation_labels_and_no_ego_box(bag: Path) -> None:
    cfg = load_config(ROOT / "config" / "compact_v2.yaml")
    aug = Augmenter(cfg.train, cfg.grid)
    ds = make_dataset(cfg, [bag], transform=aug)
    assert [k.ego for k in ds.index][:3] == ["cav_0", "rsu_0", "cav_1"]
    assert ds.label_radius == pytest.approx(math.hypot(51.2, 25.6) / 0.95)
    items = [ds[i] for i in range(len(ds))]
    assert {it.ego for it in items} == {"cav_0", "rsu_0", "cav_1"}
    for it in items:
        # no vehicle ego's GT holds a box on its own sensor, augmented or not
        if it.ego != "rsu_0":
            assert ego_box_index(it.gt_boxes) is None
            assert it.ego_box.shape == ((1, 7) if it.ego == "cav_0" else (0, 7))  # cav_1: no car
        assert "pedestrian" not in it.gt_classes
    # the old config keeps the old data: vehicles only, the ego's car in its GT
    old = load_config(ROOT / "config" / "compact.yaml")
    ds_old = make_dataset(old, [bag], transform=Augmenter(old.train, old.grid))
    assert {k.ego for k in ds_old.index} == {"cav_0", "cav_1"} and ds_old.label_radius == 0.0
    assert ds_old[0].gt_ids.tolist()[0] == 0
