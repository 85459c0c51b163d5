"""The model's run-time split behind numpy in / numpy out (used by the core objects and bench).

``ModelRunner`` owns the device choice, ``inference_mode``, the height normalization of points
(``z += sensor_height - ref_sensor_height``) and of boxes (``z -= ...``) and the wire cast, so the
nodes and the benchmarks call the model in exactly one way:

* ``encode(points, sensor_height)`` -> the (C/ratio, H, W) float32 map the wire carries (before
  the wire cast; :func:`v2x_ahd_ros.features.encode_feature` casts it);
* ``fuse_detect(maps, T_ego_agent, ego_sensor_height)`` -> boxes (K, 7) in the true ego sensor
  frame + scores (K,);
* ``detect_local(points, sensor_height)`` -> single-agent boxes (encode -> wire cast -> decode with
  itself only, i.e. what intermediate fusion gives when nobody else is heard);
* ``detect_early(points_in_ego, ego_sensor_height)`` -> boxes of the early-fusion detector.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from v2x_ahd_ros.features import FeatureSpec, wire_roundtrip

__all__ = ["ModelRunner", "Timings", "resolve_device"]


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when available, else CPU) | ``cpu`` | ``cuda`` | ``cuda:N``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device '{name}' requested but CUDA is not available")
    if name != "cpu" and not name.startswith("cuda"):
        raise ValueError(f"device must be auto, cpu or cuda[:N], got '{name}'")
    return torch.device(name)


@dataclass
class Timings:
    """Wall-clock milliseconds of the stages of one call (synchronized on CUDA)."""

    ms: dict[str, float] = field(default_factory=dict)

    def add(self, key: str, ms: float) -> None:
        self.ms[key] = self.ms.get(key, 0.0) + ms


class _Stage:
    def __init__(self, timings: Timings, key: str, device: torch.device) -> None:
        self.t, self.key, self.dev = timings, key, device

    def __enter__(self) -> None:
        if self.dev.type == "cuda":
            torch.cuda.synchronize(self.dev)
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: Any) -> None:
        if self.dev.type == "cuda":
            torch.cuda.synchronize(self.dev)
        self.t.add(self.key, (time.perf_counter() - self.t0) * 1e3)


class ModelRunner:
    """numpy <-> model calls on one device; see the module docstring."""

    def __init__(self, model: Any, cfg: Any, *, device: str = "auto", model_id: str = "",
                 threads: int | None = None) -> None:
        if threads:
            torch.set_num_threads(int(threads))
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.cfg = cfg
        self.model_id = model_id
        self.ref_height = float(cfg.grid.ref_sensor_height)
        self.wire_dtype = str(cfg.compression.wire_dtype)
        self._feature_shape: tuple[int, int, int] | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str = "auto",
                        threads: int | None = None) -> ModelRunner:
        from v2x_ahd_ros.model.checkpoint import load_checkpoint

        model, cfg, info = load_checkpoint(str(path), map_location="cpu")
        return cls(model, cfg, device=device, model_id=str(info["model_id"]), threads=threads)

    # -- helpers -------------------------------------------------------------------------------
    def _shift(self, points: np.ndarray, sensor_height: float) -> np.ndarray:
        pts = np.ascontiguousarray(points[:, :4], dtype=np.float32).copy()
        pts[:, 2] += np.float32(sensor_height - self.ref_height)
        return pts

    def _with_index(self, clouds: list[np.ndarray]) -> torch.Tensor:
        idx = np.concatenate([np.full((len(c), 1), i, np.float32) for i, c in enumerate(clouds)])
        pts = np.concatenate([idx, np.concatenate(clouds)], axis=1)
        return torch.from_numpy(pts).to(self.device)

    def _predict(self, head_out: Any) -> tuple[np.ndarray, np.ndarray]:
        predict = getattr(self.model, "predict", None) or self.model.postprocess
        det = predict(head_out)[0]
        boxes = det.boxes.detach().to("cpu", torch.float64).numpy().reshape(-1, 7)
        scores = det.scores.detach().to("cpu", torch.float64).numpy().reshape(-1)
        return boxes, scores

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """(C/ratio, H, W) of one agent's wire map (measured once on a one-point cloud)."""
        if self._feature_shape is None:
            probe = np.zeros((1, 4), np.float32)
            self._feature_shape = tuple(self.encode(probe, self.ref_height).shape)
        return self._feature_shape

    @property
    def feature_stride(self) -> int:
        return int(self.cfg.grid.ny // self.feature_shape[1])

    def feature_spec(self) -> FeatureSpec:
        """What this model's feature messages carry (shape, grid, model id, wire dtype)."""
        return FeatureSpec.from_grid(self.feature_shape, self.cfg.grid, self.feature_stride,
                                     self.model_id, self.wire_dtype)

    def warmup(self, stages: tuple[str, ...]) -> None:
        """Run ``encode`` / ``fuse`` / ``early`` once on a small cloud, so the first real sweep
        does not pay the one-off costs (allocator, kernels, rulebook caches)."""
        g = self.cfg.grid
        xs = np.linspace(g.x_range[0] + 1, g.x_range[1] - 1, 16, dtype=np.float32)
        ys = np.linspace(g.y_range[0] + 1, g.y_range[1] - 1, 8, dtype=np.float32)
        xx, yy = np.meshgrid(xs, ys)
        pts = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, -1.0, np.float32),
                               np.full(xx.size, 0.5, np.float32)]).astype(np.float32)
        if "encode" in stages or "fuse" in stages:
            m = wire_roundtrip(self.encode(pts, self.ref_height), self.wire_dtype)
            if "fuse" in stages:
                self.fuse_detect([m, m], np.stack([np.eye(4), np.eye(4)]), self.ref_height)
        if "early" in stages:
            self.detect_early(pts, self.ref_height)

    # -- stages --------------------------------------------------------------------------------
    @torch.inference_mode()
    def encode(self, points: np.ndarray, sensor_height: float,
               timings: Timings | None = None) -> np.ndarray:
        """(N, 4) sensor-frame points -> (C/ratio, H, W) float32 (before the wire cast)."""
        t = timings or Timings()
        with _Stage(t, "encode", self.device):
            pts = self._with_index([self._shift(points, sensor_height)])
            out = self.model.encode(pts, 1)
        return out[0].float().cpu().numpy()

    @torch.inference_mode()
    def fuse_detect(self, maps: list[np.ndarray], T_ego_agent: np.ndarray,
                    ego_sensor_height: float,
                    timings: Timings | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Wire maps (ego first) + (A, 4, 4) -> boxes in the true ego sensor frame, scores."""
        t = timings or Timings()
        with _Stage(t, "fuse_detect", self.device):
            x = torch.from_numpy(np.stack(maps).astype(np.float32)).to(self.device)
            rl = torch.tensor([len(maps)], dtype=torch.long, device=self.device)
            T = torch.from_numpy(np.asarray(T_ego_agent, np.float32)).to(self.device)
            head = self.model.decode_fuse_detect(x, rl, T)
        with _Stage(t, "postprocess", self.device):
            boxes, scores = self._predict(head)
        boxes[:, 2] -= ego_sensor_height - self.ref_height
        return boxes, scores

    def detect_local(self, points: np.ndarray, sensor_height: float,
                     timings: Timings | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Single-agent detection on its own view (late fusion's per-agent detector)."""
        m = wire_roundtrip(self.encode(points, sensor_height, timings), self.wire_dtype)
        return self.fuse_detect([m], np.eye(4)[None], sensor_height, timings)

    @torch.inference_mode()
    def detect_early(self, points_ego: np.ndarray, ego_sensor_height: float,
                     timings: Timings | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) points of all agents in the true ego sensor frame -> boxes, scores."""
        t = timings or Timings()
        with _Stage(t, "detect_early", self.device):
            pts = self._with_index([self._shift(points_ego, ego_sensor_height)])
            head = self.model.detect_early(pts, 1)
        with _Stage(t, "postprocess", self.device):
            boxes, scores = self._predict(head)
        boxes[:, 2] -= ego_sensor_height - self.ref_height
        return boxes, scores
