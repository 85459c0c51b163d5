"""Encoder benchmark: forward and forward+backward time per stage, and totals.

Runs on real KITTI sweeps (/work/shared/data/kitti_sample/velodyne, one sweep per batch item)
with the student of (a) config/paper.yaml (704 x 192 grid, B=1), (b) config/compact.yaml (B=2)
and (c) ``compact04``: the compact range on 0.4 m pillars (256 x 128, B=2), each with the Spare
Pillar backbone and with the dense PointPillar backbone under the same neck, and prints the
sparse vs dense ratio from the same run. Per-stage rows time each stage
alone on its real input (detached, so backward stops there); sparse rows include building their
rulebooks. ``--extras``: train-step times of compact-grid student options, channels_last on/off, and
the sparse conv's custom autograd Function against plain autograd. ``--inference-forms``: the
inference forms of the compact_v2 student (neighbour-table sparse convolution, matrix-product
neck, PFN with per-pillar constants) against the training forms of the same layers, side by side.

    PYTHONPATH=. .venv/bin/python bench/bench_encoder.py     # ~2 min on a quiet 2-core CPU
    PYTHONPATH=. .venv/bin/python bench/bench_encoder.py --threads 1 --repeats 3 --extras

glibc malloc thrashes on large tensors here; for the best dense numbers run with
``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000`` (see shared/notes/compute.md). On a
loaded machine 2 OpenMP threads spin against other processes: set OMP_WAIT_POLICY=PASSIVE or
use --threads 1.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch

from v2x_ahd_ros.config import Config, EncoderConfig, GridSpec, PillarConfig, load_config
from v2x_ahd_ros.model.backbones import PointPillarBackbone, SparePillarBackbone
from v2x_ahd_ros.model.encoder import Encoder, build_encoder
from v2x_ahd_ros.model.pillars import Pillars, pillarize, scatter_to_bev
from v2x_ahd_ros.model.sparse_conv import (
    SparseTensor,
    get_neighbors,
    get_rulebook,
    neighbor_conv,
    rulebook_conv,
)

KITTI = "/work/shared/data/kitti_sample/velodyne"
# the two densest of the six sample sweeps (11.0k and 10.5k pillars on the paper grid)
SWEEPS = ("000005", "000001")
KITTI_SENSOR_HEIGHT = 1.73
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# compact-grid student options for the team's choice (train step timed at B=2, pfn 64)
COMPACT_OPTIONS = {
    "16/32/64/128, dense 128, neck 128@s4": EncoderConfig(
        stage_channels=(16, 32, 64, 128), stage_layers=(2, 1, 1, 1), dense_channels=128,
        dense_layers=2, neck_channels=128, neck_stride=4),
    "16/32/64/128, dense 128, neck 192@s4": EncoderConfig(
        stage_channels=(16, 32, 64, 128), stage_layers=(2, 1, 1, 1), dense_channels=128,
        dense_layers=2, neck_channels=192, neck_stride=4),
    "32/64/128/256 (paper student), neck 384@s4": EncoderConfig(),
}

print = functools.partial(print, flush=True)  # noqa: A001 - progress when piped to a file


# the 256 x 128 grid of 0.4 m pillars over the compact range, with the first option above
COMPACT04_GRID = GridSpec(x_range=(-51.2, 51.2), y_range=(-25.6, 25.6), voxel=(0.4, 0.4))


def team_config(name: str) -> Config:
    """config/<name>.yaml of the repository (paper / compact), or ``compact04``: the compact
    range on 0.4 m pillars (256 x 128) with the 16/32/64/128 student and a 64-channel PFN."""
    if name == "compact04":
        student = next(iter(COMPACT_OPTIONS.values()))
        return Config(name=name, grid=COMPACT04_GRID, pillars=PillarConfig(), student=student,
                      teacher=student)
    return load_config(os.path.join(REPO, "config", f"{name}.yaml"))


def load_points(batch_size: int, grid: GridSpec) -> torch.Tensor:
    rows = []
    for b in range(batch_size):
        path = os.path.join(KITTI, f"{SWEEPS[b % len(SWEEPS)]}.bin")
        if not os.path.exists(path):
            raise SystemExit(f"KITTI sweep not found: {path}")
        p = np.fromfile(path, dtype=np.float32).reshape(-1, 4).copy()
        p[:, 2] += KITTI_SENSOR_HEIGHT - grid.ref_sensor_height  # height normalization
        rows.append(np.concatenate((np.full((len(p), 1), b, np.float32), p), 1))
    return torch.from_numpy(np.concatenate(rows))


CLOCK: dict[str, Callable[[], float]] = {"now": time.perf_counter}


def best_of(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (allocator, oneDNN primitives)
    best = float("inf")
    now = CLOCK["now"]
    for _ in range(repeats):
        t = now()
        fn()
        best = min(best, now() - t)
    return best * 1e3


def fwd_bwd(fn: Callable[[], torch.Tensor], grad_seed: int = 0) -> Callable[[], None]:
    """fn() -> output tensor; backward with a fixed random gradient of the output's shape."""
    cache: dict[str, torch.Tensor] = {}

    def run() -> None:
        out = fn()
        if "g" not in cache or cache["g"].shape != out.shape:
            g = torch.Generator().manual_seed(grad_seed)
            cache["g"] = torch.randn(out.shape, generator=g)
        out.backward(cache["g"])

    return run


def fresh(x: SparseTensor, grad: bool) -> SparseTensor:
    """Same sites, empty rulebook cache (so timing includes rulebook construction)."""
    f = x.features.detach().requires_grad_(grad)
    return SparseTensor(f, x.coords, x.spatial_shape, x.batch_size)


def stage_rows(enc: Encoder, points: torch.Tensor, batch_size: int, repeats: int):
    """[(stage, fwd ms, fwd+bwd ms)] for each stage alone, then the end-to-end total."""
    rows = []
    g, pc = enc.grid, enc.pillar_cfg
    rows.append(("pillarize", best_of(lambda: pillarize(points, batch_size, g, pc), repeats),
                 float("nan")))
    p = enc.pillarize(points, batch_size)
    rows.append(("  PFN", best_of(lambda: enc.pfn(p), repeats),
                 best_of(fwd_bwd(lambda: enc.pfn(p)), repeats)))
    with torch.no_grad():
        pf = enc.pfn(p)
    bb = enc.backbone
    if isinstance(bb, SparePillarBackbone):
        x = SparseTensor(pf, p.coords, p.shape_hw, batch_size)
        with torch.no_grad():
            outs = bb.forward_sparse(x)
        ins = [x, *outs[:-1]]
        for i, (stage, xin) in enumerate(zip(bb.stages, ins, strict=True)):
            name = f"  sparse s{2**i} ({xin.num_sites} in)"
            rows.append((name,
                         best_of(lambda s=stage, xi=xin: s(fresh(xi, False)).features, repeats),
                         best_of(fwd_bwd(lambda s=stage, xi=xin: s(fresh(xi, True)).features),
                                 repeats)))
        last = outs[-1]

        def dense_stage(grad: bool, last=last) -> torch.Tensor:
            return bb.dense(fresh(last, grad).to_dense(channels_last=bb.channels_last))

        rows.append(("  to_dense + dense s16", best_of(lambda: dense_stage(False), repeats),
                     best_of(fwd_bwd(lambda: dense_stage(True)), repeats)))
        with torch.no_grad():
            maps = bb(x)
    else:
        assert isinstance(bb, PointPillarBackbone)
        rows.append(("  scatter", best_of(
            lambda: scatter_to_bev(pf, p.coords, batch_size, p.shape_hw, True), repeats),
            float("nan")))
        xin = scatter_to_bev(pf, p.coords, batch_size, p.shape_hw, True)
        for i, block in enumerate(bb.blocks):
            def run_block(grad: bool, blk=block, xi=xin) -> torch.Tensor:
                return blk(xi.detach().requires_grad_(grad))

            rows.append((f"  dense block {i + 1} (s{bb.out_strides[i]})",
                         best_of(lambda r=run_block: r(False), repeats),
                         best_of(fwd_bwd(lambda r=run_block: r(True)), repeats)))
            with torch.no_grad():
                xin = block(xin)
        with torch.no_grad():
            maps = bb(scatter_to_bev(pf, p.coords, batch_size, p.shape_hw, True))

    def neck(grad: bool) -> torch.Tensor:
        return enc.neck([m.detach().requires_grad_(grad) for m in maps])

    rows.append(("  neck", best_of(lambda: neck(False), repeats),
                 best_of(fwd_bwd(lambda: neck(True)), repeats)))
    rows.append(("total (train mode)", best_of(lambda: enc(points, batch_size).feature, repeats),
                 best_of(fwd_bwd(lambda: enc(points, batch_size).feature), repeats)))
    opt = torch.optim.Adam(enc.parameters(), lr=1e-3)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        fwd_bwd(lambda: enc(points, batch_size).feature)()
        opt.step()

    rows.append(("train step (fwd+bwd+Adam)", float("nan"), best_of(step, repeats)))
    enc.eval()
    with torch.inference_mode():
        rows.append(("inference (eval, inference_mode)",
                     best_of(lambda: enc(points, batch_size), repeats), float("nan")))
    enc.train()
    return rows, p.num_pillars


def print_table(title: str, rows) -> None:
    print(f"\n{title}")
    print(f"{'stage':40s} {'fwd ms':>9s} {'fwd+bwd ms':>11s}")
    for name, f, fb in rows:
        fs = "" if np.isnan(f) else f"{f:9.1f}"
        fbs = "" if np.isnan(fb) else f"{fb:11.1f}"
        print(f"{name:40s} {fs:>9s} {fbs:>11s}")


def autograd_comparison(points: torch.Tensor, repeats: int) -> None:
    """Custom autograd Function vs plain autograd through index_select/index_add_."""
    cfg = team_config("paper")
    enc = build_encoder(cfg.student, cfg.pillars, cfg.grid)
    p = enc.pillarize(points, 1)
    with torch.no_grad():
        x = SparseTensor(enc.pfn(p), p.coords, p.shape_hw, 1)
    c = x.features.shape[1]
    w = torch.nn.Parameter(torch.randn(c, c, 3, 3) * 0.05)
    rb = get_rulebook(x, 3, 1, 1, subm=True)
    f = x.features.detach().requires_grad_(True)
    print(f"\n== SubM {c}->{c} at {x.num_sites} paper-grid sites, fwd+bwd (rulebook cached)")
    for custom in (True, False):
        ms = best_of(fwd_bwd(lambda c=custom: rulebook_conv(f, w, rb, custom_autograd=c)),
                     repeats)
        print(f"  {'custom autograd.Function' if custom else 'plain autograd':26s} {ms:7.1f} ms")
    ms = best_of(lambda: get_rulebook(fresh(x, False), 3, 1, 1, subm=True), repeats)
    print(f"  {'SubM rulebook build':26s} {ms:7.1f} ms")
    ms = best_of(lambda: get_rulebook(fresh(x, False), 3, 2, 1, subm=False), repeats)
    print(f"  {'strided rulebook build':26s} {ms:7.1f} ms")


def train_step_ms(cfg: EncoderConfig, pillars: PillarConfig, grid: GridSpec,
                  points: torch.Tensor, batch: int, repeats: int) -> tuple[float, float, int]:
    enc = build_encoder(cfg, pillars, grid).train()
    opt = torch.optim.Adam(enc.parameters(), lr=1e-3)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        fwd_bwd(lambda: enc(points, batch).feature)()
        opt.step()

    enc.eval()
    with torch.inference_mode():
        inf = best_of(lambda: enc(points, batch), repeats)
    enc.train()
    return best_of(step, repeats), inf, sum(q.numel() for q in enc.parameters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--grids", default="paper,compact,compact04",
                    help="paper, compact (config/*.yaml), compact04 (256 x 128, 0.4 m)")
    ap.add_argument("--extras", action="store_true",
                    help="also time compact student options, channels_last on/off and the "
                         "custom autograd Function against plain autograd (~2 min more)")
    ap.add_argument("--inference-forms", action="store_true",
                    help="only compare the compact_v2 student's inference forms with the "
                         "training forms of the same layers (one sweep, B=1)")
    ap.add_argument("--clock", choices=("auto", "wall", "process"), default="auto",
                    help="process = CPU time of this process: stable on a shared machine, "
                         "meaningful with 1 thread (auto: process if --threads 1, else wall)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    clock = args.clock if args.clock != "auto" else ("process" if args.threads == 1 else "wall")
    CLOCK["now"] = time.process_time if clock == "process" else time.perf_counter
    torch.manual_seed(0)
    load = os.getloadavg()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores (shared), "
          f"torch {torch.__version__}, {args.threads} threads, "
          f"load avg {load[0]:.1f}/{load[1]:.1f}, "
          f"MALLOC_MMAP_MAX_={os.environ.get('MALLOC_MMAP_MAX_', 'unset')}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}; "
          f"times: best of {args.repeats} after a warm-up, {clock} clock; "
          f"KITTI sweeps {', '.join(SWEEPS)}")
    t_start = time.perf_counter()
    if args.inference_forms:
        inference_forms(args.repeats)
        print(f"\nbench wall time {time.perf_counter() - t_start:.0f} s")
        return
    summary = []
    for grid_name in args.grids.split(","):
        cfg = team_config(grid_name)
        grid = cfg.grid
        batch = 1 if grid_name == "paper" else 2
        points = load_points(batch, grid)
        totals = {}
        for backbone in ("spare_pillar", "point_pillar"):
            enc_cfg = replace(cfg.student, backbone=backbone)
            enc = build_encoder(enc_cfg, cfg.pillars, grid).train()
            n_par = sum(q.numel() for q in enc.parameters())
            rows, n_pillars = stage_rows(enc, points, batch, args.repeats)
            chans = enc_cfg.stage_channels if backbone == "spare_pillar" else "64/128/256"
            print_table(
                f"== {grid_name} grid {grid.nx}x{grid.ny}, B={batch}, {backbone} (channels "
                f"{chans}, pfn {cfg.pillars.pfn_channels}, neck {enc_cfg.neck_channels}"
                f"@s{enc_cfg.neck_stride}, {n_par / 1e6:.2f} M params), {points.shape[0]} "
                f"points -> {n_pillars} pillars "
                f"({100 * n_pillars / (batch * grid.nx * grid.ny):.1f}% occupancy)", rows)
            totals[backbone] = {r[0]: r for r in rows}
        sp, dn = totals["spare_pillar"], totals["point_pillar"]
        for key, col, label in (("total (train mode)", 1, "forward"),
                                ("total (train mode)", 2, "fwd+bwd"),
                                ("train step (fwd+bwd+Adam)", 2, "train step"),
                                ("inference (eval, inference_mode)", 1, "inference")):
            summary.append((grid_name, label, sp[key][col], dn[key][col]))
    print("\n== sparse (spare_pillar) vs dense (point_pillar), same run")
    print(f"{'grid':8s} {'measure':12s} {'sparse ms':>10s} {'dense ms':>10s} {'dense/sparse':>13s}")
    for g, label, s_ms, d_ms in summary:
        print(f"{g:8s} {label:12s} {s_ms:10.1f} {d_ms:10.1f} {d_ms / s_ms:13.2f}")
    if args.extras:
        extras(args.repeats)
    print(f"\nbench wall time {time.perf_counter() - t_start:.0f} s")


def extras(repeats: int) -> None:
    team = team_config("compact")
    print("\n== compact range student options, B=2 (train step = fwd + bwd + Adam)")
    print(f"{'encoder':66s} {'params':>8s} {'train step ms':>14s} {'inference ms':>13s}")
    options = {f"config/compact.yaml: {team.grid.nx}x{team.grid.ny} grid, pfn "
               f"{team.pillars.pfn_channels}, {team.student.stage_channels}, neck "
               f"{team.student.neck_channels}@s{team.student.neck_stride}":
               (team.student, team.pillars, team.grid)}
    options.update({f"256x128 grid, pfn 64, {k}": (v, PillarConfig(), COMPACT04_GRID)
                    for k, v in COMPACT_OPTIONS.items()})
    for name, (enc_cfg, pcfg, grid) in options.items():
        step, inf, n = train_step_ms(enc_cfg, pcfg, grid, load_points(2, grid), 2, repeats)
        print(f"{name:66s} {n / 1e6:7.2f}M {step:14.1f} {inf:13.1f}")
    paper = team_config("paper")
    points = load_points(1, paper.grid)
    enc = build_encoder(paper.student, paper.pillars, paper.grid).train()
    print("\n== channels_last for the dense parts (paper student, B=1, fwd+bwd)")
    for cl in (True, False):
        enc.backbone.channels_last = cl
        ms = best_of(fwd_bwd(lambda: enc(points, 1).feature), repeats)
        print(f"  channels_last={cl!s:5s} {ms:8.1f} ms")
    autograd_comparison(points, repeats)


def pfn_with_autograd(enc: Encoder, p: Pillars) -> torch.Tensor:
    """The PFN's fused form (what training runs), here in eval with the running statistics."""
    with torch.enable_grad():
        return enc.pfn(p)


def inference_forms(repeats: int) -> None:
    """compact_v2's student in eval, one real sweep: each layer group in its inference form
    and in the form training uses, which eval ran before the inference forms (sparse tables
    built inside the timing)."""
    cfg = team_config("compact_v2")
    enc = build_encoder(cfg.student, cfg.pillars, cfg.grid).eval()
    points = load_points(1, cfg.grid)
    with torch.no_grad():
        p = enc.pillarize(points, 1)
        pf = enc.pfn(p)
        x = SparseTensor(pf, p.coords, p.shape_hw, 1)
        layers = [m for stage in enc.backbone.stages for blk in stage for m in blk[:1]]

        def sparse(table: Callable, conv: Callable) -> Callable[[], None]:
            def run() -> None:
                y = fresh(x, False)
                for layer in layers:
                    t = table(y, 3, layer.stride, layer.padding, layer.subm)
                    f = conv(y.features, layer.weight, t)
                    y = (y.replace_features(f) if layer.subm
                         else SparseTensor(f, t.out_coords, t.out_shape, 1))
            return run

        maps = enc.backbone(x)
        rows = [
            ("PFN", lambda: enc.pfn(p), lambda: pfn_with_autograd(enc, p)),
            (f"sparse convs ({len(layers)} layers, {x.num_sites} sites)",
             sparse(get_neighbors, neighbor_conv), sparse(get_rulebook, rulebook_conv)),
            ("neck", lambda: enc.neck(maps),
             lambda: torch.cat([b(m) for b, m in zip(enc.neck.branches, maps, strict=True)], 1)),
        ]
        print(f"\n== compact_v2 student inference forms, {points.shape[0]} points, "
              f"{p.num_pillars} pillars (no autograd)")
        print(f"{'layers':44s} {'inference form ms':>18s} {'training form ms':>17s} {'ratio':>6s}")
        for name, fast, slow in rows:
            a, b = best_of(fast, repeats), best_of(slow, repeats)
            print(f"{name:44s} {a:18.2f} {b:17.2f} {b / a:6.2f}")


if __name__ == "__main__":
    main()
