"""Training view: hand-built scenario with known poses; dataset and collate."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from v2x_ahd_ros.bag.layout import AgentInfo
from v2x_ahd_ros.bag.reader import SceneFrame
from v2x_ahd_ros.bag.writer import ScenarioWriter
from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.data.dataset import CoopBatch, CoopDataset, collate
from v2x_ahd_ros.data.view import FrameIndex, build_sample, iter_samples, select_egos
from v2x_ahd_ros.geometry import se3, transform_points, yaw_to_quat

GRID = GridSpec(x_range=(-40.0, 40.0), y_range=(-16.0, 16.0), z_range=(-3.0, 1.0))
AGENTS = [AgentInfo("cav_0", 0, 1.8), AgentInfo("rsu_0", 1, 5.0), AgentInfo("cav_1", 0, 1.6)]
# ego cav_0 at (10, 5) facing +y; rsu_0 20 m east facing +x, 5 m high; cav_1 100 m away.
POSES = {
    "cav_0": se3([10.0, 5.0, 1.8], yaw_to_quat(np.pi / 2)),
    "rsu_0": se3([30.0, 5.0, 5.0], yaw_to_quat(0.0)),
    "cav_1": se3([110.0, 5.0, 1.6], yaw_to_quat(np.pi)),
}
T0 = 2_000_000_000


def _clouds(k: int = 0) -> dict[str, np.ndarray]:
    """Each agent sees a marker point (intensity 0.9) plus a few of its own points."""
    rng = np.random.default_rng(k)
    out = {}
    marker_map = np.array([20.0, 5.0, 0.5, 1.0])     # a point on an object, 0.5 m above ground
    for name, T in POSES.items():
        own = rng.uniform(-5, 5, (6, 4)).astype(np.float32)
        own[:, 3] = 0.1
        m = np.linalg.solve(T, marker_map)            # marker in this agent's sensor frame
        out[name] = np.vstack([own, [[m[0], m[1], m[2], 0.9]]]).astype(np.float32)
    return out


def _frame(k: int = 0) -> SceneFrame:
    boxes = np.array([[10.0, 25.0, 0.8, 4.0, 2.0, 1.6, 0.0],     # 20 m ahead of the ego
                      [10.0, 60.0, 0.8, 4.0, 2.0, 1.6, 0.0],     # beyond the grid (x = 55)
                      [0.0, 5.0, 0.8, 4.0, 2.0, 1.6, 0.5]])      # 10 m to the ego's left
    return SceneFrame(stamp_ns=T0 + k * 100_000_000, clouds=_clouds(k), poses=dict(POSES),
                      gt_boxes=boxes, gt_ids=np.array([7, 8, 9], np.int64),
                      gt_classes=["car", "car", "van"])


def test_marker_point_lands_at_known_ego_position() -> None:
    s = build_sample(_frame(), AGENTS, "cav_0", GRID, comm_range=70.0, scenario="hand")
    assert s is not None
    assert s.agents == ["cav_0", "rsu_0"] and s.agent_types == [0, 1]   # cav_1 out of range
    # map (20, 5, 0.5) -> ego frame: 10 m along map +x = ego's right (-y); z: 0.5 - 1.8
    expected_ego = np.array([0.0, -10.0, -1.3])
    markers = s.fused[s.fused[:, 3] == np.float32(0.9)]
    assert markers.shape == (2, 4)                     # seen by both agents, same place
    np.testing.assert_allclose(markers[:, :3], [expected_ego, expected_ego], atol=1e-4)
    # own clouds: rsu's marker at z = 0.5 - 5.0 = -4.5, normalized by +(5.0 - 1.8) -> -1.3
    rsu_marker = s.clouds[1][s.clouds[1][:, 3] == np.float32(0.9)]
    np.testing.assert_allclose(rsu_marker[0, :3], [-10.0, 0.0, -1.3], atol=1e-4)
    ego_marker = s.clouds[0][s.clouds[0][:, 3] == np.float32(0.9)]
    np.testing.assert_allclose(ego_marker[0, :3], expected_ego, atol=1e-4)
    # T_ego_agent maps the rsu's (true, unshifted) points into the ego frame
    assert s.T_ego_agent.shape == (2, 4, 4)
    np.testing.assert_allclose(s.T_ego_agent[0], np.eye(4))
    raw_rsu = _clouds()["rsu_0"]
    np.testing.assert_allclose(transform_points(s.T_ego_agent[1], raw_rsu)[-1, :3], expected_ego,
                               atol=1e-4)
    assert s.fused.shape[0] == s.clouds[0].shape[0] + s.clouds[1].shape[0]


def test_gt_boxes_in_ego_frame_and_grid_filter() -> None:
    s = build_sample(_frame(), AGENTS, "cav_0", GRID)
    np.testing.assert_array_equal(s.gt_ids, [7, 9])
    np.testing.assert_allclose(s.gt_boxes[0], [20.0, 0.0, -1.0, 4.0, 2.0, 1.6, -np.pi / 2],
                               atol=1e-9)
    np.testing.assert_allclose(s.gt_boxes[1][:6], [0.0, 10.0, -1.0, 4.0, 2.0, 1.6], atol=1e-9)
    assert s.gt_boxes[1][6] == pytest.approx(0.5 - np.pi / 2)
    # seen from the roadside unit, z is shifted by its sensor height (5 m -> +3.2)
    s_rsu = build_sample(_frame(), AGENTS, "rsu_0", GRID)
    np.testing.assert_array_equal(s_rsu.gt_ids, [9])     # box 7 is at y = 20 > 16 for it
    np.testing.assert_allclose(s_rsu.gt_boxes[0, :3], [-30.0, 0.0, 0.8 - 5.0 + 3.2], atol=1e-9)


def test_comm_range_and_max_agents() -> None:
    fr = _frame()
    far = build_sample(fr, AGENTS, "cav_0", GRID, comm_range=200.0)
    assert far.agents == ["cav_0", "rsu_0", "cav_1"]          # sorted by distance
    assert build_sample(fr, AGENTS, "cav_0", GRID, max_agents=1).agents == ["cav_0"]
    alone = build_sample(fr, AGENTS, "cav_1", GRID)
    assert alone.agents == ["cav_1"] and alone.T_ego_agent.shape == (1, 4, 4)
    assert build_sample(fr, AGENTS, "nobody", GRID) is None


def test_select_egos() -> None:
    present = ["rsu_0", "cav_1", "cav_0"]
    assert select_egos(AGENTS, present, "vehicles") == ["cav_0", "cav_1"]
    assert select_egos(AGENTS, present, "first") == ["cav_0"]
    assert select_egos(AGENTS, ["rsu_0", "cav_1"], "first") == ["cav_1"]
    assert select_egos(AGENTS, present, ["rsu_0", "cav_9"]) == ["rsu_0"]
    # roadside units as egos too (DataConfig.ego_agents "all"), in agent-list order
    assert select_egos(AGENTS, present, "all") == ["cav_0", "rsu_0", "cav_1"]
    with pytest.raises(ValueError, match="egos must be"):
        select_egos(AGENTS, present, "everyone")


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("view") / "hand"
    with ScenarioWriter(path, AGENTS) as w:
        w.write_agents()
        for k in range(3):
            fr = _frame(k)
            for name in POSES:
                w.write_sweep(name, fr.stamp_ns, fr.clouds[name], fr.poses[name])
            w.write_ground_truth(fr.stamp_ns, fr.gt_boxes, fr.gt_ids, fr.gt_classes)
    return path


def test_iter_samples_from_bag_matches_direct_build(bag: Path) -> None:
    samples = list(iter_samples([bag], GRID, egos="vehicles"))
    assert [(s.stamp_ns, s.ego) for s in samples] == [
        (T0 + k * 100_000_000, e) for k in range(3) for e in ("cav_0", "cav_1")]
    direct = build_sample(_frame(1), AGENTS, "cav_0", GRID, scenario="hand")
    got = samples[2]
    assert got.scenario == "hand" and got.agents == direct.agents
    np.testing.assert_allclose(got.fused, direct.fused, atol=1e-5)
    np.testing.assert_allclose(got.gt_boxes, direct.gt_boxes, atol=1e-6)
    assert len(list(iter_samples(bag, GRID, egos="first"))) == 3


def test_frame_index_dataset_and_collate(bag: Path, tmp_path: Path) -> None:
    index = FrameIndex.build([bag], egos="vehicles")
    assert len(index) == 6 and index[0].ego == "cav_0" and index.bags() == [str(bag)]
    index.save(tmp_path / "index.json")
    assert FrameIndex.load(tmp_path / "index.json").keys == index.keys
    seen = []

    def transform(s):
        seen.append(s.ego)
        s.fused = s.fused[:3]
        return s

    ds = CoopDataset(index, GRID, comm_range=200.0, transform=transform, max_open=1)
    plain = CoopDataset(index, GRID)
    first = plain[0]
    assert len(plain._readers) == 1
    ds2 = pickle.loads(pickle.dumps(plain))            # DataLoader workers pickle the dataset
    assert len(ds2) == 6 and len(ds2._readers) == 0    # readers are per process
    np.testing.assert_array_equal(ds2[0].fused, first.fused)
    s0, s1 = ds[0], ds[1]
    assert seen == ["cav_0", "cav_1"] and s0.fused.shape[0] == 3
    batch = collate([s0, s1])
    assert isinstance(batch, CoopBatch) and batch.batch_size == 2
    assert batch.record_len.tolist() == [3, 3]
    n_pts = [c.shape[0] for s in (s0, s1) for c in s.clouds]
    assert batch.points.shape == (sum(n_pts), 5) and batch.points.dtype == torch.float32
    np.testing.assert_array_equal(batch.points[:, 0].numpy(), np.repeat(np.arange(6), n_pts))
    np.testing.assert_allclose(batch.points[n_pts[0]:n_pts[0] + n_pts[1], 1:].numpy(),
                               s0.clouds[1])
    assert batch.T_ego_agent.shape == (6, 4, 4) and batch.T_ego_agent.dtype == torch.float32
    assert batch.fused_points.shape == (6, 5)
    assert batch.fused_points[:, 0].tolist() == [0, 0, 0, 1, 1, 1]
    assert [b.shape for b in batch.gt_boxes] == [(2, 7), (s1.gt_boxes.shape[0], 7)]
    assert batch.ego == ["cav_0", "cav_1"] and batch.scenario == ["hand", "hand"]
    assert batch.agent_types.tolist() == [0, 1, 0, 0, 1, 0]
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=collate)
    assert [b.batch_size for b in loader] == [3, 3]
    with pytest.raises(ValueError, match="no readable sample"):
        collate([None])


def test_min_box_points_keeps_only_boxes_seen_by_agents_in_range() -> None:
    fr = _frame()
    # a point inside box 7 (map (10, 25, 0.8)) seen only by cav_1, which is out of range
    T = POSES["cav_1"]
    p = np.linalg.solve(T, [10.0, 25.0, 0.8, 1.0])
    fr.clouds["cav_1"] = np.vstack([fr.clouds["cav_1"], [[p[0], p[1], p[2], 0.5]]]).astype(
        np.float32)
    assert build_sample(fr, AGENTS, "cav_0", GRID).gt_ids.tolist() == [7, 9]
    assert build_sample(fr, AGENTS, "cav_0", GRID, min_box_points=1).gt_ids.tolist() == []
    both = build_sample(fr, AGENTS, "cav_0", GRID, comm_range=200.0, min_box_points=1)
    assert both.gt_ids.tolist() == [7]
