"""``v2x-ahd-eval``: AP@0.3/0.5/0.7 of recorded detections or of a checkpoint on bags.

Two inputs:
  --detections-bag BAG   a bag with ``/ground_truth/objects`` (map), ``/<ego>/detections``
                         (ego sensor frame, header stamp = the ego sweep's) and ``/<ego>/pose``;
                         GT is moved into the ego frame with the pose of the same stamp.
  --checkpoint CKPT --bags BAG...
                         runs the model through the training view (``data/view.py``) and
                         ``model/inference.py: predict_samples``.
Both compare in the height-normalized ego frame of the grid (z + sensor_height - ref height,
as the training view), select GT with all 8 corners inside ``--eval-range`` (default the peers'
[-140, -40, -3, 140, 40, 1]) and drop predictions whose BEV corners leave its x/y range (the
peers' post-processing range filter). Outputs: a table on stdout (both AP variants, labelled),
``--out-json`` and PR curves in ``--out-dir``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..model.iou import box_corners_bev
from ..strategy import available_strategies
from .ap import SORT_MODES
from .evaluator import (
    DEFAULT_THRESHOLDS,
    PEERS_GT_RANGE,
    EvalReport,
    FrameResult,
    evaluate,
    select_gt,
)

log = logging.getLogger("v2x_ahd_eval")


class EvalInputError(RuntimeError):
    """A bag or checkpoint cannot be evaluated; the message names file, topic and stamp."""


def _pred_in_range(boxes: np.ndarray, eval_range: Sequence[float]) -> np.ndarray:
    """(N,) bool: all 4 BEV corners inside the x/y part of the range (bounds inclusive)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    c = box_corners_bev(boxes)
    lo = np.array([eval_range[0], eval_range[1]])
    hi = np.array([eval_range[3], eval_range[4]])
    return np.all((c >= lo) & (c <= hi), axis=(1, 2))


def make_frame(pred_boxes: np.ndarray, pred_scores: np.ndarray, gt_boxes: np.ndarray,
               gt_ids: np.ndarray | None, eval_range: Sequence[float], name: str) -> FrameResult:
    """One FrameResult with the peers' GT selection and prediction range filter applied."""
    pb = np.asarray(pred_boxes, dtype=np.float64).reshape(-1, 7)
    ps = np.asarray(pred_scores).reshape(-1)        # dtype kept: the tie order depends on it
    keep = _pred_in_range(pb, eval_range)
    gt, _ = select_gt(gt_boxes, eval_range, ids=gt_ids)
    return FrameResult(pb[keep], ps[keep], gt, name=name)


# -- (a) recorded detections -----------------------------------------------------------------


def detection_bag_frames(path: str | Path, egos: Sequence[str] | None, eval_range: Sequence[float],
                         ref_sensor_height: float, strict: bool = False) -> Iterator[FrameResult]:
    """FrameResults of a recorded detection bag, one per detection message."""
    from ..bag.detections import detections_to_boxes
    from ..bag.layout import GT_TOPIC, detections_topic, sensor_frame, stamp_to_ns
    from ..bag.reader import BagReader
    from ..geometry import inv_se3, pose_to_matrix, transform_boxes

    reader = BagReader(path, strict=strict)
    agents = {a.name: a for a in reader.agents}
    names = list(egos) if egos else list(agents)
    unknown = [n for n in names if n not in agents]
    if unknown:
        raise EvalInputError(f"{path}: ego(s) {unknown} not in the bag's agent list "
                             f"{sorted(agents)}")
    det_topics = {detections_topic(n): n for n in names}
    pose_topics = {agents[n].pose_topic: n for n in names}
    gt: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    poses: dict[tuple[str, int], np.ndarray] = {}
    dets: list[tuple[str, int, Any]] = []
    # One pass; only boxes and poses are kept (a few KB per frame), clouds are never decoded.
    for m in reader.messages(set(det_topics) | set(pose_topics) | {GT_TOPIC}):
        try:
            msg = reader.decode(m)
            stamp = stamp_to_ns(msg.header.stamp)
        except Exception as e:  # noqa: BLE001
            raise EvalInputError(f"{m.file}: topic {m.topic} at log time {m.log_time_ns}: "
                                 f"cannot decode ({e})") from None
        if m.topic == GT_TOPIC:
            ds = detections_to_boxes(msg)
            ids = np.array([int(i) if str(i).lstrip("-").isdigit() else -1 for i in ds.ids])
            gt[stamp] = (ds.boxes, ids)
        elif m.topic in pose_topics:
            poses[(pose_topics[m.topic], stamp)] = pose_to_matrix(msg.pose)
        else:
            ego = det_topics[m.topic]
            frame_id = str(msg.header.frame_id)
            if frame_id not in (sensor_frame(ego), agents[ego].frame_id, "map"):
                raise EvalInputError(f"{m.file}: topic {m.topic} stamp {stamp}: detections in "
                                     f"frame {frame_id!r}, expected {agents[ego].frame_id!r}")
            dets.append((ego, stamp, (frame_id, detections_to_boxes(msg))))
    if not dets:
        raise EvalInputError(f"{path}: no detection messages on {sorted(det_topics)}")
    if not gt:
        raise EvalInputError(f"{path}: no {GT_TOPIC} messages")
    missing = 0
    for ego, stamp, (frame_id, ds) in sorted(dets, key=lambda d: (d[1], d[0])):
        where = f"{path}: /{ego}/detections stamp {stamp}"
        if stamp not in gt or (ego, stamp) not in poses:
            what = GT_TOPIC if stamp not in gt else agents[ego].pose_topic
            if strict:
                raise EvalInputError(f"{where}: no {what} message with the same stamp")
            log.warning("%s: no %s message with the same stamp; frame skipped", where, what)
            missing += 1
            continue
        T_ego_map = inv_se3(poses[(ego, stamp)])
        shift = agents[ego].sensor_height - ref_sensor_height
        gboxes, gids = gt[stamp]
        g = transform_boxes(T_ego_map, gboxes) if len(gboxes) else np.zeros((0, 7))
        p = ds.boxes.copy()
        if frame_id == "map" and len(p):
            p = transform_boxes(T_ego_map, p)
        g[:, 2] += shift
        p[:, 2] += shift
        yield make_frame(p, ds.scores, g, gids, eval_range, f"{ego}@{stamp}")
    if missing:
        log.warning("%s: %d detection message(s) without GT/pose at their stamp", path, missing)
    n_gt_only = len(set(gt) - {s for _, s, _ in dets})
    if n_gt_only:
        log.warning("%s: %d GT stamp(s) have no detection message and are not evaluated",
                    path, n_gt_only)


# -- (b) a checkpoint on bags ----------------------------------------------------------------


def checkpoint_frames(checkpoint: str | Path, bags: Sequence[str | Path],
                      eval_range: Sequence[float], fusion_mode: str = "intermediate",
                      egos: Any = "vehicles", device: str = "cpu",
                      max_frames: int | None = None) -> Iterator[FrameResult]:
    """FrameResults of a model run through the training view on ``bags``."""
    import torch

    from ..data.view import iter_samples
    from ..model.checkpoint import load_checkpoint
    from ..model.inference import predict_samples

    torch.set_num_threads(min(2, torch.get_num_threads()))
    model, cfg, _ = load_checkpoint(checkpoint, map_location=device)
    samples = iter_samples([str(b) for b in bags], cfg.grid, cfg.data.comm_range, egos,
                           cfg.data.max_agents)
    # Cut the samples, not the detections: no model run for a sample that is not scored.
    samples = itertools.islice(samples, max_frames)
    for sample, det in predict_samples(model, samples, fusion_mode, device):
        yield make_frame(det.boxes.detach().cpu().double().numpy(),
                         det.scores.detach().cpu().numpy(), sample.gt_boxes, sample.gt_ids,
                         eval_range, f"{sample.scenario}:{sample.ego}@{sample.stamp_ns}")


# -- outputs ---------------------------------------------------------------------------------


def save_pr_curves(report: EvalReport, out_dir: Path, title: str = "") -> list[Path]:
    """One PNG with a panel per AP variant, a curve per threshold (padded VOC envelope)."""
    import matplotlib

    matplotlib.use("Agg")               # headless
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(SORT_MODES), figsize=(11, 4.5), sharey=True)
    for ax, mode in zip(axes, SORT_MODES, strict=True):
        for thr, res in report.results.items():
            c = res.curves[mode]
            ax.plot(c.recall, c.precision, lw=1.2, label=f"IoU {thr:g}: AP {c.ap:.3f}")
        ax.set_title(f"{mode}" + (" (OpenCOOD default)" if mode == "per_frame" else
                                  " (sorted by score)"))
        ax.set_xlabel("recall")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    axes[0].set_ylabel("precision")
    fig.suptitle(title or f"PR curves ({report.iou_mode} IoU, {report.n_frames} frames)")
    fig.tight_layout()
    path = out_dir / "pr_curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v2x-ahd-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n", 1)[1])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--detections-bag", help="bag with recorded /<ego>/detections + GT")
    src.add_argument("--checkpoint", help="v2x_ahd/1 checkpoint to run on --bags")
    p.add_argument("--bags", nargs="+", default=[], help="scenario bags (with --checkpoint)")
    p.add_argument("--ego", action="append", default=None,
                   help="ego agent(s) (repeatable); default: every agent with detections "
                        "(--detections-bag) / every vehicle (--checkpoint)")
    p.add_argument("--fusion-mode", default="intermediate", choices=available_strategies(),
                   help="cooperation strategy (v2x_ahd_ros.strategy) of a --checkpoint run")
    p.add_argument("--iou-thresholds", type=float, nargs="+", default=list(DEFAULT_THRESHOLDS))
    p.add_argument("--iou-mode", choices=("bev", "3d"), default="bev",
                   help="bev: rotated footprint IoU (the peers'); 3d: volume IoU")
    p.add_argument("--corner-precision", choices=("float32", "float64"), default="float32",
                   help="float32: the corners the reference compares (OpenCOOD builds them from "
                        "float32 tensors); float64: exact corners")
    p.add_argument("--eval-range", type=float, nargs=6, default=list(PEERS_GT_RANGE),
                   metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="GT kept with all 8 corners inside; predictions with BEV corners inside "
                        "(default: the peers' -140 -40 -3 140 40 1)")
    p.add_argument("--ref-sensor-height", type=float, default=None,
                   help="grid reference sensor height for --detections-bag (default GridSpec's)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after N samples")
    p.add_argument("--device", default="cpu")
    p.add_argument("--strict", action="store_true", help="fail on any bad or unmatched message")
    p.add_argument("--out-json", type=Path, default=None)
    p.add_argument("--out-dir", type=Path, default=None, help="PR curve PNG(s) go here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.detections_bag:
            from ..config import GridSpec

            ref_h = (args.ref_sensor_height if args.ref_sensor_height is not None
                     else GridSpec().ref_sensor_height)
            frames = detection_bag_frames(args.detections_bag, args.ego, args.eval_range, ref_h,
                                          args.strict)
            source = {"detections_bag": str(args.detections_bag)}
        else:
            if not args.bags:
                raise EvalInputError("--checkpoint needs --bags BAG [BAG ...]")
            frames = checkpoint_frames(args.checkpoint, args.bags, args.eval_range,
                                       args.fusion_mode, args.ego or "vehicles", args.device,
                                       args.max_frames)
            source = {"checkpoint": str(args.checkpoint), "bags": [str(b) for b in args.bags],
                      "fusion_mode": args.fusion_mode}
        report = evaluate(frames, args.iou_thresholds, args.iou_mode,
                          corner_precision=args.corner_precision)
    except (EvalInputError, FileNotFoundError, ValueError) as e:
        print(f"v2x-ahd-eval: error: {e}", file=sys.stderr)
        return 2
    print(report.format_table())
    if report.n_gt == 0:
        print("warning: no ground truth inside the evaluation range; AP is reported as 0",
              file=sys.stderr)
    if args.out_json:
        d = report.to_dict()
        d["source"] = source
        d["eval_range"] = list(args.eval_range)
        args.out_json.parent.mkdir(parents=True, exist_ok=True)
        args.out_json.write_text(json.dumps(d, indent=1))
        print(f"wrote {args.out_json}")
    if args.out_dir:
        for path in save_pr_curves(report, args.out_dir):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
