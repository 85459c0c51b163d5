#!/usr/bin/env python3
"""Per-stage latency of the V2X-AHD run-time pipeline on a CUDA GPU (or CPU), ROS-free.

One short run (< 3 min on a GPU): for the compact and paper configs (random-init weights: the
latency does not depend on training), 1/2/3/5 agents, it times the agent side (pillars, encoder,
compress, serialize) and the ego side (decode, warp, fuse, head, NMS) stage by stage with CUDA
synchronization, and prints one table plus message sizes. Imports only torch, numpy and this
package's model/codec modules (never rclpy), so it runs on a bare CUDA machine:

    python bench/gpu_bench.py                      # device auto (CUDA when available)
    python bench/gpu_bench.py --device cpu --repeats 2 --configs compact   # quick CPU check
    python bench/gpu_bench.py --json out.json      # also write the numbers

End-to-end = agent side (one agent: agents encode in parallel on their own computers) + ego side
with all agents' features; DDS transport is not included here (see bench_latency.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from v2x_ahd_ros.config import load_config  # noqa: E402
from v2x_ahd_ros.model.detector import V2XAHD  # noqa: E402
from v2x_ahd_ros.runtime.profiling import (  # noqa: E402
    AGENT_STAGES,
    EGO_STAGES,
    StagedPipeline,
    StageTimes,
    bench_clouds,
)


def run(cfg_name: str, agents: list[int], device: torch.device, repeats: int, warmup: int,
        data_dir: str | None) -> list[dict]:
    cfg = load_config(ROOT / "config" / f"{cfg_name}.yaml")
    torch.manual_seed(0)
    model = V2XAHD(cfg, with_teacher=False)
    pipe = StagedPipeline(model, cfg, device)
    clouds, poses, source = bench_clouds(max(agents), data_dir=data_dir)
    rows = []
    for n in agents:
        times = StageTimes()
        for it in range(warmup + repeats):
            t = StageTimes() if it < warmup else times
            fields = []
            for k in range(n):
                ta = t if k == 0 else StageTimes()   # agents run in parallel: time agent 0
                f, _ = pipe.agent_side(clouds[k], poses[k], 1.8, ta, agent_id=f"cav_{k}")
                fields.append(f)
            t0 = time.perf_counter()
            pipe.ego_side(fields, t)
            t.add("ego_total", (time.perf_counter() - t0) * 1e3)
        row = {"config": cfg_name, "agents": n, "device": str(device), "points": len(clouds[0]),
               "cloud_source": source,
               "feature_bytes": len(fields[0]["payload"]),
               "cloud_bytes": int(clouds[0].shape[0]) * 16,
               "shape": list(pipe.spec.shape)}
        for s in AGENT_STAGES + EGO_STAGES:
            row[s] = times.median(s)
        row["agent_side"] = sum(row[s] for s in AGENT_STAGES)
        row["ego_side"] = sum(row[s] for s in EGO_STAGES)
        row["end_to_end"] = row["agent_side"] + row["ego_side"]
        row["e2e_cpu"] = sum(times.median(s + "/cpu") for s in AGENT_STAGES + EGO_STAGES)
        rows.append(row)
        print(f"  {cfg_name} A={n}: e2e {row['end_to_end']:.1f} ms", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    cols = list(AGENT_STAGES) + list(EGO_STAGES) + ["agent_side", "ego_side", "end_to_end",
                                                    "e2e_cpu"]
    head = f"{'config':8} {'A':>2} " + " ".join(f"{c:>10}" for c in cols)
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['config']:8} {r['agents']:>2} " + " ".join(f"{r[c]:10.2f}" for c in cols))
    lines.append("")
    lines.append("message sizes (per agent and sweep):")
    seen = set()
    for r in rows:
        if r["config"] in seen:
            continue
        seen.add(r["config"])
        lines.append(f"  {r['config']}: feature payload {r['feature_bytes'] / 1024:.1f} KiB "
                     f"(shape {r['shape']}, {('fp16')}) vs raw cloud {r['cloud_bytes'] / 1024:.0f} "
                     f"KiB ({r['points']} points, {r['cloud_source']}): "
                     f"{r['cloud_bytes'] / r['feature_bytes']:.1f}x smaller")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    ap.add_argument("--configs", default="compact,paper")
    ap.add_argument("--agents", default="1,2,3,5")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"),
                    help="folder with kitti_sample/ (real clouds); synthetic when absent")
    ap.add_argument("--json", default="", help="also write the rows as JSON here")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(a.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"gpu_bench: device {device} ({name}), torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}, {os.cpu_count()} CPUs", flush=True)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    rows = []
    t0 = time.perf_counter()
    data = a.data if Path(a.data).is_dir() else None
    for c in a.configs.split(","):
        rows += run(c.strip(), [int(x) for x in a.agents.split(",")], device, a.repeats,
                    a.warmup, data)
    print()
    print(f"median wall ms per stage ({a.repeats} repeats after {a.warmup} warm-up, device "
          f"{name}); e2e_cpu = process CPU ms of all stages (all threads):")
    print(table(rows))
    print(f"\ntotal bench time {time.perf_counter() - t0:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    assert "rclpy" not in sys.modules, "gpu_bench must not import rclpy"
    return 0


if __name__ == "__main__":
    sys.exit(main())
