"""The model's run-time stages behind numpy in / numpy out (the nodes, profiling and bench).

``ModelRunner`` owns the device choice, ``inference_mode``, the height normalization of points
(``z += sensor_height - ref_sensor_height``) and of boxes (``z -= ...``) and the wire cast, and it
runs the model only through its declared stages (``model.stages.run_stages``), so the nodes, the
profiler and the offline strategies execute the same steps. With a :class:`Timings`, every stage's
milliseconds are recorded under its name (CUDA synchronized around each stage):

* ``encode(points, sensor_height)`` -> the (C/ratio, H, W) float32 map the wire carries (before
  the wire cast; :func:`v2x_ahd_ros.features.encode_feature` casts it); stages ``pillars``,
  ``encoder``, ``compress`` [, ``select``]; ``own=True``: the agent's whole map (what its own
  detection uses); ``encode_both``: both from one encoder run;
* ``fuse_detect(maps, T_ego_agent, ego_sensor_height, agent_types=, time_delay=)`` -> boxes (K, 7)
  in the true ego sensor frame + scores (K,); stages ``decode``, ``warp``, ``fuse``, ``head``,
  ``postprocess``;
* ``detect_local(points, sensor_height)`` -> single-agent boxes (encode -> wire cast -> ego stages
  with itself only, i.e. what intermediate fusion gives when nobody else is heard);
* ``detect_early(points_in_ego, ego_sensor_height)`` -> boxes of the early-fusion detector.

The feature shape and stride come from the model's config (``V2XAHD.wire_shape``), never from a
probe run.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from v2x_ahd_ros.features import FeatureSpec, wire_roundtrip
from v2x_ahd_ros.model.stages import EgoInput, Timings, run_stages

__all__ = ["ModelRunner", "Timings", "resolve_device", "with_ego_footprint"]


def with_ego_footprint(cfg: Any, footprint: Sequence[float]) -> Any:
    """``cfg`` with ``head.ego_footprint_lw`` / ``ego_footprint_xy`` set from (length, width,
    centre x, centre y) in m, sensor frame (the weights and the model id do not change)."""
    lw = (float(footprint[0]), float(footprint[1]))
    xy = (float(footprint[2]), float(footprint[3]))
    if min(lw) <= 0:
        raise ValueError(f"ego footprint: length and width must be > 0, got {lw}")
    return dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, ego_footprint_lw=lw,
                                                             ego_footprint_xy=xy))


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when available, else CPU) | ``cpu`` | ``cuda`` | ``cuda:N``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device '{name}' requested but CUDA is not available")
    if name != "cpu" and not name.startswith("cuda"):
        raise ValueError(f"device must be auto, cpu or cuda[:N], got '{name}'")
    return torch.device(name)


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
        self.envelopes: dict[str, Any] | None = None
        self.ref_height = float(cfg.grid.ref_sensor_height)
        self.wire_dtype = str(cfg.compression.wire_dtype)

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str = "auto",
                        threads: int | None = None,
                        ego_footprint: Sequence[float] | None = None) -> ModelRunner:
        """``ego_footprint`` (length, width, centre x, centre y in m, sensor frame): this
        agent's own car, in place of the checkpoint's ``head.ego_footprint_lw`` / ``_xy`` (the
        car is a fact of the deployment, not of the model). None or a length of 0: as stored."""
        from v2x_ahd_ros.model.checkpoint import load_checkpoint

        model, cfg, info = load_checkpoint(str(path), map_location="cpu")
        if ego_footprint is not None and float(ego_footprint[0]) > 0:
            cfg = with_ego_footprint(cfg, ego_footprint)
            model.cfg = cfg
        runner = cls(model, cfg, device=device, model_id=str(info["model_id"]), threads=threads)
        runner.envelopes = info.get("envelopes")     # feature value ranges (plausibility)
        return runner

    # -- helpers -------------------------------------------------------------------------------
    def _shift(self, points: np.ndarray, sensor_height: float) -> np.ndarray:
        pts = np.ascontiguousarray(points[:, :4], dtype=np.float32).copy()
        pts[:, 2] += np.float32(sensor_height - self.ref_height)
        return pts

    def _with_index(self, clouds: list[np.ndarray]) -> torch.Tensor:
        idx = np.concatenate([np.full((len(c), 1), i, np.float32) for i, c in enumerate(clouds)])
        pts = np.concatenate([idx, np.concatenate(clouds)], axis=1)
        return torch.from_numpy(pts).to(self.device)

    def _boxes(self, dets: list[Any], ego_sensor_height: float) -> tuple[np.ndarray, np.ndarray]:
        det = dets[0]
        boxes = det.boxes.detach().to("cpu", torch.float64).numpy().reshape(-1, 7).copy()
        scores = det.scores.detach().to("cpu", torch.float64).numpy().reshape(-1)
        boxes[:, 2] -= ego_sensor_height - self.ref_height
        return boxes, scores

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """(C/ratio, H, W) of one agent's wire map (from the model config)."""
        return tuple(int(v) for v in self.model.wire_shape)

    @property
    def feature_stride(self) -> int:
        return int(self.model.stride)

    def feature_spec(self) -> FeatureSpec:
        """What this model's feature messages carry (shape, grid, model id, wire dtype)."""
        return FeatureSpec.from_grid(self.feature_shape, self.cfg.grid, self.feature_stride,
                                     self.model_id, self.wire_dtype)

    def warmup(self, stages: Sequence[str]) -> None:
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
               timings: Timings | None = None, *, own: bool = False) -> np.ndarray:
        """(N, 4) sensor-frame points -> (C/ratio, H, W) float32 (before the wire cast): the
        cells the agent shares, or with ``own`` its whole map (its own detection / ego)."""
        pts = self._with_index([self._shift(points, sensor_height)])
        rows = torch.ones(1, dtype=torch.bool, device=self.device) if own else None
        state = run_stages(self.model.agent_stages(1, rows), pts, timings, self.device)
        return state.wire[0].float().cpu().numpy()

    @torch.inference_mode()
    def encode_both(self, points: np.ndarray, sensor_height: float,
                    timings: Timings | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """One encoder run -> (the map the agent shares, its own whole map, or None when the
        model shares every cell: then the two are the same)."""
        pts = self._with_index([self._shift(points, sensor_height)])
        stages = self.model.agent_stages(1)
        select = [st for st in stages if st.name == "select"]
        state = run_stages(stages[:len(stages) - len(select)], pts, timings, self.device)
        own = state.wire[0].float().cpu().numpy() if select else None
        state = run_stages(select, state, timings, self.device)
        return state.wire[0].float().cpu().numpy(), own

    @torch.inference_mode()
    def fuse_detect(self, maps: list[np.ndarray], T_ego_agent: np.ndarray,
                    ego_sensor_height: float, timings: Timings | None = None, *,
                    agent_types: Sequence[int] | None = None,
                    time_delay: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Wire maps (ego first) + (A, 4, 4) [+ agent types, delays in s] -> boxes in the true
        ego sensor frame, scores. A roadside-unit ego (``agent_types[0] == 1``) keeps boxes on
        its origin; a vehicle ego's footprint drops are counted in ``timings.counts``."""
        dev = self.device
        x = torch.from_numpy(np.stack(maps).astype(np.float32)).to(dev)
        inp = EgoInput(
            x, torch.tensor([len(maps)], dtype=torch.long, device=dev),
            torch.from_numpy(np.asarray(T_ego_agent, np.float32)).to(dev),
            None if agent_types is None else torch.as_tensor(list(agent_types), dtype=torch.long,
                                                             device=dev),
            None if time_delay is None else torch.as_tensor(np.asarray(time_delay, np.float32),
                                                            device=dev))
        stats = None if timings is None else timings.counts
        dets = run_stages(self.model.ego_stages(stats=stats), inp, timings, dev)
        return self._boxes(dets, ego_sensor_height)

    def detect_local(self, points: np.ndarray, sensor_height: float,
                     timings: Timings | None = None, *,
                     agent_type: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Single-agent detection on its own view (late fusion's per-agent detector); a
        roadside unit (``agent_type`` 1) has no footprint of its own to drop."""
        m = wire_roundtrip(self.encode(points, sensor_height, timings, own=True),
                           self.wire_dtype)
        return self.fuse_detect([m], np.eye(4)[None], sensor_height, timings,
                                agent_types=[int(agent_type)])

    @torch.inference_mode()
    def detect_early(self, points_ego: np.ndarray, ego_sensor_height: float,
                     timings: Timings | None = None, *,
                     ego_vehicle: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) points of all agents in the true ego sensor frame -> boxes, scores
        (``ego_vehicle`` False: a roadside-unit ego, no footprint filter)."""
        pts = self._with_index([self._shift(points_ego, ego_sensor_height)])
        stages = self.model.early_stages(ego_vehicle=[bool(ego_vehicle)],
                                         stats=None if timings is None else timings.counts)
        dets = run_stages(stages, (pts, 1), timings, self.device)
        return self._boxes(dets, ego_sensor_height)
