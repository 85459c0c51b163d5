"""A cooperation strategy: what an agent shares and how the ego combines it (no rclpy).

One object per strategy owns, for both the live nodes and the offline path:

* its **payload**: the message type and topic suffix an agent publishes (``/<agent>/<suffix>``),
  and whether a ``/<agent>/shared_pose`` of the same stamp goes with it;
* the **agent side**, :meth:`Strategy.share`: one agent's cleaned sweep -> its payload;
* the **ego side**, :meth:`Strategy.combine`: the gathered contributions of one ego sweep ->
  boxes and scores in the true ego sensor frame;
* the **offline** path, :meth:`Strategy.detect_batch`: a collated training-view batch ->
  Detections per sample (height-normalized ego frame, like the samples' GT).

Live and offline run the same model stages through the same executor (``model.stages``), apply
the same wire cast and (late) the same box merge, so they agree by construction. A new strategy
is one file here with ``@register_strategy``, imported in ``strategy/__init__.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

__all__ = ["AgentSweep", "Contribution", "Payload", "Shared", "Strategy",
           "available_strategies", "get_strategy", "recorded_footprints", "register_strategy",
           "time_delays"]

NS = 1_000_000_000


@dataclass(frozen=True)
class Payload:
    """What an agent publishes under a strategy."""

    kind: str               # "feature" | "detections" | "points": how the message is built/read
    msg_type: str           # ROS type name, e.g. "v2x_ahd_msgs/msg/CooperativeFeature"
    topic_suffix: str       # published on /<agent>/<topic_suffix>
    with_pose: bool         # a /<agent>/shared_pose (PoseStamped) of the same stamp goes with it

    def topic(self, agent: str) -> str:
        return f"/{agent}/{self.topic_suffix}"


@dataclass
class AgentSweep:
    """One agent's cleaned sweep with its matched pose (the input of ``share``)."""

    agent_id: str
    agent_type: int
    stamp_ns: int
    points: np.ndarray              # (N, 4) float32, sensor frame
    T_map_sensor: np.ndarray        # (4, 4)
    sensor_height: float
    frame_id: str
    world_frame_id: str = "map"
    sequence: int = 0


@dataclass
class Shared:
    """An agent's payload content for one sweep (exactly one of the fields is set)."""

    feature: dict[str, Any] | None = None   # CooperativeFeature fields (features.encode_feature)
    boxes: np.ndarray | None = None         # (K, 7) sensor frame
    scores: np.ndarray | None = None        # (K,)
    points: np.ndarray | None = None        # (N, 4) sensor frame
    # The agent's own whole map (fields like ``feature``) when ``feature`` holds only the cells
    # it shares with others: sent on ``Strategy.own_topic`` for its own ego's fusion node.
    own_feature: dict[str, Any] | None = None


@dataclass
class Contribution:
    """What one agent contributed to one ego frame (decoded on the ego side)."""

    agent_id: str
    stamp_ns: int
    T_map_sensor: np.ndarray
    payload: Any                        # np (C,H,W) | (boxes, scores) | (N,4) points
    nbytes: int = 0
    sensor_height: float = 1.8
    arrived_ns: int = 0
    agent_type: int = 0


def time_delays(group: Sequence[Contribution]) -> np.ndarray:
    """Seconds between the ego's stamp (group[0]) and each contribution's (0 for the ego)."""
    ego = group[0].stamp_ns
    return np.array([(ego - c.stamp_ns) / NS for c in group], np.float32)


def recorded_footprints(batch: Any) -> list[np.ndarray | None] | None:
    """Per sample of an offline batch, the ego's own vehicle box (1, 7) as recorded (None
    where unknown), for the footprint filter: the configured footprint is one car's size, the
    recorded box is this ego's. None when the batch carries none (live, or a user's bag)."""
    boxes = getattr(batch, "ego_boxes", None)
    if not boxes:
        return None
    out = [b.detach().cpu().double().numpy().reshape(-1, 7)[:1] if b.numel() else None
           for b in boxes]
    return out if any(b is not None for b in out) else None


class Strategy:
    """Base class; see the module docstring. Subclasses set the class attributes."""

    name: ClassVar[str]
    payload: ClassVar[Payload]
    agent_needs_model: ClassVar[bool] = True    # the encoder node loads the checkpoint
    ego_needs_model: ClassVar[bool] = True      # the ego runs the model (late: config only)
    needs_teacher: ClassVar[bool] = False       # the ego runs the early-fusion teacher
    ego_only: ClassVar[bool] = False            # the ego hears nobody (other agents ignored)
    agent_warmup: ClassVar[tuple[str, ...]] = ()   # ModelRunner.warmup stages, agent side
    ego_warmup: ClassVar[tuple[str, ...]] = ()     # ... and ego side

    # -- live ----------------------------------------------------------------------------------
    def own_topic(self, agent: str, model: Any) -> str | None:
        """Topic of ``agent``'s own whole payload, which its own ego's fusion node reads
        instead of ``payload.topic(agent)``; None: the one payload serves every receiver."""
        return None

    def share(self, runner: Any, sweep: AgentSweep, spec: Any, timings: Any = None) -> Shared:
        """Agent side: one sweep -> payload (may raise features.FeatureError)."""
        raise NotImplementedError

    def combine(self, runner: Any, cfg: Any, group: Sequence[Contribution], T_ego: np.ndarray,
                ego_sensor_height: float, timings: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Ego side: contributions (ego first) + their ``T_ego_agent`` (A, 4, 4) -> boxes (K, 7)
        in the true ego sensor frame, scores (K,)."""
        raise NotImplementedError

    # -- offline -------------------------------------------------------------------------------
    def detect_batch(self, model: Any, batch: Any) -> list[Any]:
        """A collated CoopBatch -> Detections per sample (height-normalized ego frame)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<strategy {self.name}>"


_REGISTRY: dict[str, type[Strategy]] = {}


def register_strategy(cls: type[Strategy]) -> type[Strategy]:
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"cooperation strategy {cls.name!r} is registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def available_strategies() -> list[str]:
    return sorted(_REGISTRY)


def get_strategy(name: str | Strategy) -> Strategy:
    """The strategy object of ``name``; an unknown name raises ValueError listing the valid."""
    if isinstance(name, Strategy):
        return name
    try:
        return _REGISTRY[name]()
    except (KeyError, TypeError):
        raise ValueError(f"unknown cooperation strategy (mode) {name!r}; valid: "
                         f"{', '.join(available_strategies())}") from None


