"""Bag output of the generator: the project's ScenarioWriter (v2x_ahd_ros.bag.writer)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from v2x_ahd_ros.bag.layout import AgentInfo

__all__ = ["open_writer"]


def open_writer(path: str | Path, agents: list[AgentInfo], quantize_m: float | None = None
                ) -> Any:
    """A ScenarioWriter context manager for ``path`` (a rosbag2 directory that must not exist);
    ``quantize_m``: see ScenarioWriter."""
    from v2x_ahd_ros.bag.writer import ScenarioWriter

    return ScenarioWriter(Path(path), agents, quantize_m=quantize_m)
