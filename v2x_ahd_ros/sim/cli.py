"""``v2x-ahd-sim``: generate scenario bags (one scenario, the sample set, or a benchmark split).

    v2x-ahd-sim generate --out bags/my_scene --seed 3 --layout cross --frames 100 --cavs 3 --rsus 1
    v2x-ahd-sim samples --out bags --force          # the committed sample set (bags/README.md)
    v2x-ahd-sim benchmark --split train|val|test|all [--recipe v2|v1] [--jobs 2]
        # v2 (default, generator 2) -> data/benchmark_v2; v1 (the shipped checkpoint's) ->
        # data/benchmark
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from v2x_ahd_ros.sim.lidar import PRESETS
from v2x_ahd_ros.sim.noise import NoiseConfig
from v2x_ahd_ros.sim.recipes import RECIPES, SAMPLES, SPLITS, split_configs
from v2x_ahd_ros.sim.roads import LAYOUTS
from v2x_ahd_ros.sim.scenario import FrameData, Scenario, ScenarioConfig, write_scenario

__all__ = ["bag_generator", "main", "run_one"]


class _Stats:
    """Running point statistics of the frames written (printed as a summary)."""

    def __init__(self) -> None:
        self.n_sweeps = self.n_points = self.n_w20 = self.n_b50 = 0
        self.max_range = 0.0
        self.z = [np.inf, -np.inf]
        self.gt: list[int] = []

    def add(self, fr: FrameData) -> FrameData:
        for p in fr.points.values():
            r = np.linalg.norm(p[:, :3], axis=1)
            self.n_sweeps += 1
            self.n_points += len(p)
            self.n_w20 += int((r < 20).sum())
            self.n_b50 += int((r > 50).sum())
            if len(p):
                self.max_range = max(self.max_range, float(r.max()))
                self.z = [min(self.z[0], float(p[:, 2].min())),
                          max(self.z[1], float(p[:, 2].max()))]
        self.gt.append(len(fr.gt_ids))
        return fr

    def line(self) -> str:
        n = max(self.n_points, 1)
        return (f"points/sweep {self.n_points / max(self.n_sweeps, 1):.0f}, within 20 m "
                f"{100 * self.n_w20 / n:.0f} %, beyond 50 m {100 * self.n_b50 / n:.1f} %, "
                f"max range {self.max_range:.1f} m, z {self.z[0]:.1f}..{self.z[1]:.1f} m, "
                f"GT objects/frame {np.mean(self.gt) if self.gt else 0:.1f}")


def run_one(name: str, cfg: ScenarioConfig, out: Path, *, force: bool = False) -> dict[str, float]:
    """Generate one scenario bag at ``out``; prints a one-line summary."""
    if out.exists():
        if not force:
            raise SystemExit(f"{out}: exists (use --force to overwrite)")
        shutil.rmtree(out)
    t0 = time.perf_counter()
    sc = Scenario(cfg)
    st = _Stats()
    counts = write_scenario(out, sc, (st.add(f) for f in sc.frames()))
    wall = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in out.iterdir()) / 1e6
    agents = ", ".join(f"{a.name}({a.sensor.name}@{a.sensor_height:.1f}m)" for a in sc.agents)
    n_obj = f"{len(sc.traffic.s)} vehicles"
    if sc.ground is not None:
        n_obj += f" + {len(sc.parked.classes)} parked, {len(sc.actors)} pedestrians/cyclists"
    print(f"{name}: generator {cfg.generator}, seed {cfg.seed} {cfg.layout}, {n_obj}, "
          f"agents {agents}; "
          f"{counts['frames']} frames in {wall:.1f} s, {size:.1f} MB -> {out}")
    print(f"  {st.line()}")
    return {**counts, "wall_s": wall, "size_mb": size}


def bag_generator(bag: Path) -> int:
    """The generator version a bag was written by (metadata custom_data; absent = 1)."""
    import yaml

    meta = yaml.safe_load((bag / "metadata.yaml").read_text()) or {}
    info = meta.get("rosbag2_bagfile_information", meta)
    custom = info.get("custom_data") or {}
    return int(custom.get("v2x_ahd_ros.generator", 1))


def _add_generate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="bag directory to create")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", choices=LAYOUTS, default="cross")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--vehicles", type=int, default=None, help="default: drawn from 10-60")
    p.add_argument("--cavs", type=int, default=3, help="connected vehicles (1-5)")
    p.add_argument("--rsus", type=int, default=0, help="roadside units (0-2)")
    p.add_argument("--generator", type=int, choices=(1, 2), default=2,
                   help="1: the sample bags' generator (solid boxes, flat ground); 2: parts, "
                   "ground, parked vehicles, pedestrians and cyclists (default)")
    p.add_argument("--vehicle-sensor", choices=sorted(PRESETS), default=None,
                   help="default: vehicle32 (generator 1) or the datasheet default (2)")
    p.add_argument("--rsu-sensor", choices=sorted(PRESETS), default=None,
                   help="default: rsu64 (generator 1) or the datasheet default (2)")
    p.add_argument("--min-points", type=int, default=1, help="GT: points of one agent on a box")
    p.add_argument("--loc-noise-xy", type=float, default=0.0, help="pose noise std (m)")
    p.add_argument("--loc-noise-yaw-deg", type=float, default=0.0, help="pose yaw noise std")
    p.add_argument("--latency-frames", type=int, default=0,
                   help="non-ego agents' sweeps arrive this many 100 ms frames late")
    p.add_argument("--force", action="store_true", help="overwrite an existing bag")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    _add_generate(sub.add_parser("generate", help="one scenario"))
    ps = sub.add_parser("samples", help="the committed sample bags (bags/README.md)")
    ps.add_argument("--out", type=Path, default=Path("bags"))
    ps.add_argument("--only", default=None, help="generate only this sample name")
    ps.add_argument("--force", action="store_true")
    pb = sub.add_parser("benchmark", help="train/val/test scenarios (disjoint seeds and layouts)")
    pb.add_argument("--out", type=Path, default=None,
                    help="default: data/benchmark_v2 (recipe v2), data/benchmark (v1)")
    pb.add_argument("--recipe", choices=sorted(RECIPES), default="v2",
                    help="v2: generator 2, >= 12 val/test scenarios (default); v1: the recipe "
                    "of the shipped checkpoint")
    pb.add_argument("--split", choices=[*SPLITS, "all"], default="all")
    pb.add_argument("--jobs", type=int, default=1,
                    help="scenarios generated in parallel processes (2 on 2 cores)")
    pb.add_argument("--scenarios", type=int, default=None, help="override scenarios per split")
    pb.add_argument("--frames", type=int, default=None, help="override frames per scenario")
    pb.add_argument("--force", action="store_true")
    pr = sub.add_parser("realism", help="sensor model vs. real sweeps (bags/README.md)")
    pr.add_argument("--real", type=Path, required=True, help="KITTI or SUSTechPOINTS folder")
    pr.add_argument("--sensor", default=None, help="preset (default: the real sensor's)")
    pr.add_argument("--sim-sweeps", type=int, default=8, help="generated street sweeps")
    a = ap.parse_args(argv)
    if a.cmd == "realism":
        from v2x_ahd_ros.sim.realism import report

        try:
            _, lines = report(a.real, sensor=a.sensor, n_sim=a.sim_sweeps)
        except (ValueError, OSError) as e:
            print(f"v2x-ahd-sim: error: {e}", file=sys.stderr)
            return 2
        print("\n".join(lines))
        return 0

    try:
        if a.cmd == "generate":
            cfg = ScenarioConfig(
                seed=a.seed, layout=a.layout, n_frames=a.frames, n_vehicles=a.vehicles,
                n_cavs=a.cavs, n_rsus=a.rsus, generator=a.generator,
                vehicle_sensor=PRESETS[a.vehicle_sensor] if a.vehicle_sensor else None,
                rsu_sensor=PRESETS[a.rsu_sensor] if a.rsu_sensor else None,
                min_points=a.min_points,
                noise=NoiseConfig(a.loc_noise_xy, a.loc_noise_yaw_deg, a.latency_frames))
            run_one(a.out.name, cfg, a.out, force=a.force)
        elif a.cmd == "samples":
            todo = [(n, c) for n, c in SAMPLES if a.only in (None, n)]
            if not todo:
                raise SystemExit(f"no sample named {a.only!r}; known: {[n for n, _ in SAMPLES]}")
            total = 0.0
            for name, cfg in todo:
                total += run_one(name, cfg, a.out / name, force=a.force)["size_mb"]
            print(f"samples: {len(todo)} bags, {total:.1f} MB")
        else:
            splits = list(SPLITS) if a.split == "all" else [a.split]
            out_root = a.out or Path("data/benchmark_v2" if a.recipe == "v2" else
                                     "data/benchmark")
            a.out = out_root
            t0 = time.perf_counter()
            todo = []
            for sp in splits:
                for name, cfg in split_configs(sp, n_scenarios=a.scenarios, n_frames=a.frames,
                                               recipe=a.recipe):
                    out = a.out / sp / name
                    if out.exists() and not a.force and (out / "metadata.yaml").exists():
                        had = bag_generator(out)
                        if had != cfg.generator:
                            raise ValueError(f"{out}: made by generator {had}, recipe "
                                             f"{a.recipe} needs {cfg.generator}; use another "
                                             "--out or --force")
                        print(f"{name}: exists, kept (use --force to regenerate)")
                        continue
                    todo.append((name, cfg, out))
            if a.jobs > 1 and len(todo) > 1:
                import multiprocessing as mp
                from concurrent.futures import ProcessPoolExecutor

                # Every scenario has its own seed: the bags do not depend on the process count.
                with ProcessPoolExecutor(min(a.jobs, len(todo)),
                                         mp_context=mp.get_context("spawn")) as pool:
                    list(pool.map(_generate, todo))
            else:
                for item in todo:
                    _generate(item)
            print(f"benchmark: {len(todo)} scenarios written in {time.perf_counter() - t0:.0f} s "
                  f"-> {a.out}")
    except ValueError as e:
        print(f"v2x-ahd-sim: error: {e}", file=sys.stderr)
        return 2
    return 0


def _generate(item: tuple[str, Any, Path]) -> None:
    name, cfg, out = item
    run_one(name, cfg, out, force=True)


if __name__ == "__main__":
    sys.exit(main())
