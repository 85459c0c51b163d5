#!/usr/bin/env python3
"""Issue 8's targets for a checkpoint on a benchmark split, each printed met / not met.

One model run per fusion mode over every ego sample of the split (the evaluator's own frames,
``v2x_ahd_ros.eval.cli.checkpoint_frames``, protocol ``v2``); everything else is computed from
those frames:

* AP@0.5 / AP@0.7 per mode (per_frame and global_sort), and intermediate within 0.05 of early;
* AP@0.5 per scenario: intermediate > none and late > none on every scenario;
* recall@0.5 by the GT vehicle's heading relative to the ego (folded to 0-90 degrees): 30-60
  degrees against within 10 degrees (target ratio >= 0.9), and the same bins split by vehicle
  kind (car/van, truck/bus) and distance from the ego (0-20, 20-40, 40+ m), so that a gap
  between the bins can be told apart from a different mix of vehicles or ranges in them;
  and split by motion: ``stationary`` GT (the object's map position moves <= 0.05 m over the
  whole scenario: parked vehicles, and any that stand still throughout) against ``moving``;
* recall@0.5 of trucks and buses together (target >= 0.7), and per class;
* predictions on the ego's own vehicle (the evaluator's ``n_on_ego``; target 0).

    .venv/bin/python bench/bench_targets.py --checkpoint runs/compact_v2/last.pt \
        --bags data/benchmark_v2/val/* --json /tmp/targets.json
    .venv/bin/python bench/bench_targets.py ... --modes intermediate none --frame-stride 2
    .venv/bin/python bench/bench_targets.py --merge a.json b.json     # modes run in parallel

``--frame-stride k`` scores every k-th frame of each scenario (quicker; say so when reporting).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from v2x_ahd_ros.eval.cli import checkpoint_frames  # noqa: E402
from v2x_ahd_ros.eval.evaluator import PROTOCOLS, EvalReport, FrameResult, evaluate  # noqa: E402

MODES = ("intermediate", "none", "late", "early")
HEAVY = ("truck", "bus")


def heading_bin(yaw: np.ndarray) -> list[str]:
    """Ego-frame yaw -> 'aligned' (within 10 deg of the ego's axis, either direction),
    'diagonal' (30-60 deg) or 'other'; the heading is folded to 0-90 degrees."""
    a = np.degrees(np.abs(np.arctan2(np.sin(yaw), np.cos(yaw))))     # 0..180
    a = np.minimum(a, 180.0 - a)                                      # 0..90
    return np.where(a <= 10.0, "aligned", np.where((a >= 30.0) & (a <= 60.0), "diagonal",
                                                   "other")).tolist()


def _strata(frames: list[FrameResult], third: Callable[[FrameResult, np.ndarray], list[str]]
            ) -> dict[str, dict[str, float]]:
    """recall@0.5 per (heading bin, vehicle kind, ``third(frame, gt)``) of the GT."""
    binned = []
    for fr in frames:
        g = np.asarray(fr.gt_boxes, dtype=float).reshape(-1, 7)
        kind = ["truck/bus" if c in HEAVY else "car/van" for c in (fr.gt_classes or
                                                                    ["car"] * len(g))]
        keys = [f"{h}|{k}|{x}" for h, k, x in zip(heading_bin(g[:, 6]), kind, third(fr, g),
                                                  strict=True)]
        binned.append(dataclasses.replace(fr, gt_classes=keys))
    rep = evaluate(binned)
    return {c: {"recall": rep.class_recall(c, 0.5), "gt": rep.per_class[c]["gt"]}
            for c in sorted(rep.per_class)}


def heading_strata(frames: list[FrameResult]) -> dict[str, dict[str, float]]:
    """recall@0.5 per (heading bin, vehicle kind, distance band) of the GT."""
    def band(_: FrameResult, g: np.ndarray) -> list[str]:
        d = np.hypot(g[:, 0], g[:, 1])
        return np.where(d < 20.0, "0-20m", np.where(d < 40.0, "20-40m", "40m+")).tolist()
    return _strata(frames, band)


def stationary_ids(bag: str | Path, tol_m: float = 0.05) -> set[int]:
    """Ids of the GT objects whose map-frame centre moves at most ``tol_m`` over the bag (seen
    in at least two frames): parked vehicles and any that stand still throughout."""
    from v2x_ahd_ros.bag.layout import GT_TOPIC
    from v2x_ahd_ros.bag.reader import BagReader
    from v2x_ahd_ros.convert.detections import detections_to_boxes

    reader = BagReader(bag)
    ids, xy = [], []
    for m in reader.messages([GT_TOPIC]):
        ds = detections_to_boxes(reader.decode(m))
        ok = [i.lstrip("-").isdigit() for i in ds.ids]
        ids.append(np.array([int(i) for i, k in zip(ds.ids, ok, strict=True) if k], np.int64))
        xy.append(np.asarray(ds.boxes, dtype=float).reshape(-1, 7)[np.array(ok, bool), :2])
    if not ids:
        return set()
    i_all, xy_all = np.concatenate(ids), np.concatenate(xy)
    uniq, inv, n = np.unique(i_all, return_inverse=True, return_counts=True)
    lo = np.full((len(uniq), 2), np.inf)
    hi = np.full((len(uniq), 2), -np.inf)
    np.minimum.at(lo, inv, xy_all)
    np.maximum.at(hi, inv, xy_all)
    still = (n >= 2) & (np.hypot(*(hi - lo).T) <= tol_m)
    return {int(i) for i in uniq[still]}


def motion_strata(frames: list[FrameResult], still: dict[str, set[int]]
                  ) -> dict[str, dict[str, float]]:
    """recall@0.5 per (heading bin, vehicle kind, stationary|moving) of the GT."""
    def motion(fr: FrameResult, g: np.ndarray) -> list[str]:
        if fr.gt_ids is None or len(fr.gt_ids) != len(g):
            raise ValueError(f"{fr.name}: frames carry no GT ids: cannot split by motion")
        s = still[scenario_of(fr)]
        return ["stationary" if int(i) in s else "moving" for i in fr.gt_ids]
    return _strata(frames, motion)


def scenario_of(fr: FrameResult) -> str:
    return fr.name.split(":", 1)[0]


def recall(rep: EvalReport, classes: tuple[str, ...], thr: float = 0.5) -> tuple[float, int]:
    gt = sum(rep.per_class[c]["gt"] for c in classes if c in rep.per_class)
    hit = sum(rep.class_recall(c, thr) * rep.per_class[c]["gt"] for c in classes
              if c in rep.per_class)
    return (hit / gt if gt else float("nan")), gt


def run_mode(ckpt: str, bags: list[str], mode: str, stride: int, egos: str,
             still: dict[str, set[int]]) -> dict[str, object]:
    """One mode's figures; ``still``: stationary GT ids per scenario (``stationary_ids``)."""
    t0 = time.perf_counter()
    rng = PROTOCOLS["v2"].eval_range
    frames = list(checkpoint_frames(ckpt, bags, rng, mode, egos, protocol="v2",
                                    frame_stride=stride))
    rep = evaluate(frames, protocol="v2")
    per_scn = {}
    for name, group in itertools.groupby(sorted(frames, key=scenario_of), scenario_of):
        per_scn[name] = evaluate(list(group)).ap(0.5)
    binned = [dataclasses.replace(fr, gt_classes=heading_bin(np.asarray(fr.gt_boxes)[:, 6])
                                  if len(fr.gt_boxes) else [])
              for fr in frames]
    hrep = evaluate(binned)
    heavy, n_heavy = recall(rep, HEAVY)
    unknown = {scenario_of(fr) for fr in frames} - set(still)
    if unknown:
        raise ValueError(f"scenarios {sorted(unknown)} are not the name of a --bags path")
    return {
        "mode": mode, "frames": len(frames), "gt": rep.n_gt, "wall_s": time.perf_counter() - t0,
        "ap": {m: {f"{t:g}": getattr(r, f"ap_{m}") for t, r in rep.results.items()}
               for m in ("per_frame", "global_sort")},
        "per_scenario_ap50": per_scn,
        "recall50_by_heading": {c: {"recall": hrep.class_recall(c, 0.5),
                                    "gt": hrep.per_class[c]["gt"]} for c in hrep.per_class},
        "recall50_by_heading_strata": heading_strata(frames),
        "recall50_by_heading_motion": motion_strata(frames, still),
        "stationary_objects": {k: len(v) for k, v in still.items()},
        "recall50_by_class": {c: {"recall": rep.class_recall(c, 0.5),
                                  "gt": rep.per_class[c]["gt"]} for c in rep.per_class},
        "recall50_truck_bus": {"recall": heavy, "gt": n_heavy},
        "on_ego": rep.n_on_ego,
    }


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def report(res: dict[str, dict]) -> list[str]:
    lines = []
    for m, r in res.items():
        ap = r["ap"]
        lines.append(f"{m:<12} frames {r['frames']:>5}  GT {r['gt']:>6}  AP@0.5/0.7 per_frame "
                     f"{ap['per_frame']['0.5']:.4f} / {ap['per_frame']['0.7']:.4f}  global_sort "
                     f"{ap['global_sort']['0.5']:.4f} / {ap['global_sort']['0.7']:.4f}  "
                     f"on ego {r['on_ego']}  ({r['wall_s']:.0f} s)")
    inter = res.get("intermediate")
    if inter is None:
        return lines
    ap5, ap7 = inter["ap"]["per_frame"]["0.5"], inter["ap"]["per_frame"]["0.7"]
    lines.append(f"target intermediate AP@0.5 >= 0.80: {ap5:.4f} {verdict(ap5 >= 0.80)}")
    lines.append(f"target intermediate AP@0.7 >= 0.60: {ap7:.4f} {verdict(ap7 >= 0.60)}")
    if "early" in res:
        e5 = res["early"]["ap"]["per_frame"]["0.5"]
        lines.append(f"target intermediate within 0.05 of early at AP@0.5: {ap5:.4f} vs "
                     f"{e5:.4f} {verdict(ap5 >= e5 - 0.05)}")
    for other in ("intermediate", "late"):
        if other in res and "none" in res:
            a, b = res[other]["per_scenario_ap50"], res["none"]["per_scenario_ap50"]
            worse = [s for s in a if not a[s] > b.get(s, 1.0)]
            lines.append(f"target {other} > none on every scenario (AP@0.5): "
                         f"{len(a) - len(worse)}/{len(a)} {verdict(not worse)}"
                         + (f" (not on {', '.join(worse)})" if worse else ""))
    h = inter["recall50_by_heading"]
    if not ("aligned" in h and "diagonal" in h):
        lines.append(f"target recall@0.5 30-60 deg >= 0.9x within 10 deg: no GT in a bin "
                     f"({ {c: v['gt'] for c, v in h.items()} }) NOT measured")
    else:
        ratio = h["diagonal"]["recall"] / max(h["aligned"]["recall"], 1e-9)
        lines.append(f"target recall@0.5 30-60 deg >= 0.9x within 10 deg: "
                     f"{h['diagonal']['recall']:.4f} ({h['diagonal']['gt']} GT) vs "
                     f"{h['aligned']['recall']:.4f} ({h['aligned']['gt']} GT), ratio "
                     f"{ratio:.3f} {verdict(ratio >= 0.9)}")
    for key, thirds, width in (("recall50_by_heading_strata", ("0-20m", "20-40m", "40m+"), 6),
                               ("recall50_by_heading_motion", ("stationary", "moving"), 10)):
        strata = inter.get(key, {})
        for kind in ("car/van", "truck/bus"):
            for x in thirds:
                cells = [f"{b} {strata[k]['recall']:.3f} ({strata[k]['gt']} GT)"
                         for b in ("aligned", "diagonal", "other")
                         if (k := f"{b}|{kind}|{x}") in strata]
                if cells:
                    lines.append(f"  heading recall@0.5 {kind:<9} {x:<{width}}: "
                                 + ", ".join(cells))
    tb = inter["recall50_truck_bus"]
    lines.append(f"target trucks+buses recall@0.5 >= 0.7: {tb['recall']:.4f} ({tb['gt']} GT) "
                 f"{verdict(tb['recall'] >= 0.7)}")
    on_ego = {m: r["on_ego"] for m, r in res.items()}
    lines.append(f"target zero detections on the ego's footprint: {on_ego} "
                 f"{verdict(not any(on_ego.values()))}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--merge", nargs="+", type=Path, metavar="JSON",
                    help="report on the --json files of earlier runs (e.g. modes run in parallel)")
    ap.add_argument("--checkpoint")
    ap.add_argument("--bags", nargs="+")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--egos", default="vehicles", help="as v2x-ahd-eval (default: vehicles)")
    ap.add_argument("--frame-stride", type=int, default=1)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.merge:
        res = {}
        for p in a.merge:
            res.update(json.loads(p.read_text())["results"])
        for line in report(res):
            print(line)
        return 0
    if not (a.checkpoint and a.bags):
        ap.error("--checkpoint and --bags are needed (or --merge)")
    still = {Path(b).name: stationary_ids(b) for b in a.bags}       # GT only: read once
    res = {m: run_mode(a.checkpoint, a.bags, m, a.frame_stride, a.egos, still) for m in a.modes}
    for line in report(res):
        print(line)
    if a.json:
        a.json.write_text(json.dumps({"checkpoint": a.checkpoint, "bags": a.bags,
                                      "frame_stride": a.frame_stride, "results": res},
                                     indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
