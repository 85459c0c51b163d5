"""Configuration schema: frozen dataclasses, overridden by YAML files with inheritance.

A YAML file may name a parent with ``base: other.yaml`` (relative to itself); its keys override the
parent's key by key, so a per-method config is a few lines. Unknown keys are rejected with the full
dotted key name, so a typo never silently falls back to a default. Derived values (grid size,
feature size) are properties, never stored.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
import warnings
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

    def __post_init__(self) -> None:
        _positive(self, ("max_points_per_pillar", "max_pillars", "pfn_channels"))


@dataclass(frozen=True)
class EncoderConfig:
    """Spare Pillar (sparse) or PointPillar (dense) encoder + neck (paper Table 1)."""

    backbone: str = "spare_pillar"            # "spare_pillar" | "point_pillar"
    stage_channels: tuple[int, ...] = (32, 64, 128, 256)   # sparse stages, strides 1/2/4/8
    # SubM layers per stage (after the strided one); Table 1 student: 2/1/1/1
    stage_layers: tuple[int, ...] = (2, 1, 1, 1)
    dense_channels: int = 256                              # dense stage at stride 16
    dense_layers: int = 2
    neck_channels: int = 384                               # output of the neck, at neck_stride
    neck_stride: int = 4
    sparse_backend: str = "auto"                           # "auto" | "torch" | "spconv"

    def __post_init__(self) -> None:
        _choice(self, "backbone", ("spare_pillar", "point_pillar"))
        _choice(self, "sparse_backend", ("auto", "torch", "spconv"))
        _positive(self, ("dense_channels", "neck_channels", "neck_stride"))
        if not self.stage_channels or min(self.stage_channels) <= 0:
            raise ConfigError(
                f"stage_channels: need positive channel counts, got {self.stage_channels}")
        if len(self.stage_layers) != len(self.stage_channels) or min(self.stage_layers) < 0:
            raise ConfigError(
                f"stage_layers: need one non-negative count per stage "
                f"({len(self.stage_channels)}), got {self.stage_layers}"
            )
        if self.dense_layers < 0:
            raise ConfigError(f"dense_layers: must be >= 0, got {self.dense_layers}")


@dataclass(frozen=True)
class CompressionConfig:
    """1x1 conv C -> C/ratio before the wire and 1x1 conv back after it (paper eq. 2-4)."""

    ratio: int = 32
    wire_dtype: str = "float16"     # what the feature message carries; the model itself is fp32

    def __post_init__(self) -> None:
        _positive(self, ("ratio",))
        _choice(self, "wire_dtype", ("float16", "float32"))


# Keys that FusionConfig once had and nothing read (the live ones are DataConfig's and the fusion
# node's): dropped with a warning, so checkpoints that stored them keep loading.
_DEAD_FUSION_KEYS = ("comm_range", "max_agents")


def _fusion_config_class(method: str) -> type:
    # The registry lives with the torch modules; import it only when a fusion config is built.
    from .model.fusion import fusion_config_class

    return fusion_config_class(method)


@dataclass(frozen=True)
class FusionConfig:
    """Fusion module: a registry name (model/fusion) + ``params``, an instance of that method's
    own frozen config dataclass (its defaults when None). In YAML the section stays flat:
    ``method`` plus the method's fields (``fusion: {method: msa, dim: 256, heads: 3}``).
    The method's fields also read as attributes (``cfg.fusion.dim`` = ``cfg.fusion.params.dim``).
    """

    method: str = "msa"
    params: Any = None

    def __post_init__(self) -> None:
        if not self.method or not isinstance(self.method, str):
            raise ConfigError("method: must name a registered fusion method")
        cls = _fusion_config_class(self.method)
        if self.params is None:
            object.__setattr__(self, "params", cls())
        elif not isinstance(self.params, cls):
            raise ConfigError(f"params: fusion method {self.method!r} takes a {cls.__name__}, "
                              f"got {type(self.params).__name__}")

    def __getattr__(self, name: str) -> Any:
        # Only reached for names that are not fields: read the method's own settings.
        if name.startswith("__") or name == "params":
            raise AttributeError(name)
        try:
            return getattr(self.__dict__["params"], name)
        except (KeyError, AttributeError):
            raise AttributeError(f"fusion method {self.method!r} has no setting {name!r}") from None

    @classmethod
    def of(cls, method: str = "msa", **fields: Any) -> FusionConfig:
        """``FusionConfig.of("msa", dim=16, heads=3)``: checked like the YAML section."""
        return cls.from_flat({"method": method, **fields})

    @classmethod
    def from_flat(cls, values: dict[str, Any], prefix: str = "fusion") -> FusionConfig:
        """The flat YAML/checkpoint section -> FusionConfig; unknown keys name the method and its
        valid keys; dead keys (``comm_range``, ``max_agents``) are dropped with a warning."""
        if not isinstance(values, dict):
            raise ConfigError(f"{prefix}: expected a mapping, got {type(values).__name__}")
        values = dict(values)
        method = values.pop("method", cls.method)
        if not isinstance(method, str) or not method:
            raise ConfigError(f"{prefix}.method: must name a registered fusion method")
        dead = [k for k in _DEAD_FUSION_KEYS if values.pop(k, None) is not None]
        if dead:
            keys = ", ".join(f"{prefix}.{k}" for k in dead)
            warnings.warn(f"{keys}: no longer fusion settings, ignored (the live ones are "
                          f"data.comm_range / data.max_agents and the fusion node's parameters)",
                          stacklevel=3)
        try:
            params_cls = _fusion_config_class(method)
        except ConfigError as exc:
            raise ConfigError(str(exc).replace("fusion.", f"{prefix}.", 1)) from None
        names = sorted(f.name for f in dataclasses.fields(params_cls))
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ConfigError(
                f"unknown config key {prefix}.{unknown[0]} for fusion method {method!r} "
                f"(valid keys here: {', '.join(['method', *names])})")
        return cls(method, _build(params_cls, values, prefix))

    def to_flat(self) -> dict[str, Any]:
        return {"method": self.method, **_to_plain(dataclasses.asdict(self.params))}


ANCHOR_MATCHING = ("enclosing", "rotated")
DIR_TARGETS = ("global", "anchor")


@dataclass(frozen=True)
class AnchorConfig:
    """Anchors per feature cell: every size x every rotation (size-major, see model/anchors.py).

    ``size_lwh`` / ``z_center`` is the first size (car/van); ``extra_sizes`` adds more, each
    (l, w, h, z_center), e.g. a truck/bus anchor. The default (no extra size) is the old
    single-size layout, so old stored configs build the same head.
    """

    size_lwh: tuple[float, float, float] = (3.9, 1.6, 1.56)
    z_center: float = -1.0
    rotations: tuple[float, ...] = (0.0, math.pi / 2)
    pos_iou: float = 0.6
    neg_iou: float = 0.45
    extra_sizes: tuple[tuple[float, float, float, float], ...] = ()
    # How anchors and GT are compared for assignment (model/targets.py): "enclosing" (the peers'
    # axis-aligned boxes around each rotated footprint) or "rotated" (exact rotated BEV IoU).
    # With anchors at 45 and 135 degrees, "enclosing" cannot tell the two apart: both enclose
    # the same square, so every diagonal vehicle is positive on both.
    matching: str = "enclosing"

    def __post_init__(self) -> None:
        if len(self.size_lwh) != 3 or min(self.size_lwh) <= 0:
            raise ConfigError(f"size_lwh: need three positive sizes, got {self.size_lwh}")
        for i, size in enumerate(self.extra_sizes):
            if len(size) != 4 or min(size[:3]) <= 0:
                raise ConfigError(
                    f"extra_sizes[{i}]: need (l, w, h, z_center) with positive sizes, got {size}")
        if not self.rotations:
            raise ConfigError("rotations: need at least one anchor rotation")
        if self.matching not in ANCHOR_MATCHING:
            raise ConfigError(f"matching: must be one of {ANCHOR_MATCHING}, got {self.matching!r}")
        if not 0.0 <= self.neg_iou <= self.pos_iou <= 1.0:
            raise ConfigError(
                f"pos_iou: need 0 <= neg_iou ({self.neg_iou}) <= pos_iou ({self.pos_iou}) <= 1"
            )

    @property
    def sizes(self) -> tuple[tuple[float, float, float, float], ...]:
        """Every anchor size as (l, w, h, z_center), the first one from size_lwh/z_center."""
        first = (*(float(v) for v in self.size_lwh), float(self.z_center))
        return (first, *(tuple(float(v) for v in s) for s in self.extra_sizes))

    @property
    def num_anchors(self) -> int:
        """Anchors per feature cell."""
        return len(self.sizes) * len(self.rotations)


@dataclass(frozen=True)
class HeadConfig:
    direction_classifier: bool = True
    score_threshold: float = 0.27
    nms_iou: float = 0.15
    pre_nms_top_k: int = 1000
    max_detections: int = 100
    max_box_extent: float = 6.0
    dir_offset: float = math.pi / 4   # direction bins are [off, off+pi) and [off+pi, off+2pi)
    # What the direction bin says (model/targets.py): "global" (the peers': which half turn,
    # from ``dir_offset``, the yaw lies in) or "anchor" (whether the vehicle faces along its
    # anchor's heading or against it: no bin boundary inside any anchor's matches, which
    # "global" has at the 45-degree anchor with dir_offset pi/4).
    dir_target: str = "global"
    # The ego vehicle's own footprint (l, w) in its sensor frame, centred at ``ego_footprint_xy``
    # (box centre relative to the sensor, x forward): a vehicle ego's detection that covers it
    # by more than ``ego_overlap`` of the smaller box is dropped (model/ego_footprint.py).
    # (0, 0) = off, the old behaviour.
    ego_footprint_lw: tuple[float, float] = (0.0, 0.0)
    ego_footprint_xy: tuple[float, float] = (0.0, 0.0)
    ego_overlap: float = 0.2

    def __post_init__(self) -> None:
        if self.dir_target not in DIR_TARGETS:
            raise ConfigError(f"dir_target: must be one of {DIR_TARGETS}, got {self.dir_target!r}")
        if not 0.0 <= self.score_threshold < 1.0:
            raise ConfigError(f"score_threshold: must lie in [0, 1), got {self.score_threshold}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ConfigError(f"nms_iou: must lie in (0, 1], got {self.nms_iou}")
        _positive(self, ("pre_nms_top_k", "max_detections", "max_box_extent"))
        if min(self.ego_footprint_lw) < 0:
            raise ConfigError(
                f"ego_footprint_lw: sizes must be >= 0 (0 = off), got {self.ego_footprint_lw}")
        if not 0.0 < self.ego_overlap <= 1.0:
            raise ConfigError(f"ego_overlap: must lie in (0, 1], got {self.ego_overlap}")

    @property
    def ego_footprint_on(self) -> bool:
        return min(self.ego_footprint_lw) > 0


@dataclass(frozen=True)
class LossConfig:
    lambda_det: float = 1.0
    lambda_kd: float = 1.0
    kd_temperature: float = 10.0
    kd_region: str = "all"          # "all" | "occupied" (teacher input has points) | "foreground"
    kd_detach_teacher: bool = True  # KD moves the student towards the teacher, not the reverse
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    cls_weight: float = 1.0
    reg_weight: float = 2.0
    dir_weight: float = 0.2

    def __post_init__(self) -> None:
        _choice(self, "kd_region", ("all", "occupied", "foreground"))
        _positive(self, ("kd_temperature", "smooth_l1_beta"))
        for name in ("lambda_det", "lambda_kd", "focal_alpha", "focal_gamma",
                     "cls_weight", "reg_weight", "dir_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 60
    batch_size: int = 2
    lr: float = 1e-3
    lr_step_epochs: int = 20
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    # "joint": the teacher trains with the student; "frozen": loaded from teacher_checkpoint;
    # "off": no teacher is built or run (a method without distillation and not early fusion,
    # whose detector the teacher is: the step then costs the student alone).
    teacher_mode: str = "joint"     # "joint" | "frozen" | "off"
    seed: int = 0
    num_workers: int = 0
    augment_flip: bool = True
    augment_rotation_deg: float = 45.0
    augment_scale: tuple[float, float] = (0.95, 1.05)
    # Label a disk around the ego before rotating and crop to the grid after (train/augment.py):
    # a large rotation then fills the grid with labelled points. False = the old grid-only crop.
    augment_full_scene: bool = False
    # Simulated latency (data/latency.py): each non-ego agent of a training sample comes from a
    # frame drawn uniformly in [low, high] ms earlier (whole frames), with that time delay in
    # the fusion input. (0, 0) = off: every agent from the ego's frame, delay 0.
    latency_ms: tuple[float, float] = (0.0, 0.0)
    amp: bool = True                # only takes effect on CUDA
    grad_clip: float = 10.0         # 0 = off
    teacher_checkpoint: str = ""    # teacher_mode "frozen": checkpoint whose teacher weights load
    # Warm start (model/checkpoint.py warm_start): before the first step, every weight takes
    # the value of the same name and shape in the first of these checkpoints that has one;
    # the rest (e.g. a fusion module the sources lack) keeps its initialization. A resumed run
    # loads its own weights instead. () = train from scratch.
    init_from: tuple[str, ...] = ()
    val_every: int = 1              # epochs between validations (the last epoch always validates)
    val_max_samples: int = 0        # 0 = the whole validation split
    # GT protocol of the validation AP (eval/evaluator.py PROTOCOLS): "opencood" = the peers'
    # range and filters (the old validation), "v2" = every vehicle class, pedestrians don't care
    val_protocol: str = "opencood"
    log_every: int = 10             # iterations between TensorBoard scalars

    def __post_init__(self) -> None:
        _positive(self, ("epochs", "batch_size", "lr", "lr_step_epochs", "val_every", "log_every"))
        _choice(self, "teacher_mode", ("joint", "frozen", "off"))
        _choice(self, "val_protocol", ("opencood", "v2"))
        if not 0.0 < self.lr_gamma <= 1.0:
            raise ConfigError(f"lr_gamma: must lie in (0, 1], got {self.lr_gamma}")
        if self.augment_rotation_deg < 0 or self.augment_rotation_deg > 180:
            raise ConfigError(
                f"augment_rotation_deg: must lie in [0, 180], got {self.augment_rotation_deg}")
        lo, hi = self.augment_scale
        if not 0 < lo <= hi:
            raise ConfigError(f"augment_scale: need 0 < low <= high, got {self.augment_scale}")
        lo, hi = self.latency_ms
        if not 0 <= lo <= hi:
            raise ConfigError(f"latency_ms: need 0 <= low <= high, got {self.latency_ms}")
        for name in ("weight_decay", "grad_clip", "num_workers", "val_max_samples"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class DataConfig:
    comm_range: float = 70.0
    # "vehicles": every connected vehicle takes a turn as the ego; "all": every agent, roadside
    # units included; "first": the first vehicle of the agent list.
    ego_agents: str = "vehicles"
    max_agents: int = 5
    # False: a vehicle ego's own vehicle (the GT box holding its sensor) is not in its GT
    # (data/view.py). True is the old GT, with which the shipped checkpoint was trained.
    keep_ego_box: bool = True

    def __post_init__(self) -> None:
        _positive(self, ("comm_range", "max_agents"))
        _choice(self, "ego_agents", ("vehicles", "all", "first"))


@dataclass(frozen=True)
class Config:
    name: str = "paper"
    grid: GridSpec = field(default_factory=GridSpec)
    pillars: PillarConfig = field(default_factory=PillarConfig)
    student: EncoderConfig = field(default_factory=EncoderConfig)
    # Table 1 teacher: 2/2/2/2 SubM layers after each strided conv, 3 dense layers at stride 16.
    teacher: EncoderConfig = field(
        default_factory=lambda: EncoderConfig(stage_layers=(2, 2, 2, 2), dense_layers=3)
    )
    compression: CompressionConfig = field(default_factory=CompressionConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def __post_init__(self) -> None:
        # Cross-section checks: the message names the dotted key to change.
        s, t = self.student, self.teacher
        if t.neck_channels != s.neck_channels:
            raise ConfigError(
                f"teacher.neck_channels: {t.neck_channels} must equal student.neck_channels "
                f"{s.neck_channels} (distillation compares the two neck features channel-wise)"
            )
        if t.neck_stride != s.neck_stride:
            raise ConfigError(
                f"teacher.neck_stride: {t.neck_stride} must equal student.neck_stride "
                f"{s.neck_stride}"
            )
        if s.neck_channels % self.compression.ratio:
            raise ConfigError(
                f"compression.ratio: {self.compression.ratio} does not divide "
                f"student.neck_channels {s.neck_channels}"
            )
        try:
            self.grid.feature_shape(s.neck_stride)
        except ConfigError as exc:
            raise ConfigError(f"student.neck_stride: {exc}") from None
        if self.train.teacher_mode == "frozen" and not self.train.teacher_checkpoint:
            raise ConfigError(
                "train.teacher_checkpoint: teacher_mode 'frozen' needs a checkpoint path")
        if self.train.teacher_mode == "off" and self.loss.lambda_kd > 0:
            raise ConfigError(
                f"train.teacher_mode: 'off' builds no teacher, but loss.lambda_kd is "
                f"{self.loss.lambda_kd:g} (distillation needs it): use 'joint' or lambda_kd 0")

    @property
    def feature_hw(self) -> tuple[int, int]:
        """(H, W) of the neck / fusion / head maps."""
        return self.grid.feature_shape(self.student.neck_stride)

    def to_dict(self) -> dict[str, Any]:
        out = _to_plain(dataclasses.asdict(self))
        out["fusion"] = self.fusion.to_flat()      # flat, as in the YAML
        return out


def _positive(obj: Any, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not value > 0:
            raise ConfigError(f"{name}: must be positive, got {value!r}")


def _choice(obj: Any, name: str, valid: tuple[str, ...]) -> None:
    value = getattr(obj, name)
    if value not in valid:
        raise ConfigError(f"{name}: {value!r} is not one of {', '.join(valid)}")


def _to_plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    return value


_YAML11_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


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
        if isinstance(value, str) and _YAML11_FLOAT.fullmatch(value.strip()):
            # YAML 1.1 reads an exponent without a dot (3e-4, 1e3) as a string.
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            # YAML 1.1 reads unquoted off/on/no/yes as booleans (train.teacher_mode: off).
            hint = ' (an unquoted off/on/no/yes is a boolean in YAML: quote it, "off")' \
                if isinstance(value, bool) else ""
            raise ConfigError(f"{key}: expected a string, got {value!r}{hint}")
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
            if hints[name] is FusionConfig:
                kwargs[name] = FusionConfig.from_flat(values[name], key)
            elif dataclasses.is_dataclass(hints[name]) and isinstance(values[name], dict):
                merged = _merge(_to_plain(dataclasses.asdict(getattr(default, name))), values[name])
                kwargs[name] = _build(hints[name], merged, key)
            else:
                kwargs[name] = _coerce(values[name], hints[name], key)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        msg = str(exc)
        if prefix and not msg.startswith(prefix):
            msg = f"{prefix}.{msg}"  # section checks name their field: "fusion.heads: ..."
        raise ConfigError(msg) from None


def _schema_default(path: tuple[str, ...]) -> Any:
    """The schema's default at a dotted path (None where there is none)."""
    obj: Any = Config()
    for part in path:
        obj = getattr(obj, part, None)
    return obj


def _switches_method(section: dict[str, Any], method: Any, path: tuple[str, ...]) -> bool:
    """True when ``method`` names another method than ``section`` (or the schema default)."""
    return method != section.get("method", _schema_default((*path, "method")))


def _merge(base: dict[str, Any], override: dict[str, Any],
           path: tuple[str, ...] = ()) -> dict[str, Any]:
    out = dict(base)
    for k, v in override.items():
        if (isinstance(v, dict) and isinstance(out.get(k), dict) and "method" in v
                and _switches_method(out[k], v["method"], (*path, k))):
            out[k] = v      # another method: the base's settings belong to the old one
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v, (*path, k))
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


def parse_set(items: list[str]) -> dict[str, Any]:
    """``--set dotted.key=value`` items (the CLIs' config overrides); values read as YAML."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> Config:
    """Load a YAML config (with ``base:`` inheritance) and optional dotted-key overrides."""
    data = _read_yaml(Path(path))
    for dotted, value in (overrides or {}).items():
        node = data
        parts = dotted.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        if parts[-1] == "method" and _switches_method(node, value, tuple(parts[:-1])):
            node.clear()    # another method: the old method's settings do not apply
        node[parts[-1]] = value
    return config_from_dict(data)
