"""``v2x-ahd-train``: train V2X-AHD from bags.

    v2x-ahd-train --config config/compact.yaml --data data/benchmark/train \\
        --val data/benchmark/val --out runs/compact [--epochs N] [--max-iters N] [--resume]
Multi-GPU: ``torchrun --nproc_per_node=4 -m v2x_ahd_ros.train.cli ...`` (same arguments).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path

import torch

from ..config import ConfigError, load_config, parse_set

log = logging.getLogger("v2x_ahd_ros.train")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="v2x-ahd-train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="model/training YAML (base: inheritance)")
    ap.add_argument("--data", required=True, nargs="+", help="bag directories or folders of bags")
    ap.add_argument("--val", nargs="*", default=None, help="validation bags (AP each val_every)")
    ap.add_argument("--out", required=True, help="output folder (checkpoints, tb/, metrics.json)")
    ap.add_argument("--epochs", type=int, default=None, help="override train.epochs")
    ap.add_argument("--max-iters", type=int, default=None, help="stop after this many iterations")
    ap.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                    help="stop training after this many minutes (then validate + checkpoint)")
    ap.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--resume", nargs="?", const="", default=None,
                    help="resume from a checkpoint (default OUT/last.pt)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. --set train.lr_step_epochs=8 (repeatable)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        cfg = load_config(args.config, parse_set(args.set))
    except ConfigError as exc:
        print(f"v2x-ahd-train: {exc}", file=sys.stderr)
        return 2
    from .trainer import Trainer

    resume = None
    if args.resume is not None:
        resume = Path(args.resume) if args.resume else Path(args.out) / "last.pt"
    budget = None if args.time_budget is None else 60.0 * args.time_budget
    try:
        trainer = Trainer(cfg, args.data, args.val, args.out, epochs=args.epochs,
                          max_iters=args.max_iters, device=args.device, resume=resume,
                          progress=not args.no_progress,
                          time_budget_s=budget)
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        # e.g. unknown fusion method, no bags, a warm-start checkpoint of another architecture
        print(f"v2x-ahd-train: {exc}", file=sys.stderr)
        return 2
    def stop(signum: int, _frame: object) -> None:
        # First signal: finish the iteration, write last.pt, exit 0 (resume with --resume);
        # a second one interrupts at once.
        log.warning("%s: stopping after this iteration and saving %s/last.pt (again to abort)",
                    signal.Signals(signum).name, args.out)
        trainer.request_stop()
        signal.signal(signum, signal.SIG_DFL if signum == signal.SIGTERM
                      else signal.default_int_handler)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, stop)
    result = trainer.run()
    if trainer.is_main:
        # epochs_done counts complete epochs; a cut-short one shows as epoch_samples_done > 0.
        summary = {"out": str(result.out_dir), "epochs_done": result.epochs_done,
                   "epoch_samples_done": trainer.epoch_samples_done,
                   "iterations": result.iterations, "wall_time_s": round(result.wall_time_s, 1),
                   "skipped": trainer.skips.as_dict(),
                   "last_val": result.metrics.get("last_epoch", {}).get("val", {}).get("ap")}
        (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=2))
        print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
