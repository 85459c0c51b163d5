"""Fusion registry: name -> module class. ``build_fusion`` is the only way the detector gets one.

Add a method: one file here with ``@register_fusion("name")`` on a ``FusionBase`` subclass
(constructor ``(in_channels, cfg: FusionConfig)``), imported at the bottom of this file.
"""

from __future__ import annotations

from collections.abc import Callable

from ...config import ConfigError, FusionConfig
from .base import FusionBase, FusionModule, agent_slots, regroup, ungroup

_REGISTRY: dict[str, type[FusionBase]] = {}


def register_fusion(name: str) -> Callable[[type[FusionBase]], type[FusionBase]]:
    def deco(cls: type[FusionBase]) -> type[FusionBase]:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"fusion method {name!r} is registered twice")
        _REGISTRY[name] = cls
        return cls
    return deco


def available_fusions() -> list[str]:
    return sorted(_REGISTRY)


def build_fusion(cfg: FusionConfig, in_channels: int) -> FusionBase:
    """Instantiate ``cfg.method``; an unknown name raises ConfigError listing the valid ones."""
    try:
        cls = _REGISTRY[cfg.method]
    except KeyError:
        raise ConfigError(
            f"fusion.method: unknown fusion method {cfg.method!r} "
            f"(valid: {', '.join(available_fusions())})"
        ) from None
    return cls(in_channels, cfg)


from . import max as _max  # noqa: E402,F401  (registers "max")
from . import msa as _msa  # noqa: E402,F401  (registers "msa")

__all__ = ["FusionBase", "FusionModule", "agent_slots", "available_fusions", "build_fusion",
           "regroup", "register_fusion", "ungroup"]
