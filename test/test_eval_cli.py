"""v2x-ahd-eval on tiny bags written with ScenarioWriter (real rosbag2/MCAP files, no mocks)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE, AgentInfo
from v2x_ahd_ros.bag.writer import ScenarioWriter
from v2x_ahd_ros.eval import FrameResult, evaluate
from v2x_ahd_ros.eval.cli import main
from v2x_ahd_ros.geometry import se2_to_matrix, transform_boxes

STAMPS = [1_000_000_000 + i * 100_000_000 for i in range(3)]
EGO_HEIGHT = 2.0            # z-shift into the grid frame: +0.2 m


def _ego_pose(i: int) -> np.ndarray:
    return se2_to_matrix(100.0 + 5 * i, -40.0, math.radians(30 + 10 * i), z=EGO_HEIGHT + 0.3)


def _scene(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GT in the ego frame (3 in range + 1 beyond x = 140) and detections in the ego frame."""
    gt = np.array([
        [10.0, 2.0, -1.2, 4.2, 1.8, 1.5, 0.1 * i],
        [-25.0, -8.0, -1.2, 4.5, 1.9, 1.6, 1.2],
        [60.0, 15.0, -1.2, 4.0, 1.7, 1.5, -0.4],
        [150.0, 0.0, -1.2, 4.0, 1.7, 1.5, 0.0],       # outside the evaluation range
    ])
    det = np.concatenate([
        gt[:3] + [0.15, -0.1, 0.0, 0.0, 0.0, 0.0, 0.02],   # 3 TPs
        gt[:1] + [0.4, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0],      # duplicate of GT 0 -> FP
        [[30.0, -20.0, -1.2, 4.0, 1.8, 1.5, 0.0]],         # nothing there -> FP
        gt[3:] + [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],      # outside the range: dropped
    ])
    scores = np.array([0.9, 0.8, 0.7 - 0.1 * i, 0.85, 0.95 - 0.1 * i, 0.99])
    return gt, det, scores


def _write_bag(path: Path, det_frame: str | None = None, skip_gt_at: int | None = None) -> None:
    agents = [AgentInfo("cav_0", sensor_height=EGO_HEIGHT),
              AgentInfo("rsu_0", agent_type=AGENT_INFRASTRUCTURE, sensor_height=5.0)]
    rng = np.random.default_rng(0)
    with ScenarioWriter(path, agents) as w:
        w.write_agents(STAMPS[0])
        for i, stamp in enumerate(STAMPS):
            T = _ego_pose(i)
            pts = rng.uniform(-5, 5, (20, 4)).astype(np.float32)
            pts[:, 3] = 0.5
            w.write_sweep("cav_0", stamp, pts, T)
            w.write_sweep("rsu_0", stamp, pts, se2_to_matrix(120.0, -30.0, 0.0, z=5.0))
            gt, det, scores = _scene(i)
            if i != skip_gt_at:
                w.write_ground_truth(stamp, transform_boxes(T, gt), ids=[10, 11, 12, 13],
                                     classes=["car"] * 4)
            w.write_detections("cav_0", stamp, det, scores, frame_id=det_frame)


def _expected_report():
    frames = []
    for i in range(len(STAMPS)):
        gt, det, scores = _scene(i)
        frames.append(FrameResult(det[:5], scores[:5], gt[:3]))
    return evaluate(frames)


def test_detection_bag_table_json_and_png(tmp_path, capsys):
    bag = tmp_path / "dets"
    _write_bag(bag)
    out_json, out_dir = tmp_path / "eval.json", tmp_path / "plots"
    rc = main(["--detections-bag", str(bag), "--out-json", str(out_json),
               "--out-dir", str(out_dir)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "per_frame (OpenCOOD default)" in table and "global_sort" in table
    d = json.loads(out_json.read_text())
    assert d["counts"] == {"frames": 3, "gt": 9, "predictions": 15}
    assert d["tp_fp"]["0.5"] == {"tp": 9, "fp": 6}
    exp = _expected_report()
    for thr in ("0.3", "0.5", "0.7"):
        assert d["ap"]["per_frame"][thr] == pytest.approx(exp.ap(float(thr)), abs=1e-9)
        assert d["ap"]["global_sort"][thr] == pytest.approx(exp.ap(float(thr), "global_sort"),
                                                            abs=1e-9)
    # The case separates the two sort modes (the far FP outranks TPs in later frames).
    assert d["ap"]["per_frame"]["0.5"] != pytest.approx(d["ap"]["global_sort"]["0.5"])
    png = out_dir / "pr_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_detections_in_map_frame_give_the_same_result(tmp_path, capsys):
    bag = tmp_path / "dets_map"
    agents = [AgentInfo("cav_0", sensor_height=EGO_HEIGHT)]
    with ScenarioWriter(bag, agents) as w:
        w.write_agents(STAMPS[0])
        for i, stamp in enumerate(STAMPS):
            T = _ego_pose(i)
            w.write_sweep("cav_0", stamp, np.zeros((4, 4), np.float32), T)
            gt, det, scores = _scene(i)
            w.write_ground_truth(stamp, transform_boxes(T, gt), ids=[1, 2, 3, 4],
                                 classes=["car"] * 4)
            w.write_detections("cav_0", stamp, transform_boxes(T, det), scores, frame_id="map")
    out_json = tmp_path / "e.json"
    assert main(["--detections-bag", str(bag), "--out-json", str(out_json)]) == 0
    d = json.loads(out_json.read_text())
    assert d["ap"]["per_frame"]["0.7"] == pytest.approx(_expected_report().ap(0.7), abs=1e-9)


def test_bad_frame_id_and_missing_gt_are_reported(tmp_path, capsys):
    bag = tmp_path / "bad_frame"
    _write_bag(bag, det_frame="cav_9/lidar")
    assert main(["--detections-bag", str(bag)]) == 2
    err = capsys.readouterr().err
    assert "/cav_0/detections" in err and f"stamp {STAMPS[0]}" in err and "cav_9/lidar" in err
    assert "expected one of" in err and "'map'" in err and "'cav_0/lidar'" in err

    bag2 = tmp_path / "missing_gt"
    _write_bag(bag2, skip_gt_at=1)
    assert main(["--detections-bag", str(bag2), "--strict"]) == 2
    assert f"stamp {STAMPS[1]}: no /ground_truth/objects" in capsys.readouterr().err
    out_json = tmp_path / "m.json"
    assert main(["--detections-bag", str(bag2), "--out-json", str(out_json)]) == 0
    assert json.loads(out_json.read_text())["counts"]["frames"] == 2


def test_console_script_help_runs_in_a_child_process():
    r = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.eval.cli", "--help"],
                       capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert "--detections-bag" in r.stdout and "--checkpoint" in r.stdout


def test_checkpoint_on_bags_runs_the_model_through_the_training_view(tmp_path, capsys):
    import torch

    from v2x_ahd_ros.config import Config, EncoderConfig, GridSpec, HeadConfig
    from v2x_ahd_ros.data.view import iter_samples
    from v2x_ahd_ros.eval.cli import make_frame
    from v2x_ahd_ros.model.checkpoint import load_checkpoint
    from v2x_ahd_ros.model.detector import V2XAHD
    from v2x_ahd_ros.model.inference import predict_samples

    torch.manual_seed(0)
    enc = EncoderConfig(stage_channels=(8, 16, 16, 16), stage_layers=(1, 1, 1, 1),
                        dense_channels=16, dense_layers=1, neck_channels=32)
    # An untrained model scores ~prior; a low threshold gives it detections to evaluate.
    cfg = Config(grid=GridSpec(x_range=(-25.6, 25.6), y_range=(-12.8, 12.8)), student=enc,
                 teacher=enc, head=HeadConfig(score_threshold=0.001, max_detections=50))
    ckpt = tmp_path / "tiny.pt"
    # The architecture.md checkpoint format, written directly (a given model_id skips
    # model_checkpoint.model_fingerprint, which fails on 0-dim buffers at the time of writing).
    sd = {k: v.float() if v.is_floating_point() else v
          for k, v in V2XAHD(cfg, with_teacher=False).state_dict().items()}
    torch.save({"format": "v2x_ahd/1", "config": cfg.to_dict(), "state_dict": sd,
                "metrics": {}, "train_state": None, "model_id": "test-tiny"}, ckpt)

    bag = tmp_path / "scene"
    agents = [AgentInfo("cav_0"), AgentInfo("cav_1")]
    rng = np.random.default_rng(1)
    cars_map = np.array([[105.0, -38.0, 0.8, 4.2, 1.8, 1.5, 0.3],    # z: 1 m below the sensors
                         [112.0, -45.0, 0.8, 4.5, 1.9, 1.6, 1.0]])
    with ScenarioWriter(bag, agents) as w:
        w.write_agents(STAMPS[0])
        for stamp in STAMPS[:1]:
            for k, name in enumerate(("cav_0", "cav_1")):
                T = se2_to_matrix(100.0 + 8 * k, -40.0, 0.2 * k, z=1.8)
                pts = rng.uniform([-20, -10, -1.5, 0], [20, 10, 0.5, 1], (400, 4))
                w.write_sweep(name, stamp, pts.astype(np.float32), T)
            w.write_ground_truth(stamp, cars_map, ids=[1, 2], classes=["car", "car"])

    out_json = tmp_path / "ck.json"
    rc = main(["--checkpoint", str(ckpt), "--bags", str(bag), "--out-json", str(out_json),
               "--eval-range", "-25.6", "-12.8", "-3", "25.6", "12.8", "1"])
    assert rc == 0, capsys.readouterr().err
    d = json.loads(out_json.read_text())

    # The same pipeline by hand: training view -> predict_samples -> peers' selection.
    model, cfg2, _ = load_checkpoint(ckpt)
    rng_ = (-25.6, -12.8, -3.0, 25.6, 12.8, 1.0)
    frames = [make_frame(det.boxes.double().numpy(), det.scores.numpy(), s.gt_boxes, s.gt_ids,
                         rng_, "")
              for s, det in predict_samples(model, iter_samples([bag], cfg2.grid), "intermediate")]
    exp = evaluate(frames)
    assert d["counts"]["frames"] == 2                # 1 stamp x 2 vehicle egos
    assert d["counts"]["gt"] == exp.n_gt == 4
    assert d["counts"]["predictions"] == exp.n_pred > 0
    assert d["ap"]["per_frame"]["0.3"] == pytest.approx(exp.ap(0.3), abs=1e-9)
    assert d["source"]["fusion_mode"] == "intermediate"


def test_frame_stride_keeps_every_kth_frame_with_all_its_egos():
    from types import SimpleNamespace

    from v2x_ahd_ros.data.view import every_kth_frame

    stream = [SimpleNamespace(scenario=scn, stamp_ns=t, ego=e)
              for scn in ("a", "b") for t in range(5) for e in ("cav_0", "cav_1")]
    kept = [(s.scenario, s.stamp_ns, s.ego) for s in every_kth_frame(iter(stream), 2)]
    assert kept == [(scn, t, e) for scn in ("a", "b") for t in (0, 2, 4)
                    for e in ("cav_0", "cav_1")]
    assert len(list(every_kth_frame(iter(stream), 1))) == len(stream)


def test_robustness_flags_need_a_checkpoint(tmp_path, capsys):
    """--pose-noise / --latency-frames change how samples are built from the bags; recorded
    detections cannot be re-made under them: a clear error, exit status 2."""
    from v2x_ahd_ros.eval.cli import main

    for flags in (["--latency-frames", "1"], ["--pose-noise", "0.2", "0.2"]):
        assert main(["--detections-bag", str(tmp_path / "none"), *flags]) == 2
        err = capsys.readouterr().err
        assert "--pose-noise / --latency-frames" in err and "--checkpoint" in err
