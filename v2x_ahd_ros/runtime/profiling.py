"""Per-stage timing of the run-time pipeline (ROS-free: torch + our model modules + the codec).

``StagedPipeline`` runs exactly the computation of ``V2XAHD.encode`` / ``decode_fuse_detect`` /
``predict`` split into named stages, synchronizing CUDA around each one:

agent side: ``pillars`` (pillarize), ``encoder`` (PFN + backbone + neck), ``compress``,
``serialize`` (wire cast + CooperativeFeature payload via the codec);
ego side: ``decode`` (payload validation + fp16 -> fp32 + host -> device + decompress),
``warp`` (warp to the ego grid + regroup), ``fuse``, ``head``, ``nms`` (box decoding, score
filter, rotated NMS). Used by bench/bench_latency.py (CPU, plus DDS transport) and
bench/gpu_bench.py (CUDA); neither imports rclpy through this module.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from v2x_ahd_ros.features import FeatureSpec, decode_feature, encode_feature

__all__ = ["AGENT_STAGES", "EGO_STAGES", "StagedPipeline", "StageTimes", "bench_clouds"]

AGENT_STAGES = ("pillars", "encoder", "compress", "serialize")
EGO_STAGES = ("decode", "warp", "fuse", "head", "nms")


@dataclass
class StageTimes:
    ms: dict[str, list[float]] = field(default_factory=dict)

    def add(self, key: str, v: float) -> None:
        self.ms.setdefault(key, []).append(v)

    def median(self, key: str) -> float:
        v = self.ms.get(key)
        return float(np.median(v)) if v else float("nan")


class StagedPipeline:
    """One model on one device, timed stage by stage (see the module docstring)."""

    def __init__(self, model: Any, cfg: Any, device: torch.device, model_id: str = "bench"
                 ) -> None:
        self.model = model.to(device).eval()
        self.cfg, self.device = cfg, device
        self.ref = float(cfg.grid.ref_sensor_height)
        with torch.inference_mode():
            probe = torch.zeros(1, 5, device=device)
            shape = tuple(self.model.encode(probe, 1).shape[1:])
        stride = cfg.grid.ny // shape[1]
        self.spec = FeatureSpec.from_grid(shape, cfg.grid, stride, model_id,
                                          cfg.compression.wire_dtype)

    @contextmanager
    def _stage(self, times: StageTimes, key: str) -> Iterator[None]:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t0, c0 = time.perf_counter(), time.process_time()
        yield
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        times.add(key, (time.perf_counter() - t0) * 1e3)
        # CPU time of the whole process (all torch threads): robust on a shared, loaded host
        times.add(key + "/cpu", (time.process_time() - c0) * 1e3)

    @torch.inference_mode()
    def agent_side(self, points: np.ndarray, T_map_sensor: np.ndarray, sensor_height: float,
                   times: StageTimes, agent_id: str = "cav_0", stamp_ns: int = 0
                   ) -> tuple[dict[str, Any], torch.Tensor]:
        """(N, 4) sensor-frame points -> CooperativeFeature fields (+ the fp32 wire map)."""
        m = self.model
        enc = m.student
        pts = np.ascontiguousarray(points[:, :4], np.float32).copy()
        pts[:, 2] += np.float32(sensor_height - self.ref)
        with self._stage(times, "pillars"):
            x = torch.from_numpy(np.concatenate([np.zeros((len(pts), 1), np.float32), pts], 1))
            p = enc.pillarize(x.to(self.device), 1)
        with self._stage(times, "encoder"):
            feat = enc.neck(enc.backbone(enc.backbone_input(p, enc.pfn(p)))).contiguous()
        with self._stage(times, "compress"):
            wire = m.compressor.compress(feat)
        with self._stage(times, "serialize"):
            fields = encode_feature(wire[0].cpu().numpy(), self.spec, agent_id=agent_id,
                                    agent_type=0, stamp_ns=stamp_ns,
                                    frame_id=f"{agent_id}/lidar", T_map_sensor=T_map_sensor,
                                    sensor_height=sensor_height, sequence=0)
        return fields, wire[0]

    @torch.inference_mode()
    def ego_side(self, fields: list[dict[str, Any]], times: StageTimes
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Feature fields (ego first) -> boxes (height-normalized ego frame), scores."""
        m = self.model
        with self._stage(times, "decode"):
            dec = [decode_feature(f, self.spec) for f in fields]
            x = torch.from_numpy(np.stack([d.tensor for d in dec])).to(self.device)
            T_map_ego = dec[0].T_map_sensor
            T = np.stack([np.linalg.inv(T_map_ego) @ d.T_map_sensor for d in dec])
            T[0] = np.eye(4)
            T_t = torch.from_numpy(T.astype(np.float32)).to(self.device)
            rl = torch.tensor([len(dec)], device=self.device)
            feature = m.compressor.decompress(x)
        with self._stage(times, "warp"):
            xs, mask = m.fusion.warp_and_regroup(feature, rl, T_t, m.grid, m.stride)
        with self._stage(times, "fuse"):
            fused = m.fusion.fuse(xs, mask)
        with self._stage(times, "head"):
            head = m.head(fused)
        with self._stage(times, "nms"):
            det = m.predict(head)[0]
            boxes = det.boxes.cpu().numpy()
            scores = det.scores.cpu().numpy()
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
