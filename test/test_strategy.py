"""Cooperation strategies as objects: registry, payloads, share/combine per strategy."""

from __future__ import annotations

import numpy as np
import pytest

from v2x_ahd_ros.geometry import se2_to_matrix
from v2x_ahd_ros.runtime.encoder_core import EncoderParams
from v2x_ahd_ros.runtime.fusion_core import FusionParams
from v2x_ahd_ros.runtime.model_runner import ModelRunner
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, toy_frame
from v2x_ahd_ros.strategy import (
    AgentSweep,
    Contribution,
    available_strategies,
    get_strategy,
    time_delays,
)
from v2x_ahd_ros.strategy.late import merge_boxes

T0 = 1_000_000_000


@pytest.fixture(scope="module")
def runner(tmp_path_factory) -> ModelRunner:
    ck = make_random_checkpoint(tmp_path_factory.mktemp("ck") / "tiny.pt")
    return ModelRunner.from_checkpoint(ck, device="cpu")


def _sweep(frame, info) -> AgentSweep:
    return AgentSweep(info.name, info.agent_type, T0, frame.clouds[info.name],
                      frame.poses[info.name], info.sensor_height, f"{info.name}/lidar")


def test_registry_lists_the_four_and_refuses_unknown_names():
    assert available_strategies() == ["early", "intermediate", "late", "none"]
    for bad in ("mid", "", "Late"):
        with pytest.raises(ValueError) as e:
            get_strategy(bad)
        assert all(n in str(e.value) for n in available_strategies()) and repr(bad) in str(e.value)
    # The cores and node parameters validate through the same registry.
    with pytest.raises(ValueError, match="early, intermediate, late, none"):
        EncoderParams(agent_id="cav_0", mode="middle")
    with pytest.raises(ValueError, match="early, intermediate, late, none"):
        FusionParams(ego_id="cav_0", mode="middle")


def test_payloads_name_message_type_topic_and_pose():
    p = {n: get_strategy(n).payload for n in available_strategies()}
    assert p["intermediate"].topic("cav_1") == "/cav_1/feature" == p["none"].topic("cav_1")
    assert p["intermediate"].msg_type == "v2x_ahd_msgs/msg/CooperativeFeature"
    assert p["late"].topic("rsu_0") == "/rsu_0/detections_local" and p["late"].with_pose
    assert p["late"].msg_type == "vision_msgs/msg/Detection3DArray"
    assert p["early"].topic("cav_0") == "/cav_0/shared_points" and p["early"].with_pose
    assert p["early"].msg_type == "sensor_msgs/msg/PointCloud2"
    assert not p["intermediate"].with_pose
    assert get_strategy("none").ego_only and not get_strategy("intermediate").ego_only
    assert not get_strategy("early").agent_needs_model and get_strategy("early").needs_teacher


def test_share_per_strategy(runner):
    frame, infos = toy_frame(T0)
    rsu = next(i for i in infos if i.name == "rsu_0")
    sweep = _sweep(frame, rsu)
    spec = runner.feature_spec()
    f = get_strategy("intermediate").share(runner, sweep, spec).feature
    assert f["agent_id"] == "rsu_0" and f["agent_type"] == 1 and f["header"]["stamp_ns"] == T0
    assert get_strategy("none").share(runner, sweep, spec).feature["payload"] == f["payload"]
    late = get_strategy("late").share(runner, sweep, spec)
    ref_b, ref_s = runner.detect_local(sweep.points, rsu.sensor_height)
    np.testing.assert_array_equal(late.boxes, ref_b)
    np.testing.assert_array_equal(late.scores, ref_s)
    assert late.feature is None and late.points is None
    early = get_strategy("early").share(None, sweep, None)     # no model on the agent
    assert early.points is sweep.points and early.boxes is None


def _contrib(name, stamp, T, payload, h=1.8, agent_type=0):
    return Contribution(name, stamp, T, payload, sensor_height=h, agent_type=agent_type)


def test_late_combine_moves_merges_and_suppresses(runner):
    cfg = runner.cfg
    T_1 = se2_to_matrix(10, 2, np.pi / 2, 0.0)
    car = np.array([[12.0, 5.0, -1.0, 4.0, 1.8, 1.5, 0.2]])
    seen_by_1 = np.array([[3.0, -2.0, -1.0, 4.0, 1.8, 1.5, 0.2 - np.pi / 2]])
    group = [_contrib("cav_0", T0, np.eye(4), (car, np.array([0.9]))),
             _contrib("cav_1", T0, T_1, (seen_by_1, np.array([0.7])))]
    T_ego = np.stack([np.eye(4), T_1])
    boxes, scores = get_strategy("late").combine(None, cfg, group, T_ego, 1.8)
    assert len(boxes) == 1 and scores.tolist() == [0.9]           # the duplicate is suppressed
    np.testing.assert_allclose(boxes[0], car[0], atol=1e-9)
    # The union is post-processed in the height-normalized frame: an ego sensor at 5 m moves
    # the z test; boxes come back in the true frame either way.
    low = merge_boxes([(car, np.array([0.9]))], np.eye(4)[None], cfg.head, cfg.grid, 0.0)
    assert len(low[0]) == 1
    empty = merge_boxes([(np.zeros((0, 7)), np.zeros(0))], np.eye(4)[None], cfg.head, cfg.grid)
    assert empty[0].shape == (0, 7) and empty[1].shape == (0,)


def test_intermediate_combine_uses_types_and_delays_none_only_the_ego(runner):
    frame, infos = toy_frame(T0)
    spec = runner.feature_spec()
    from v2x_ahd_ros.features import decode_feature

    group = []
    for i, info in enumerate(infos):
        f = get_strategy("intermediate").share(runner, _sweep(frame, info), spec).feature
        d = decode_feature(f, spec)
        group.append(_contrib(info.name, T0 - 20_000_000 * i, d.T_map_sensor, d.tensor,
                              d.sensor_height, d.agent_type))
    assert time_delays(group).tolist() == pytest.approx([0.0, 0.02, 0.04])
    T_ego = np.stack([np.linalg.inv(group[0].T_map_sensor) @ c.T_map_sensor for c in group])
    T_ego[0] = np.eye(4)
    b_int, s_int = get_strategy("intermediate").combine(runner, runner.cfg, group, T_ego, 1.8)
    b_none, s_none = get_strategy("none").combine(runner, runner.cfg, group, T_ego, 1.8)
    ref = runner.fuse_detect([group[0].payload], np.eye(4)[None], group[0].sensor_height)
    np.testing.assert_array_equal(b_none, ref[0])
    np.testing.assert_array_equal(s_none, ref[1])
    assert b_int.shape != b_none.shape or not np.allclose(b_int, b_none)


def test_early_combine_moves_clouds_into_the_ego_frame(runner):
    frame, infos = toy_frame(T0)
    group = [_contrib(i.name, T0, frame.poses[i.name], frame.clouds[i.name]) for i in infos]
    T_ego = np.stack([np.linalg.inv(group[0].T_map_sensor) @ c.T_map_sensor for c in group])
    T_ego[0] = np.eye(4)
    boxes, scores = get_strategy("early").combine(runner, runner.cfg, group, T_ego, 1.8)
    from v2x_ahd_ros.geometry import transform_points

    pts = np.concatenate([transform_points(T, c.payload) for T, c in zip(T_ego, group,
                                                                          strict=True)])
    ref = runner.detect_early(pts, 1.8)
    np.testing.assert_array_equal(boxes, ref[0])
    ego_only = runner.detect_early(frame.clouds["cav_0"], 1.8)
    assert len(boxes) != len(ego_only[0]) or not np.allclose(boxes, ego_only[0])
