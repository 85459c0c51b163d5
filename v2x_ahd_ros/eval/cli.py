"""``v2x-ahd-eval``: AP@0.3/0.5/0.7 of recorded detections or of a checkpoint on bags.

Two inputs:
  --detections-bag BAG   a bag with ``/ground_truth/objects`` (map), ``/<ego>/detections``
                         (ego sensor frame, header stamp = the ego sweep's) and ``/<ego>/pose``;
                         GT is moved into the ego frame with the pose of the same stamp.
  --checkpoint CKPT --bags BAG...
                         runs the model through the training view (``data/view.py``) and
                         ``model/inference.py: predict_samples``; ``--pose-noise`` and
                         ``--latency-frames`` evaluate it under the benchmark's robustness
                         conditions (``data/conditions.py``).
Both compare in the height-normalized ego frame of the grid (z + sensor_height - ref height,
as the training view), select GT with all 8 corners inside the range of ``--protocol`` (or
``--eval-range``) and drop predictions whose BEV corners leave its x/y range (the peers'
post-processing range filter). ``--protocol v2`` (default): every vehicle class (trucks and
buses up to 4 m tall: z up to +3), pedestrians/cyclists don't care, a vehicle ego's own car is
not GT; recall per class is printed. ``--protocol opencood``: the peers' range
[-140, -40, -3, 140, 40, 1] and filters as before, for comparison with published numbers.
Outputs: a table on stdout (both AP variants and recall per class, labelled), ``--out-json``
and PR curves in ``--out-dir``.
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

from ..strategy import available_strategies
from .ap import SORT_MODES
from .evaluator import (
    DEFAULT_THRESHOLDS,
    PROTOCOLS,
    EvalReport,
    FrameResult,
    evaluate,
    protocol_frame,
)

log = logging.getLogger("v2x_ahd_eval")


class EvalInputError(RuntimeError):
    """A bag or checkpoint cannot be evaluated; the message names file, topic and stamp."""


def sample_max_agents(cfg: Any, fusion_mode: str, override: int | None = None) -> int:
    """Agents an evaluation sample gathers (ego included): ``override``, else the checkpoint's
    ``data.max_agents``. A checkpoint trained on the ego alone (``max_agents`` 1, the none
    method's) evaluated in a cooperative mode (late fusion of that single-agent detector) gets
    the default of ``DataConfig`` instead: its 1 describes its training views, not the
    cooperation, and would make late fusion the ego alone."""
    from ..config import DataConfig
    from ..strategy import get_strategy

    if override is not None:
        if override < 1:
            raise EvalInputError(f"--max-agents {override} must be >= 1")
        return int(override)
    n = int(cfg.data.max_agents)
    if n == 1 and not get_strategy(fusion_mode).ego_only:
        return DataConfig().max_agents
    return n


def make_frame(pred_boxes: np.ndarray, pred_scores: np.ndarray, gt_boxes: np.ndarray,
               gt_ids: np.ndarray | None, eval_range: Sequence[float] | None, name: str, *,
               protocol: str = "opencood", gt_classes: Sequence[str] | None = None,
               dontcare_boxes: np.ndarray | None = None,
               ego_box: np.ndarray | None = None) -> FrameResult:
    """One FrameResult with a protocol's GT selection and the prediction range filter applied
    (``eval.evaluator.protocol_frame``; ``eval_range`` None = the protocol's)."""
    return protocol_frame(pred_boxes, pred_scores, gt_boxes, protocol=protocol,
                          gt_classes=gt_classes, gt_ids=gt_ids, dontcare_boxes=dontcare_boxes,
                          ego_box=ego_box, eval_range=eval_range, name=name)


def split_ego_box(gt_boxes: np.ndarray, gt_ids: np.ndarray, gt_classes: Sequence[str],
                  ego_is_vehicle: bool, protocol: str
                  ) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray | None]:
    """GT in a vehicle ego's frame -> (boxes, ids, classes, the ego's own box or None): the
    ego's own car leaves the GT unless the protocol keeps it (opencood)."""
    from ..model.ego_footprint import ego_box_index

    own = ego_box_index(gt_boxes) if ego_is_vehicle else None
    ego_box = None if own is None else gt_boxes[own:own + 1]
    cls = list(gt_classes)
    if own is not None and not PROTOCOLS[protocol].ego_box_is_gt:
        rest = np.arange(len(gt_boxes)) != own
        return (gt_boxes[rest], gt_ids[rest], [c for c, k in zip(cls, rest, strict=True) if k],
                ego_box)
    return gt_boxes, gt_ids, cls, ego_box


# -- (a) recorded detections -----------------------------------------------------------------


def detection_bag_frames(path: str | Path, egos: Sequence[str] | None,
                         eval_range: Sequence[float] | None, ref_sensor_height: float,
                         strict: bool = False, *,
                         protocol: str = "opencood") -> Iterator[FrameResult]:
    """FrameResults of a recorded detection bag, one per detection message."""
    from ..bag.layout import GT_TOPIC, detections_topic, sensor_frame, stamp_to_ns
    from ..bag.reader import BagReader
    from ..convert.detections import detections_to_boxes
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
    gt: dict[int, tuple[np.ndarray, np.ndarray, list[str]]] = {}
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
            gt[stamp] = (ds.boxes, ids, list(ds.classes))
        elif m.topic in pose_topics:
            poses[(pose_topics[m.topic], stamp)] = pose_to_matrix(msg.pose)
        else:
            ego = det_topics[m.topic]
            frame_id = str(msg.header.frame_id)
            frames = (sensor_frame(ego), agents[ego].frame_id, "map")
            if frame_id not in frames:
                raise EvalInputError(f"{m.file}: topic {m.topic} stamp {stamp}: detections in "
                                     f"frame {frame_id!r}, expected one of "
                                     f"{sorted(set(frames))}")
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
        gboxes, gids, gcls = gt[stamp]
        g = transform_boxes(T_ego_map, gboxes) if len(gboxes) else np.zeros((0, 7))
        p = ds.boxes.copy()
        if frame_id == "map" and len(p):
            p = transform_boxes(T_ego_map, p)
        g[:, 2] += shift
        p[:, 2] += shift
        g, gids, gcls, ego_box = split_ego_box(g, gids, gcls, agents[ego].is_vehicle, protocol)
        yield make_frame(p, ds.scores, g, gids, eval_range, f"{ego}@{stamp}", protocol=protocol,
                         gt_classes=gcls, ego_box=ego_box)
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
                      max_frames: int | None = None, *,
                      protocol: str = "opencood", frame_stride: int = 1,
                      pose_noise: tuple[float, float] = (0.0, 0.0), latency_frames: int = 0,
                      noise_seed: int = 0, max_agents: int | None = None
                      ) -> Iterator[FrameResult]:
    """FrameResults of a model run through the training view on ``bags``; ``frame_stride`` k
    scores every k-th frame of each bag (every ego of it), the first one included;
    ``pose_noise`` / ``latency_frames``: the robustness conditions (data/conditions.py);
    ``max_agents``: see :func:`sample_max_agents`."""
    import torch

    from ..data.conditions import condition_samples
    from ..data.view import every_kth_frame
    from ..model.checkpoint import load_checkpoint
    from ..model.inference import predict_samples

    torch.set_num_threads(min(2, torch.get_num_threads()))
    model, cfg, _ = load_checkpoint(checkpoint, map_location=device)
    n_agents = sample_max_agents(cfg, fusion_mode, max_agents)
    samples = condition_samples(bags, cfg.grid, cfg.data.comm_range, n_agents, egos,
                                pose_noise=pose_noise, latency_frames=latency_frames,
                                seed=noise_seed,
                                keep_ego_box=PROTOCOLS[protocol].ego_box_is_gt)
    if frame_stride < 1:
        raise ValueError(f"frame_stride {frame_stride} must be >= 1")
    if frame_stride > 1:
        samples = every_kth_frame(samples, frame_stride)
    # Cut the samples, not the detections: no model run for a sample that is not scored.
    samples = itertools.islice(samples, max_frames)
    for sample, det in predict_samples(model, samples, fusion_mode, device):
        yield make_frame(det.boxes.detach().cpu().double().numpy(),
                         det.scores.detach().cpu().numpy(), sample.gt_boxes, sample.gt_ids,
                         eval_range, f"{sample.scenario}:{sample.ego}@{sample.stamp_ns}",
                         protocol=protocol, gt_classes=sample.gt_classes,
                         dontcare_boxes=sample.dontcare_boxes, ego_box=sample.ego_box)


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
    p.add_argument("--protocol", choices=tuple(PROTOCOLS), default="v2",
                   help="; ".join(f"{k}: {v.description}" for k, v in PROTOCOLS.items()))
    p.add_argument("--eval-range", type=float, nargs=6, default=None,
                   metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="GT kept with all 8 corners inside; predictions with BEV corners inside "
                        "(default: the protocol's; opencood: the peers' -140 -40 -3 140 40 1)")
    p.add_argument("--ref-sensor-height", type=float, default=None,
                   help="grid reference sensor height for --detections-bag (default GridSpec's)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after N samples")
    p.add_argument("--frame-stride", type=int, default=1, metavar="K",
                   help="with --checkpoint: score every K-th frame of each bag (default 1: all)")
    p.add_argument("--pose-noise", type=float, nargs=2, default=(0.0, 0.0),
                   metavar=("SIGMA_XY_M", "SIGMA_YAW_DEG"),
                   help="with --checkpoint: Gaussian errors on every non-ego pose (robustness)")
    p.add_argument("--latency-frames", type=int, default=0, metavar="K",
                   help="with --checkpoint: the other agents' data K sweeps late (robustness)")
    p.add_argument("--noise-seed", type=int, default=0, help="seed of --pose-noise")
    p.add_argument("--max-agents", type=int, default=None, metavar="N",
                   help="with --checkpoint: agents per sample, ego included (default: the "
                        "checkpoint's data.max_agents; for a single-agent checkpoint in a "
                        "cooperative mode, e.g. late, the data default 5)")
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

            if args.latency_frames or any(args.pose_noise):
                raise EvalInputError("--pose-noise / --latency-frames apply to a --checkpoint "
                                     "run, not to recorded detections")

            ref_h = (args.ref_sensor_height if args.ref_sensor_height is not None
                     else GridSpec().ref_sensor_height)
            frames = detection_bag_frames(args.detections_bag, args.ego, args.eval_range, ref_h,
                                          args.strict, protocol=args.protocol)
            source = {"detections_bag": str(args.detections_bag)}
        else:
            if not args.bags:
                raise EvalInputError("--checkpoint needs --bags BAG [BAG ...]")
            frames = checkpoint_frames(args.checkpoint, args.bags, args.eval_range,
                                       args.fusion_mode, args.ego or "vehicles", args.device,
                                       args.max_frames, protocol=args.protocol,
                                       frame_stride=args.frame_stride,
                                       pose_noise=tuple(args.pose_noise),
                                       latency_frames=args.latency_frames,
                                       noise_seed=args.noise_seed, max_agents=args.max_agents)
            source = {"checkpoint": str(args.checkpoint), "bags": [str(b) for b in args.bags],
                      "fusion_mode": args.fusion_mode, "frame_stride": args.frame_stride,
                      "pose_noise": list(args.pose_noise),
                      "latency_frames": args.latency_frames}
        report = evaluate(frames, args.iou_thresholds, args.iou_mode,
                          corner_precision=args.corner_precision, protocol=args.protocol)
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
        d["eval_range"] = list(args.eval_range if args.eval_range is not None
                               else PROTOCOLS[args.protocol].eval_range)
        args.out_json.parent.mkdir(parents=True, exist_ok=True)
        args.out_json.write_text(json.dumps(d, indent=1))
        print(f"wrote {args.out_json}")
    if args.out_dir:
        for path in save_pr_curves(report, args.out_dir):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
