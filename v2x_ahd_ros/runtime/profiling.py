"""Per-stage timing of the run-time pipeline (ROS-free: torch + our model modules + the codec).

``StagedPipeline`` does not rebuild the pipeline: it calls :class:`ModelRunner`, which runs the
model's declared stages (``V2XAHD.agent_stages`` / ``ego_stages``) with per-stage timings, and
adds the codec steps around them:

agent side: ``pillars``, ``encoder``, ``compress`` (+ ``select`` for a fusion method that
chooses the shared cells), ``serialize`` (wire cast + CooperativeFeature payload via the codec);
ego side: ``unpack`` (payload validation + fp16 -> fp32 + relative poses), ``decode``
(host -> device + decompress), ``warp``, ``fuse``, ``head``, ``postprocess`` (box decoding,
score filter, rotated NMS). Every stage also reports ``<stage>/cpu`` (process CPU time).
Used by bench/bench_latency.py (CPU, plus DDS transport) and bench/gpu_bench.py (CUDA).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from v2x_ahd_ros.features import decode_feature, encode_feature
from v2x_ahd_ros.runtime.model_runner import ModelRunner, Timings

__all__ = ["AGENT_STAGES", "EGO_STAGES", "StagedPipeline", "StageTimes", "bench_clouds"]

AGENT_STAGES = ("pillars", "encoder", "compress", "serialize")
EGO_STAGES = ("unpack", "decode", "warp", "fuse", "head", "postprocess")


@dataclass
class StageTimes:
    ms: dict[str, list[float]] = field(default_factory=dict)

    def add(self, key: str, v: float) -> None:
        self.ms.setdefault(key, []).append(v)

    def median(self, key: str) -> float:
        v = self.ms.get(key)
        return float(np.median(v)) if v else float("nan")

    def extend(self, t: Timings) -> None:
        for k, v in t.ms.items():
            self.add(k, v)


class _Timed:
    """Time a non-model step (codec) like run_stages times a model stage."""

    def __init__(self, t: Timings, key: str, device: torch.device) -> None:
        self.t, self.key, self.dev = t, key, device

    def __enter__(self) -> None:
        if self.dev.type == "cuda":
            torch.cuda.synchronize(self.dev)
        self.t0, self.c0 = time.perf_counter(), time.process_time()

    def __exit__(self, *exc: Any) -> None:
        if self.dev.type == "cuda":
            torch.cuda.synchronize(self.dev)
        self.t.add(self.key, (time.perf_counter() - self.t0) * 1e3)
        self.t.add(self.key + "/cpu", (time.process_time() - self.c0) * 1e3)


class StagedPipeline:
    """One model on one device, timed stage by stage (see the module docstring)."""

    def __init__(self, model: Any, cfg: Any, device: torch.device, model_id: str = "bench"
                 ) -> None:
        self.runner = ModelRunner(model, cfg, device=str(device), model_id=model_id)
        self.model, self.cfg, self.device = self.runner.model, cfg, self.runner.device
        self.spec = self.runner.feature_spec()      # shape and stride from the config

    def agent_side(self, points: np.ndarray, T_map_sensor: np.ndarray, sensor_height: float,
                   times: StageTimes, agent_id: str = "cav_0", stamp_ns: int = 0
                   ) -> tuple[dict[str, Any], np.ndarray]:
        """(N, 4) sensor-frame points -> CooperativeFeature fields (+ the fp32 wire map)."""
        t = Timings(cpu=True)
        wire = self.runner.encode(points, sensor_height, t)
        with _Timed(t, "serialize", self.device):
            fields = encode_feature(wire, self.spec, agent_id=agent_id, agent_type=0,
                                    stamp_ns=stamp_ns, frame_id=f"{agent_id}/lidar",
                                    T_map_sensor=T_map_sensor, sensor_height=sensor_height,
                                    sequence=0)
        times.extend(t)
        return fields, wire

    def ego_side(self, fields: list[dict[str, Any]], times: StageTimes
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Feature fields (ego first) -> boxes (true ego sensor frame), scores."""
        t = Timings(cpu=True)
        with _Timed(t, "unpack", self.device):
            dec = [decode_feature(f, self.spec) for f in fields]
            T_map_ego = dec[0].T_map_sensor
            T = np.stack([np.linalg.inv(T_map_ego) @ d.T_map_sensor for d in dec])
            T[0] = np.eye(4)
        boxes, scores = self.runner.fuse_detect(
            [d.tensor for d in dec], T, dec[0].sensor_height, t,
            agent_types=[d.agent_type for d in dec],
            time_delay=[(dec[0].stamp_ns - d.stamp_ns) / 1e9 for d in dec])
        times.extend(t)
        return boxes, scores


def bench_clouds(n_agents: int, *, data_dir: str | None = None, n_points: int = 120_000,
                 seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray], str]:
    """Clouds (sensor frame) and poses for ``n_agents`` agents 15 m apart along x.

    Real KITTI sweeps (113k-127k points) from ``data_dir``/kitti_sample/velodyne when present,
    else a synthetic cloud of ``n_points`` (ground ring + clutter). Returns clouds, poses, source.
    """
    from pathlib import Path

    from v2x_ahd_ros.geometry import se2_to_matrix

    rng = np.random.default_rng(seed)
    files = sorted(Path(data_dir).glob("kitti_sample/velodyne/*.bin")) if data_dir else []
    clouds = []
    for k in range(n_agents):
        if files:
            pts = np.fromfile(files[k % len(files)], dtype=np.float32).reshape(-1, 4)
            clouds.append(np.clip(pts, [-1e9, -1e9, -1e9, 0], [1e9, 1e9, 1e9, 1]))
        else:
            r = 3 + 60 * rng.random(n_points) ** 2
            a = rng.uniform(-np.pi, np.pi, n_points)
            z = np.where(rng.random(n_points) < 0.7, -1.7, rng.uniform(-1.7, 1.5, n_points))
            clouds.append(np.column_stack([r * np.cos(a), r * np.sin(a), z,
                                           rng.random(n_points)]).astype(np.float32))
    poses = [se2_to_matrix(15.0 * k, 2.0 * (k % 2), 0.1 * k, 1.8) for k in range(n_agents)]
    return clouds, poses, ("kitti_sample" if files else "synthetic")
