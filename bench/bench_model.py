"""Model benchmark (not a test): training seconds per iteration and inference latency per stage
for config/compact.yaml and config/paper.yaml on this machine, plus the sparse (Spare Pillar)
encoder against the dense PointPillar backbone as a ratio measured in the same run.

    .venv/bin/python bench/bench_model.py [--configs compact paper] [--repeats 5] [--threads 1]

Inputs are real samples of the committed sample bag (bags/sample_train_000) through the training
view, so point counts, agent counts and occupancy are those of the simulator. Stages (inference
mode, one sample = the ego and its cooperators, batch 1):
    pillars      pillarization + pillar feature net, all agents
    encoder      sparse/dense backbone + neck, all agents (what an encoder node runs after pillars)
    compression  1x1 compress (sender) and 1x1 decompress (receiver)
    warp         pose warp of every agent's decompressed map into the ego grid
    fusion       regroup + fusion module (MSA) on the warped maps
    head         1x1 head convolutions
    decode+nms   anchor decoding + post-processing (score filter, rotated NMS)
Times are medians over --repeats (min in brackets), wall clock; the machine is shared, so the
load average is printed with the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from v2x_ahd_ros.config import load_config  # noqa: E402
from v2x_ahd_ros.data.dataset import CoopDataset, collate  # noqa: E402
from v2x_ahd_ros.model.detector import V2XAHD  # noqa: E402
from v2x_ahd_ros.model.encoder import build_encoder  # noqa: E402
from v2x_ahd_ros.model.warp import warp_to_ego  # noqa: E402


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()                                                         # warm-up (allocations, caches)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), min(ts)


def pick_samples(cfg, bag: Path, n: int) -> list:
    ds = CoopDataset([bag], cfg.grid, comm_range=cfg.data.comm_range,
                     max_agents=cfg.data.max_agents, egos="vehicles")
    best = sorted((ds[i] for i in range(0, len(ds), max(1, len(ds) // 8))),
                  key=lambda s: -len(s.agents))
    return best[:n]


def bench_config(path: Path, bag: Path, repeats: int, train_iters: int) -> list[tuple[str, str]]:
    cfg = load_config(path)
    torch.manual_seed(0)
    model = V2XAHD(cfg).eval()
    sample = pick_samples(cfg, bag, 2)
    batch = collate(sample[:1])
    n = int(batch.record_len.sum())
    rows: list[tuple[str, str]] = []

    def fmt(t: tuple[float, float]) -> str:
        return f"{1e3 * t[0]:9.1f} ms  [{1e3 * t[1]:.1f}]"

    with torch.inference_mode():
        enc = model.student
        p = enc.pillarize(batch.points, n)
        rows.append(("agents / points / pillars",
                     f"{n} / {batch.points.shape[0]} / {p.coords.shape[0]}"))
        rows.append(("pillars", fmt(timed(lambda: enc.pfn(enc.pillarize(batch.points, n)),
                                          repeats))))
        pf = enc.pfn(p)
        rows.append(("encoder (backbone+neck)", fmt(timed(
            lambda: enc.neck(enc.backbone(enc.backbone_input(p, pf))), repeats))))
        feat = enc(batch.points, n).feature
        rows.append(("compression: compress", fmt(timed(lambda: model.compressor.compress(feat),
                                                        repeats))))
        wire = model.compressor.compress(feat)
        rows.append(("compression: decompress", fmt(timed(
            lambda: model.compressor.decompress(wire.half()), repeats))))
        dec = model.compressor.decompress(wire.half())
        T = batch.T_ego_agent
        rows.append(("warp", fmt(timed(lambda: warp_to_ego(dec, T, cfg.grid), repeats))))
        from v2x_ahd_ros.model.fusion import FusionInput

        fin = FusionInput.build(dec, batch.record_len, T, cfg.grid, model.stride,
                                batch.agent_types)
        rows.append(("fusion (regroup + MSA)", fmt(timed(lambda: model.fusion(fin), repeats))))
        fused = model.fusion(fin)
        rows.append(("head", fmt(timed(lambda: model.head(fused), repeats))))
        ho = model.head(fused)
        rows.append(("decode+nms", fmt(timed(lambda: model.predict(ho), repeats))))
        rows.append(("total intermediate (encode..predict)", fmt(timed(
            lambda: model.predict(model.decode_fuse_detect(model.encode(batch.points, n),
                                                           batch.record_len, T)), repeats))))
        rows.append(("early fusion (teacher)", fmt(timed(
            lambda: model.predict(model.detect_early(batch.fused_points, 1)), repeats))))
        # Sparse Spare Pillar encoder vs the dense PointPillar backbone, same run, same input.
        dense = build_encoder(dataclasses.replace(cfg.student, backbone="point_pillar"),
                              cfg.pillars, cfg.grid).eval()
        ts = timed(lambda: enc(batch.points, n), repeats)
        td = timed(lambda: dense(batch.points, n), repeats)
        rows.append(("encoder sparse / dense PointPillar", f"{1e3 * ts[0]:.1f} / {1e3 * td[0]:.1f}"
                     f" ms = {td[0] / ts[0]:.2f}x faster sparse"))
    # Training step: forward_train + backward + Adam, batch = train.batch_size samples.
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    bsz = cfg.train.batch_size
    tb = collate((sample * bsz)[:bsz])

    def step() -> None:
        out = model.forward_train(tb)
        opt.zero_grad(set_to_none=True)
        out.total.backward()
        opt.step()

    rows.append((f"training s/iter (batch {bsz}, teacher+student)",
                 f"{timed(step, train_iters)[0]:9.2f} s"))
    params = sum(q.numel() for q in model.parameters())
    test = sum(q.numel() for m in model.test_time_modules().values() for q in m.parameters())
    rows.append(("parameters train / test", f"{params:,} / {test:,}"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["compact", "paper"])
    ap.add_argument("--bag", type=Path, default=ROOT / "bags/sample_train_000")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--train-iters", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} thread(s), {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} at start")
    for name in a.configs:
        path = ROOT / "config" / f"{name}.yaml"
        t0 = time.perf_counter()
        rows = bench_config(path, a.bag, a.repeats, a.train_iters)
        print(f"\n== {name} ({path.name}), {time.perf_counter() - t0:.0f} s, "
              f"load average {os.getloadavg()[0]:.1f}")
        for k, v in rows:
            print(f"  {k:<44}{v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
