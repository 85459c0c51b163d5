"""Real sweeps through the real nodes (issue 8): KITTI and SUSTech, ego alone, over DDS.

One ``encoder_node`` (agent ``ego``, a vehicle, at the real mount height) and one
``fusion_node`` with only that agent run in their own processes, signed as the demo does (a key
made with ``ensure_keys``, the fusion node verifying against its ``trust.yaml``). Each sweep is
published as PointCloud2 (x, y, z, intensity in [0, 1]: KITTI reflectance as is, SUSTech 0-255
divided by 255 by ``load_real``, as the encoder's ``auto`` scaling would) with an identity pose;
its Detection3DArray is matched by stamp. The first sweep is sent once more as a warm-up (graph
matching, first inference) and not scored.

Scoring, BEV rotated IoU (``model/iou.py``), greedy by score: each detection takes the
unmatched target label of highest IoU >= ``--iou``. Targets: KITTI ``Car``; SUSTech ``Car``,
``Truck``, ``Bus``; label centre inside the checkpoint's grid x/y range. A detection that matches
no target is a false positive, except where it lands on another label (any class, or a target
outside the grid): BEV overlap > ``DONTCARE_COVER`` of the smaller footprint (a car-sized box on a
12 m truck); KITTI also excuses a detection whose centre projects (P2) into a ``DontCare``
rectangle. A second detection on a car already matched is a false positive. FPs are counted only
where labels exist: KITTI in the camera's view (centre projects with P2 to 0 <= u < 1242, in
front of the camera), SUSTech within 50 m.

    PYTHONPATH=. nice -n 10 .venv/bin/python bench/bench_real.py [--checkpoint C] \
        [--dataset kitti|sustech|both] [--data-root ../shared/data] [--iou 0.5] [--json out.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:       # run from a checkout without the package installed
    sys.path.insert(0, str(REPO))
print = functools.partial(print, flush=True)  # noqa: A001 - progress when piped to a file

AGENT = "ego"
KITTI_HEIGHT = 1.73                 # m, KITTI's HDL-64E mount
IMAGE_WIDTH = 1242                  # px, KITTI camera 2
SUSTECH_RANGE = 50.0                # m, SUSTech labels reach about this far around the sensor
TARGETS = {"kitti": ("Car",), "sustech": ("Car", "Truck", "Bus")}
FOLDERS = {"kitti": "kitti_sample", "sustech": "sustech_sample"}


@dataclass
class SweepResult:
    name: str
    labels: int                         # target labels inside the grid
    found: int
    fp: int
    detections: int
    nearest_m: float | None             # planar range of the nearest detection
    excused: int = 0                    # unmatched, counted region, on another label/DontCare
    missed: list[str] = field(default_factory=list)
    fp_ranges_m: list[float] = field(default_factory=list)
    latency_s: float = 0.0


def kitti_view(root: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(3, 4) LiDAR -> image-2 projection (P2 @ R0_rect @ Tr_velo_to_cam) and the (D, 4)
    DontCare rectangles (x1, y1, x2, y2) of one KITTI frame (the readers keep neither)."""
    from v2x_ahd_ros.importer import kitti

    calib = root / "calib" / f"{name}.txt"
    p2 = next(ln.split(":", 1)[1] for ln in calib.read_text().splitlines()
              if ln.startswith("P2:"))
    proj = np.array(p2.split(), dtype=np.float64).reshape(3, 4) @ kitti.read_calib(
        calib).T_cam_velo
    rows = [ln.split()[4:8] for ln in (root / "label_2" / f"{name}.txt").read_text().splitlines()
            if ln.startswith("DontCare")]
    return proj, np.array(rows, dtype=np.float64).reshape(-1, 4)


def project(proj: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (u, v) of LiDAR points and whether they lie in front of the camera."""
    uvw = np.column_stack([xyz, np.ones(len(xyz))]) @ proj.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, uvw[:, 2] > 0


def greedy_match(det: np.ndarray, scores: np.ndarray, gt: np.ndarray, thr: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detections by falling score each take the free label of highest BEV IoU >= thr.
    Returns (N,) detection matched, (K,) label matched, (K,) best IoU of each label."""
    from v2x_ahd_ros.model.iou import pairwise_iou

    iou = pairwise_iou(det, gt, "bev")
    tp, used = np.zeros(len(det), bool), np.zeros(len(gt), bool)
    for i in np.argsort(-scores, kind="stable"):      # <= max_detections per sweep
        row = np.where(used, -1.0, iou[i])
        j = int(np.argmax(row)) if len(gt) else -1
        if j >= 0 and row[j] >= thr:
            tp[i], used[j] = True, True
    return tp, used, (iou.max(axis=0) if len(det) else np.zeros(len(gt)))


def score_sweep(dataset: str, sw: Any, det: np.ndarray, scores: np.ndarray, grid: Any,
                thr: float, view: tuple[np.ndarray, np.ndarray] | None) -> SweepResult:
    from v2x_ahd_ros.eval.evaluator import DONTCARE_COVER
    from v2x_ahd_ros.model.ego_footprint import cover_fraction

    boxes = sw.boxes.reshape(-1, 7)
    cls = np.array(sw.classes, dtype=object)
    in_grid = ((boxes[:, 0] >= grid.x_range[0]) & (boxes[:, 0] <= grid.x_range[1])
               & (boxes[:, 1] >= grid.y_range[0]) & (boxes[:, 1] <= grid.y_range[1]))
    is_target = np.isin(cls, TARGETS[dataset]) & in_grid
    tp, found, best = greedy_match(det, scores, boxes[is_target], thr)
    others = boxes[~is_target]
    excused = (cover_fraction(det, others).max(axis=1) > DONTCARE_COVER if len(others)
               else np.zeros(len(det), bool))
    rng = np.hypot(det[:, 0], det[:, 1])
    if view is not None:                # KITTI: only the camera's view is labelled
        uv, ahead = project(view[0], det[:, :3])
        counted = ahead & (uv[:, 0] >= 0) & (uv[:, 0] < IMAGE_WIDTH)
        dc = view[1]
        excused |= ((uv[:, None, 0] >= dc[None, :, 0]) & (uv[:, None, 0] <= dc[None, :, 2])
                    & (uv[:, None, 1] >= dc[None, :, 1])
                    & (uv[:, None, 1] <= dc[None, :, 3])).any(axis=1) & ahead
    else:
        counted = rng <= SUSTECH_RANGE
    tgt = boxes[is_target]
    missed = [f"{c}@{np.hypot(b[0], b[1]):.1f}m(best IoU {v:.2f})"
              for c, b, v, f in zip(cls[is_target], tgt, best, found, strict=True) if not f]
    fp = ~tp & ~excused & counted
    return SweepResult(sw.name, int(is_target.sum()), int(found.sum()), int(fp.sum()), len(det),
                       float(rng.min()) if len(det) else None,
                       int((~tp & excused & counted).sum()), missed,
                       sorted(round(float(v), 1) for v in rng[fp]))


class Rig:
    """Encoder + fusion node (ego alone, signed) in their own processes, and a probe."""

    def __init__(self, checkpoint: Path, height: float, workdir: Path, domain: int,
                 threads: int) -> None:
        from sensor_msgs.msg import PointCloud2
        from vision_msgs.msg import Detection3DArray

        from v2x_ahd_ros.nodes.testing import NodeProcess, Probe, ros_test_env
        from v2x_ahd_ros.security.keys import ensure_keys, trust_path

        env = ros_test_env(domain)
        for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                  "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
                  "RMW_FASTRTPS_USE_QOS_FROM_XML"):
            if k in env:
                os.environ[k] = env[k]   # the probe joins the same graph
        key = ensure_keys(workdir / "keys", [(AGENT, 0)])[AGENT]
        common = {"checkpoint": str(checkpoint), "device": "cpu", "threads": threads}
        self.procs = (
            NodeProcess("encoder", {**common, "agent_id": AGENT, "agent_type": 0,
                                    "sensor_height": float(height), "signing_key": str(key),
                                    "pose_wait_s": 2.0}, env, workdir, namespace=f"/{AGENT}"),
            NodeProcess("fusion", {**common, "ego_id": AGENT, "agents": [AGENT], "wait_s": 0.0,
                                   "trust_file": str(trust_path(workdir / "keys"))},
                        env, workdir, namespace=f"/{AGENT}"))
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped

        from v2x_ahd_ros.nodes import reliable_qos, sensor_qos

        self.probe = Probe(domain, "bench_real_probe")
        self.dets = self.probe.collect(Detection3DArray, f"/{AGENT}/detections")
        diag = self.probe.collect(DiagnosticArray, "/diagnostics")
        node = self.probe.node
        self.pub_cloud = node.create_publisher(PointCloud2, f"/{AGENT}/lidar/points",
                                               sensor_qos(5))
        self.pub_pose = node.create_publisher(PoseStamped, f"/{AGENT}/pose", reliable_qos(10))

        def ready() -> bool:
            seen = {st.hardware_id for arr in diag for st in arr.status}
            return ({AGENT, f"{AGENT}/fusion"} <= seen
                    and self.pub_cloud.get_subscription_count() > 0
                    and self.pub_pose.get_subscription_count() > 0)
        self.probe.spin_until(ready, 180, "encoder and fusion node ready", self.procs)

    def detect(self, points: np.ndarray, timeout: float) -> tuple[Any, float]:
        """Publish pose + cloud at a fresh stamp; the fusion node's output for that stamp."""
        from v2x_ahd_ros.convert.detections import detections_to_boxes
        from v2x_ahd_ros.convert.stamps import stamp_to_ns
        from v2x_ahd_ros.nodes.testing import cloud_msg, pose_msg

        stamp = time.time_ns()
        self.pub_pose.publish(pose_msg(np.eye(4), stamp))
        self.probe.spin_for(0.1)
        t0 = time.monotonic()
        self.pub_cloud.publish(cloud_msg(points.astype(np.float32), stamp, f"{AGENT}/lidar"))

        def mine() -> Any:
            return next((m for m in self.dets if stamp_to_ns(m.header.stamp) == stamp), None)
        self.probe.spin_until(lambda: mine() is not None, timeout,
                              f"the Detection3DArray of the sweep stamped {stamp} ns "
                              f"({len(points)} points)", self.procs)
        return detections_to_boxes(mine()), time.monotonic() - t0

    def close(self) -> dict[str, int]:
        codes = {p.log_path.name: p.stop() for p in self.procs}
        self.probe.close()
        return codes


def run_dataset(dataset: str, root: Path, checkpoint: Path, cfg: Any, args: argparse.Namespace,
                workdir: Path) -> dict[str, Any]:
    from v2x_ahd_ros.sim.realism import ground_height, load_real

    kind, sweeps = load_real(root)
    if kind != dataset:
        raise SystemExit(f"{root}: a {kind} folder, expected {dataset}")
    if dataset == "kitti":
        height, how = KITTI_HEIGHT, "HDL-64E mount"
    elif args.sustech_height is not None:
        height, how = args.sustech_height, "--sustech-height"
    else:   # one mount for all sweeps: the median of the per-sweep ground estimates
        height = -float(np.median([ground_height(s.points) for s in sweeps]))
        how = "median ground_height of the sweeps"
    print(f"{dataset}: {len(sweeps)} sweeps from {root}, sensor height {height:.2f} m ({how})")
    workdir.mkdir(parents=True, exist_ok=True)
    rig = Rig(checkpoint, height, workdir, args.domain, args.threads)
    rows: list[SweepResult] = []
    try:
        rig.detect(sweeps[0].points, 3 * args.timeout)                     # warm-up
        for sw in sweeps:
            ds, lat = rig.detect(sw.points, args.timeout)
            keep = ds.scores >= cfg.head.score_threshold      # as published; kept for clarity
            view = kitti_view(root, sw.name) if dataset == "kitti" else None
            r = score_sweep(dataset, sw, ds.boxes[keep], ds.scores[keep], cfg.grid, args.iou,
                            view)
            r.latency_s = lat
            rows.append(r)
            near = f"{r.nearest_m:.1f} m" if r.nearest_m is not None else "-"
            print(f"  {dataset} {sw.name}: labels in grid {r.labels}, found {r.found}, FPs "
                  f"{r.fp} (+{r.excused} on other labels), detections {r.detections}, nearest "
                  f"{near}, {lat:.2f} s" + (f", missed {' '.join(r.missed)}" if r.missed else ""))
    finally:
        codes = rig.close()
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        print(f"  {dataset}: nodes exited with {bad} (logs in {workdir})")
    labels, found = sum(r.labels for r in rows), sum(r.found for r in rows)
    fps = [r.fp for r in rows]
    out = {"sensor_height": height, "sweeps": [asdict(r) for r in rows], "labels": labels,
           "found": found, "recall": found / labels if labels else None,
           "fp_per_sweep": float(np.mean(fps)), "fp_max": max(fps), "node_exit_codes": codes}
    rec = f"{found}/{labels} = {out['recall']:.2f}" if labels else "no labels"
    if dataset == "kitti":
        out["met_recall"], out["met_fp"] = found == labels, max(fps) <= 1
        print(f"kitti: cars in grid found at BEV IoU >= {args.iou}: {rec} (target: all) "
              f"{'MET' if out['met_recall'] else 'NOT MET'}")
        print(f"kitti: FPs in the camera view per sweep {fps}, max {max(fps)} "
              f"(target <= 1 per sweep) {'MET' if out['met_fp'] else 'NOT MET'}")
    else:
        print(f"sustech: recall@{args.iou} (Car, Truck, Bus in grid): {rec} (figure, no target)")
        print(f"sustech: FPs within {SUSTECH_RANGE:.0f} m per sweep {fps}, mean "
              f"{out['fp_per_sweep']:.2f} (figure, no target)")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "compact.pt")
    p.add_argument("--dataset", choices=("kitti", "sustech", "both"), default="both")
    p.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    p.add_argument("--iou", type=float, default=0.5)
    p.add_argument("--sustech-height", type=float, default=None,
                   help="m; default: estimated from the sweeps (sim/realism.py ground_height)")
    p.add_argument("--timeout", type=float, default=60.0, help="s per sweep")
    p.add_argument("--threads", type=int, default=1, help="torch threads per node")
    p.add_argument("--domain", type=int, default=20 + os.getpid() % 60)
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = p.parse_args(argv)
    from v2x_ahd_ros.config import config_from_dict
    from v2x_ahd_ros.model.checkpoint import read_checkpoint

    cfg = config_from_dict(read_checkpoint(args.checkpoint)["config"])
    print(f"checkpoint {args.checkpoint}: grid x {cfg.grid.x_range} y {cfg.grid.y_range}, "
          f"score threshold {cfg.head.score_threshold}")
    names = ("kitti", "sustech") if args.dataset == "both" else (args.dataset,)
    for n in names:
        if not (args.data_root / FOLDERS[n]).is_dir():
            raise SystemExit(f"{args.data_root / FOLDERS[n]}: not found (--data-root)")
    res: dict[str, Any] = {"checkpoint": str(args.checkpoint), "iou": args.iou,
                           "date": time.strftime("%Y-%m-%d %H:%M %Z")}
    with tempfile.TemporaryDirectory(prefix="bench_real_") as tmp:
        for n in names:
            res[n] = run_dataset(n, args.data_root / FOLDERS[n], args.checkpoint, cfg, args,
                                 Path(tmp) / n)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
        print(f"figures written to {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
