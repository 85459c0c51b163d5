"""The model's run-time stages and the one executor that runs them (optionally timed).

A model declares ordered named stages (``V2XAHD.agent_stages`` / ``ego_stages`` /
``early_stages``); each stage maps the previous stage's typed output to its own.
:func:`run_stages` walks them, timing each one (CUDA synchronized around a stage only when
timings are asked for, so the untimed path pays nothing). ``runtime/model_runner.py`` and the
offline strategies run the model only through here, so live, offline and profiling all execute
exactly the same steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch import Tensor

__all__ = ["AgentState", "EgoInput", "Stage", "Timings", "Warped", "run_stages"]


class Stage(NamedTuple):
    name: str
    fn: Callable[[Any], Any]


@dataclass
class Timings:
    """Wall-clock milliseconds per stage name (summed over repeated calls in one record); with
    ``cpu=True`` also the process CPU time (all torch threads) under ``<stage>/cpu``, which is
    robust on a shared, loaded host. ``counts``: post-processing drops by reason (e.g.
    ``on_ego_footprint``), for the node's diagnostics."""

    ms: dict[str, float] = field(default_factory=dict)
    cpu: bool = False
    counts: dict[str, int] = field(default_factory=dict)

    def add(self, key: str, ms: float) -> None:
        self.ms[key] = self.ms.get(key, 0.0) + ms


@dataclass
class AgentState:
    """Agent side after ``compress`` (and ``select``): what goes on the wire."""

    feature: Tensor                 # (n, C, H, W) encoder output (never leaves the agent)
    wire: Tensor                    # (n, C/ratio, H, W) float32, before the wire dtype cast
    shared: Tensor | None = None    # (n, 1, H, W) bool cells shared (agent_select), None = all


@dataclass
class EgoInput:
    """Ego side input: the wire maps of every agent (ego first per sample) and their context."""

    wire: Tensor                    # (sum A, C/ratio, H, W)
    record_len: Tensor              # (B,)
    T_ego_agent: Tensor             # (sum A, 4, 4)
    agent_types: Tensor | None = None   # (sum A,) int64; None = vehicles
    time_delay: Tensor | None = None    # (sum A,) float32 s; None = 0
    # (B,) each ego's own vehicle box (1, 7) as recorded (offline), for the post-processing's
    # footprint filter; None (or a None item) = the configured footprint
    ego_footprints: Sequence[Any] | None = None

    def ego_vehicle(self) -> list[bool] | None:
        """Per sample: is the ego (first agent) a vehicle? Roadside units (type 1) have no
        footprint to drop; None when the agent types are unknown (all vehicles)."""
        if self.agent_types is None:
            return None
        start = torch.cumsum(self.record_len, 0) - self.record_len
        return (self.agent_types.to(start.device)[start] != 1).tolist()


@dataclass
class Warped:
    """Output of ``warp``: padded per-sample agents and the validity mask."""

    x: Tensor                       # (B, L, C, H, W)
    mask: Tensor                    # (B, L, H, W) bool


def _sync(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def run_stages(stages: Sequence[Stage], x: Any, timings: Timings | None = None,
               device: torch.device | None = None,
               trace: list[tuple[str, Any]] | None = None) -> Any:
    """Run ``stages`` in order on ``x``; with ``timings`` each stage's milliseconds are added
    under its name; with ``trace`` every (stage name, output) is appended."""
    for st in stages:
        if timings is not None:
            _sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            x = st.fn(x)
            _sync(device)
            timings.add(st.name, (time.perf_counter() - t0) * 1e3)
            if timings.cpu:
                timings.add(st.name + "/cpu", (time.process_time() - c0) * 1e3)
        else:
            x = st.fn(x)
        if trace is not None:
            trace.append((st.name, x))
    return x
