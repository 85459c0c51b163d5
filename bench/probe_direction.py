#!/usr/bin/env python3
"""Can a vehicle's front be told from its back? The data's cue against a checkpoint's classifier.

The direction classifier picks which end of a box is the front (the regressed yaw only fixes its
axis, and the evaluator's BEV IoU does not see a 180-degree flip). This script prints two
figures on the same bags, so that a classifier that does not learn can be told apart from data
that holds no cue:

* ``cue``: a small MLP on each GT vehicle's own points in its box frame (a histogram of 8 bins
  along the length x 6 in height, point counts and intensity), trained on the ``--train``
  samples with every box also mirrored front to back, tested the same way on ``--val``:
  accuracy overall and per class. 0.5 is no cue at all.
* ``model``: the checkpoint's direction bin on the positive anchors of the ``--val`` samples
  (the training targets, no augmentation), overall and per anchor rotation.

    .venv/bin/python bench/probe_direction.py --checkpoint checkpoints/compact_v2.pt \
        --train data/benchmark_v2/train --val data/benchmark_v2/val --samples 150 80
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BINS_X, BINS_Z = 8, 6
MIN_POINTS = 30


def box_frame_histograms(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2 * BINS_X * BINS_Z + 1) features of each box's own points in its frame (x along the
    heading over l/2, z over the height; counts and intensity, each over the box's point count,
    plus log count) and (K,) point counts. Vectorized over points x boxes in blocks."""
    k = len(boxes)
    hist = np.zeros((k, 2, BINS_X, BINS_Z))
    n = np.zeros(k, dtype=np.int64)
    if k == 0 or len(points) == 0:
        return np.zeros((k, 2 * BINS_X * BINS_Z + 1)), n
    b = boxes.astype(np.float64)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    step = max(1, (1 << 21) // k)
    for i in range(0, len(points), step):
        p = points[i:i + step].astype(np.float64)
        d = p[:, None, :2] - b[None, :, :2]                                 # (m, K, 2)
        u = (d[..., 0] * c + d[..., 1] * s) / (b[:, 3] / 2)
        v = (-d[..., 0] * s + d[..., 1] * c) / (b[:, 4] / 2)
        z = (p[:, None, 2] - (b[:, 2] - b[:, 5] / 2)) / b[:, 5]
        pi, bi = np.nonzero((np.abs(u) < 1) & (np.abs(v) < 1) & (z > -0.1) & (z < 1.1))
        ix = np.clip(((u[pi, bi] + 1) / 2 * BINS_X).astype(int), 0, BINS_X - 1)
        iz = np.clip(((z[pi, bi] + 0.1) / 1.2 * BINS_Z).astype(int), 0, BINS_Z - 1)
        np.add.at(hist, (bi, 0, ix, iz), 1.0)
        np.add.at(hist, (bi, 1, ix, iz), p[pi, 3])
        n += np.bincount(bi, minlength=k)
    feats = hist.reshape(k, -1) / np.maximum(n, 1)[:, None]
    return np.concatenate([feats, np.log1p(n)[:, None] / 8], axis=1), n


def mirrored(feats: np.ndarray) -> np.ndarray:
    """The same features with each box's front and back swapped (x bins reversed)."""
    h = feats[:, :-1].reshape(len(feats), 2, BINS_X, BINS_Z)[:, :, ::-1]
    return np.concatenate([h.reshape(len(feats), -1), feats[:, -1:]], axis=1)


def cue_features(dataset, n_items: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Features of the ego-view vehicles of ``n_items`` evenly spaced samples, each box as it
    is (label 0) and mirrored (label 1)."""
    feats, classes = [], []
    for i in np.linspace(0, len(dataset) - 1, min(n_items, len(dataset))).astype(int):
        s = dataset[int(i)]
        if s is None:
            continue
        f, n = box_frame_histograms(s.clouds[0], np.asarray(s.gt_boxes).reshape(-1, 7))
        keep = n >= MIN_POINTS
        feats.append(f[keep])
        classes += [c for c, k in zip(s.gt_classes, keep, strict=True) if k]
    f = np.concatenate(feats) if feats else np.zeros((0, 2 * BINS_X * BINS_Z + 1))
    x = np.concatenate([f, mirrored(f)]).astype(np.float32)
    y = np.concatenate([np.zeros(len(f)), np.ones(len(f))]).astype(np.float32)
    return x, y, classes + classes


def cue_accuracy(train: tuple, val: tuple, steps: int = 400, seed: int = 0) -> dict[str, float]:
    import torch

    torch.manual_seed(seed)
    xt, yt = torch.tensor(train[0]), torch.tensor(train[1])
    mu, sd = xt.mean(0), xt.std(0) + 1e-6
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], 64), torch.nn.ReLU(),
                              torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4)
    for _ in range(steps):      # full batch: a few thousand boxes
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net((xt - mu) / sd)[:, 0], yt)
        loss.backward()
        opt.step()
    with torch.no_grad():
        right = ((net((torch.tensor(val[0]) - mu) / sd)[:, 0] > 0).numpy() == (val[1] > 0.5))
    out = {"all": float(right.mean()) if len(right) else float("nan")}
    classes = np.array(val[2])
    for c in sorted(set(val[2])):
        out[c] = float(right[classes == c].mean())
    return out


def model_accuracy(model, dataset, n_items: int) -> dict[str, tuple[float, int]]:
    """Direction accuracy of a checkpoint on the positive anchors: overall and per rotation."""
    import torch

    from v2x_ahd_ros.data.dataset import collate

    got: dict[str, list] = {}
    heads: list = []
    # The student head's maps, as the training step computes them (the same targets).
    hook = model.head.register_forward_hook(lambda _m, _i, out: heads.append(out))
    model.eval()
    try:
        with torch.no_grad():
            for i in np.linspace(0, len(dataset) - 1, min(n_items, len(dataset))).astype(int):
                s = dataset[int(i)]
                if s is None:
                    continue
                batch = collate([s])
                heads.clear()
                model.forward_train(batch)
                dr = heads[0].flat()[2]
                if dr is None:
                    raise SystemExit("this checkpoint has no direction classifier")
                t = model.targets(list(batch.gt_boxes))
                pos = t.labels[0] == 1
                right = (dr[0][pos].argmax(-1) == t.dir[0][pos]).cpu().numpy()
                rot = np.round(np.degrees(model.anchors.reshape(-1, 7)[pos, 6].cpu().numpy()))
                got.setdefault("all", []).append(right)
                for r in np.unique(rot):
                    got.setdefault(f"anchor {r:.0f} deg", []).append(right[rot == r])
    finally:
        hook.remove()
    order = sorted(got, key=lambda k: -1.0 if k == "all" else float(k.split()[1]))
    return {k: (float(np.concatenate(got[k]).mean()), int(sum(len(x) for x in got[k])))
            for k in order}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "compact_v2.pt"))
    ap.add_argument("--train", nargs="+", required=True,
                    help="bags (or folders) to fit the cue probe")
    ap.add_argument("--val", nargs="+", required=True, help="bags (or folders) to score on")
    ap.add_argument("--samples", type=int, nargs=2, default=(150, 80), metavar=("TRAIN", "VAL"),
                    help="evenly spaced samples read from each side (default 150 80)")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)

    import torch

    from v2x_ahd_ros.data.dataset import CoopDataset
    from v2x_ahd_ros.model.checkpoint import load_checkpoint
    from v2x_ahd_ros.train.trainer import expand_bags

    torch.set_num_threads(a.threads)
    model, cfg, _ = load_checkpoint(a.checkpoint)

    def dataset(paths: list[str]) -> CoopDataset:
        return CoopDataset(expand_bags(paths), cfg.grid, comm_range=cfg.data.comm_range,
                           max_agents=cfg.data.max_agents, egos=cfg.data.ego_agents,
                           keep_ego_box=cfg.data.keep_ego_box)

    val_set = dataset(a.val)
    train = cue_features(dataset(a.train), a.samples[0])
    val = cue_features(val_set, a.samples[1])
    cue = cue_accuracy(train, val)
    print(f"cue probe (box-frame points, MLP): {len(train[1]) // 2} training boxes, "
          f"{len(val[1]) // 2} validation boxes (>= {MIN_POINTS} points each, ego view)")
    for k, v in cue.items():
        n = len(val[1]) if k == "all" else val[2].count(k)
        print(f"  {k:<12} front/back right {v:.3f}  ({n // 2} boxes)")
    res = model_accuracy(model, val_set, a.samples[1])
    print(f"model {Path(a.checkpoint).name}: direction bin on positive anchors "
          f"(dir_offset {math.degrees(cfg.head.dir_offset):.1f} deg)")
    for k, (acc, n) in res.items():
        print(f"  {k:<14} right {acc:.3f}  ({n} anchors)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
