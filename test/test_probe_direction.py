"""bench/probe_direction.py: box-frame histograms put a box's points at the right end, the
mirror swaps the ends, and the probe separates front from back when the data has a cue."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _probe():
    spec = importlib.util.spec_from_file_location("probe_direction",
                                                  REPO / "bench" / "probe_direction.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["probe_direction"] = mod
    spec.loader.exec_module(mod)
    return mod


P = _probe()


def _car_points(box: np.ndarray, rng: np.random.Generator, cue: bool) -> np.ndarray:
    """Points on a box; with ``cue``, the front half is low (a bonnet) and the back tall."""
    x, y, z, l, w, h, yaw = box
    u = rng.uniform(-0.5, 0.5, 400) * l
    v = rng.uniform(-0.5, 0.5, 400) * w
    top = np.where(u > 0, 0.5, 1.0) if cue else np.full_like(u, 1.0)
    zz = z - h / 2 + rng.uniform(0, 1, 400) * h * top
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.stack([x + u * c - v * s, y + u * s + v * c, zz, rng.uniform(0, 1, 400)], 1)
    return pts.astype(np.float32)


def test_histogram_follows_the_heading_and_mirror_swaps_ends():
    rng = np.random.default_rng(0)
    box = np.array([[10.0, -3.0, -0.9, 4.4, 1.8, 1.6, math.radians(135)]])
    pts = _car_points(box[0], rng, cue=False)
    front = pts[((pts[:, 0] - 10) * math.cos(2.356) + (pts[:, 1] + 3) * math.sin(2.356)) > 0.3]
    far = np.array([[50.0, 50.0, 0.0, 1.0]], np.float32)    # outside the box: not counted
    f, n = P.box_frame_histograms(np.concatenate([front, far]), box)
    assert n.tolist() == [len(front)]
    h = f[0, :-1].reshape(2, P.BINS_X, P.BINS_Z)[0]
    assert h[P.BINS_X // 2:].sum() > 0.99 and h[:P.BINS_X // 2].sum() < 0.01
    m = P.mirrored(f)[0, :-1].reshape(2, P.BINS_X, P.BINS_Z)[0]
    assert m[:P.BINS_X // 2].sum() > 0.99
    assert P.mirrored(f)[0, -1] == f[0, -1]


def _split(rng: np.random.Generator, n: int, cue: bool) -> tuple:
    feats = []
    for _ in range(n):
        box = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), -0.9, 4.4, 1.8, 1.6,
                        rng.uniform(-math.pi, math.pi)])
        f, _ = P.box_frame_histograms(_car_points(box, rng, cue), box[None])
        feats.append(f)
    f = np.concatenate(feats)
    x = np.concatenate([f, P.mirrored(f)]).astype(np.float32)
    y = np.concatenate([np.zeros(n), np.ones(n)]).astype(np.float32)
    return x, y, ["car"] * (2 * n)


def test_cue_probe_tells_a_cue_from_none():
    rng = np.random.default_rng(1)
    with_cue = P.cue_accuracy(_split(rng, 60, True), _split(rng, 40, True), steps=200)
    without = P.cue_accuracy(_split(rng, 60, False), _split(rng, 40, False), steps=200)
    assert with_cue["all"] > 0.95
    assert abs(without["all"] - 0.5) < 0.15
