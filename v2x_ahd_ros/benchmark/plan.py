"""What the benchmark runs: every training run (config + overrides) and every evaluation.

A *training run* is one ``v2x-ahd-train`` call (one checkpoint); an *evaluation* reads one
checkpoint with one cooperation strategy under one condition (clean, pose noise, latency).
Several evaluations share a training run: late fusion uses the single-agent detector of ``none``.

Warm start: with 24 runs in 8 hours of a 2-core CPU, a run from scratch gets about half an
epoch (1,373 iterations of batch 2: the single-agent detector then scored AP@0.5 0.055 on the
test split). So the single-agent detector of each backbone and the early-fusion detector (the
distillation teacher) train first, PRETRAIN_FACTOR times as long as the others (``pre_*``
runs); every run of the tables, these methods' own included, then starts from them: each
weight of the same name and shape (student encoder, compressor, head; a teacher from the
early-fusion source of its architecture), the rest (fusion modules, a head of another width)
from its initialization, and trains the same number of iterations as every other.

Tables (issue 9): Table 2 = every method x {Spare Pillar, PointPillar}; Table 3 = V2X-AHD with
the distillation temperature T in TEMPERATURES; Table 4 = the ablation (baseline PointPillar +
max fusion, + Spare Pillar, + AHD distillation, + MSA); robustness = every Table 2 method with
the Spare Pillar backbone under pose noise and latency.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config" / "methods"

# method -> (config stem, cooperation strategy, label in the tables)
METHODS: dict[str, tuple[str, str, str]] = {
    "none": ("none", "none", "No fusion (ego only)"),
    "late": ("none", "late", "Late fusion"),
    "early": ("early", "early", "Early fusion"),
    "fcooper": ("fcooper", "intermediate", "F-Cooper (max)"),
    "att": ("att", "intermediate", "OPV2V attentive fusion"),
    "v2vnet": ("v2vnet", "intermediate", "V2VNet"),
    "disconet": ("disconet", "intermediate", "DiscoNet"),
    "v2xvit": ("v2xvit", "intermediate", "V2X-ViT"),
    "where2comm": ("where2comm", "intermediate", "Where2comm"),
    "v2xahd": ("v2xahd", "intermediate", "V2X-AHD (MSA + distillation)"),
}
BACKBONES = {"spare_pillar": "", "point_pillar": "_pointpillar"}
TEMPERATURES = (1.0, 2.0, 5.0, 10.0, 15.0, 20.0)
QUICK_TEMPERATURES = (1.0, 10.0)
PRETRAIN_FACTOR = 6   # a pre_* run trains this many times the iterations of a run (docs/methods.md)
# Robustness conditions: (name, pose sigma xy m, pose sigma yaw deg, latency frames of 100 ms)
CONDITIONS = (("clean", 0.0, 0.0, 0), ("noise_0.2", 0.2, 0.2, 0), ("noise_0.4", 0.4, 0.4, 0),
              ("noise_0.6", 0.6, 0.6, 0), ("latency_100ms", 0.0, 0.0, 1),
              ("latency_200ms", 0.0, 0.0, 2), ("latency_300ms", 0.0, 0.0, 3))
QUICK_CONDITIONS = (CONDITIONS[0], CONDITIONS[1], CONDITIONS[4])

# --quick: tiny grid and channels (the shapes of the unit tests), so that a whole benchmark runs
# in the default test suite. Per-method fusion widths because each method has its own keys.
QUICK_SET: dict[str, Any] = {
    "grid.x_range": [-12.8, 12.8], "grid.y_range": [-6.4, 6.4], "grid.voxel": [0.4, 0.4],
    "pillars.pfn_channels": 8, "pillars.max_pillars": 4000,
    "student.stage_channels": [8, 8, 16, 16], "student.dense_channels": 16,
    "student.neck_channels": 24, "teacher.stage_channels": [8, 8, 16, 16],
    "teacher.dense_channels": 16, "teacher.neck_channels": 24, "compression.ratio": 4,
    "train.batch_size": 2, "train.num_workers": 0, "train.val_max_samples": 2,
    "data.ego_agents": "first",
}
QUICK_FUSION: dict[str, dict[str, Any]] = {
    "msa": {"fusion.dim": 16}, "v2xvit": {"fusion.dim": 16}, "v2vnet": {"fusion.hidden": 8},
    "disconet": {"fusion.hidden": 8},
}


# --paper (default on a GPU): the paper's geometry and widths (config/paper.yaml) on top of each
# method's YAML; the backbone stays the method's, the fusion widths scale with the channels.
PAPER_FUSION: dict[str, dict[str, Any]] = {
    "msa": {"fusion.dim": 256, "fusion.heads": 3}, "v2xvit": {"fusion.dim": 256, "fusion.heads": 8},
    "v2vnet": {"fusion.hidden": 256}, "disconet": {"fusion.hidden": 128},
}


def paper_set() -> dict[str, Any]:
    """config/paper.yaml as dotted overrides (grid, pillars, encoders, compression, loss, train)."""
    from ..config import load_config

    d = load_config(CONFIG_DIR.parent / "paper.yaml").to_dict()
    out: dict[str, Any] = {}
    for sec in ("grid", "pillars", "student", "teacher", "compression", "train"):
        for k, v in d[sec].items():
            if k != "backbone":
                out[f"{sec}.{k}"] = v
    out["loss.kd_temperature"] = d["loss"]["kd_temperature"]
    return out


@dataclass(frozen=True)
class TrainRun:
    id: str                                   # folder name under OUT/runs
    config: str                               # path of the YAML
    overrides: dict[str, Any] = field(default_factory=dict)
    pretrain: bool = False                    # trains first, PRETRAIN_FACTOR x the iterations
    init_from: tuple[str, ...] = ()           # pre_* run ids whose last.pt warm-starts it


@dataclass(frozen=True)
class EvalRun:
    id: str                                   # key in results.json
    train: str                                # TrainRun.id whose checkpoint it reads
    method: str
    backbone: str
    strategy: str
    condition: tuple[str, float, float, int] = CONDITIONS[0]
    tables: tuple[str, ...] = ()


@dataclass
class Plan:
    trains: dict[str, TrainRun]
    evals: list[EvalRun]


def _fusion_method(config: str) -> str:
    from ..config import load_config

    return load_config(config).fusion.method


def _teacher_of(config: str, extra: dict[str, Any] | None) -> str | None:
    """The teacher backbone of a run, None when it builds no teacher (teacher_mode off)."""
    from ..config import load_config

    cfg = load_config(config, extra)
    return None if cfg.train.teacher_mode == "off" else cfg.teacher.backbone


def build_plan(quick: bool = False, paper: bool = False,
               common: dict[str, Any] | None = None) -> Plan:
    """``common``: dotted config overrides for every training run (``v2x-ahd-benchmark --set``),
    applied over the quick / paper settings and under each run's own (a temperature row keeps
    its temperature)."""
    trains: dict[str, TrainRun] = {}
    evals: list[EvalRun] = []
    backbones = {"spare_pillar": ""} if quick else BACKBONES
    common = dict(common or {})

    def overrides(path: str, extra: dict[str, Any] | None) -> dict[str, Any]:
        over = {**common, **(extra or {})}
        if quick:
            return {**QUICK_SET, **QUICK_FUSION.get(_fusion_method(path), {}), **over}
        if paper:
            return {**paper_set(), **PAPER_FUSION.get(_fusion_method(path), {}), **over}
        return over

    def pre(stem: str) -> str:      # a warm-start source, added to the plan when first used
        run_id = f"pre_{stem}"
        if run_id not in trains:
            path = str(CONFIG_DIR / f"{stem}.yaml")
            trains[run_id] = TrainRun(run_id, path, overrides(path, None), pretrain=True)
        return run_id

    def train(run_id: str, stem: str, extra: dict[str, Any] | None = None) -> str:
        if run_id not in trains:
            path = str(CONFIG_DIR / f"{stem}.yaml")
            suffix = "_pointpillar" if stem.endswith("_pointpillar") else ""
            # the single-agent detector of the backbone and, for a run with a teacher, the
            # early-fusion detector of its teacher architecture (early*.yaml: teacher =
            # backbone); a run without one does not wait for that source
            sources = (pre(f"none{suffix}"),)
            teacher = _teacher_of(path, extra)
            if teacher is not None:
                sources += (pre("early_pointpillar" if teacher == "point_pillar" else "early"),)
            trains[run_id] = TrainRun(run_id, path, overrides(path, extra), init_from=sources)
        return run_id

    for bb, suffix in backbones.items():
        for method, (stem, strategy, _) in METHODS.items():
            tid = train(stem + suffix, stem + suffix)
            tables = ("table2",) + (("robustness",) if bb == "spare_pillar" else ())
            evals.append(EvalRun(f"{method}{suffix}", tid, method, bb, strategy, tables=tables))
    # Table 4: baseline (PointPillar + max, no KD), + Spare Pillar, + AHD, + MSA.
    ablation = [("baseline", "fcooper_pointpillar", {}),
                ("+spare_pillar", "fcooper", {}),
                # fcooper.yaml builds no teacher (teacher_mode off); distillation needs one.
                ("+ahd", "fcooper", {"loss.lambda_kd": 1.0, "train.teacher_mode": "joint"}),
                ("+msa", "v2xahd", {})]
    for step, stem, extra in ablation:
        tid = train("ablation_ahd_max" if step == "+ahd" else stem, stem, extra)
        method = "v2xahd" if step == "+msa" else "fcooper"
        bb = "point_pillar" if step == "baseline" else "spare_pillar"
        evals.append(EvalRun(f"ablation:{step}", tid, method, bb, "intermediate",
                             tables=("table4",)))
    # Table 3: temperatures (T = 10 is the v2xahd run itself).
    for t in (QUICK_TEMPERATURES if quick else TEMPERATURES):
        tid = "v2xahd" if t == 10.0 else train(f"v2xahd_T{t:g}", "v2xahd",
                                               {"loss.kd_temperature": t})
        evals.append(EvalRun(f"temperature:{t:g}", tid, "v2xahd", "spare_pillar",
                             "intermediate", tables=("table3",)))
    # Robustness: every Spare Pillar method of Table 2 under each non-clean condition.
    for cond in (QUICK_CONDITIONS if quick else CONDITIONS)[1:]:
        for method, (stem, strategy, _) in METHODS.items():
            evals.append(EvalRun(f"{method}@{cond[0]}", stem, method, "spare_pillar", strategy,
                                 condition=cond, tables=("robustness",)))
    return Plan(trains, evals)
