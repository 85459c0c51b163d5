"""Run the plan: generate (or reuse) the splits, train every run, evaluate every evaluation.

Resumable: a training run whose ``OUT/runs/<id>/run.json`` exists (written once it reached its
iterations) is skipped; one with a last.pt and no run.json (time budget, signal) resumes from
it; an evaluation whose ``OUT/evals/<id>.json`` exists is read back. Every artifact stays under
OUT: checkpoints, TensorBoard logs, training logs, train summaries, eval JSON.

Evaluation reads the test split through the training view (``data/view.py``) under one of the
robustness conditions (``data/conditions.py``: pose noise, latency) and runs the strategy's
offline path, the same code as ``v2x-ahd-eval``: every row's recorded command reproduces it.
"""

from __future__ import annotations

import dataclasses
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
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .plan import CONDITIONS, PRETRAIN_FACTOR, EvalRun, Plan, TrainRun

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
                frames: int | None, jobs: int = 1) -> list[str]:
    cmd = [sys.executable, "-m", "v2x_ahd_ros.sim.cli", "benchmark", "--out", str(data)]
    if jobs > 1:
        cmd += ["--jobs", str(jobs)]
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
                scenarios: int | None = None, frames: int | None = None,
                jobs: int = 1) -> dict[str, Any]:
    """Reuse the splits under ``data`` or generate the missing ones (``v2x-ahd-sim benchmark``,
    which keeps existing scenarios; ``jobs`` processes)."""
    cmd = sim_command(data, quick, recipe, scenarios, frames, jobs)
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


def test_bags(data: Path) -> list[Path]:
    return sorted(p for p in (data / "test").glob("*") if (p / "metadata.yaml").exists())


def count_eval_samples(bags: Sequence[Path], frame_stride: int) -> int:
    """Test samples of one evaluation (every vehicle as the ego on every ``frame_stride``-th
    frame), from the bags' metadata and agent lists; an estimate for the schedule (a frame
    where an ego has no pose is not scored)."""
    import math

    import yaml

    from ..bag.layout import AGENT_VEHICLE
    from ..bag.reader import BagReader

    n = 0
    for bag in bags:
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())
        counts = {t["topic_metadata"]["name"]: t["message_count"]
                  for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]}
        for a in BagReader(bag).agents:
            if a.agent_type == AGENT_VEHICLE:
                n += math.ceil(counts.get(a.points_topic, 0) / frame_stride)
    return n


# -- training -------------------------------------------------------------------------------
def train_argv(run: TrainRun, data: Path, out: Path, epochs: int, max_iters: int | None,
               threads: int, device: str, time_budget_min: float | None = None) -> list[str]:
    # No --val: the benchmark scores every checkpoint on the test split itself. A run that an
    # earlier call left unfinished (last.pt, no run.json) resumes from its last.pt.
    argv = ["--config", run.config, "--data", str(data / "train"),
            "--out", str(out), "--epochs", str(epochs), "--no-progress", "--device", device,
            "--threads", str(threads)]
    if max_iters:
        argv += ["--max-iters", str(max_iters)]
    for k, v in run.overrides.items():
        argv += ["--set", f"{k}={json.dumps(v, separators=(',', ':'))}"]
    if (out / "last.pt").exists() and not (out / "run.json").exists():
        argv += ["--resume", str(out / "last.pt")]
    if time_budget_min is not None:
        argv += ["--time-budget", f"{max(time_budget_min, 0.05):.2f}"]
    return argv


def _done_info(out: Path) -> dict[str, Any] | None:
    done = out / "run.json"
    if done.exists() and (out / "last.pt").exists():
        return {**json.loads(done.read_text()), "skipped": True}
    return None


def _finish(run: TrainRun, out: Path, argv: list[str], max_iters: int | None,
            wall_s: float, cpu_s: float) -> dict[str, Any]:
    """Record a finished run (``run.json``); a run stopped early (time budget, signal) stays
    unfinished and resumes next time."""
    summary = json.loads((out / "summary.json").read_text())
    argv = list(argv)
    if "--resume" in argv:                  # the command of the run, not of this leg of it
        i = argv.index("--resume")
        del argv[i:i + 2]
    if "--time-budget" in argv:
        i = argv.index("--time-budget")
        del argv[i:i + 2]
    prev = {}
    if (out / "partial.json").exists():     # earlier legs of a resumed run
        prev = json.loads((out / "partial.json").read_text())
    wall_s += prev.get("wall_s", 0.0)
    cpu_s += prev.get("cpu_s", 0.0)
    info = {"id": run.id, "command": "python -m v2x_ahd_ros.train.cli " + shlex.join(argv),
            "wall_s": round(wall_s, 2), "cpu_s": round(cpu_s, 2),
            "legs": prev.get("legs", 0) + 1,
            "iterations": summary["iterations"], "epochs_done": summary["epochs_done"],
            # the training loop alone (the trainer's own clock, every leg): no start-up
            "loop_wall_s": summary["wall_time_s"],
            "checkpoint": str(out / "last.pt"), "skipped": False}
    info["loop_s_per_iter"] = round(info["loop_wall_s"] / max(1, info["iterations"]), 3)
    info["cpu_s_per_iter"] = round(info["cpu_s"] / max(1, info["iterations"]), 3)
    if max_iters is not None and summary["iterations"] < max_iters:
        (out / "partial.json").write_text(json.dumps(
            {"wall_s": wall_s, "cpu_s": cpu_s, "legs": info["legs"]}, indent=1))
        info["finished"] = False
        return info
    info["finished"] = True
    (out / "run.json").write_text(json.dumps(info, indent=1))
    (out / "partial.json").unlink(missing_ok=True)
    return info


def run_training(run: TrainRun, data: Path, out_root: Path, epochs: int,
                 max_iters: int | None, threads: int, device: str,
                 time_budget_min: float | None = None) -> dict[str, Any]:
    """Train one run in this process (the same code as ``v2x-ahd-train``) unless done.
    CPU seconds are this process's (the loader worker's are not counted)."""
    from ..train.cli import main as train_main

    out = out_root / "runs" / run.id
    info = _done_info(out)
    if info is not None:
        return info
    argv = train_argv(run, data, out, epochs, max_iters, threads, device, time_budget_min)
    t0, c0 = time.perf_counter(), time.process_time()
    rc = train_main(argv)
    if rc != 0:
        raise RuntimeError(f"training run {run.id} failed (rc {rc}): v2x-ahd-train "
                           + " ".join(argv))
    return _finish(run, out, argv, max_iters, time.perf_counter() - t0,
                   time.process_time() - c0)


def run_iters(run: TrainRun, max_iters: int | None) -> int | None:
    """The iterations of ``run``: ``max_iters``, PRETRAIN_FACTOR times that for a ``pre_*``."""
    return None if max_iters is None else max_iters * (PRETRAIN_FACTOR if run.pretrain else 1)


def warm_started(run: TrainRun, trains: dict[str, dict[str, Any]]) -> TrainRun:
    """``run`` with ``train.init_from`` set to the checkpoints of its (finished) sources."""
    if not run.init_from:
        return run
    paths = [trains[src]["checkpoint"] for src in run.init_from]
    return dataclasses.replace(run, overrides={**run.overrides, "train.init_from": paths})


def run_trainings(runs: Sequence[TrainRun], data: Path, out_root: Path, epochs: int,
                  max_iters: int | None, device: str, jobs: int,
                  deadline: float | None = None, threads: int = 1
                  ) -> dict[str, dict[str, Any]]:
    """Train ``runs``: ``jobs`` 1 one after the other in this process (``threads`` threads),
    more in ``jobs`` parallel ``v2x-ahd-train`` processes of one thread each.

    A run starts once the runs it warm-starts from (``init_from``) have finished, the ready
    ones in the order given; each trains ``run_iters`` iterations. Each process's log goes to
    ``OUT/runs/<id>/train.log``; its CPU seconds (wait4: the process and its loader worker) and
    wall seconds go to run.json. A run that fails raises once the others have ended; with a
    ``deadline`` (time.monotonic) every run gets the time left as ``--time-budget`` and no run
    starts after it; a run stopped short of its iterations before the deadline (a signal)
    starts no other."""
    results: dict[str, dict[str, Any]] = {}
    todo: list[TrainRun] = []
    for run in runs:
        info = _done_info(out_root / "runs" / run.id)
        if info is None:
            todo.append(run)
        else:
            results[run.id] = info

    def ready(run: TrainRun) -> bool:
        return all(src in results and results[src].get("finished", True)
                   for src in run.init_from)

    def late(margin: float = 0.0) -> bool:
        return deadline is not None and time.monotonic() >= deadline - margin

    if jobs <= 1:
        for run in todo:
            if late():
                break
            if not ready(run):
                continue
            log.info("train %s", run.id)
            left = None if deadline is None else (deadline - time.monotonic()) / 60.0
            results[run.id] = run_training(warm_started(run, results), data, out_root, epochs,
                                           run_iters(run, max_iters), threads, device, left)
            if not results[run.id].get("finished", True) and not late(60.0):
                break                                   # stopped by a signal
        return {r.id: results[r.id] for r in runs if r.id in results}     # the given order
    active: dict[int, tuple[TrainRun, list[str], float, Any]] = {}
    failed: list[str] = []
    stopped = False     # a run ended short of its iterations before the deadline: a signal
    try:
        while todo or active:
            while len(active) < jobs and not stopped and not late(30.0):
                run = next((r for r in todo if ready(r)), None)
                if run is None:
                    break
                todo.remove(run)
                out = out_root / "runs" / run.id
                out.mkdir(parents=True, exist_ok=True)
                left = None if deadline is None else (deadline - time.monotonic()) / 60.0
                argv = train_argv(warm_started(run, results), data, out, epochs,
                                  run_iters(run, max_iters), 1, device, left)
                logf = (out / "train.log").open("a")
                proc = subprocess.Popen([sys.executable, "-m", "v2x_ahd_ros.train.cli", *argv],
                                        stdout=logf, stderr=subprocess.STDOUT,
                                        env={**os.environ, "OMP_NUM_THREADS": "1"})
                logf.close()
                log.info("train %s (pid %d)", run.id, proc.pid)
                active[proc.pid] = (run, argv, time.perf_counter(), proc)
            if not active:
                break             # the deadline came first, or what is left cannot start
            ended = []
            for pid in active:            # our children only (wait4: their own rusage)
                got, status, ru = os.wait4(pid, os.WNOHANG)
                if got == pid:
                    ended.append((pid, status, ru))
            if not ended:
                time.sleep(0.5)
                continue
            for pid, status, ru in ended:
                run, argv, t0, proc = active.pop(pid)
                proc.returncode = os.waitstatus_to_exitcode(status)   # reaped: Popen knows
                if proc.returncode != 0:
                    failed.append(f"{run.id} (rc {proc.returncode}, log "
                                  f"{out_root / 'runs' / run.id / 'train.log'})")
                    continue
                results[run.id] = _finish(run, out_root / "runs" / run.id, argv,
                                          run_iters(run, max_iters), time.perf_counter() - t0,
                                          ru.ru_utime + ru.ru_stime)
                if not results[run.id]["finished"] and not stopped and not late(60.0):
                    stopped = True      # (SIGINT/SIGTERM to the runs): start no other run
                    log.warning("%s stopped before its iterations: no further run starts",
                                run.id)
    finally:
        for _, _, _, proc in active.values():          # interrupted: the children save last.pt
            proc.terminate()
        for _, _, _, proc in active.values():
            proc.wait()
    if failed:
        raise RuntimeError("training run(s) failed: " + "; ".join(failed))
    return {r.id: results[r.id] for r in runs if r.id in results}         # the given order


# -- evaluation ----------------------------------------------------------------------------
def detect(model: Any, batch: Any, strategy: str) -> list[Any]:
    """The strategy's offline detection (intermediate fusion passes the samples' time delays
    to the model, as the live ego does)."""
    from ..strategy import get_strategy

    return get_strategy(strategy).detect_batch(model, batch)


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


_SAMPLE_CACHE: dict[tuple[Any, ...], list[Any]] = {}
CACHE_MAX_FRAMES = 50     # small evaluations (--quick) keep their samples in memory


def eval_samples(bags: Sequence[Path], cfg: Any, cond: tuple[str, float, float, int],
                 egos: str, max_frames: int | None, frame_stride: int = 1,
                 protocol: str = "v2", max_agents: int | None = None) -> list[Any] | Any:
    """The test samples of one condition (data/conditions.py): every ``frame_stride``-th
    frame of every test scenario (each with all its egos), at most ``max_frames`` samples;
    ``max_agents`` per sample (default the checkpoint's)."""
    from ..data.conditions import condition_samples
    from ..data.view import every_kth_frame
    from ..eval.evaluator import PROTOCOLS

    n_agents = cfg.data.max_agents if max_agents is None else max_agents
    key = (tuple(map(str, bags)), cfg.grid, cfg.data.comm_range, n_agents, cond,
           egos, max_frames, frame_stride, protocol)
    if key in _SAMPLE_CACHE:
        return _SAMPLE_CACHE[key]
    _, sxy, syaw, k = cond
    it = condition_samples(bags, cfg.grid, cfg.data.comm_range, n_agents, egos,
                           pose_noise=(sxy, syaw), latency_frames=k,
                           keep_ego_box=PROTOCOLS[protocol].ego_box_is_gt)
    it = itertools.islice(every_kth_frame(it, frame_stride), max_frames)
    if max_frames is None or max_frames > CACHE_MAX_FRAMES:
        return it
    _SAMPLE_CACHE[key] = list(it)
    return _SAMPLE_CACHE[key]


def condition_flags(cond: tuple[str, float, float, int]) -> str:
    """The ``v2x-ahd-eval`` flags of a condition ("" for clean)."""
    _, sxy, syaw, k = cond
    if k > 0:
        return f" --latency-frames {k}"
    if sxy or syaw:
        return f" --pose-noise {sxy:g} {syaw:g}"
    return ""


def eval_path(out_root: Path, ev: EvalRun) -> Path:
    return out_root / "evals" / f"{ev.id.replace(':', '_').replace('+', 'plus_')}.json"


def run_eval(ev: EvalRun, ckpt: Path, data: Path, out_root: Path, max_frames: int | None,
             egos: str = "vehicles", frame_stride: int = 1,
             protocol: str = "v2") -> dict[str, Any]:
    """AP@0.5/0.7 (both sort modes) and recall per class of one checkpoint + strategy +
    condition on the test split, under the evaluator's ``protocol`` (v2: trucks and buses are
    GT, pedestrians and cyclists don't care, the ego's own car is not GT)."""
    import torch

    from ..data.dataset import collate
    from ..eval.cli import make_frame, sample_max_agents
    from ..eval.evaluator import evaluate
    from ..model.checkpoint import load_checkpoint

    path = eval_path(out_root, ev)
    if path.exists():
        return {**json.loads(path.read_text()), "skipped": True}
    t0, c0 = time.perf_counter(), time.process_time()
    model, cfg, info = load_checkpoint(ckpt)
    model.eval()
    eval_range = cfg.grid.as_array()
    bags = test_bags(data)
    frames, nbytes, n_agents = [], [], []
    # The same rule as v2x-ahd-eval: late fusion of the ego-only detector gathers every agent.
    samples = eval_samples(bags, cfg, ev.condition, egos, max_frames, frame_stride, protocol,
                           sample_max_agents(cfg, ev.strategy))
    with torch.no_grad():
        for sample in samples:
            batch = collate([sample])
            det = detect(model, batch, ev.strategy)[0]
            frames.append(make_frame(det.boxes.double().numpy(), det.scores.numpy(),
                                     sample.gt_boxes, sample.gt_ids, eval_range,
                                     f"{sample.scenario}:{sample.ego}@{sample.stamp_ns}",
                                     protocol=protocol, gt_classes=sample.gt_classes,
                                     dontcare_boxes=sample.dontcare_boxes,
                                     ego_box=sample.ego_box))
            n_agents.append(len(sample.agents))
            if ev.condition[0] == "clean":
                nbytes.append(message_bytes(model, batch, ev.strategy))
    report = evaluate(frames, (0.5, 0.7), protocol=protocol)
    res = {"id": ev.id, "train": ev.train, "method": ev.method, "backbone": ev.backbone,
           "strategy": ev.strategy, "condition": ev.condition[0], "tables": list(ev.tables),
           "checkpoint": str(ckpt), "model_id": info["model_id"], "protocol": protocol,
           "ap": {sort: {str(t): round(report.ap(t, sort), 4) for t in (0.5, 0.7)}
                  for sort in ("per_frame", "global_sort")},
           "recall_per_class": _recall_per_class(report), "predictions_on_ego": report.n_on_ego,
           "frames": report.n_frames, "gt": report.n_gt, "predictions": report.n_pred,
           "mean_agents": float(np.mean(n_agents)) if n_agents else 0.0,
           "bytes_per_message": round(float(np.mean(nbytes)), 1) if nbytes else None,
           "test_time_params": test_time_params(model, ev.strategy),
           "eval_command": (f"python -m v2x_ahd_ros.eval.cli --checkpoint {ckpt} --bags "
                            f"{' '.join(str(b) for b in bags)} --fusion-mode {ev.strategy} "
                            f"--protocol {protocol} "
                            f"--eval-range {' '.join(f'{v:g}' for v in eval_range)}"
                            + condition_flags(ev.condition)
                            + (f" --frame-stride {frame_stride}" if frame_stride > 1 else "")
                            + (f" --max-frames {max_frames}" if max_frames else "")),
           "wall_s": round(time.perf_counter() - t0, 2),
           "cpu_s": round(time.process_time() - c0, 2), "skipped": False}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    return res


def _recall_per_class(report: Any) -> dict[str, dict[str, float]]:
    """GT count and recall@0.5 per GT class (car, van, truck, bus), as the evaluator prints."""
    return {c: {"gt": v["gt"], "recall_0.5": round(report.class_recall(c, 0.5), 4)}
            for c, v in report.per_class.items()}


def measure_latency(items: Sequence[tuple[str, Path, str]], data: Path, n_samples: int,
                    repeats: int = 3) -> dict[str, dict[str, float]]:
    """CPU latency of one frame (every agent's agent stages + the ego stages, batch 1, one
    thread) per method, measured side by side: the methods take turns on each sample, so a
    change in machine load hits all of them alike. Median wall ms and median process CPU ms."""
    import torch

    from ..data.dataset import collate
    from ..eval.cli import sample_max_agents
    from ..model.checkpoint import load_checkpoint

    torch.set_num_threads(1)
    models = {}
    for name, ckpt, strategy in items:
        m, cfg, _ = load_checkpoint(ckpt)
        models[name] = (m.eval(), cfg, strategy)
    cfg0 = next(iter(models.values()))[1]
    # One set of samples for every method, with as many agents as the most cooperative one
    # gathers (the first model is often the ego-only one: its max_agents 1 would time every
    # method on the ego alone); an ego-only strategy reads the ego of each.
    agents = max(sample_max_agents(cfg, strategy) for _, cfg, strategy in models.values())
    # Spread over every test scenario (the first frames of one scenario hold fewer agents in
    # range than the split does): every 5th clean frame, first vehicle as the ego, then n
    # evenly.
    pool = list(eval_samples(test_bags(data), cfg0, CONDITIONS[0], "first", None, 5,
                             max_agents=agents))
    pick = np.unique(np.linspace(0, len(pool) - 1, min(n_samples, len(pool))).round())
    samples = [pool[int(i)] for i in pick] if pool else []
    wall: dict[str, list[float]] = {n: [] for n in models}
    cpu: dict[str, list[float]] = {n: [] for n in models}
    with torch.no_grad():
        for s in samples:
            batch = collate([s])
            for _ in range(repeats):
                for name, (m, _, strategy) in models.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    detect(m, batch, strategy)
                    wall[name].append((time.perf_counter() - t0) * 1e3)
                    cpu[name].append((time.process_time() - c0) * 1e3)
    mean_agents = float(np.mean([len(s.agents) for s in samples])) if samples else 0.0
    return {n: {"wall_ms": round(float(np.median(wall[n])), 2),
                "cpu_ms": round(float(np.median(cpu[n])), 2), "samples": len(samples),
                "mean_agents": round(mean_agents, 2)}
            for n in models}


def _eval_worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def run_evals(tasks: dict[Any, tuple[Any, ...]], jobs: int,
              deadline: float | None = None) -> dict[Any, dict[str, Any]]:
    """``run_eval(*args)`` for every task (key -> args), ``jobs`` one-thread processes side by
    side (1: in this process); stored results are read back, and after the ``deadline``
    (time.monotonic) no evaluation starts: the missing keys are the ones not done."""
    def late() -> bool:
        return deadline is not None and time.monotonic() >= deadline

    done: dict[Any, dict[str, Any]] = {}
    if jobs <= 1:
        for key, args in tasks.items():
            if late() and not eval_path(args[3], args[0]).exists():
                continue
            log.info("eval %s", args[0].id)
            done[key] = run_eval(*args)
        return done
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    pending = deque(tasks.items())
    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn"),
                             initializer=_eval_worker_init) as pool:
        running: dict[Any, Any] = {}
        while pending or running:
            while pending and len(running) < jobs:
                key, args = pending.popleft()
                if eval_path(args[3], args[0]).exists():
                    done[key] = run_eval(*args)           # reads the stored result
                elif not late():
                    running[pool.submit(run_eval, *args)] = key
            if not running:
                break
            ended, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in ended:
                done[running.pop(fut)] = fut.result()
    return done


def run_plan(plan: Plan, data: Path, out: Path, *, epochs: int,
             max_iters: int | None, threads: int, device: str, max_frames: int | None,
             latency_samples: int, frame_stride: int = 1, protocol: str = "v2",
             jobs: int = 1, deadline: float | None = None) -> dict[str, Any]:
    """The warm-start sources (``pre_*``, PRETRAIN_FACTOR x ``max_iters``), every other
    training run from them, then every evaluation, then the side-by-side latency.

    ``jobs`` 1 runs everything in this process (``threads`` threads); more runs that many
    one-thread training processes, then that many one-thread evaluation processes. With a
    ``deadline`` (time.monotonic) nothing starts after it and the result has
    ``complete: False``: the same call later resumes (unfinished runs from their last.pt)."""
    # The warm-start sources first (they take longest and the others wait for them).
    order = sorted(plan.trains.values(), key=lambda r: not r.pretrain)
    trains = run_trainings(order, data, out, epochs, max_iters, device, jobs, deadline, threads)
    trains = {t: trains[t] for t in plan.trains if t in trains}           # the plan's order
    finished = {t for t, i in trains.items() if i.get("finished", True)}
    progress = {"trains_done": len(finished), "trains": len(plan.trains)}
    if len(finished) < len(plan.trains):
        return {"complete": False, "trains": trains, "progress": progress}

    # Evaluations: one per (checkpoint, strategy, condition); the rows that share one copy it.
    unique: dict[tuple[str, str, str], EvalRun] = {}
    for ev in plan.evals:
        unique.setdefault((ev.train, ev.strategy, ev.condition[0]), ev)

    def args_of(ev: EvalRun) -> tuple[Any, ...]:
        return (ev, Path(trains[ev.train]["checkpoint"]), data, out, max_frames, "vehicles",
                frame_stride, protocol)

    done = run_evals({key: args_of(ev) for key, ev in unique.items()}, jobs, deadline)
    progress.update(evals_done=len(done), evals=len(unique))
    if len(done) < len(unique):
        return {"complete": False, "trains": trains, "progress": progress}
    evals: list[dict[str, Any]] = []
    for ev in plan.evals:
        key = (ev.train, ev.strategy, ev.condition[0])
        res = done[key]
        if res["id"] != ev.id:   # same checkpoint, strategy and condition: the same numbers
            res = {**res, "id": ev.id, "method": ev.method, "backbone": ev.backbone,
                   "tables": list(ev.tables), "same_as": res["id"]}
        evals.append(res)
    lat_items = [(e.method + ("" if e.backbone == "spare_pillar" else "_pointpillar"),
                  Path(trains[e.train]["checkpoint"]), e.strategy)
                 for e in plan.evals if "table2" in e.tables]
    latency = measure_latency(lat_items, data, latency_samples)
    return {"complete": True, "trains": trains, "evals": evals, "latency": latency,
            "progress": progress}
