"""v2x-ahd-demo (``make demo``): replay a held-out scenario through the real nodes and score them.

Steps: start one encoder node per agent and the ego's fusion node as separate processes
(:class:`~v2x_ahd_ros.tools.launch.Launcher`); record ``/<ego>/detections`` (and the fusion node's
latency topic) into an mcap bag with :class:`~v2x_ahd_ros.tools.record.Recorder`; play the bag
with :class:`~v2x_ahd_ros.tools.play.Player`; stop everything; read the recorded bag back and
print AP, latency, bandwidth; draw BEV pictures and the evaluator's PR curves; write one mcap
to look at (``<out>/recording``, :mod:`v2x_ahd_ros.tools.recording`): the scenario's clouds,
/tf and ground truth (also as markers) with the nodes' detections and markers, all in bag time,
for Foxglove (``config/foxglove_layout.json``) and rviz2 (``config/v2x_ahd.rviz``).
``--record-all`` records every topic of the graph into it (features, shared poses...).

Nodes: managed (lifecycle) nodes, brought up by the launcher (configure: checkpoint; activate).
Marker lifetimes: three sweep periods of the bag (``runtime.markers.lifetime_for_period``), so
boxes neither blink nor pile up when the recording is played in bag time.

Pacing. By default the player runs in lock-step: it publishes one sweep (every message sharing
the ego cloud's log time) and waits until that sweep's detections arrive (timeout: counted as
lost, never silently), so CPU nodes slower than real time lose no frame and the latency is the
pipeline's, not a queue's. ``--rate K`` plays on the bag's clock K times faster instead and
reports the frames that got no detections.

Latency, on one clock. Playback restamps nothing (headers keep the bag's stamps, so detections
match the bag's ground truth by stamp). The sweep's "capture" time is the wall time (system
clock) at which the player put the ego cloud on the wire; the detections' publish time is their
DDS source timestamp, set by the fusion node's writer from the same host's system clock. Latency
= publish time - capture time for the detections whose header stamp is that sweep's stamp, i.e.
everything from the sweep entering DDS to the fused detections leaving the fusion node.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from v2x_ahd_ros.strategy import available_strategies, get_strategy
from v2x_ahd_ros.tools import configure_ros_environment, repo_root

__all__ = ["DemoResult", "build_parser", "main", "run_demo"]

# What one payload message is called in the summary, by the strategy's payload kind.
PAYLOAD_LABEL = {"feature": "feature", "detections": "boxes", "points": "cloud"}
HOUSEKEEPING = frozenset({"/rosout", "/parameter_events"})


def _log(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


def default_bag() -> Path:
    """The shipped held-out scenario: bags/sample_test_000 (else the first bags/sample_test_*)."""
    bags = repo_root() / "bags"
    first = bags / "sample_test_000"
    if first.is_dir():
        return first
    cands = sorted(p for p in bags.glob("sample_test_*") if (p / "metadata.yaml").is_file())
    if not cands:
        raise FileNotFoundError(f"no sample bag under {bags} (expected sample_test_000); "
                                "give --bag")
    return cands[0]


def default_checkpoint() -> Path:
    return repo_root() / "checkpoints" / "compact.pt"


@dataclass
class DemoResult:
    bag: Path
    checkpoint: Path
    method: str
    ego: str
    agents: list[str]
    frames_played: list[int] = field(default_factory=list)      # ego sweep stamps, in order
    frames_detected: list[int] = field(default_factory=list)
    frames_lost: list[int] = field(default_factory=list)
    latency_ms: dict[int, float] = field(default_factory=dict)  # stamp -> e2e latency
    node_latency_ms: list[float] = field(default_factory=list)
    payload_bytes: dict[str, list[int]] = field(default_factory=dict)
    cloud_bytes: dict[str, list[int]] = field(default_factory=dict)
    report: Any = None
    pictures: list[Path] = field(default_factory=list)
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    phases_s: dict[str, float] = field(default_factory=dict)
    out_bag: Path | None = None
    eval_range: list[float] = field(default_factory=list)
    protocol: str = "v2"
    pr_curves: list[Path] = field(default_factory=list)
    recording: Any = None                                        # tools.recording.ViewBag
    marker_lifetime_s: float = 0.0

    # -- derived numbers ------------------------------------------------------------------------
    def latency_stats(self) -> dict[str, float]:
        """p50/p95 over all frames but the first (model warm-up), which is reported apart."""
        vals = [self.latency_ms[s] for s in self.frames_played if s in self.latency_ms]
        out: dict[str, float] = {"n": float(max(len(vals) - 1, 0))}
        if vals:
            out["first_ms"] = vals[0]
        rest = np.asarray(vals[1:] if len(vals) > 1 else vals, dtype=np.float64)
        if len(rest):
            out.update(p50_ms=float(np.percentile(rest, 50)), p95_ms=float(np.percentile(rest, 95)),
                       mean_ms=float(rest.mean()))
        return out

    def bandwidth(self) -> dict[str, float]:
        pay = [n for v in self.payload_bytes.values() for n in v]
        raw = [n for v in self.cloud_bytes.values() for n in v]
        out: dict[str, float] = {}
        if pay:
            out["payload_bytes_mean"] = float(np.mean(pay))
            out["payload_messages"] = float(len(pay))
        if raw:
            out["cloud_bytes_mean"] = float(np.mean(raw))
        if pay and raw:
            out["ratio"] = out["cloud_bytes_mean"] / out["payload_bytes_mean"]
        return out

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "bag": str(self.bag), "checkpoint": str(self.checkpoint), "method": self.method,
            "ego": self.ego, "agents": self.agents,
            "frames": {"played": len(self.frames_played),
                       "with_detections": len(self.frames_detected),
                       "lost": len(self.frames_lost), "lost_stamps_ns": self.frames_lost},
            "latency_e2e": self.latency_stats(),
            "node_latency_ms": _percentiles(self.node_latency_ms),
            "bandwidth": self.bandwidth(),
            "pictures": [str(p) for p in self.pictures],
            "exit_codes": self.exit_codes, "phases_s": self.phases_s,
            "detections_bag": str(self.out_bag) if self.out_bag else None,
            "eval_range": self.eval_range,
            "protocol": self.protocol,
            "pr_curves": [str(p) for p in self.pr_curves],
            "marker_lifetime_s": self.marker_lifetime_s,
        }
        if self.recording is not None:
            rec = self.recording
            d["recording"] = {"bag": str(rec.path), "mcap": str(rec.mcap),
                              "topics": {t: {"type": rec.types[t], "messages": n}
                                         for t, n in sorted(rec.counts.items())},
                              "span_ns": list(rec.span_ns)}
        if self.report is not None:
            d["eval"] = self.report.to_dict(curves=False)
        return d

    def summary(self) -> str:
        lines = ["", "=" * 72, "v2x-ahd-demo summary", "-" * 72]
        lines.append(f"{'bag':<22}{self.bag}")
        lines.append(f"{'agents / ego':<22}{', '.join(self.agents)}  (ego {self.ego})")
        lines.append(f"{'checkpoint':<22}{self.checkpoint}")
        lines.append(f"{'method':<22}{self.method}")
        lines.append(f"{'frames':<22}played {len(self.frames_played)}, with detections "
                     f"{len(self.frames_detected)}, lost {len(self.frames_lost)}")
        if self.report is not None:
            r = self.report
            rng = " ".join(f"{v:g}" for v in self.eval_range)
            lines.append(f"{'AP (' + r.iou_mode + ' IoU)':<22}{'@0.5':>8}{'@0.7':>8}"
                         f"   ({r.n_gt} GT, {r.n_pred} detections; protocol {self.protocol}, "
                         f"range [{rng}])")
            for mode, label in (("per_frame", "per_frame (OpenCOOD)"),
                                ("global_sort", "global_sort")):
                lines.append(f"  {label:<20}{r.ap(0.5, mode):>8.4f}{r.ap(0.7, mode):>8.4f}")
        lat = self.latency_stats()
        if "p50_ms" in lat:
            lines.append(f"{'latency e2e [ms]':<22}p50 {lat['p50_ms']:.1f}  p95 {lat['p95_ms']:.1f}"
                         f"  (n={int(lat['n'])}; first frame {lat['first_ms']:.0f} ms, warm-up,"
                         " excluded)")
        else:
            lines.append(f"{'latency e2e [ms]':<22}n/a (no detections)")
        nl = _percentiles(self.node_latency_ms)
        if nl and 0 <= nl["p50"] < 3_600_000:
            lines.append(f"{'node-reported [ms]':<22}p50 {nl['p50']:.1f}  p95 {nl['p95']:.1f}"
                         "  (fusion node's ~/latency_ms)")
        bw = self.bandwidth()
        if "payload_bytes_mean" in bw:
            what = PAYLOAD_LABEL.get(get_strategy(self.method).payload.kind, "payload")
            txt = f"{what} msg {bw['payload_bytes_mean'] / 1024:.1f} KiB"
            if "ratio" in bw:
                txt += (f" vs raw cloud {bw['cloud_bytes_mean'] / 1024:.1f} KiB "
                        f"(raw / shared = {bw['ratio']:.1f})")
            lines.append(f"{'bytes / message':<22}{txt}")
        elif "cloud_bytes_mean" in bw:
            lines.append(f"{'bytes / message':<22}raw cloud {bw['cloud_bytes_mean'] / 1024:.1f} "
                         "KiB (no payload message seen)")
        if self.pictures:
            lines.append(f"{'pictures':<22}{len(self.pictures)} in {self.pictures[0].parent} "
                         f"({self.pictures[0].name} ...)")
        if self.pr_curves:
            lines.append(f"{'PR curves':<22}" + ", ".join(str(p) for p in self.pr_curves))
        if self.out_bag is not None:
            lines.append(f"{'detections bag':<22}{self.out_bag}")
        if self.recording is not None:
            rec = self.recording
            lines.append(f"{'recording (mcap)':<22}{rec.mcap}  ({len(rec.counts)} topics, "
                         f"{sum(rec.counts.values())} messages, bag time)")
            lines.append(f"{'':<22}Foxglove: open it, import config/foxglove_layout.json; "
                         "rviz2: -d config/v2x_ahd.rviz")
        ph = self.phases_s
        lines.append(f"{'wall time [s]':<22}total {ph.get('total', 0):.0f} (nodes up "
                     f"{ph.get('nodes_ready', 0):.0f}, play {ph.get('play', 0):.0f}, "
                     f"evaluation {ph.get('evaluate', 0):.0f})")
        lines.append("=" * 72)
        return "\n".join(lines)


def _percentiles(vals: list[float]) -> dict[str, float]:
    if not vals:
        return {}
    a = np.asarray(vals, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "n": float(len(a))}


class _NodeLog:
    """Node output: everything to a file, warnings/errors (and tracebacks) to the console."""

    def __init__(self, path: Path, verbose: bool) -> None:
        self.f = path.open("w", buffering=1)
        self.verbose = verbose
        self.lock = threading.Lock()

    def __call__(self, line: str) -> None:
        with self.lock:
            self.f.write(line + "\n")
            quiet = "] [INFO] [" in line or "] [DEBUG] [" in line
            if self.verbose or not quiet:
                print(line, flush=True)

    def close(self) -> None:
        self.f.close()


def _grid_of(checkpoint: Path) -> Any:
    """The checkpoint's GridSpec (BEV range of the model: the evaluation and picture range)."""
    from v2x_ahd_ros.config import config_from_dict
    from v2x_ahd_ros.model.checkpoint import read_checkpoint

    return config_from_dict(read_checkpoint(checkpoint)["config"]).grid


def run_demo(args: argparse.Namespace) -> DemoResult:
    """Run the whole demo (see the module docstring); raises on fatal errors."""
    from v2x_ahd_ros.bag.layout import GT_TOPIC
    from v2x_ahd_ros.bag.reader import BagReader
    from v2x_ahd_ros.tools.launch import Launcher, NodeDied, node_specs_for_bag
    from v2x_ahd_ros.tools.play import Player, header_stamp_ns, message_class
    from v2x_ahd_ros.tools.record import Recorder, qos_matching_publishers

    t_total = time.monotonic()
    bag = Path(args.bag) if args.bag else default_bag()
    ckpt = Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    if not (bag / "metadata.yaml").is_file():
        raise FileNotFoundError(f"bag {bag}: not a rosbag2 directory (no metadata.yaml)")
    if not ckpt.is_file():
        raise FileNotFoundError(f"checkpoint {ckpt} not found (train one, or give --checkpoint)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    out_bag = out / "detections"
    if out_bag.exists():          # our own output of a previous run
        shutil.rmtree(out_bag)
    for old in [*out.glob("frame_*.png"), out / "pr_curves.png"]:
        old.unlink(missing_ok=True)

    agents_info = BagReader(bag).agents
    all_names = [a.name for a in agents_info]
    ego = args.ego or next((a.name for a in agents_info if a.is_vehicle), None)
    if ego is None or ego not in all_names:
        raise ValueError(f"{bag}: ego {args.ego or '(first vehicle)'} not among {all_names}")
    strategy = get_strategy(args.method)
    mode = strategy.name
    used = [ego] if strategy.ego_only else all_names
    used_info = [a for a in agents_info if a.name in used]
    res = DemoResult(bag=bag, checkpoint=ckpt, method=args.method, ego=ego, agents=used,
                     out_bag=out_bag)
    grid = _grid_of(ckpt)
    from v2x_ahd_ros.runtime.markers import lifetime_for_period, sweep_period_s

    ego_info0 = next(a for a in agents_info if a.name == ego)
    res.marker_lifetime_s = lifetime_for_period(sweep_period_s(
        _header_stamps(bag, ego_info0.pose_topic)))
    _log(f"bag {bag} (agents {', '.join(all_names)}), ego {ego}, method {args.method}, "
         f"checkpoint {ckpt}, ROS domain {args.domain_id}")

    configure_ros_environment(args.domain_id)
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    specs = node_specs_for_bag(
        bag, ckpt, egos=[ego], mode=mode, params_file=args.params, only_agents=used,
        keys_dir=out / "keys",           # every agent signs; the fusion node verifies
        encoder_params={"device": args.device, "threads": int(args.threads)},
        # Ego alone: nobody to wait for (the fusion node would otherwise sit out its window).
        fusion_params={"device": args.device, "threads": max(int(args.threads), 2),
                       "wait_s": 0.0 if strategy.ego_only else float(args.wait_window),
                       "marker_lifetime_s": res.marker_lifetime_s},
        managed=not args.plain)
    node_log = _NodeLog(out / "nodes.log", args.verbose)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=args.domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("v2x_ahd_demo", context=ctx)
    play_node = rclpy.create_node("v2x_ahd_demo_player", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    launcher = Launcher(specs, domain_id=args.domain_id, log=node_log, graph_node=node)
    det_topic = f"/{ego}/detections"
    lat_topic = f"/{ego}/fusion_node/latency_ms"
    cond = threading.Condition()
    received: dict[int, tuple[int, int]] = {}     # stamp -> (source ts, receive ts)
    published: dict[int, int] = {}                # ego sweep stamp -> wall ns on the wire
    spinning = threading.Event()
    recorder = None
    spin_thread = None
    try:
        t0 = time.monotonic()
        launcher.start()
        _log(f"started {len(specs)} nodes; "
             + ("" if args.plain else "configuring and activating them (lifecycle), ")
             + f"waiting until they are ready (up to {args.ready_timeout:.0f} s)")
        launcher.bring_up(timeout=args.ready_timeout)
        launcher.wait_ready(timeout=args.ready_timeout)
        res.phases_s["nodes_ready"] = time.monotonic() - t0
        _log(f"nodes ready after {res.phases_s['nodes_ready']:.1f} s")

        def on_message(topic: str, raw: bytes, info: dict) -> None:
            if topic == det_topic:
                with cond:
                    received[header_stamp_ns(raw)] = (int(info["source_timestamp"]),
                                                      int(info["received_timestamp"]))
                    cond.notify_all()

        topics = None
        if strategy.ego_only:          # play only what the ego itself needs
            from v2x_ahd_ros.tools.play import BagMessages
            topics = [t for t in BagMessages(bag).topics
                      if t in ("/agents", "/tf", "/tf_static", GT_TOPIC)
                      or t.startswith(f"/{ego}/")]
        player = Player(play_node, bag, rate=args.rate or 0.0, topics=topics)
        ego_info = next(a for a in used_info if a.name == ego)
        # The output bag holds what `v2x-ahd-eval --detections-bag` needs besides detections.
        context_topics = [t for t in ("/agents", GT_TOPIC, ego_info.pose_topic)
                          if t in player.publishers]
        # Also the viewing outputs (markers, counters, diagnostics); --record-all: everything.
        view_topics = [f"/{ego}/markers", f"/{ego}/fusion_node/agents_fused", "/diagnostics"]
        recorder = Recorder(node, out_bag, None if args.record_all else
                            [det_topic, lat_topic, *view_topics, *context_topics],
                            on_message=on_message)
        # Bytes on the wire: what each encoder shares (its payload topics), measured raw.
        payload_type = strategy.payload.msg_type
        payload_subs = []
        for spec in specs:
            if not spec.label.startswith("encoder"):
                continue
            for topic, types in node.get_publisher_names_and_types_by_node(spec.node_name,
                                                                           spec.namespace):
                if topic in HOUSEKEEPING or payload_type not in types:
                    continue
                qos = qos_matching_publishers(node, topic, depth=10)
                sizes = res.payload_bytes.setdefault(topic, [])
                payload_subs.append(node.create_subscription(
                    message_class(payload_type), topic,
                    lambda raw, sizes=sizes: sizes.append(len(raw)), qos, raw=True))
        if not payload_subs:
            _log(f"note: no encoder advertises a {payload_type} topic; bytes not measured")

        def spin() -> None:
            while not spinning.is_set():
                executor.spin_once(timeout_sec=0.05)

        spin_thread = threading.Thread(target=spin, name="demo spin", daemon=True)
        spin_thread.start()
        deadline = time.monotonic() + 20.0
        for t in [det_topic, *context_topics]:
            while recorder.matched(t) == 0:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the demo's recorder never matched a publisher of {t}")
                launcher.check_alive()
                time.sleep(0.05)
        ego_points = ego_info.points_topic
        cloud_topics = {a.points_topic for a in used_info}
        # Every played input of the encoders (clouds and poses) must be matched before the first
        # sweep, or that sweep is lost to discovery.
        inputs = {t for a in used_info for t in (a.points_topic, a.pose_topic)
                  if t in player.publishers}
        subs = player.wait_for_subscribers(sorted(inputs), timeout=20.0)
        missing = [t for t, n in subs.items() if n == 0]
        if missing:
            raise TimeoutError(f"no subscriber on {missing} after 20 s (encoder nodes?)")

        def on_publish(topic: str, _t: int, wall_ns: int, raw: bytes) -> None:
            if topic in cloud_topics:
                res.cloud_bytes.setdefault(topic, []).append(len(raw))
            if topic == ego_points:
                stamp = header_stamp_ns(raw)
                published[stamp] = wall_ns
                res.frames_played.append(stamp)

        def after_frame(stamp: int) -> None:
            # Lock-step: wait for this sweep's detections (first frame: model warm-up).
            first = len(res.frames_played) == 1
            limit = args.frame_timeout * (3.0 if first else 1.0)
            t_wait = time.monotonic() + limit
            with cond:
                while stamp not in received and time.monotonic() < t_wait:
                    cond.wait(timeout=0.25)
                    launcher.check_alive()
            if stamp not in received:
                _log(f"frame {stamp} ns: no detections after {limit:.0f} s (counted as lost)")
            n = len(res.frames_played)
            if n % 10 == 0:
                _log(f"{n} frames played, {len(received)} with detections")
            if args.frames and n >= args.frames:
                player.stop()

        _log("playing " + ("in lock-step (each sweep waits for its detections)"
                           if not args.rate else f"at {args.rate:g}x the recorded rate"))
        t0 = time.monotonic()
        stats = player.play(frame_topic=ego_points,
                            after_frame=None if args.rate else after_frame,
                            on_publish=on_publish)
        if args.rate:         # timed playback: let the pipeline finish the tail
            t_tail = time.monotonic() + args.frame_timeout
            while time.monotonic() < t_tail and not set(res.frames_played) <= set(received):
                launcher.check_alive()
                time.sleep(0.1)
        res.phases_s["play"] = time.monotonic() - t0
        _log(f"played {sum(stats.counts.values())} messages ({len(res.frames_played)} sweeps "
             f"of {ego}) in {res.phases_s['play']:.1f} s")
        time.sleep(0.3)       # the latency topic's last sample
    except NodeDied as e:
        _log(f"a node died: {e}")
        raise
    finally:
        # A second Ctrl-C (KeyboardInterrupt from _raise_interrupt) or a failing drain must not
        # skip launcher.stop(): the nested finally blocks always reach it.
        try:
            spinning.set()
            if spin_thread is not None:
                spin_thread.join(timeout=5.0)
            if recorder is not None:
                try:
                    recorder.stop_discovery()
                    recorder.drain(executor, quiet_s=0.2, max_s=3.0)
                finally:
                    recorder.close()
        finally:
            try:
                res.exit_codes = launcher.stop()
            finally:
                node_log.close()
                executor.shutdown()
                node.destroy_node()
                play_node.destroy_node()
                rclpy.try_shutdown(context=ctx)

    for stamp in res.frames_played:
        if stamp in received:
            res.frames_detected.append(stamp)
            res.latency_ms[stamp] = (received[stamp][0] - published[stamp]) / 1e6
        else:
            res.frames_lost.append(stamp)
    t0 = time.monotonic()
    from v2x_ahd_ros.eval.evaluator import PROTOCOLS

    z_lo, z_hi = PROTOCOLS[args.protocol].eval_range[2::3]
    eval_range = (list(args.eval_range) if args.eval_range is not None else
                  [grid.x_range[0], grid.y_range[0], z_lo, grid.x_range[1], grid.y_range[1], z_hi])
    res.eval_range = eval_range
    res.protocol = args.protocol
    _evaluate(res, bag, out_bag, det_topic, lat_topic, grid, eval_range,
              ego_info0.sensor_height - grid.ref_sensor_height, ego_info0.is_vehicle, used,
              args.pictures, out)
    if res.report is not None:
        from v2x_ahd_ros.eval.cli import save_pr_curves

        res.pr_curves = save_pr_curves(res.report, out, title=(
            f"{bag.name}, ego {ego}, method {args.method}: PR curves ({res.report.iou_mode} "
            f"IoU, {res.report.n_frames} frames)"))
    res.phases_s["evaluate"] = time.monotonic() - t0
    if args.recording and res.frames_played:
        from v2x_ahd_ros.tools.recording import write_view_bag

        t0 = time.monotonic()
        res.recording = write_view_bag(out / "recording", bag, out_bag, agents=used,
                                       stamps=res.frames_played, wall_of_stamp=published,
                                       marker_lifetime_s=res.marker_lifetime_s)
        res.phases_s["recording"] = time.monotonic() - t0
        _log(f"recording: {res.recording.mcap} ({sum(res.recording.counts.values())} messages)")
    res.phases_s["total"] = time.monotonic() - t_total
    return res


def _header_stamps(bag: Path, topic: str) -> list[int]:
    """Header stamps of one (small, stamped) topic of a bag, e.g. the ego's pose."""
    from rosbags.highlevel import AnyReader

    from v2x_ahd_ros.tools.play import header_stamp_ns

    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [header_stamp_ns(raw) for _c, _t, raw in r.messages(connections=conns)]


def _evaluate(res: DemoResult, bag: Path, out_bag: Path, det_topic: str, lat_topic: str,
              grid: Any, eval_range: list[float], z_shift: float, ego_is_vehicle: bool,
              used: list[str], n_pictures: int, out: Path) -> None:
    """Read the recorded detections back, score them against the bag's GT, draw pictures.

    Same protocol as ``v2x-ahd-eval --detections-bag`` (eval/cli.py ``make_frame``: the
    protocol's GT selection and prediction range filter, in the height-normalized ego frame,
    the ego's own car out of its GT), except that a played sweep without detections still
    counts, with no predictions (its GT are misses).
    """
    from v2x_ahd_ros.bag.reader import BagReader
    from v2x_ahd_ros.convert.detections import detections_to_boxes
    from v2x_ahd_ros.convert.stamps import stamp_to_ns
    from v2x_ahd_ros.eval.cli import make_frame, split_ego_box
    from v2x_ahd_ros.eval.evaluator import evaluate
    from v2x_ahd_ros.geometry import inv_se3, transform_boxes, transform_points
    from v2x_ahd_ros.tools.bev_plot import plot_bev

    rec = BagReader(out_bag)
    dets: dict[int, Any] = {}
    for m in rec.messages([det_topic, lat_topic]):
        msg = rec.decode(m)
        if m.topic == det_topic:
            stamp = stamp_to_ns(msg.header.stamp)
            dets[stamp] = detections_to_boxes(msg)
        elif hasattr(msg, "data"):
            res.node_latency_ms.append(float(msg.data))
    played = set(res.frames_played)
    picture_stamps: dict[int, int] = {}
    if n_pictures > 0 and res.frames_played:
        idx = np.unique(np.linspace(0, len(res.frames_played) - 1, n_pictures).astype(int))
        picture_stamps = {res.frames_played[i]: int(i) for i in idx}
    frames = []
    empty = np.zeros((0, 7))
    for fr in BagReader(bag).frames():
        if fr.stamp_ns not in played or res.ego not in fr.poses:
            continue
        T_ego_map = inv_se3(fr.poses[res.ego])
        g = transform_boxes(T_ego_map, fr.gt_boxes) if len(fr.gt_boxes) else empty.copy()
        d = dets.get(fr.stamp_ns)
        p, sc = (d.boxes.copy(), d.scores) if d is not None else (empty.copy(), np.zeros(0))
        g[:, 2] += z_shift
        p[:, 2] += z_shift
        g, gids, gcls, ego_box = split_ego_box(g, np.asarray(fr.gt_ids).reshape(-1),
                                               fr.gt_classes, ego_is_vehicle, res.protocol)
        result = make_frame(p, sc, g, gids if len(g) else None, eval_range,
                            f"{bag.name}@{fr.stamp_ns}", protocol=res.protocol,
                            gt_classes=gcls, ego_box=ego_box)
        frames.append(result)
        if fr.stamp_ns in picture_stamps:
            clouds, others = [], []
            for a in used:
                if a in fr.clouds and a in fr.poses:
                    T = T_ego_map @ fr.poses[a]
                    clouds.append(transform_points(T, fr.clouds[a]))
                    if a != res.ego:
                        others.append(T[:2, 3])
            pts = np.concatenate(clouds) if clouds else np.zeros((0, 4), np.float32)
            n = picture_stamps[fr.stamp_ns]
            gt_true, det_true = result.gt_boxes.copy(), result.pred_boxes.copy()
            gt_true[:, 2] -= z_shift        # pictures in the true sensor frame
            det_true[:, 2] -= z_shift
            res.pictures.append(plot_bev(
                out / f"frame_{n:04d}.png", pts, gt_true, det_true, result.pred_scores,
                x_range=grid.x_range, y_range=grid.y_range,
                agent_positions=np.asarray(others) if others else None,
                title=f"{bag.name}  frame {n}  stamp {fr.stamp_ns} ns  ego {res.ego}  "
                      f"method {res.method}  ({len(det_true)} detections, {len(gt_true)} GT)"))
    if len(frames) != len(played):
        _log(f"warning: {len(played) - len(frames)} played sweeps have no frame in the bag "
             "reader (skipped as bad input?); they are not scored")
    res.report = evaluate(frames, iou_thresholds=(0.3, 0.5, 0.7), protocol=res.protocol)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v2x-ahd-demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--bag", type=Path, default=None,
                   help="scenario bag (default bags/sample_test_000, a held-out test scenario)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="model checkpoint (default checkpoints/compact.pt)")
    p.add_argument("--method", choices=available_strategies(), default="intermediate",
                   help="cooperation: intermediate (features), late (boxes), early (clouds), "
                        "none (ego alone)")
    p.add_argument("--ego", default=None, help="ego agent (default: the first vehicle)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    p.add_argument("--rate", type=float, default=None,
                   help="play at K x the recorded rate instead of lock-step")
    p.add_argument("--frames", type=int, default=0, help="play at most N sweeps (0 = all)")
    p.add_argument("--pictures", type=int, default=4, help="BEV pictures to write")
    p.add_argument("--params", type=Path, default=None,
                   help="ROS parameter file for the nodes (default config/nodes.yaml)")
    p.add_argument("--device", default="auto",
                   help="node device: auto (CUDA when torch has it) | cpu | cuda")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads per encoder node (the fusion node gets max(N, 2)); the "
                        "encoders of one sweep run at the same time, so 1 suits a 2-core CPU")
    p.add_argument("--protocol", choices=("v2", "opencood"), default="v2",
                   help="evaluation protocol, as v2x-ahd-eval --protocol (default v2: every "
                        "vehicle class, pedestrians and cyclists don't care)")
    p.add_argument("--eval-range", type=float, nargs=6, default=None,
                   metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="GT kept with all 8 corners inside, predictions with BEV corners inside "
                        "(default: the model grid's x/y range, the protocol's z range)")
    p.add_argument("--wait-window", type=float, default=3.0,
                   help="fusion node's wait for the other agents of a sweep, s (CPU: generous; "
                        "it fires as soon as every agent delivered)")
    p.add_argument("--frame-timeout", type=float, default=30.0,
                   help="lock-step: seconds to wait for a sweep's detections (x3 for the first)")
    p.add_argument("--ready-timeout", type=float, default=300.0,
                   help="seconds to wait for the nodes to come up")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS domain (default: one derived from the process id, so parallel runs "
                        "on one machine do not hear each other)")
    p.add_argument("--verbose", action="store_true", help="print the nodes' INFO output too")
    p.add_argument("--plain", action="store_true",
                   help="nodes bring themselves up (no lifecycle management by the launcher)")
    p.add_argument("--recording", action=argparse.BooleanOptionalAction, default=True,
                   help="write <out>/recording: one mcap with clouds, /tf, ground truth, "
                        "detections and markers in bag time (default on)")
    p.add_argument("--record-all", action="store_true",
                   help="record every topic of the graph (features, shared poses, ...) into "
                        "the detections bag and the recording")
    return p


def _raise_interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import os

    args = build_parser().parse_args(argv)
    if args.domain_id is None:
        args.domain_id = 100 + os.getpid() % 100
    if args.params is None:
        default = repo_root() / "config" / "nodes.yaml"
        args.params = default if default.is_file() else None
    # SIGINT (also when inherited as ignored, e.g. under nohup or `&`) and SIGTERM behave like
    # Ctrl-C: the finally blocks stop the nodes and close the bag.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _raise_interrupt)
    try:
        res = run_demo(args)
    except KeyboardInterrupt:
        _log("interrupted; nodes stopped")
        return 130
    except Exception as e:  # noqa: BLE001 - one clear line for a user, not a traceback
        _log(f"failed: {type(e).__name__}: {e}")
        return 1
    summary = res.summary()
    print(summary, flush=True)
    (Path(args.out) / "summary.json").write_text(json.dumps(res.to_dict(), indent=2))
    (Path(args.out) / "summary.txt").write_text(summary + "\n")
    if not res.frames_detected:
        return 1
    from v2x_ahd_ros.tools.launch import CLEAN_EXIT_CODES

    bad = {k: v for k, v in res.exit_codes.items() if v not in CLEAN_EXIT_CODES}
    if bad:
        _log(f"nodes exited uncleanly: {bad}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
