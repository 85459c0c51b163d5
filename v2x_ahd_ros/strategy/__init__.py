"""Cooperation strategies (none, late, early, intermediate) as objects; see ``base.py``.

    strategy = get_strategy("late")      # ValueError listing the valid names if unknown
    strategy.payload.topic("cav_1")      # "/cav_1/detections_local"
"""

from . import early as _early  # noqa: F401  (registers "early")
from . import intermediate as _intermediate  # noqa: F401  (registers "intermediate")
from . import late as _late  # noqa: F401  (registers "late")
from . import none as _none  # noqa: F401  (registers "none")
from .base import (
    AgentSweep,
    Contribution,
    Payload,
    Shared,
    Strategy,
    available_strategies,
    get_strategy,
    register_strategy,
    time_delays,
)

__all__ = ["AgentSweep", "Contribution", "Payload", "Shared", "Strategy",
           "available_strategies", "get_strategy", "register_strategy", "time_delays"]
