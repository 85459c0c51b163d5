"""Scene generator throughput: a 3-agent x 100-frame scenario, bag writing included.

    .venv/bin/python bench/bench_sim.py [--frames 100] [--rsus 0] [--generator 2] [--keep DIR]

Prints frames/s, points/s and wall time (target: <= 120 s on the project's 2-core machine), the
machine load (the machine is shared: compare runs at similar load), and the generated point
statistics next to the real scans in ../shared/data (when that folder is there).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from v2x_ahd_ros.sim import Scenario, ScenarioConfig, write_scenario  # noqa: E402

SHARED = REPO.parent / "shared" / "data"


def _stats(points: list[np.ndarray]) -> str:
    n = np.array([len(p) for p in points])
    allp = np.vstack(points)
    r = np.linalg.norm(allp[:, :3], axis=1)
    return (f"points/sweep {n.mean():.0f} ({n.min()}-{n.max()}), "
            f"within 20 m {100 * (r < 20).mean():.0f} %, "
            f"beyond 50 m {100 * (r > 50).mean():.1f} %, max range {r.max():.1f} m, "
            f"z {allp[:, 2].min():.1f}..{allp[:, 2].max():.1f} m, intensity "
            f"{allp[:, 3].min():.2f}..{allp[:, 3].max():.2f}")


def _real() -> list[str]:
    out = []
    kitti = SHARED / "kitti_sample" / "velodyne"
    if kitti.is_dir():
        pts = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in sorted(kitti.glob("*.bin"))]
        out.append(f"real KITTI HDL-64E ({len(pts)} scans): {_stats(pts)}")
    opv = SHARED / "opv2v_pcd_sample"
    if opv.is_dir():
        from v2x_ahd_ros.importer.opv2v import read_pcd
        pts = [read_pcd(f) for f in sorted(opv.glob("*.pcd"))]
        out.append(f"real OPV2V CARLA ({len(pts)} scans): {_stats(pts)}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--cavs", type=int, default=3)
    ap.add_argument("--rsus", type=int, default=0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--layout", default="cross")
    ap.add_argument("--generator", type=int, choices=(1, 2), default=2,
                    help="2: parts, ground, parked vehicles, pedestrians (default sensors of "
                    "generator 2); 1: the sample bags' generator")
    ap.add_argument("--keep", type=Path, default=None, help="write the bag here and keep it")
    a = ap.parse_args()
    cfg = ScenarioConfig(seed=a.seed, layout=a.layout, n_frames=a.frames, n_vehicles=40,
                         n_cavs=a.cavs, n_rsus=a.rsus, generator=a.generator)
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    out = a.keep or tmp / "bag"
    if out.exists():
        shutil.rmtree(out)
    load0 = os.getloadavg()
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    sc = Scenario(cfg)
    sample: list[np.ndarray] = []
    n_pts = 0

    def tap(frames):  # keep a few sweeps for the statistics, count points
        nonlocal n_pts
        for i, fr in enumerate(frames):
            n_pts += sum(len(p) for p in fr.points.values())
            if i % 10 == 0:
                sample.extend(p for k, p in fr.points.items() if k.startswith("cav"))
            yield fr

    counts = write_scenario(out, sc, tap(sc.frames()))
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    size = sum(f.stat().st_size for f in out.iterdir()) / 1e6
    agents = ", ".join(f"{x.name}:{x.sensor.name}" for x in sc.agents)
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, "
          f"load avg before {load0[0]:.2f} after {os.getloadavg()[0]:.2f}")
    extra = ""
    if sc.ground is not None:
        extra = (f" + {len(sc.parked.classes)} parked, {len(sc.actors)} pedestrians/cyclists, "
                 f"{len(sc.tmpl)} parts, {len(sc.kerbs)} kerb boxes")
    print(f"scenario: generator {cfg.generator}, seed {cfg.seed} {cfg.layout}, "
          f"{len(sc.traffic.s)} vehicles{extra}, agents {agents}, {counts['frames']} frames, "
          f"GT objects/frame {counts['gt_objects'] / max(counts['frames'], 1):.1f}")
    print(f"wall {wall:.1f} s (CPU {cpu:.1f} s), {counts['frames'] / wall:.2f} frames/s, "
          f"{counts['frames'] * len(sc.agents) / wall:.1f} sweeps/s, {n_pts / wall / 1e6:.2f} M "
          f"points/s, bag {size:.0f} MB; target <= 120 s: {'OK' if wall <= 120 else 'TOO SLOW'}")
    print(f"generated vehicle sweeps: {_stats(sample)}")
    for line in _real():
        print(line)
    if a.keep is None:
        shutil.rmtree(tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
