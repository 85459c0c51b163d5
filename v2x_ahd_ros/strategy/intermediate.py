"""Intermediate fusion (the paper's): every agent shares its compressed BEV feature; the ego
decompresses, warps, fuses (the model's fusion method) and detects."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .base import (
    AgentSweep,
    Contribution,
    Payload,
    Shared,
    Strategy,
    recorded_footprints,
    register_strategy,
    time_delays,
)


def wire_cast(model: Any, wire: Any) -> Any:
    """The wire dtype round trip a feature message applies (torch), so offline numbers equal
    what the live ego decodes from the messages."""
    from v2x_ahd_ros.model.compression import wire_dtype

    return wire.to(wire_dtype(model.cfg.compression)).float()


def encode_batch(model: Any, points: Any, n_agents: int, own: Any = None) -> Any:
    """Agent stages of ``n_agents`` agents at once + the wire cast: what the ego receives.
    ``own`` ((n_agents,) bool; None = none): rows used by their own agent (the egos, a
    single-agent detection), whole even where the fusion method selects the shared cells."""
    from v2x_ahd_ros.model.stages import run_stages

    return wire_cast(model, run_stages(model.agent_stages(n_agents, own), points).wire)


def all_own(n: int, device: Any) -> Any:
    """(n,) True: every row is its own agent's map (late fusion's and no fusion's detections)."""
    import torch

    return torch.ones(n, dtype=torch.bool, device=device)


def fuse_batch(model: Any, wire: Any, record_len: Any, T_ego_agent: Any,
               agent_types: Any = None, time_delay: Any = None,
               footprints: Any = None) -> list[Any]:
    """Ego stages on received wire maps; ``time_delay`` ((sum A,) s, None = 0) as the live ego
    computes it from the stamps; ``footprints``: each ego's recorded box (``recorded_footprints``)
    for the footprint filter, None = the configured one."""
    from v2x_ahd_ros.model.stages import EgoInput, run_stages

    return run_stages(model.ego_stages(), EgoInput(wire, record_len, T_ego_agent, agent_types,
                                                  time_delay, footprints))


OWN_SUFFIX = "feature_own"     # an agent's whole map for its own ego (selective methods)


def feature_fields(fmap: np.ndarray, sweep: AgentSweep, spec: Any) -> dict[str, Any]:
    """CooperativeFeature fields of one map of ``sweep``, in its smallest encoding: a fusion
    method that selects the shared cells (agent_select) zeroes the others (sparse cells win),
    ReLU maps have many zero values (value bitmask wins), else dense. All decode
    bit-identically."""
    from v2x_ahd_ros.features import ENCODING_AUTO, encode_feature

    return encode_feature(
        fmap, spec, agent_id=sweep.agent_id, agent_type=sweep.agent_type,
        stamp_ns=sweep.stamp_ns, frame_id=sweep.frame_id, T_map_sensor=sweep.T_map_sensor,
        sensor_height=sweep.sensor_height, sequence=sweep.sequence,
        world_frame_id=sweep.world_frame_id, encoding=ENCODING_AUTO)


@register_strategy
class IntermediateStrategy(Strategy):
    name = "intermediate"
    payload = Payload("feature", "v2x_ahd_msgs/msg/CooperativeFeature", "feature", False)
    agent_warmup = ("encode",)
    ego_warmup = ("fuse",)

    def own_topic(self, agent: str, model: Any) -> str | None:
        # A method that selects the shared cells: the ego reads its own whole map from here.
        return f"/{agent}/{OWN_SUFFIX}" if getattr(model, "shares_selectively", False) else None

    def share(self, runner: Any, sweep: AgentSweep, spec: Any, timings: Any = None) -> Shared:
        fmap, own = runner.encode_both(sweep.points, sweep.sensor_height, timings)
        return Shared(feature=feature_fields(fmap, sweep, spec),
                      own_feature=None if own is None else feature_fields(own, sweep, spec))

    def combine(self, runner: Any, cfg: Any, group: Sequence[Contribution], T_ego: np.ndarray,
                ego_sensor_height: float, timings: Any = None) -> tuple[np.ndarray, np.ndarray]:
        # The ego's feature carries its own sensor height: that is the frame's normalization.
        return runner.fuse_detect([c.payload for c in group], T_ego, group[0].sensor_height,
                                  timings, agent_types=[c.agent_type for c in group],
                                  time_delay=time_delays(group))

    def detect_batch(self, model: Any, batch: Any) -> list[Any]:
        rl = batch.record_len.to(model.anchors.device)
        wire = encode_batch(model, batch.points, int(rl.sum()), model.ego_rows(rl))
        delay = getattr(batch, "time_delay", None)     # set by simulated / evaluated latency
        return fuse_batch(model, wire, rl, batch.T_ego_agent, getattr(batch, "agent_types", None),
                          None if delay is None else delay.to(rl.device),
                          recorded_footprints(batch))
