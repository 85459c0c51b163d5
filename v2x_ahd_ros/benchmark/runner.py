"""Run the plan: generate (or reuse) the splits, train every run, evaluate every evaluation.

Resumable: a training run whose ``OUT/runs/<id>/run.json`` exists (written after a successful
``v2x-ahd-train``) is skipped; an evaluation whose ``OUT/evals/<id>.json`` exists is read back.
Every artifact stays under OUT: checkpoints, TensorBoard logs, train summaries, eval JSON.

Evaluation reads the test split through the training view (``data/view.py``) and the strategy's
offline path; intermediate fusion passes the time delays to the model itself, so V2X-ViT sees
the simulated latency as it would live. Conditions (the peers' robustness protocol):
- pose noise: every non-ego agent's pose gets Gaussian x/y (sigma m) and yaw (sigma deg) errors
  (the fused cloud of early fusion is rebuilt from the noisy poses; GT is untouched);
- latency k frames: every non-ego agent's cloud and (true) pose come from k sweeps (100 ms each)
  before the ego's, and their time delay is the stamp difference.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import platform
import shlex
import subprocess
import sys
import time
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .plan import EvalRun, Plan, TrainRun

log = logging.getLogger("v2x_ahd_benchmark")

LATE_BYTES_PER_BOX = 11 * 8     # Detection3D: position 3 + orientation 4 + size 3 + score, f64
POINT_BYTES = 16                # PointCloud2 x, y, z, intensity float32


def machine() -> dict[str, Any]:
    import torch

    info = {"platform": platform.platform(), "python": platform.python_version(),
            "torch": torch.__version__, "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    try:
        info["loadavg_1min"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return info


# -- data -----------------------------------------------------------------------------------
def sim_command(data: Path, quick: bool, recipe: str | None, scenarios: int | None,
                frames: int | None) -> list[str]:
    cmd = [sys.executable, "-m", "v2x_ahd_ros.sim.cli", "benchmark", "--out", str(data)]
    if quick:
        scenarios, frames = scenarios or 1, frames or 4
    if scenarios is not None:
        cmd += ["--scenarios", str(scenarios)]
    if frames is not None:
        cmd += ["--frames", str(frames)]
    if recipe:
        cmd += ["--recipe", recipe]      # the v2 recipe of the detection-quality issue
    return cmd


def ensure_data(data: Path, quick: bool, recipe: str | None = None,
                scenarios: int | None = None, frames: int | None = None) -> dict[str, Any]:
    """Reuse the splits under ``data`` or generate the missing ones (``v2x-ahd-sim benchmark``,
    which keeps existing scenarios)."""
    cmd = sim_command(data, quick, recipe, scenarios, frames)
    splits = {s: sorted(p for p in (data / s).glob("*") if (p / "metadata.yaml").exists())
              for s in ("train", "val", "test")}
    if all(splits.values()):
        return {"command": " ".join(cmd), "reused": True, "wall_s": 0.0,
                "scenarios": {s: len(v) for s, v in splits.items()}}
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"benchmark data: {' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    splits = {s: sorted(p for p in (data / s).glob("*") if (p / "metadata.yaml").exists())
              for s in ("train", "val", "test")}
    return {"command": " ".join(cmd), "reused": False, "wall_s": time.perf_counter() - t0,
            "scenarios": {s: len(v) for s, v in splits.items()}}


# -- training -------------------------------------------------------------------------------
def train_argv(run: TrainRun, data: Path, out: Path, epochs: int, max_iters: int | None,
               threads: int, device: str) -> list[str]:
    # No --val: the benchmark scores every checkpoint on the test split itself.
    argv = ["--config", run.config, "--data", str(data / "train"),
            "--out", str(out), "--epochs", str(epochs), "--no-progress", "--device", device,
            "--threads", str(threads)]
    if max_iters:
        argv += ["--max-iters", str(max_iters)]
    for k, v in run.overrides.items():
        argv += ["--set", f"{k}={json.dumps(v, separators=(',', ':'))}"]
    return argv


def run_training(run: TrainRun, data: Path, out_root: Path, epochs: int,
                 max_iters: int | None, threads: int, device: str) -> dict[str, Any]:
    """Train one run (in this process, the same code as ``v2x-ahd-train``) unless done."""
    from ..train.cli import main as train_main

    out = out_root / "runs" / run.id
    done = out / "run.json"
    if done.exists() and (out / "last.pt").exists():
        info = json.loads(done.read_text())
        info["skipped"] = True
        return info
    argv = train_argv(run, data, out, epochs, max_iters, threads, device)
    t0, c0 = time.perf_counter(), time.process_time()
    rc = train_main(argv)
    if rc != 0:
        raise RuntimeError(f"training run {run.id} failed (rc {rc}): v2x-ahd-train "
                           + " ".join(argv))
    summary = json.loads((out / "summary.json").read_text())
    info = {"id": run.id, "command": "python -m v2x_ahd_ros.train.cli " + shlex.join(argv),
            "wall_s": round(time.perf_counter() - t0, 2),
            "cpu_s": round(time.process_time() - c0, 2),
            "iterations": summary["iterations"], "epochs_done": summary["epochs_done"],
            "checkpoint": str(out / "last.pt"), "skipped": False}
    info["cpu_s_per_iter"] = round(info["cpu_s"] / max(1, info["iterations"]), 3)
    done.write_text(json.dumps(info, indent=1))
    return info


# -- evaluation conditions ------------------------------------------------------------------
def _planar(dx: float, dy: float, dyaw: float) -> np.ndarray:
    c, s = np.cos(dyaw), np.sin(dyaw)
    D = np.eye(4)
    D[:2, :2] = [[c, -s], [s, c]]
    D[:2, 3] = dx, dy
    return D


def with_pose_noise(sample: Any, rng: np.random.Generator, sigma_xy: float,
                    sigma_yaw_deg: float) -> Any:
    """Copy of a CoopSample whose non-ego poses carry Gaussian errors (x, y, yaw about the
    agent's own origin); the fused cloud is rebuilt from the noisy poses."""
    import dataclasses

    T = sample.T_ego_agent.copy()
    a = T.shape[0]
    if a < 2 or (sigma_xy == 0 and sigma_yaw_deg == 0):
        return sample
    dxy = rng.normal(0.0, sigma_xy, (a - 1, 2))
    dyaw = np.deg2rad(rng.normal(0.0, sigma_yaw_deg, a - 1))
    parts = np.split(sample.fused, np.cumsum([len(c) for c in sample.clouds])[:-1])
    fused = [parts[0]]
    for i in range(1, a):
        Tn = T[i].copy()
        Tn[:3, :3] = _planar(0, 0, dyaw[i - 1])[:3, :3] @ T[i][:3, :3]
        Tn[:2, 3] += dxy[i - 1]
        D = Tn @ np.linalg.inv(T[i])              # planar: commutes with the z shift
        p = parts[i].copy()
        p[:, :3] = (p[:, :3].astype(np.float64) @ D[:3, :3].T + D[:3, 3]).astype(np.float32)
        fused.append(p)
        T[i] = Tn
    return dataclasses.replace(sample, T_ego_agent=T, fused=np.concatenate(fused))


def delayed_samples(bags: Sequence[Path], cfg: Any, k: int, egos: str) -> Iterator[
        tuple[Any, np.ndarray]]:
    """(CoopSample, time delays (A,) s) with every non-ego agent k sweeps late."""
    from ..bag.reader import BagReader
    from ..data.view import build_sample, delayed_frame, select_egos

    for path in bags:
        reader = BagReader(path)
        history: deque[Any] = deque(maxlen=k + 1)
        for frame in reader.frames():
            history.append(frame)
            if len(history) <= k:
                continue
            old = history[0]
            present = [a for a in frame.clouds if a in frame.poses]
            for ego in select_egos(reader.agents, present, egos):
                merged = delayed_frame(frame, ego, {n: old for n in {*old.clouds, *old.poses}})
                s = build_sample(merged, reader.agents, ego, cfg.grid, cfg.data.comm_range,
                                 cfg.data.max_agents, reader.name)
                if s is None:
                    continue
                delay = np.array([0.0] + [(frame.stamp_ns - old.stamp_ns) * 1e-9] *
                                 (len(s.agents) - 1), np.float32)
                yield s, delay


def condition_samples(bags: Sequence[Path], cfg: Any, cond: tuple[str, float, float, int],
                      egos: str, seed: int = 0) -> Iterator[tuple[Any, np.ndarray]]:
    from ..data.view import iter_samples

    _, sxy, syaw, k = cond
    if k > 0:
        yield from delayed_samples(bags, cfg, k, egos)
        return
    rng = np.random.default_rng(seed)
    for s in iter_samples([str(b) for b in bags], cfg.grid, cfg.data.comm_range, egos,
                          cfg.data.max_agents):
        yield with_pose_noise(s, rng, sxy, syaw), np.zeros(len(s.agents), np.float32)


def detect(model: Any, batch: Any, strategy: str, delay: np.ndarray) -> list[Any]:
    """The strategy's offline detection; intermediate fusion also gets the time delays."""
    import torch

    from ..strategy import get_strategy

    if strategy != "intermediate":
        return get_strategy(strategy).detect_batch(model, batch)
    from ..model.stages import EgoInput, run_stages
    from ..strategy.intermediate import encode_batch

    rl = batch.record_len
    wire = encode_batch(model, batch.points, int(rl.sum()), model.ego_rows(rl))
    return run_stages(model.ego_stages(), EgoInput(wire, rl, batch.T_ego_agent,
                                                  batch.agent_types,
                                                  torch.as_tensor(delay)))


def message_bytes(model: Any, batch: Any, strategy: str) -> float:
    """Mean bytes of one agent's shared payload for this sample (intermediate: the feature
    codec's smallest encoding, as the nodes send it; late: the boxes each agent detects on its
    own sweep, which is what it shares, not the ego's merged output)."""
    import torch

    from ..features import ENCODING_AUTO, FeatureSpec, encode_feature
    from ..strategy.intermediate import all_own, encode_batch, fuse_batch

    n = max(1, int(batch.record_len.sum()))
    if strategy == "none":
        return 0.0
    if strategy == "early":
        return float(len(batch.points)) / n * POINT_BYTES
    if strategy == "late":
        dev = model.anchors.device
        own = fuse_batch(model, encode_batch(model, batch.points, n, all_own(n, dev)),
                         torch.ones(n, dtype=torch.long, device=dev),
                         torch.eye(4, device=dev).expand(n, 4, 4),
                         getattr(batch, "agent_types", None))
        return float(np.mean([len(d.boxes) for d in own])) * LATE_BYTES_PER_BOX

    # What each agent sends the others (the cells it shares; its own ego reads it whole).
    wire = encode_batch(model, batch.points, n).cpu().numpy()
    spec = FeatureSpec.from_grid(wire.shape[1:], model.grid, model.stride, "bench",
                                 model.cfg.compression.wire_dtype)
    sizes = [len(encode_feature(w, spec, agent_id="a", agent_type=0, stamp_ns=0,
                                frame_id="a/lidar", T_map_sensor=np.eye(4), sensor_height=1.8,
                                sequence=0, encoding=ENCODING_AUTO)["payload"]) for w in wire]
    return float(np.mean(sizes))


def test_time_params(model: Any, strategy: str) -> int:
    from ..model.params import count

    if strategy == "early":
        return count(model.teacher) + count(model.teacher_head)
    mods = [model.student, model.head]
    if strategy == "intermediate":
        mods += [model.compressor, model.fusion]
    return sum(count(m) for m in mods)


_SAMPLE_CACHE: dict[tuple[Any, ...], list[tuple[Any, np.ndarray]]] = {}
CACHE_MAX_FRAMES = 50     # small evaluations (--quick) keep their samples in memory


def eval_samples(bags: Sequence[Path], cfg: Any, cond: tuple[str, float, float, int],
                 egos: str, max_frames: int | None) -> list[tuple[Any, np.ndarray]] | Any:
    key = (tuple(map(str, bags)), cfg.grid, cfg.data.comm_range, cfg.data.max_agents, cond,
           egos, max_frames)
    if key in _SAMPLE_CACHE:
        return _SAMPLE_CACHE[key]
    it = itertools.islice(condition_samples(bags, cfg, cond, egos), max_frames)
    if max_frames is None or max_frames > CACHE_MAX_FRAMES:
        return it
    _SAMPLE_CACHE[key] = list(it)
    return _SAMPLE_CACHE[key]


def run_eval(ev: EvalRun, ckpt: Path, data: Path, out_root: Path, max_frames: int | None,
             egos: str = "vehicles") -> dict[str, Any]:
    """AP@0.5/0.7 (both sort modes) of one checkpoint + strategy + condition on the test split."""
    import torch

    from ..data.dataset import collate
    from ..eval.cli import make_frame
    from ..eval.evaluator import evaluate
    from ..model.checkpoint import load_checkpoint

    path = out_root / "evals" / f"{ev.id.replace(':', '_').replace('+', 'plus_')}.json"
    if path.exists():
        return {**json.loads(path.read_text()), "skipped": True}
    t0 = time.perf_counter()
    model, cfg, info = load_checkpoint(ckpt)
    model.eval()
    eval_range = cfg.grid.as_array()
    bags = sorted(p for p in (data / "test").glob("*") if (p / "metadata.yaml").exists())
    frames, nbytes, n_agents = [], [], []
    samples = eval_samples(bags, cfg, ev.condition, egos, max_frames)
    with torch.no_grad():
        for sample, delay in samples:
            batch = collate([sample])
            det = detect(model, batch, ev.strategy, delay)[0]
            frames.append(make_frame(det.boxes.double().numpy(), det.scores.numpy(),
                                     sample.gt_boxes, sample.gt_ids, eval_range,
                                     f"{sample.scenario}:{sample.ego}@{sample.stamp_ns}"))
            n_agents.append(len(sample.agents))
            if ev.condition[0] == "clean":
                nbytes.append(message_bytes(model, batch, ev.strategy))
    report = evaluate(frames, (0.5, 0.7))
    res = {"id": ev.id, "train": ev.train, "method": ev.method, "backbone": ev.backbone,
           "strategy": ev.strategy, "condition": ev.condition[0], "tables": list(ev.tables),
           "checkpoint": str(ckpt), "model_id": info["model_id"],
           "ap": {sort: {str(t): round(report.ap(t, sort), 4) for t in (0.5, 0.7)}
                  for sort in ("per_frame", "global_sort")},
           "frames": report.n_frames, "gt": report.n_gt, "predictions": report.n_pred,
           "mean_agents": float(np.mean(n_agents)) if n_agents else 0.0,
           "bytes_per_message": round(float(np.mean(nbytes)), 1) if nbytes else None,
           "test_time_params": test_time_params(model, ev.strategy),
           "eval_command": (f"python -m v2x_ahd_ros.eval.cli --checkpoint {ckpt} --bags "
                            f"{' '.join(str(b) for b in bags)} --fusion-mode {ev.strategy} "
                            f"--eval-range {' '.join(f'{v:g}' for v in eval_range)}"
                            + (f" --max-frames {max_frames}" if max_frames else "")),
           "wall_s": round(time.perf_counter() - t0, 2), "skipped": False}
    if ev.condition[0] != "clean":
        res["eval_command"] += "  # + condition " + ev.condition[0] + " (v2x-ahd-benchmark only)"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    return res


def measure_latency(items: Sequence[tuple[str, Path, str]], data: Path, n_samples: int,
                    repeats: int = 3) -> dict[str, dict[str, float]]:
    """CPU latency of one frame (every agent's agent stages + the ego stages, batch 1, one
    thread) per method, measured side by side: the methods take turns on each sample, so a
    change in machine load hits all of them alike. Median wall ms and median process CPU ms."""
    import torch

    from ..data.dataset import collate
    from ..data.view import iter_samples
    from ..model.checkpoint import load_checkpoint

    torch.set_num_threads(1)
    models = {}
    for name, ckpt, strategy in items:
        m, cfg, _ = load_checkpoint(ckpt)
        models[name] = (m.eval(), cfg, strategy)
    cfg0 = next(iter(models.values()))[1]
    bags = sorted(p for p in (data / "test").glob("*") if (p / "metadata.yaml").exists())
    samples = list(itertools.islice(iter_samples([str(b) for b in bags], cfg0.grid,
                                                 cfg0.data.comm_range, "first",
                                                 cfg0.data.max_agents), n_samples))
    wall: dict[str, list[float]] = {n: [] for n in models}
    cpu: dict[str, list[float]] = {n: [] for n in models}
    with torch.no_grad():
        for s in samples:
            batch = collate([s])
            for _ in range(repeats):
                for name, (m, _, strategy) in models.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    detect(m, batch, strategy, np.zeros(len(s.agents), np.float32))
                    wall[name].append((time.perf_counter() - t0) * 1e3)
                    cpu[name].append((time.process_time() - c0) * 1e3)
    return {n: {"wall_ms": round(float(np.median(wall[n])), 2),
                "cpu_ms": round(float(np.median(cpu[n])), 2), "samples": len(samples)}
            for n in models}


def run_plan(plan: Plan, data: Path, out: Path, *, epochs: int,
             max_iters: int | None, threads: int, device: str, max_frames: int | None,
             latency_samples: int) -> dict[str, Any]:
    trains = {}
    for tid, run in plan.trains.items():
        log.info("train %s", tid)
        trains[tid] = run_training(run, data, out, epochs, max_iters, threads, device)
    evals: list[dict[str, Any]] = []
    done: dict[tuple[str, str, str], dict[str, Any]] = {}
    for ev in plan.evals:
        key = (ev.train, ev.strategy, ev.condition[0])
        if key in done:          # same checkpoint, strategy and condition: the same numbers
            evals.append({**done[key], "id": ev.id, "method": ev.method,
                          "backbone": ev.backbone, "tables": list(ev.tables), "same_as":
                          done[key]["id"]})
            continue
        log.info("eval %s", ev.id)
        res = run_eval(ev, Path(trains[ev.train]["checkpoint"]), data, out, max_frames)
        done[key] = res
        evals.append(res)
    lat_items = [(e.method + ("" if e.backbone == "spare_pillar" else "_pointpillar"),
                  Path(trains[e.train]["checkpoint"]), e.strategy)
                 for e in plan.evals if "table2" in e.tables]
    latency = measure_latency(lat_items, data, latency_samples)
    return {"trains": trains, "evals": evals, "latency": latency}
