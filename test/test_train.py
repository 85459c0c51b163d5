"""Training: consistent augmentation, the trainer end to end on the sample bags (checkpoints,
metrics, resume, skip counts, TensorBoard), the CLI, and DDP on CPU (gloo, 2 processes)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_model_detector import random_sample

from v2x_ahd_ros.config import GridSpec, TrainConfig, load_config
from v2x_ahd_ros.model.checkpoint import load_checkpoint
from v2x_ahd_ros.train.augment import Augmenter, similarity
from v2x_ahd_ros.train.cli import main as train_main
from v2x_ahd_ros.train.trainer import (
    CountingCollate,
    EpochSampler,
    SkipCounter,
    Trainer,
    expand_bags,
)

ROOT = Path(__file__).resolve().parents[1]
GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.4, 0.4))
TRAIN_BAG = ROOT / "bags/sample_train_000"
VAL_BAG = ROOT / "bags/sample_test_000"


def to_ego(T: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    return cloud[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]


@pytest.mark.parametrize("theta, flip, scale", [(0.4, False, 1.0), (-0.7, True, 1.04),
                                                (math.pi / 4, True, 0.95), (0.0, True, 1.0)])
def test_fused_cloud_equals_agents_moved_by_augmented_poses(theta, flip, scale):
    s = random_sample(np.random.default_rng(5), 3, (20.0, 10.0))     # reaches past the grid
    aug = Augmenter(TrainConfig(), GRID).apply(s, theta, flip, scale)
    T = aug.T_ego_agent
    assert np.allclose(T[0], np.eye(4), atol=1e-9)                   # ego stays the identity
    for t in T:                                                      # poses stay rigid
        assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
    moved = np.concatenate([to_ego(t, c) for t, c in zip(T, aug.clouds, strict=True)])
    assert moved.shape == aug.fused[:, :3].shape
    assert np.allclose(moved, aug.fused[:, :3], atol=1e-4)
    # ... and equals the original fused cloud under G, cropped to the labelled (grid) range.
    G = similarity(theta, flip, scale)
    keep = ((s.fused[:, 0] >= GRID.x_range[0]) & (s.fused[:, 0] < GRID.x_range[1])
            & (s.fused[:, 1] >= GRID.y_range[0]) & (s.fused[:, 1] < GRID.y_range[1]))
    assert np.allclose(to_ego(G, s.fused[keep]), aug.fused[:, :3], atol=1e-4)
    assert np.array_equal(aug.fused[:, 3], s.fused[keep, 3])         # intensity untouched


@pytest.mark.parametrize("theta, flip, scale", [(0.9, False, 1.0), (-2.0, True, 1.05)])
def test_gt_boxes_follow_their_points(theta, flip, scale):
    rng = np.random.default_rng(1)
    box = np.array([[3.0, -1.0, -1.0, 4.2, 1.8, 1.5, 0.5]])
    s = random_sample(rng, 1, (5.0, 3.0))
    s.gt_boxes = box
    aug = Augmenter(TrainConfig(), GRID).apply(s, theta, flip, scale)
    u = rng.uniform(-0.45, 0.45, (200, 3)) * box[0, 3:6]             # points inside the box
    c, sn = np.cos(box[0, 6]), np.sin(box[0, 6])
    pts = np.column_stack([box[0, 0] + c * u[:, 0] - sn * u[:, 1],
                           box[0, 1] + sn * u[:, 0] + c * u[:, 1], box[0, 2] + u[:, 2]])
    p = to_ego(similarity(theta, flip, scale), pts)
    b = aug.gt_boxes[0]
    d = p - b[:3]
    c, sn = np.cos(b[6]), np.sin(b[6])
    local = np.column_stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1], d[:, 2]])
    assert np.all(np.abs(local) <= b[3:6] / 2 + 1e-6)
    assert b[3:6] == pytest.approx(box[0, 3:6] * scale)


def test_augmentation_is_deterministic_per_sample_and_epoch():
    s = random_sample(np.random.default_rng(2), 2, (10.0, 5.0))
    a, b = Augmenter(TrainConfig(seed=3), GRID), Augmenter(TrainConfig(seed=3), GRID)
    assert np.array_equal(a(s).fused, b(s).fused)
    b.set_epoch(1)
    assert not np.array_equal(a(s).fused, b(s).fused)
    off = Augmenter(TrainConfig(augment_flip=False, augment_rotation_deg=0.0,
                                augment_scale=(1.0, 1.0)), GRID)
    assert off(s) is s


def test_counting_collate_reports_missing_items():
    s = random_sample(np.random.default_rng(0), 2, (5.0, 3.0))
    c = CountingCollate(SkipCounter())
    kind, missing, batch = c([None, s, None])
    assert kind == "ok" and missing == 2 and batch.batch_size == 1
    assert c([None, None]) == ("skip", 2)


def tiny_yaml(tmp_path: Path, extra: str = "") -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(f"""base: {ROOT / 'config/compact.yaml'}
name: tiny
grid: {{x_range: [-12.8, 12.8], y_range: [-6.4, 6.4], voxel: [0.4, 0.4]}}
pillars: {{pfn_channels: 8, max_pillars: 4000}}
student: {{stage_channels: [8, 8, 16, 16], dense_channels: 16, neck_channels: 24}}
teacher: {{stage_channels: [8, 8, 16, 16], dense_channels: 16, neck_channels: 24}}
compression: {{ratio: 4}}
fusion: {{dim: 16}}
data: {{ego_agents: first}}
train: {{batch_size: 2, num_workers: 0, val_max_samples: 2, log_every: 1}}
{extra}""")
    return p


def test_trainer_end_to_end_checkpoint_resume(tmp_path, capsys):
    assert expand_bags([ROOT / "bags"]) == sorted(str(p) for p in (TRAIN_BAG, VAL_BAG))
    cfg_path, out = tiny_yaml(tmp_path), tmp_path / "run"
    args = ["--config", str(cfg_path), "--data", str(TRAIN_BAG), "--val", str(VAL_BAG),
            "--out", str(out), "--epochs", "3", "--no-progress", "--device", "cpu"]
    assert train_main(args + ["--max-iters", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    # 15 samples = 8 batches per epoch: 2 iterations are a partial epoch, not a done one.
    assert summary["iterations"] == 2 and summary["epochs_done"] == 0
    assert summary["epoch_samples_done"] == 4
    assert summary["skipped"]["unreadable_samples"] == 0 and summary["skipped"]["samples_seen"] == 4
    assert set(summary["last_val"]) == {"per_frame", "global_sort"}
    model, cfg, info = load_checkpoint(out / "last.pt")
    assert cfg.name == "tiny" and info["train_state"]["iteration"] == 2
    assert info["train_state"]["epoch"] == 0 and info["train_state"]["epoch_samples_done"] == 4
    assert info["metrics"]["last_epoch"]["complete"] is False
    assert "history" in info["metrics"] and info["metrics"]["skipped"]["nonfinite_steps"] == 0
    assert (out / "best.pt").is_file()
    assert any((out / "tb").iterdir())                                # TensorBoard events
    w_before = next(model.head.parameters()).clone()
    # Resume continues the iteration count *inside* the interrupted epoch and changes the weights.
    assert train_main(args + ["--max-iters", "3", "--resume"]) == 0
    m2, _, info2 = load_checkpoint(out / "last.pt")
    assert info2["train_state"]["iteration"] == 3 and info2["train_state"]["epoch"] == 0
    assert info2["train_state"]["epoch_samples_done"] == 6
    assert info2["train_state"]["skips"]["samples_seen"] == 6
    assert not torch.equal(w_before, next(m2.head.parameters()))
    assert info2["model_id"] != info["model_id"]
    capsys.readouterr()


def test_epoch_sampler_keeps_the_seeded_order_and_resumes_part_way():
    s = EpochSampler(15, seed=3)
    s.set_epoch(2)
    full = list(s)
    # The order the trainer used before (RandomSampler, generator seeded seed * 1000 + epoch).
    ref = torch.utils.data.RandomSampler(range(15), generator=torch.Generator().manual_seed(3002))
    assert full == list(ref) and sorted(full) == list(range(15))
    s.set_epoch(2, start=6)
    assert list(s) == full[6:] and len(s) == 9
    s.set_epoch(3)
    assert list(s) != full


def test_loader_workers_draw_each_epochs_augmentation(tmp_path):
    """A DataLoader worker holds its own copy of the Augmenter: the trainer's set_epoch must
    reach it (persistent workers froze every epoch at epoch 0's augmentation)."""
    cfg = load_config(tiny_yaml(tmp_path), {"train.num_workers": 1, "train.batch_size": 8})
    assert cfg.train.augment_rotation_deg > 0
    tr = Trainer(cfg, [TRAIN_BAG], None, tmp_path / "o", device="cpu", progress=False)

    def gt_per_sample() -> dict:
        tr.begin_epoch()
        out = {}
        for kind, _, batch in tr.loader:
            assert kind == "ok"
            for i in range(batch.batch_size):
                out[(batch.stamp_ns[i], batch.ego[i])] = batch.gt_boxes[i]
        return out

    e0 = gt_per_sample()
    tr.epoch = 1
    e1 = gt_per_sample()
    assert e0.keys() == e1.keys() and len(e0) == 15
    with_gt = [k for k in e0 if len(e0[k])]
    assert with_gt
    assert all(e0[k].shape != e1[k].shape or not torch.allclose(e0[k], e1[k]) for k in with_gt)


def test_validation_selects_gt_as_the_evaluator_does():
    """validate() reports the AP ``v2x-ahd-eval`` would: GT de-duplicated by id and kept only
    with all 8 corners inside the peers' range (it used to count every GT box as given)."""
    from test_model_detector import tiny_config

    from v2x_ahd_ros.model.detector import V2XAHD
    from v2x_ahd_ros.train.trainer import validate

    s = random_sample(np.random.default_rng(4), 2, (10.0, 5.0))
    s.gt_boxes = np.array([[2.0, 1.0, -1.0, 4.0, 1.8, 1.5, 0.2],     # kept
                           [2.0, 1.0, -1.0, 4.0, 1.8, 1.5, 0.2],     # same id: a duplicate
                           [-4.0, 2.0, 0.6, 4.0, 1.8, 1.5, 0.0]])    # top above z = 1
    s.gt_ids = np.array([7, 7, 8])
    torch.manual_seed(0)
    out = validate(V2XAHD(tiny_config()), [s, s])
    assert out["counts"]["gt"] == 2 and out["counts"]["frames"] == 2


def test_compact_config_trains_from_the_sample_bag(tmp_path, capsys):
    """The shipped config itself (not a shrunk copy) takes real steps on the sample bag."""
    out = tmp_path / "compact"
    assert train_main(["--config", str(ROOT / "config/compact.yaml"), "--data", str(TRAIN_BAG),
                       "--out", str(out), "--max-iters", "2", "--no-progress", "--device", "cpu",
                       "--set", "train.num_workers=0"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["skipped"]["unreadable_samples"] == 0
    _, cfg, info = load_checkpoint(out / "last.pt")
    assert cfg.name == "compact" and info["metrics"]["skipped"]["nonfinite_steps"] == 0
    train = info["metrics"]["last_epoch"]["train"]
    assert train["det"] > 0 and train["kd"] > 0 and all(map(math.isfinite, train.values()))
    capsys.readouterr()


def test_teacher_off_trains_and_saves_no_teacher(tmp_path, capsys):
    """train.teacher_mode "off" (the methods without KD): the trainer's model and checkpoint
    have no teacher, and resuming it with a teacher config names the setting."""
    out = tmp_path / "off"
    args = ["--config", str(tiny_yaml(tmp_path)), "--data", str(TRAIN_BAG), "--out", str(out),
            "--no-progress", "--device", "cpu", "--set", "loss.lambda_kd=0"]
    assert train_main(args + ["--max-iters", "1", "--set", 'train.teacher_mode="off"']) == 0
    sd = torch.load(out / "last.pt", weights_only=True)["state_dict"]
    assert not any(k.startswith("teacher") for k in sd)
    model, cfg, info = load_checkpoint(out / "last.pt")
    assert not model.has_teacher and cfg.train.teacher_mode == "off"
    train = info["metrics"]["last_epoch"]["train"]
    assert "teacher_det" not in train and train["kd"] == 0.0 and train["student_det"] > 0
    cfg_joint = load_config(tiny_yaml(tmp_path), {"loss.lambda_kd": 0.0})
    with pytest.raises(ValueError, match="has no teacher weights.*teacher_mode is 'joint'"):
        Trainer(cfg_joint, [TRAIN_BAG], None, tmp_path / "o", device="cpu", progress=False,
                resume=out / "last.pt")
    capsys.readouterr()


def test_cli_rejects_bad_config_with_key(tmp_path, capsys):
    bad = tiny_yaml(tmp_path, "loss:\n  kd_region: nowhere\n")
    rc = train_main(["--config", str(bad), "--data", str(TRAIN_BAG), "--out", str(tmp_path / "o")])
    assert rc == 2 and "loss.kd_region" in capsys.readouterr().err
    rc = train_main(["--config", str(tiny_yaml(tmp_path)), "--data", str(TRAIN_BAG),
                     "--out", str(tmp_path / "o"), "--set", "fusion.method=nosuchnet"])
    err = capsys.readouterr().err
    from v2x_ahd_ros.model.fusion import available_fusions
    assert rc == 2 and "fusion.method" in err and "nosuchnet" in err
    assert f"valid: {', '.join(available_fusions())}" in err
    rc = train_main(["--config", str(tiny_yaml(tmp_path)), "--data", str(tmp_path / "none"),
                     "--out", str(tmp_path / "o")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signal_saves_last_checkpoint_and_resume_continues(tmp_path, sig):
    """A stopped run (SIGTERM of a shutdown, Ctrl-C) writes last.pt with its train state at
    once, exits 0, and --resume continues from that iteration; a loader worker runs too."""
    import signal
    import time

    out = tmp_path / "run"
    cfg = tiny_yaml(tmp_path, "train: {num_workers: 1}\n")
    cmd = [sys.executable, "-m", "v2x_ahd_ros.train.cli", "--config", str(cfg),
           "--data", str(TRAIN_BAG), "--val", str(VAL_BAG), "--out", str(out),
           "--epochs", "50", "--no-progress", "--device", "cpu", "--threads", "1"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 180
    while not list((out / "tb").glob("events*")) and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(0.2)
    time.sleep(1.0)                         # a few iterations in
    # Ctrl-C and a service stop reach the whole process group, the loader worker too.
    os.killpg(proc.pid, getattr(signal, sig))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert "stopping after this iteration" in err
    _, _, info = load_checkpoint(out / "last.pt")
    state = info["train_state"]
    assert state["iteration"] >= 1
    assert train_main(["--config", str(cfg), "--data", str(TRAIN_BAG), "--out", str(out),
                       "--epochs", "50", "--no-progress", "--device", "cpu",
                       "--max-iters", str(state["iteration"] + 1), "--resume"]) == 0
    _, _, info2 = load_checkpoint(out / "last.pt")
    assert info2["train_state"]["iteration"] == state["iteration"] + 1


def test_ddp_two_processes_on_cpu(tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "v2x_ahd_ros.train.cli", "--config", str(tiny_yaml(tmp_path)),
           "--data", str(TRAIN_BAG), "--out", str(out), "--epochs", "1", "--max-iters", "2",
           "--no-progress", "--device", "cpu"]
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iterations"] == 2
    _, _, info = load_checkpoint(out / "last.pt")
    assert info["metrics"]["world_size"] == 2
    # Each rank saw its own half: rank 0's counter covers 2 iterations x batch 2.
    assert summary["skipped"]["samples_seen"] == 4


# -- simulated latency (train.latency_ms, data/latency.py) -----------------------------------
def _latency_sets(latency_ms):
    from v2x_ahd_ros.data.dataset import CoopDataset
    from v2x_ahd_ros.data.latency import LatencySim

    off = CoopDataset([TRAIN_BAG], GRID, egos="first")
    on = CoopDataset(off.index, GRID, egos="first", latency=LatencySim(latency_ms, seed=1))
    return off, on


def test_latency_takes_the_other_agents_from_earlier_frames():
    from v2x_ahd_ros.bag.reader import BagReader
    from v2x_ahd_ros.geometry import inv_se3

    off, on = _latency_sets((100.0, 100.0))                 # exactly one frame late
    reader = BagReader(TRAIN_BAG)
    infos = sorted(reader.scan(), key=lambda fi: fi.stamp_ns)
    assert len(infos) == len(off) == 15
    first, later = on[0], on[5]
    assert first.time_delay is not None and not first.time_delay.any()    # clamped at start
    a, b = off[5], later
    assert b.agents == a.agents and len(b.agents) >= 2
    prev = reader.frame_at(infos[4].stamp_ns, infos[4].log_range)
    now = reader.frame_at(infos[5].stamp_ns, infos[5].log_range)
    shift = np.float32(1.8 - GRID.ref_sensor_height)
    np.testing.assert_array_equal(b.clouds[0], a.clouds[0])                 # the ego: now
    np.testing.assert_array_equal(b.gt_boxes, a.gt_boxes)                   # GT: now
    for k, n in enumerate(b.agents[1:], start=1):
        want = prev.clouds[n].copy()
        want[:, 2] += shift
        np.testing.assert_array_equal(b.clouds[k], want)                    # the earlier sweep
        assert not np.array_equal(b.clouds[k], a.clouds[k])
        np.testing.assert_allclose(b.T_ego_agent[k],
                                   inv_se3(now.poses[b.ego]) @ prev.poses[n], atol=1e-9)
    np.testing.assert_allclose(b.time_delay, [0.0] + [0.1] * (len(b.agents) - 1), atol=1e-6)
    batch = CountingCollate(SkipCounter())([on[4], on[5]])[2]
    assert batch.time_delay is not None and batch.time_delay.shape == (int(batch.record_len.sum()),)
    assert float(batch.time_delay.max()) > 0 and float(batch.time_delay[0]) == 0.0


def test_latency_draw_is_per_agent_whole_frames_and_reproducible():
    _, on = _latency_sets((0.0, 200.0))
    delays = np.concatenate([on[i].time_delay for i in range(2, 15)])
    frames = set(np.rint(delays / 0.1).astype(int).tolist())
    np.testing.assert_allclose(delays, np.rint(delays / 0.1) * 0.1, atol=1e-6)   # whole frames
    assert frames == {0, 1, 2}                                             # 0-200 ms
    assert any(len(set(on[i].time_delay[1:].tolist())) > 1 for i in range(2, 15))  # per agent
    again = np.concatenate([on[i].time_delay for i in range(2, 15)])
    np.testing.assert_array_equal(delays, again)                           # same epoch
    on.latency.set_epoch(1)
    assert not np.array_equal(delays, np.concatenate([on[i].time_delay for i in range(2, 15)]))


def test_trainer_draws_latency_for_training_only(tmp_path):
    cfg = load_config(tiny_yaml(tmp_path), {"train.latency_ms": [0, 200]})
    tr = Trainer(cfg, [TRAIN_BAG], [VAL_BAG], tmp_path / "o", device="cpu", progress=False)
    assert tr.train_set.latency is tr.latency and tr.latency.active
    assert tr.val_set.dataset.latency is None                      # evaluated as recorded
    tr.epoch = 2
    tr.begin_epoch()
    assert tr.latency.epoch == 2
    assert Trainer(load_config(tiny_yaml(tmp_path)), [TRAIN_BAG], None, tmp_path / "p",
                   device="cpu", progress=False).train_set.latency is None


def test_latency_off_is_todays_sample_bit_for_bit():
    from v2x_ahd_ros.data.dataset import collate

    off, zero = _latency_sets((0.0, 0.0))
    assert zero.latency is None
    for i in (0, 7):
        a, b = off[i], zero[i]
        assert a.time_delay is None and b.time_delay is None
        for name in ("clouds", "T_ego_agent", "fused", "gt_boxes", "gt_ids"):
            x, y = getattr(a, name), getattr(b, name)
            for u, v in zip(x if name == "clouds" else [x], y if name == "clouds" else [y],
                            strict=True):
                assert u.dtype == v.dtype and np.array_equal(u, v), name
    assert collate([off[3], off[4]]).time_delay is None
    tr_cfg = load_config(ROOT / "config/compact.yaml").train
    assert tuple(tr_cfg.latency_ms) == (0.0, 0.0)


def test_latency_reaches_the_fusion_input_in_training():
    import dataclasses

    from test_model_detector import tiny_config

    from v2x_ahd_ros.config import FusionConfig
    from v2x_ahd_ros.data.dataset import collate
    from v2x_ahd_ros.model.detector import V2XAHD

    _, on = _latency_sets((100.0, 100.0))
    cfg = dataclasses.replace(tiny_config(), fusion=FusionConfig.of("v2xvit", dim=16, heads=2))
    torch.manual_seed(0)
    model = V2XAHD(cfg).train()
    seen = []
    model.fusion.register_forward_pre_hook(lambda m, args: seen.append(args[0].time_delay))
    batch = collate([on[3], on[6]])
    model.forward_train(batch)
    assert torch.equal(seen[-1], batch.time_delay) and float(seen[-1].max()) > 0.09
    model.forward_train(dataclasses.replace(batch, time_delay=None))
    assert not seen[-1].any()
