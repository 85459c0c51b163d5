"""Fusion registry: name -> (module class, its config dataclass). ``build_fusion`` is the only
way the detector gets a fusion module, and ``config.py`` reads the config classes from here.

Add a method: one file ``<name>.py`` in this package with
``@register_fusion("name", config=NameConfig)`` on a ``FusionBase`` subclass (constructor
``(in_channels, cfg: NameConfig)``; ``NameConfig`` a frozen dataclass whose defaults work),
imported at the bottom of this file. Aliases (``aliases=("fcooper",)``) resolve to the same class.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from ...config import ConfigError, FusionConfig
from .base import (
    FusionBase,
    FusionInput,
    FusionOutput,
    agent_slots,
    fused_map,
    regroup,
    ungroup,
)

_REGISTRY: dict[str, tuple[type[FusionBase], type]] = {}
_ALIASES: dict[str, str] = {}


@dataclasses.dataclass(frozen=True)
class NoParams:
    """Config of a method without settings."""


def register_fusion(name: str, config: type = NoParams, aliases: tuple[str, ...] = ()
                    ) -> Callable[[type[FusionBase]], type[FusionBase]]:
    """Class decorator: register a fusion method under ``name`` with its config dataclass."""
    if not (dataclasses.is_dataclass(config) and isinstance(config, type)):
        raise TypeError(f"register_fusion({name!r}): config must be a dataclass type")
    try:
        config()
    except TypeError as exc:
        raise TypeError(f"register_fusion({name!r}): {config.__name__} needs defaults for every "
                        f"field ({exc})") from None

    def deco(cls: type[FusionBase]) -> type[FusionBase]:
        for n in (name, *aliases):
            known = _REGISTRY.get(n) or (_REGISTRY.get(_ALIASES[n]) if n in _ALIASES else None)
            if known is not None and known[0] is not cls:
                raise ValueError(f"fusion method {n!r} is registered twice")
        _REGISTRY[name] = (cls, config)
        for a in aliases:
            _ALIASES[a] = name
        return cls
    return deco


def available_fusions() -> list[str]:
    """Registered method names, sorted (aliases not repeated: see ``fusion_aliases``)."""
    return sorted(_REGISTRY)


def fusion_aliases() -> dict[str, str]:
    """alias -> registered name (e.g. ``fcooper`` -> ``max``)."""
    return dict(sorted(_ALIASES.items()))


def _entry(name: str) -> tuple[type[FusionBase], type]:
    try:
        return _REGISTRY[_ALIASES.get(name, name)]
    except KeyError:
        aliases = ", ".join(f"{a} = {n}" for a, n in fusion_aliases().items())
        raise ConfigError(
            f"fusion.method: unknown fusion method {name!r} "
            f"(valid: {', '.join(available_fusions())}" + (f"; aliases: {aliases})" if aliases
                                                           else ")")
        ) from None


def fusion_class(name: str) -> type[FusionBase]:
    return _entry(name)[0]


def fusion_config_class(name: str) -> type:
    """The config dataclass of method ``name`` (ConfigError listing the valid names if unknown)."""
    return _entry(name)[1]


def build_fusion(cfg: FusionConfig | Any, in_channels: int) -> FusionBase:
    """Instantiate ``cfg.method`` with ``cfg.params``; an unknown name raises ConfigError."""
    cls, config_cls = _entry(cfg.method)
    params = cfg.params
    if not isinstance(params, config_cls):
        raise ConfigError(f"fusion: params of {cfg.method!r} must be a {config_cls.__name__}, "
                          f"got {type(params).__name__}")
    return cls(in_channels, params)


from . import max as _max  # noqa: E402,F401  (registers "max", alias "fcooper")
from . import msa as _msa  # noqa: E402,F401  (registers "msa")

__all__ = ["FusionBase", "FusionInput", "FusionOutput", "NoParams", "agent_slots",
           "available_fusions", "build_fusion", "fused_map", "fusion_aliases", "fusion_class",
           "fusion_config_class", "regroup", "register_fusion", "ungroup"]
