"""Benchmark: evaluate 1,000 frames x 50 GT x 100 detections (target <= 30 s on the 2-core CPU).

Run: .venv/bin/python bench/bench_eval.py [--frames 1000] [--gt 50] [--det 100] [--mode bev]
Prints the wall time of ``evaluate`` (all thresholds, both sort modes) and the machine load.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

try:
    from v2x_ahd_ros.eval import FrameResult, evaluate
except ModuleNotFoundError:  # run from a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from v2x_ahd_ros.eval import FrameResult, evaluate


def make_frames(n_frames: int, n_gt: int, n_det: int, seed: int = 0) -> list[FrameResult]:
    """Cars over the peers' range; 70% of detections near a GT (noisy), 30% anywhere."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n_frames):
        gt = np.column_stack([
            rng.uniform(-138, 138, n_gt), rng.uniform(-38, 38, n_gt), rng.uniform(-1.5, -0.5, n_gt),
            rng.uniform(3.5, 5.0, n_gt), rng.uniform(1.6, 2.2, n_gt), rng.uniform(1.3, 2.0, n_gt),
            rng.uniform(-math.pi, math.pi, n_gt)])
        n_near = int(0.7 * n_det)
        det = gt[rng.integers(0, n_gt, n_det)].copy()
        det[:n_near] += rng.normal(0, 1, (n_near, 7)) * [0.4, 0.4, 0.2, 0.2, 0.1, 0.1, 0.1]
        det[n_near:, :2] = np.column_stack([rng.uniform(-138, 138, n_det - n_near),
                                            rng.uniform(-38, 38, n_det - n_near)])
        det[:, 3:6] = np.abs(det[:, 3:6])
        scores = rng.uniform(0.27, 1.0, n_det).astype(np.float32)
        frames.append(FrameResult(det, scores, gt, name=f"bench@{i}"))
    return frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--gt", type=int, default=50)
    ap.add_argument("--det", type=int, default=100)
    ap.add_argument("--mode", choices=("bev", "3d"), default="bev")
    args = ap.parse_args()
    frames = make_frames(args.frames, args.gt, args.det)
    load = os.getloadavg()
    t0 = time.perf_counter()
    report = evaluate(frames, iou_mode=args.mode)
    dt = time.perf_counter() - t0
    print(report.format_table())
    print(f"evaluate: {args.frames} frames x {args.gt} GT x {args.det} detections, "
          f"{args.mode} IoU: {dt:.2f} s (target <= 30 s); "
          f"load average before {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on "
          f"{os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
