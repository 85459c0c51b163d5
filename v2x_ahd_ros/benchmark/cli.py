"""``v2x-ahd-benchmark``: train and evaluate every fusion method; write docs/results.{md,json}.

    v2x-ahd-benchmark --quick --out /tmp/bench_quick           # tiny end-to-end run (~1 min)
    v2x-ahd-benchmark --out runs/bench --data data/benchmark_v2 --jobs 2 --measure 20
    v2x-ahd-benchmark --out runs/bench --data data/benchmark_v2 --jobs 2 --schedule
    v2x-ahd-benchmark --out runs/bench --data data/benchmark_v2 --jobs 2 [--time-budget MIN]

The full run reuses (or generates with ``v2x-ahd-sim benchmark``, recipe v2 by default) the
train/val/test splits, trains every run of the plan (v2x_ahd_ros.benchmark.plan) with the same
number of iterations, evaluates every ``--frame-stride``-th frame of every test scenario under
the v2 protocol and resumes: finished runs and evaluations are skipped, a run cut short by
``--time-budget`` (or a signal) continues from its last.pt, everything stays under --out. It
exits 0 when the report is written and 3 when the time budget ended it first (run the same
command again). ``--measure N`` times N iterations of every distinct config with ``--jobs``
runs side by side, the way the full run trains; ``--schedule`` turns that into the iterations
per run that fit 8 hours of this machine. Results go to --docs (default docs/ of this
checkout; --quick writes them under --out unless --docs is given).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..config import ConfigError, load_config, parse_set
from .plan import PRETRAIN_FACTOR, build_plan
from .runner import (
    count_eval_samples,
    ensure_data,
    machine,
    run_evals,
    run_plan,
    run_trainings,
    test_bags,
)

BUDGET_S = 8 * 3600
EXIT_INCOMPLETE = 3
ROOT = Path(__file__).resolve().parents[2]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v2x-ahd-benchmark", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="runs, checkpoints, eval JSON")
    p.add_argument("--data", type=Path, default=None,
                   help="benchmark splits (train/val/test); default OUT/data")
    p.add_argument("--recipe", default=None, help="passed to v2x-ahd-sim benchmark --recipe")
    p.add_argument("--scenarios", type=int, default=None, help="scenarios per split (sim)")
    p.add_argument("--frames", type=int, default=None, help="frames per scenario (sim)")
    p.add_argument("--quick", action="store_true",
                   help="tiny data, grid and channels, 2 iterations per run (the default test)")
    p.add_argument("--iters", type=int, default=None,
                   help="training iterations of every run (default: the schedule's, quick: 2)")
    p.add_argument("--max-frames", type=int, default=None,
                   help="at most N test samples per evaluation (default: quick 3, full all)")
    p.add_argument("--frame-stride", type=int, default=None, metavar="K",
                   help="evaluate every K-th frame of every test scenario, each with all its "
                        "vehicle egos (default: quick 1, full 5)")
    p.add_argument("--protocol", default="v2", choices=("v2", "opencood"),
                   help="evaluation protocol (v2x-ahd-eval --protocol); default v2")
    p.add_argument("--latency-samples", type=int, default=None, help="default quick 2, full 20")
    p.add_argument("--paper", action="store_true",
                   help="paper geometry and widths (default when --device resolves to cuda)")
    p.add_argument("--measured", type=Path, default=None,
                   help="a measure.json to plan from (default OUT/measure.json)")
    p.add_argument("--threads", type=int, default=1, help="torch threads with --jobs 1")
    p.add_argument("--jobs", type=int, default=1,
                   help="parallel one-thread training / evaluation processes (2 on 2 cores)")
    p.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                   help="stop (resumably) after this many minutes; exit code 3")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    p.add_argument("--docs", type=Path, default=None, help="where results.md/json/png go")
    p.add_argument("--measure", type=int, default=None, metavar="N",
                   help="only time N iterations of every Table 2 config, --jobs side by side")
    p.add_argument("--schedule", action="store_true",
                   help="print the 8-hour schedule from OUT/measure.json and exit")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every training run, e.g. anchors.matching=rotated "
                        "(repeatable; fixed in OUT/plan.json by the first full call)")
    return p


def measure(args: argparse.Namespace, data: Path, common: dict[str, Any]) -> dict[str, Any]:
    """N training iterations of each distinct config, ``--jobs`` of them side by side (as the
    full run trains), then one evaluation per strategy on a few test samples. Wall seconds per
    iteration of the training loop (each under the others' load), start-up per run, CPU
    seconds, and wall seconds per evaluated sample."""
    plan = build_plan(quick=args.quick, common=common)
    out = args.out / "measure"
    # One run per distinct config (the others cost what their base costs), from scratch: the
    # cost of an iteration does not depend on the starting weights.
    runs = [dataclasses.replace(r, init_from=()) for tid, r in plan.trains.items()
            if "_T" not in tid and not tid.startswith("ablation") and not r.pretrain]
    infos = run_trainings(runs, data, out, 1000, args.measure, "cpu", args.jobs,
                          threads=args.threads)
    res: dict[str, Any] = {"jobs": args.jobs, "iterations": args.measure, "runs": {}}
    for tid, info in infos.items():
        res["runs"][tid] = {k: info[k] for k in ("loop_s_per_iter", "cpu_s_per_iter", "wall_s",
                                                 "loop_wall_s", "iterations")}
        res["runs"][tid]["startup_s"] = round(info["wall_s"] - info["loop_wall_s"], 1)
        print(f"{tid:24s} {info['loop_s_per_iter']:7.3f} s/iter wall "
              f"({info['cpu_s_per_iter']:.3f} CPU s/iter, {info['iterations']} iterations, "
              f"{res['runs'][tid]['startup_s']:.0f} s start-up)", flush=True)
    # One evaluation per strategy on a few test samples, --jobs of them side by side too
    # (one per checkpoint and strategy: the Table 3/4 rows that share v2xahd's are the same).
    tasks: dict[tuple[str, str], tuple[Any, ...]] = {}
    for ev in plan.evals:
        if (ev.condition[0] == "clean" and ev.train in infos and ev.backbone == "spare_pillar"
                and ev.method in ("v2xahd", "early", "late")):
            tasks.setdefault((ev.train, ev.strategy), (
                ev, Path(infos[ev.train]["checkpoint"]), data, out, 12, "vehicles", 1,
                args.protocol))
    ev_s = []
    for key, r in run_evals(tasks, args.jobs).items():
        eid = tasks[key][0].id
        ev_s.append(r["wall_s"] / max(1, r["frames"]))
        print(f"eval {eid:18s} {ev_s[-1]:.3f} s/sample ({r['frames']} samples, model load "
              "included)", flush=True)
    res["eval_s_per_sample"] = round(max(ev_s), 3) if ev_s else None
    (args.out / "measure.json").write_text(json.dumps(res, indent=1))
    return res


def schedule(measured: dict[str, Any], n_eval_samples: int, budget_s: float,
             data_s: float = 0.0) -> tuple[int, str]:
    """Iterations per run so that every run + evaluation fits ``budget_s`` of wall time.

    ``measured`` is ``--measure``'s JSON: with ``jobs`` processes side by side, the training
    wall time is the sum over runs of (s/iteration x iterations + start-up), divided by jobs;
    the evaluations take ``n_eval_samples`` x s/sample each, divided by jobs."""
    plan = build_plan()
    runs, jobs = measured["runs"], max(1, int(measured.get("jobs", 1)))

    def base(tid: str) -> dict[str, float]:
        b = tid.removeprefix("pre_")
        # ablation_ahd_max: max fusion with a joint teacher, the cost of v2xahd (MSA is small)
        b = b.split("_T")[0] if "_T" in b else ("v2xahd" if b.startswith("ablation") else b)
        return runs.get(b) or max(runs.values(), key=lambda v: v["loop_s_per_iter"])

    def factor(tid: str) -> int:
        return PRETRAIN_FACTOR if plan.trains[tid].pretrain else 1

    per_iter = sum(base(t)["loop_s_per_iter"] * factor(t) for t in plan.trains) / jobs

    def run_min(tid: str) -> float:
        return (base(tid)["loop_s_per_iter"] * iters * factor(tid) + base(tid)["startup_s"]) / 60

    startup = sum(base(t)["startup_s"] for t in plan.trains) / jobs
    n_evals = len({(e.train, e.strategy, e.condition[0]) for e in plan.evals})   # deduplicated
    eval_s_per_sample = measured.get("eval_s_per_sample") or 0.4
    eval_s = n_evals * n_eval_samples * eval_s_per_sample / jobs
    train_s = budget_s - eval_s - data_s - startup
    iters = max(0, int(train_s / per_iter))
    lines = [f"- {len(plan.trains)} training runs and {n_evals} evaluations of "
             f"{n_eval_samples} test samples each, {jobs} process(es) side by side.",
             f"- Training: {per_iter:.2f} s of wall time per iteration of all the runs together "
             f"(each run's s/iteration measured with `--measure` under the same load, "
             f"divided by {jobs}) + {startup / 60:.0f} min of start-ups.",
             f"- Budget {budget_s / 3600:.1f} h = data generation ~{data_s / 60:.0f} min + "
             f"evaluation ~{eval_s / 60:.0f} min ({eval_s_per_sample:.3f} s/sample) + training "
             f"{(train_s + startup) / 60:.0f} min -> **{iters} iterations per run** "
             f"(batch 2: {2 * iters} samples), after the warm-start sources "
             f"({', '.join(t for t in plan.trains if plan.trains[t].pretrain)}) of "
             f"{PRETRAIN_FACTOR * iters} iterations each.",
             "- Per run: " + ", ".join(f"{t} {base(t)['loop_s_per_iter']:.2f} s/it ~"
                                       f"{run_min(t):.0f} min" for t in plan.trains) + "."]
    return iters, "\n".join(lines)


def _planned_iters(out: Path, iters: int, forced: bool,
                   common: dict[str, Any] | None = None) -> int:
    """The iterations per run (and the --set overrides) fixed by the first full call under OUT
    (plan.json), so that a resumed benchmark trains every run alike even if the schedule's
    inputs moved."""
    path = out / "plan.json"
    common = dict(common or {})
    if path.exists():
        planned = json.loads(path.read_text())
        had = int(planned["iterations_per_run"])
        if forced and had != iters:
            raise ValueError(f"{out} was planned with {had} iterations per run (plan.json); "
                             f"--iters {iters} would train its runs unlike each other")
        had_set = planned.get("set", {})
        if had_set != common:
            raise ValueError(f"{out} was planned with --set {had_set} (plan.json), this call "
                             f"has {common}: its runs would be trained unlike each other")
        return had
    path.write_text(json.dumps({"iterations_per_run": iters, "set": common}, indent=1))
    return iters


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt (as SIGINT does) inside the block; the previous handler
    comes back after it (off the main thread no handler can be set: nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    prev = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, prev)


def _legs(out: Path, leg: dict[str, Any]) -> list[dict[str, Any]]:
    """Every call of the full run under OUT (start, wall, complete): the benchmark's wall time
    is their sum."""
    path = out / "legs.json"
    legs = json.loads(path.read_text()) if path.exists() else []
    legs.append(leg)
    path.write_text(json.dumps(legs, indent=1))
    return legs


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    t0 = time.perf_counter()
    deadline = None if args.time_budget is None else time.monotonic() + 60 * args.time_budget
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    try:    # a bad --set names itself now, not in the log of a training run hours later
        common = parse_set(args.set)
        for run in build_plan(quick=args.quick, paper=args.paper, common=common).trains.values():
            load_config(run.config, run.overrides)
    except ConfigError as exc:
        print(f"v2x-ahd-benchmark: --set: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    data = args.data or args.out / "data"
    max_frames = args.max_frames or (3 if args.quick else None)
    stride = args.frame_stride or (1 if args.quick else 5)
    try:
        data_info = ({} if args.schedule else
                     ensure_data(data, args.quick, args.recipe, args.scenarios, args.frames,
                                 args.jobs))
    except RuntimeError as exc:
        print(f"v2x-ahd-benchmark: {exc}", file=sys.stderr)
        return 2
    bags = test_bags(data)
    n_eval = count_eval_samples(bags, stride) if bags else 0
    if max_frames:
        n_eval = min(n_eval, max_frames)
    measured_path = args.measured or args.out / "measure.json"
    if args.schedule:
        if not measured_path.exists():
            print(f"v2x-ahd-benchmark: {measured_path} missing: run --measure N first",
                  file=sys.stderr)
            return 2
        # Data still to generate: ~25 min (recipe v2 with 2 processes, 2-core machine).
        _, text = schedule(json.loads(measured_path.read_text()), n_eval, BUDGET_S,
                           data_s=0.0 if n_eval else 1500.0)
        print(text)
        return 0
    if args.measure:
        measure(args, data, common)
        return 0
    sched_iters, sched_text = None, ""
    if measured_path.exists() and not args.quick:
        sched_iters, sched_text = schedule(json.loads(measured_path.read_text()), n_eval,
                                           BUDGET_S, data_s=data_info["wall_s"])
    iters = args.iters or (2 if args.quick else sched_iters)
    if iters is None:
        print("v2x-ahd-benchmark: the full run needs --iters N or OUT/measure.json "
              "(run --measure N first)", file=sys.stderr)
        return 2
    try:
        iters = iters if args.quick else _planned_iters(args.out, iters, bool(args.iters), common)
    except ValueError as exc:
        print(f"v2x-ahd-benchmark: {exc}", file=sys.stderr)
        return 2
    device = args.device
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    paper = args.paper or (device == "cuda" and not args.quick)
    plan = build_plan(quick=args.quick, paper=paper, common=common)
    # --max-iters ends every run; the epoch count only has to be large enough (quick: a run's
    # 2 iterations are one epoch of the tiny split, so a warm-start source needs
    # PRETRAIN_FACTOR epochs).
    epochs = PRETRAIN_FACTOR if args.quick else 1000
    # SIGTERM stops it as Ctrl-C does: the training children are told to stop and save their
    # last.pt (runner.run_trainings), and this call ends resumably instead of with a traceback.
    try:
        with _sigterm_as_interrupt():
            results = run_plan(plan, data, args.out, epochs=epochs, max_iters=iters,
                               threads=args.threads, device=device, max_frames=max_frames,
                               latency_samples=args.latency_samples or (2 if args.quick else 20),
                               frame_stride=stride, protocol=args.protocol, jobs=args.jobs,
                               deadline=deadline)
    except KeyboardInterrupt:
        wall = round(time.perf_counter() - t0, 1)
        _legs(args.out, {"started": started, "wall_s": wall, "complete": False,
                         "interrupted": True})
        print(f"v2x-ahd-benchmark: stopped by a signal after {wall:.0f} s; unfinished runs "
              "saved their last.pt: run the same command again to continue", file=sys.stderr)
        return EXIT_INCOMPLETE
    wall = round(time.perf_counter() - t0, 1)
    legs = _legs(args.out, {"started": started, "wall_s": wall,
                            "complete": results["complete"], **results["progress"]})
    if not results["complete"]:
        p = results["progress"]
        why = ("time budget reached" if deadline is not None and time.monotonic() >= deadline
               else "stopped before the end (a run was stopped by a signal)")
        print(f"v2x-ahd-benchmark: {why} after {wall:.0f} s: "
              f"{p['trains_done']}/{p['trains']} training runs"
              + (f", {p['evals_done']}/{p['evals']} evaluations" if "evals" in p else "")
              + " done; run the same command again to continue", file=sys.stderr)
        return EXIT_INCOMPLETE
    measured = json.loads(measured_path.read_text()) if measured_path.exists() else None
    results.update({
        "quick": args.quick, "machine": machine(), "data": data_info,
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": "v2x-ahd-benchmark " + " ".join(argv if argv is not None else sys.argv[1:]),
        "iterations_per_run": iters, "max_frames": max_frames, "frame_stride": stride,
        "protocol": args.protocol, "jobs": args.jobs, "paper_config": paper, "set": common,
        "eval_samples": n_eval, "wall_s": wall, "legs": legs,
        "total_wall_s": round(sum(leg["wall_s"] for leg in legs), 1),
        "schedule": sched_text, "measured": measured if not args.quick else None})
    from .report import write_report

    docs = args.docs or (args.out if args.quick else ROOT / "docs")
    write_report(results, docs / "results.md", docs / "results.json", docs / "fig6_params_ap.png")
    print(f"wrote {docs / 'results.md'}, {docs / 'results.json'}, {docs / 'fig6_params_ap.png'} "
          f"in {results['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
