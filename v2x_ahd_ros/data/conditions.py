"""Evaluation conditions of the robustness study (the peers' protocol) on the training view.

- pose noise: every non-ego agent's pose gets Gaussian x/y (sigma m) and yaw (sigma deg) errors
  about the agent's own origin; the fused cloud of early fusion is rebuilt from the noisy poses;
  the GT is untouched;
- latency of k frames: every non-ego agent's cloud and (true) pose come from k sweeps before the
  ego's; the sample's ``time_delay`` holds the stamp difference, which the offline intermediate
  strategy hands to the fusion (V2X-ViT reads it), as the live ego does.

``v2x-ahd-benchmark`` and ``v2x-ahd-eval --pose-noise/--latency-frames`` both read their samples
from ``condition_samples``, so a robustness row of the benchmark is reproducible with the eval CLI.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.data.view import (
    CoopSample,
    EgoSpec,
    build_sample,
    delayed_frame,
    iter_samples,
    select_egos,
)

__all__ = ["condition_samples", "delayed_samples", "with_pose_noise"]


def _planar(dx: float, dy: float, dyaw: float) -> np.ndarray:
    c, s = np.cos(dyaw), np.sin(dyaw)
    D = np.eye(4)
    D[:2, :2] = [[c, -s], [s, c]]
    D[:2, 3] = dx, dy
    return D


def with_pose_noise(sample: CoopSample, rng: np.random.Generator, sigma_xy: float,
                    sigma_yaw_deg: float) -> CoopSample:
    """Copy of a sample whose non-ego poses carry Gaussian errors (x, y, yaw about the agent's
    own origin); the fused cloud is rebuilt from the noisy poses. Sigmas 0: the sample itself
    (no draw)."""
    T = sample.T_ego_agent.copy()
    a = T.shape[0]
    if a < 2 or (sigma_xy == 0 and sigma_yaw_deg == 0):
        return sample
    dxy = rng.normal(0.0, sigma_xy, (a - 1, 2))
    dyaw = np.deg2rad(rng.normal(0.0, sigma_yaw_deg, a - 1))
    parts = np.split(sample.fused, np.cumsum([len(c) for c in sample.clouds])[:-1])
    fused = [parts[0]]
    for i in range(1, a):
        Tn = T[i].copy()
        Tn[:3, :3] = _planar(0, 0, dyaw[i - 1])[:3, :3] @ T[i][:3, :3]
        Tn[:2, 3] += dxy[i - 1]
        D = Tn @ np.linalg.inv(T[i])              # planar: commutes with the z shift
        p = parts[i].copy()
        p[:, :3] = (p[:, :3].astype(np.float64) @ D[:3, :3].T + D[:3, 3]).astype(np.float32)
        fused.append(p)
        T[i] = Tn
    return dataclasses.replace(sample, T_ego_agent=T, fused=np.concatenate(fused))


def delayed_samples(bags: Sequence[str | Path], grid: GridSpec, comm_range: float,
                    max_agents: int, k: int, egos: EgoSpec = "vehicles",
                    keep_ego_box: bool = True) -> Iterator[CoopSample]:
    """Samples with every non-ego agent k sweeps late (from the k-th frame of each bag on),
    ``time_delay`` set to the stamp differences (s)."""
    for path in bags:
        reader = BagReader(path)
        history: deque = deque(maxlen=k + 1)
        for frame in reader.frames():
            history.append(frame)
            if len(history) <= k:
                continue
            old = history[0]
            present = [a for a in frame.clouds if a in frame.poses]
            for ego in select_egos(reader.agents, present, egos):
                merged = delayed_frame(frame, ego, {n: old for n in {*old.clouds, *old.poses}})
                s = build_sample(merged, reader.agents, ego, grid, comm_range, max_agents,
                                 reader.name, keep_ego_box=keep_ego_box)
                if s is None:
                    continue
                s.time_delay = np.array([0.0] + [(frame.stamp_ns - old.stamp_ns) * 1e-9] *
                                        (len(s.agents) - 1), np.float32)
                yield s


def condition_samples(bags: Sequence[str | Path], grid: GridSpec, comm_range: float,
                      max_agents: int, egos: EgoSpec = "vehicles", *,
                      pose_noise: tuple[float, float] = (0.0, 0.0), latency_frames: int = 0,
                      seed: int = 0, keep_ego_box: bool = True) -> Iterator[CoopSample]:
    """The samples of one condition: ``latency_frames`` > 0 delays the other agents, else
    ``pose_noise`` (sigma x/y m, sigma yaw deg) perturbs their poses (one generator seeded with
    ``seed``, drawn in stream order). Both zero: exactly ``iter_samples``."""
    if latency_frames < 0:
        raise ValueError(f"latency_frames {latency_frames} must be >= 0")
    if min(pose_noise) < 0:
        raise ValueError(f"pose noise sigmas {pose_noise} must be >= 0")
    if latency_frames > 0:
        yield from delayed_samples(bags, grid, comm_range, max_agents, latency_frames, egos,
                                   keep_ego_box)
        return
    rng = np.random.default_rng(seed)
    for s in iter_samples([str(b) for b in bags], grid, comm_range, egos, max_agents,
                          keep_ego_box=keep_ego_box):
        yield with_pose_noise(s, rng, *pose_noise)
