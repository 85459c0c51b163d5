"""Configuration schema: frozen dataclasses, overridden by YAML files with inheritance.

A YAML file may name a parent with ``base: other.yaml`` (relative to itself); its keys override the
parent's key by key, so a per-method config is a few lines. Unknown keys are rejected with the full
dotted key name, so a typo never silently falls back to a default. Derived values (grid size,
feature size) are properties, never stored.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the dotted key."""


@dataclass(frozen=True)
class GridSpec:
    """The BEV grid shared by every agent (in each agent's own, height-normalized sensor frame)."""

    x_range: tuple[float, float] = (-140.8, 140.8)
    y_range: tuple[float, float] = (-38.4, 38.4)
    z_range: tuple[float, float] = (-3.0, 1.0)
    voxel: tuple[float, float] = (0.4, 0.4)
    ref_sensor_height: float = 1.8

    def __post_init__(self) -> None:
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ConfigError(f"grid.{name}: upper bound {hi} must exceed lower bound {lo}")
        if min(self.voxel) <= 0:
            raise ConfigError(f"grid.voxel: sizes must be positive, got {self.voxel}")
        axes = (("x", self.x_range, self.voxel[0]), ("y", self.y_range, self.voxel[1]))
        for axis, (lo, hi), v in axes:
            n = (hi - lo) / v
            if abs(n - round(n)) > 1e-6:
                raise ConfigError(
                    f"grid.{axis}_range: extent {hi - lo} is not a multiple of voxel {v}"
                )

    @property
    def nx(self) -> int:
        return int(round((self.x_range[1] - self.x_range[0]) / self.voxel[0]))

    @property
    def ny(self) -> int:
        return int(round((self.y_range[1] - self.y_range[0]) / self.voxel[1]))

    @property
    def shape_hw(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    def feature_shape(self, stride: int) -> tuple[int, int]:
        """(H, W) of a BEV map at ``stride`` (cells of the pillar grid per feature cell)."""
        if self.ny % stride or self.nx % stride:
            raise ConfigError(
                f"grid: {self.ny}x{self.nx} cells are not divisible by stride {stride}"
            )
        return (self.ny // stride, self.nx // stride)

    def as_array(self) -> list[float]:
        """[x_min, y_min, z_min, x_max, y_max, z_max] as in the peers' configs."""
        return [self.x_range[0], self.y_range[0], self.z_range[0],
                self.x_range[1], self.y_range[1], self.z_range[1]]


@dataclass(frozen=True)
class PillarConfig:
    max_points_per_pillar: int = 32
    max_pillars: int = 40000
    pfn_channels: int = 64


@dataclass(frozen=True)
class EncoderConfig:
    """Spare Pillar (sparse) or PointPillar (dense) encoder + neck (paper Table 1)."""

    backbone: str = "spare_pillar"            # "spare_pillar" | "point_pillar"
    stage_channels: tuple[int, ...] = (32, 64, 128, 256)   # sparse stages, strides 1/2/4/8
    # SubM layers per stage (after the strided one)
    stage_layers: tuple[int, ...] = (1, 2, 2, 2)
    dense_channels: int = 256                              # dense stage at stride 16
    dense_layers: int = 2
    neck_channels: int = 384                               # output of the neck, at neck_stride
    neck_stride: int = 4
    sparse_backend: str = "auto"                           # "auto" | "torch" | "spconv"


@dataclass(frozen=True)
class CompressionConfig:
    ratio: int = 32
    wire_dtype: str = "float16"


@dataclass(frozen=True)
class FusionConfig:
    method: str = "msa"
    dim: int = 256
    heads: int = 3
    comm_range: float = 70.0
    max_agents: int = 5


@dataclass(frozen=True)
class AnchorConfig:
    size_lwh: tuple[float, float, float] = (3.9, 1.6, 1.56)
    z_center: float = -1.0
    rotations: tuple[float, ...] = (0.0, math.pi / 2)
    pos_iou: float = 0.6
    neg_iou: float = 0.45


@dataclass(frozen=True)
class HeadConfig:
    direction_classifier: bool = True
    score_threshold: float = 0.27
    nms_iou: float = 0.15
    pre_nms_top_k: int = 1000
    max_detections: int = 100
    max_box_extent: float = 6.0


@dataclass(frozen=True)
class LossConfig:
    lambda_det: float = 1.0
    lambda_kd: float = 1.0
    kd_temperature: float = 10.0
    kd_region: str = "all"          # "all" | "occupied" | "foreground"
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    cls_weight: float = 1.0
    reg_weight: float = 2.0
    dir_weight: float = 0.2


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 60
    batch_size: int = 2
    lr: float = 1e-3
    lr_step_epochs: int = 20
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    teacher_mode: str = "joint"     # "joint" | "frozen"
    seed: int = 0
    num_workers: int = 0
    augment_flip: bool = True
    augment_rotation_deg: float = 45.0
    augment_scale: tuple[float, float] = (0.95, 1.05)
    amp: bool = True                # only takes effect on CUDA
    grad_clip: float = 10.0


@dataclass(frozen=True)
class DataConfig:
    comm_range: float = 70.0
    ego_agents: str = "vehicles"    # "vehicles" (every connected vehicle takes a turn) | "first"
    max_agents: int = 5


@dataclass(frozen=True)
class Config:
    name: str = "paper"
    grid: GridSpec = field(default_factory=GridSpec)
    pillars: PillarConfig = field(default_factory=PillarConfig)
    student: EncoderConfig = field(default_factory=EncoderConfig)
    teacher: EncoderConfig = field(
        default_factory=lambda: EncoderConfig(stage_layers=(2, 3, 3, 3), dense_layers=3)
    )
    compression: CompressionConfig = field(default_factory=CompressionConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))


def _to_plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    return value


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    """Convert a YAML value to the annotated field type, naming ``key`` on failure."""
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        return _build(annotation, value, key)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in pairs)
    if origin in (typing.Union, types.UnionType):
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def _build(cls: type, values: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(
            f"unknown config key {where}{unknown[0]} (valid keys here: {', '.join(sorted(names))})"
        )
    default = cls()
    kwargs = {}
    for name in names:
        key = f"{prefix}.{name}" if prefix else name
        if name in values:
            if dataclasses.is_dataclass(hints[name]) and isinstance(values[name], dict):
                merged = _merge(_to_plain(dataclasses.asdict(getattr(default, name))), values[name])
                kwargs[name] = _build(hints[name], merged, key)
            else:
                kwargs[name] = _coerce(values[name], hints[name], key)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        msg = str(exc)
        if prefix and not msg.startswith(prefix):
            msg = f"{prefix}: {msg}"
        raise ConfigError(msg) from None


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: circular 'base:' chain")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    base = data.pop("base", None)
    if base is None:
        return data
    return _merge(_read_yaml(path.parent / base, seen + (path,)), data)


def config_from_dict(values: dict[str, Any]) -> Config:
    """Build a Config from plain values (as stored in a checkpoint), validating every key."""
    return _build(Config, values, "")


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> Config:
    """Load a YAML config (with ``base:`` inheritance) and optional dotted-key overrides."""
    data = _read_yaml(Path(path))
    for dotted, value in (overrides or {}).items():
        node = data
        parts = dotted.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return config_from_dict(data)
