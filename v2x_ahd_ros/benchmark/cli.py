"""``v2x-ahd-benchmark``: train and evaluate every fusion method; write docs/results.{md,json}.

    v2x-ahd-benchmark --quick --out /tmp/bench_quick           # tiny end-to-end run (~1 min)
    v2x-ahd-benchmark --measure 8 --out runs/bench             # CPU s/iteration per config
    v2x-ahd-benchmark --schedule --out runs/bench              # the 8-hour plan from them
    v2x-ahd-benchmark --out runs/bench --data data/benchmark [--recipe v2]   # the full run

The full run reuses (or generates with ``v2x-ahd-sim benchmark``) the train/val/test splits,
trains every run of the plan (v2x_ahd_ros.benchmark.plan) with the same number of iterations,
evaluates on the test split and resumes: finished runs and evaluations are skipped, everything
stays under --out. Results go to --docs (default docs/ of this checkout; --quick writes them
under --out unless --docs is given).
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import sys
import time
from pathlib import Path

from .plan import build_plan
from .runner import ensure_data, machine, run_plan, run_training

BUDGET_S = 8 * 3600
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
                   help="test samples per evaluation (default: quick 4, full 300)")
    p.add_argument("--latency-samples", type=int, default=None, help="default quick 2, full 20")
    p.add_argument("--paper", action="store_true",
                   help="paper geometry and widths (default when --device resolves to cuda)")
    p.add_argument("--measured", type=Path, default=None,
                   help="a measure.json whose 8-hour schedule goes into the report")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    p.add_argument("--docs", type=Path, default=None, help="where results.md/json/png go")
    p.add_argument("--measure", type=int, default=None, metavar="N",
                   help="only measure CPU s/iteration of every Table 2 config (N iterations)")
    p.add_argument("--schedule", action="store_true",
                   help="print the 8-hour schedule from OUT/measure.json and exit")
    return p


def measure(args: argparse.Namespace, data: Path) -> dict[str, dict[str, float]]:
    """N training iterations of each distinct config; CPU seconds per iteration."""
    plan = build_plan(quick=args.quick)
    out = args.out / "measure"
    res = {}
    for tid, run in plan.trains.items():
        if "_T" in tid or tid.startswith("ablation"):
            continue          # same cost as their base config
        info = run_training(run, data, out, 1, args.measure, args.threads, "cpu")
        res[tid] = {"cpu_s_per_iter": info["cpu_s_per_iter"], "iterations": info["iterations"],
                    "wall_s": info["wall_s"]}
        print(f"{tid:24s} {info['cpu_s_per_iter']:7.3f} CPU s/iter "
              f"({info['iterations']} iterations, {info['wall_s']:.0f} s wall)", flush=True)
    (args.out / "measure.json").write_text(json.dumps(res, indent=1))
    return res


def schedule(measured: dict[str, dict[str, float]], n_eval_frames: int, budget_s: float,
             eval_s_per_frame: float = 0.4, data_s: float = 1500.0) -> tuple[int, str]:
    """Iterations per run so that all runs + evaluations fit ``budget_s`` of CPU.

    Defaults measured on this machine (2 cores, shared): evaluation 0.28-0.38 CPU s per test
    sample for the compact intermediate methods (bag reading + model + message encoding), data
    generation ~1 s per frame (16 scenarios x 80 frames ~ 25 min)."""
    plan = build_plan()

    def cost(tid: str) -> float:
        base = tid.split("_T")[0] if "_T" in tid else ("fcooper" if tid.startswith("ablation")
                                                       else tid)
        return measured.get(base, {}).get("cpu_s_per_iter", max(
            v["cpu_s_per_iter"] for v in measured.values()))

    per_iter = sum(cost(t) for t in plan.trains)
    n_evals = len({(e.train, e.strategy, e.condition[0]) for e in plan.evals})   # deduplicated
    eval_s = n_evals * n_eval_frames * eval_s_per_frame
    train_s = budget_s - eval_s - data_s
    iters = max(0, int(train_s / per_iter))
    lines = [f"- {len(plan.trains)} training runs, {n_evals} evaluations "
             f"of {n_eval_frames} test samples each.",
             f"- Sum of CPU s/iteration over the runs (measured, `--measure`): {per_iter:.1f} s.",
             f"- Budget {budget_s / 3600:.1f} h = data generation ~{data_s / 60:.0f} min + "
             f"evaluation ~{eval_s / 60:.0f} min ({eval_s_per_frame} s/sample) + training "
             f"{train_s / 60:.0f} min -> **{iters} iterations per run** "
             f"(batch 2: {2 * iters} samples).",
             "- Per run: " + ", ".join(f"{t} {cost(t):.2f} s/it ~{cost(t) * iters / 60:.0f} min"
                                        for t in plan.trains) + "."]
    return iters, "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args.out.mkdir(parents=True, exist_ok=True)
    data = args.data or args.out / "data"
    max_frames = args.max_frames or (3 if args.quick else 150)
    if args.schedule:
        path = args.out / "measure.json"
        if not path.exists():
            print(f"v2x-ahd-benchmark: {path} missing: run --measure N first", file=sys.stderr)
            return 2
        iters, text = schedule(json.loads(path.read_text()), max_frames, BUDGET_S)
        print(text)
        return 0
    t0 = time.perf_counter()
    try:
        data_info = ensure_data(data, args.quick, args.recipe, args.scenarios, args.frames)
    except RuntimeError as exc:
        print(f"v2x-ahd-benchmark: {exc}", file=sys.stderr)
        return 2
    if args.measure:
        measure(args, data)
        return 0
    sched_text = ""
    iters = args.iters or (2 if args.quick else None)
    if iters is None:
        path = args.out / "measure.json"
        if not path.exists():
            print("v2x-ahd-benchmark: the full run needs --iters N or OUT/measure.json "
                  "(run --measure N first)", file=sys.stderr)
            return 2
        iters, sched_text = schedule(json.loads(path.read_text()), max_frames, BUDGET_S)
    device = args.device
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    paper = args.paper or (device == "cuda" and not args.quick)
    plan = build_plan(quick=args.quick, paper=paper)
    if args.measured and not sched_text:
        _, sched_text = schedule(json.loads(args.measured.read_text()), 150, BUDGET_S)
    # --max-iters ends every run; the epoch count only has to be large enough.
    epochs = 1 if args.quick else 1000
    results = run_plan(plan, data, args.out, epochs=epochs, max_iters=iters,
                       threads=args.threads, device=device, max_frames=max_frames,
                       latency_samples=args.latency_samples or (2 if args.quick else 20))
    results.update({
        "quick": args.quick, "machine": machine(), "data": data_info,
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": "v2x-ahd-benchmark " + " ".join(argv if argv is not None else sys.argv[1:]),
        "iterations_per_run": iters, "max_frames": max_frames, "paper_config": paper,
        "wall_s": round(time.perf_counter() - t0, 1), "schedule": sched_text,
        "measured": json.loads(args.measured.read_text()) if args.measured else None})
    from .report import write_report

    docs = args.docs or (args.out if args.quick else ROOT / "docs")
    write_report(results, docs / "results.md", docs / "results.json", docs / "fig6_params_ap.png")
    print(f"wrote {docs / 'results.md'}, {docs / 'results.json'}, {docs / 'fig6_params_ap.png'} "
          f"in {results['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
