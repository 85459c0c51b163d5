"""fusion_node: on each ego. Gathers what the agents shared for each ego sweep, fuses, detects.

Inputs per agent (``agents`` parameter, the ego included or not; empty = accept every agent
whose topic ``/<agent>/<suffix>`` is discovered, checked every ``discovery_period_s``; with a
list, discovered agents outside it are counted as ``unknown_agent`` drops), the payload of the
cooperation strategy (``mode``; ``v2x_ahd_ros.strategy``):

* intermediate: ``/<agent>/feature`` (CooperativeFeature); the ego's own from
  ``/<ego>/feature_own`` (its whole map) when the fusion method shares only some cells
  (Where2comm: ``Strategy.own_topic``);
* none: the ego's own ``/<ego>/feature`` only (nobody else is subscribed);
* late: ``/<agent>/detections_local`` (Detection3DArray) + ``/<agent>/shared_pose``;
* early: ``/<agent>/shared_points`` (PointCloud2) + ``/<agent>/shared_pose``.

Subscriptions are raw (serialized bytes), so ``bytes_received`` is what really crossed the wire
and an undecodable message is a counted drop, not a crash. Outputs: ``/<ego>/detections``
(Detection3DArray, ego sensor frame, the ego sweep's stamp, class ``vehicle``),
``/<ego>/markers`` (MarkerArray), ``~/latency_ms`` (sweep stamp -> publish, node clock),
``~/agents_fused`` (UInt32), ``~/bytes_received`` (UInt64), ``/diagnostics``.
The callbacks only take and decode messages; the core calls (gate, fusion, head) run on one
worker thread (``runtime/worker.py``), so the subscriptions are served while a frame is fused.
Due frames are fused, oldest first, once the worker has taken every waiting message
(``FusionCore.flush``); a due frame more than ``max_lag_s`` older than the newest due one is
dropped (``behind``). A node slower than its input thus fuses recent sweeps and counts the
others, instead of losing messages in the middleware's history or fusing an ever older
backlog.
The logic is in :class:`v2x_ahd_ros.runtime.fusion_core.FusionCore`; nothing is believed before
it passed the core's trust gate (``security/gate.py``: signatures against ``trust_file``,
replay windows, pose plausibility, value envelopes; late/early payloads need the signed
attestation on ``/<agent>/shared_auth``). Without ``trust_file`` configure fails unless
``accept_unsigned`` (lab mode, logged as an error).

A managed (lifecycle) node (``nodes.ManagedNode``): configure loads the checkpoint (model,
warm-up) and makes the core, publishers and subscriptions; only an active node fuses and
publishes; cleanup releases them and the model. Parameters: ``runtime/params.py``
``FusionNodeParams`` (declared with descriptors; the changeable ones apply at once; the trust
settings are read-only, read at configure).
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from typing import Any

from geometry_msgs.msg import Point, PoseStamped
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64, UInt32, UInt64
from visualization_msgs.msg import Marker, MarkerArray

from v2x_ahd_ros.geometry import pose_to_matrix
from v2x_ahd_ros.nodes import (
    ManagedNode,
    diagnostic_array,
    guarded,
    now_ns,
    reliable_qos,
    run_node,
    stamp_ns,
    watch_params,
)
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.runtime.fusion_core import FusionCore, FusionOutput, FusionParams
from v2x_ahd_ros.runtime.markers import build_marker_array, marker_dicts
from v2x_ahd_ros.runtime.params import FusionNodeParams, footprint_of
from v2x_ahd_ros.runtime.params import schema as param_schema
from v2x_ahd_ros.runtime.worker import CoreWorker
from v2x_ahd_ros.strategy import get_strategy

_NAME = re.compile(r"^/([A-Za-z][A-Za-z0-9_]*)/([a-z_]+)$")


class FusionNode(ManagedNode):
    schema = FusionNodeParams
    label = "fusion"
    node_name = "fusion_node"

    def setup(self) -> None:
        v = self.values
        if not v.ego_id:
            raise ValueError("parameter ego_id is required (e.g. -p ego_id:=cav_0)")
        if not v.checkpoint:
            raise ValueError("parameter checkpoint is required (model, grid and head config)")
        self.strategy = get_strategy(v.mode)      # unknown mode: fails listing the valid ones
        self.label = f"fusion {v.ego_id}"
        self.params = FusionParams(
            ego_id=v.ego_id, mode=v.mode, agents=tuple(a for a in v.agents if a),
            wait_s=v.wait_s, max_age_s=v.max_age_s, comm_range=v.comm_range,
            max_agents=v.max_agents, future_tolerance_s=v.future_tolerance_s,
            ego_sensor_height=v.ego_sensor_height, clock_jump_s=v.clock_jump_s,
            deferred=True, max_lag_s=v.max_lag_s)
        self.diag = Diagnostics(f"fusion {v.ego_id}", self.get_logger().warning,
                                v.warn_period_s)
        self.core: FusionCore | None = None
        self.worker: CoreWorker | None = None
        self.gate: Any = None             # security.gate.TrustGate, built at configure
        from vision_msgs.msg import Detection3D, Detection3DArray, ObjectHypothesisWithPose

        self._det_classes = (Detection3DArray, Detection3D, ObjectHypothesisWithPose)
        self._subscribed: set[str] = set()
        self._subs: dict[str, Any] = {}          # topic -> subscription (for publisher counts)
        self._last_seq: dict[str, int] = {}
        self._refused: set[str] = set()          # discovered beyond max_discovered_topics
        core_fields = {s.name: s.core_field for s in param_schema(FusionNodeParams)}
        # A changeable parameter goes to the core's params (read on every frame); the node's
        # own (marker_lifetime_s) is read from self.values on every publish.
        watch_params(self, self.schema, self.values,
                     lambda n, val: core_fields.get(n) and setattr(self.params, core_fields[n],
                                                                   val))

    # -- lifecycle ------------------------------------------------------------------------------
    def build(self) -> str:
        from v2x_ahd_ros.runtime.model_runner import ModelRunner

        v, ego = self.values, self.values.ego_id
        from v2x_ahd_ros.security.gate import TrustGate, TrustParams

        runner = ModelRunner.from_checkpoint(v.checkpoint, device=v.device,
                                             threads=int(v.threads) or None,
                                             ego_footprint=footprint_of(v))
        log = self.get_logger()
        # Raises (configure fails) without a trust file unless accept_unsigned (logged loudly).
        self.gate = TrustGate(
            TrustParams(trust_file=v.trust_file, accept_unsigned=v.accept_unsigned,
                        replay_window_s=v.replay_window_s, clock_window_s=v.clock_window_s,
                        max_position_m=v.max_position_m),
            self.diag, runner.envelopes, info=log.info, warn=log.error)
        self.core = FusionCore(self.params, runner, self.diag, gate=self.gate)
        self.strategy = self.core.strategy
        runner.warmup(self.strategy.ego_warmup)
        arr_cls = self._det_classes[0]
        self.pub_det = self.publisher(arr_cls, v.detections_topic or f"/{ego}/detections", 10)
        self.pub_markers = self.publisher(MarkerArray, v.markers_topic or f"/{ego}/markers", 10)
        self.pub_latency = self.publisher(Float64, "~/latency_ms", 10)
        self.pub_agents = self.publisher(UInt32, "~/agents_fused", 10)
        self.pub_bytes = self.publisher(UInt64, "~/bytes_received", 10)
        from diagnostic_msgs.msg import DiagnosticArray

        self.pub_diag = self.publisher(DiagnosticArray, "/diagnostics", 10)
        self._subscribed = set()
        self._subs = {}
        self._last_seq = {}
        self._refused = set()
        # One raw-message reader per payload kind (the strategy names the kind).
        self._payload_sub = {
            "feature": (self._feature_class, self._on_feature),
            "detections": (lambda: self._det_classes[0], self._on_dets),
            "points": (lambda: PointCloud2, self._on_points),
        }[self.strategy.payload.kind]
        others = [] if self.strategy.ego_only else list(self.params.agents)
        for agent in dict.fromkeys([ego, *others]):
            self._subscribe(agent)
        # Discovery runs always: with an agents list, topics of other agents are subscribed too
        # so that their messages show up as unknown_agent drops instead of passing unnoticed.
        self.timer(v.discovery_period_s, self._discover)
        # Every core call runs on this thread, in arrival order; it also polls the core.
        self.worker = CoreWorker(self._on_poll, self.diag.drop, poll_period_s=v.poll_period_s,
                                 idle=self._on_idle, trim_period_s=v.malloc_trim_period_s,
                                 name=f"{ego} fusion")
        self.timer(v.diagnostics_period_s, self._on_diag)
        self.get_logger().info(
            f"fusion for ego '{ego}' ready: mode {v.mode}, agents "
            f"{list(self.params.agents) or 'discovered'}, device {runner.device}, "
            f"model {runner.model_id}")
        return f"mode {v.mode}, model {runner.model_id}, device {runner.device}"

    def release(self) -> None:
        if self.worker is not None:     # first: no core call may run once the core is gone
            self.worker.stop()
            self.worker = None
        super().release()
        self.core = None              # the model goes with it
        self.gate = None
        self._subscribed, self._subs, self._last_seq, self._refused = set(), {}, {}, set()

    # -- subscriptions -------------------------------------------------------------------------
    @staticmethod
    def _feature_class() -> type:
        from v2x_ahd_msgs.msg import CooperativeFeature

        return CooperativeFeature

    def _subscribe(self, agent: str) -> None:
        if agent in self._subscribed:
            return
        self._subscribed.add(agent)
        q = reliable_qos(self.values.qos_depth)
        payload = self.strategy.payload
        msg_cls, callback = self._payload_sub
        # (raw, info) callbacks: ``_rx`` counts messages that never arrived (sequence gaps).
        topic = payload.topic(agent)
        if agent == self.values.ego_id and self.core is not None:
            topic = self.strategy.own_topic(agent, getattr(self.core.runner, "model", None)) \
                or topic
        self._subs[topic] = self.subscription(
            msg_cls(), topic, lambda b, i, a=agent, cb=callback, t=topic: (
                self._rx(t, i), cb(a, b)), q, raw=True)
        if payload.with_pose:
            pt = f"/{agent}/shared_pose"
            self._subs[pt] = self.subscription(
                PoseStamped, pt, lambda b, i, a=agent, t=pt: (self._rx(t, i), self._on_pose(a, b)),
                q, raw=True)
            from v2x_ahd_ros.security.attest import ATTEST_SUFFIX

            self.subscription(self._feature_class(), f"/{agent}/{ATTEST_SUFFIX}",
                              lambda b, a=agent: self._on_attestation(a, b), q, raw=True)

    def _rx(self, topic: str, info: dict[str, Any]) -> None:
        # One publisher per topic: a jump in its sequence numbers is messages lost before we
        # took them (a reliable keep-last history overwritten while this node was busy).
        seq = info.get("publication_sequence_number")
        sub = self._subs.get(topic)
        if seq is None or sub is None or sub.get_publisher_count() != 1:
            self._last_seq.pop(topic, None)
            return
        last = self._last_seq.get(topic)
        self._last_seq[topic] = int(seq)
        if last is not None and seq > last + 1:
            self.diag.drops["dds_lost"] += int(seq - last - 1)
            self.diag.log("dds_lost", f"dropped (dds_lost): {seq - last - 1} message(s) on "
                                      f"{topic} never reached the node")

    @guarded
    def _discover(self) -> None:
        if self.core is None or self.strategy.ego_only:   # ego_only: nobody else to discover
            return
        suffix = self.strategy.payload.topic_suffix
        for name, _types in self.get_topic_names_and_types():
            m = _NAME.match(name)
            if m and m.group(2) == suffix and m.group(1) not in self._subscribed:
                # A bounded number of subscriptions: topics invented by a flood of fake agents
                # must not grow this node without limit (each refused topic counted once).
                if len(self._subscribed) >= self.values.max_discovered_topics:
                    if name not in self._refused:
                        if len(self._refused) < 4096:        # the memo is bounded too
                            self._refused.add(name)
                        self.diag.drop("discovery_cap", f"not subscribing {name}: already "
                                                        f"{len(self._subscribed)} agents "
                                                        "(max_discovered_topics)")
                    continue
                self.get_logger().info(f"discovered agent '{m.group(1)}' ({name})")
                self._subscribe(m.group(1))

    def _decode(self, raw: bytes, cls: type, agent: str, what: str) -> Any | None:
        self.diag.count("received")         # every raw message, decodable or not
        try:
            return deserialize_message(raw, cls)
        except Exception as exc:  # noqa: BLE001 - rclpy raises several types for bad CDR
            self.diag.drop("malformed", f"agent '{agent}': undecodable {what} "
                                        f"({len(raw)} bytes): {exc}")
            return None

    # -- callbacks -----------------------------------------------------------------------------
    @guarded
    def _on_feature(self, agent: str, raw: bytes) -> None:
        if self.inactive_input():
            return
        msg = self._decode(raw, self._feature_class(), agent, "feature")
        if msg is None:
            return
        t, n = now_ns(self), len(raw)
        self._submit(lambda: self.core.on_feature_msg(msg, t, topic_agent=agent, nbytes=n),
                     f"feature of '{agent}'")

    @guarded
    def _on_attestation(self, agent: str, raw: bytes) -> None:
        if self.inactive_input():
            return
        msg = self._decode(raw, self._feature_class(), agent, "attestation")
        if msg is not None:
            t = now_ns(self)
            self._submit(lambda: self.core.on_attestation(msg, t, topic_agent=agent),
                         f"attestation of '{agent}'")

    @guarded
    def _on_dets(self, agent: str, raw: bytes) -> None:
        if self.inactive_input():
            return
        from v2x_ahd_ros.convert.detections import detections_to_boxes

        msg = self._decode(raw, self._det_classes[0], agent, "detections")
        if msg is None:
            return
        ds, t, n = detections_to_boxes(msg), now_ns(self), len(raw)
        self._submit(lambda: self.core.on_detections(
            agent, stamp_ns(msg.header.stamp), ds.boxes, ds.scores, n, t, msg.header.frame_id),
            f"detections of '{agent}'")

    @guarded
    def _on_points(self, agent: str, raw: bytes) -> None:
        if self.inactive_input():
            return
        from v2x_ahd_ros.convert.pointcloud import PointCloudError, cloud_to_xyzi

        msg = self._decode(raw, PointCloud2, agent, "shared cloud")
        if msg is None:
            return
        stamp = stamp_ns(msg.header.stamp)
        try:
            pts, stats = cloud_to_xyzi(msg)
        except PointCloudError as exc:
            self.diag.drop("malformed_cloud", f"agent '{agent}': shared cloud at {stamp} ns: {exc}")
            return
        if stats.nonfinite_intensity:
            self.diag.note("nonfinite_intensity", f"agent '{agent}': shared cloud at {stamp} ns: "
                                                  f"{stats.nonfinite_intensity} NaN/Inf "
                                                  "intensities set to 0")
        t, n = now_ns(self), len(raw)
        self._submit(lambda: self.core.on_points(agent, stamp, pts, n, t, msg.header.frame_id),
                     f"shared cloud of '{agent}'")

    @guarded
    def _on_pose(self, agent: str, raw: bytes) -> None:
        if self.inactive_input():
            return
        msg = self._decode(raw, PoseStamped, agent, "shared pose")
        if msg is None or not self.gate.pose(msg.pose, f"shared pose of agent '{agent}'"):
            return
        try:
            T = pose_to_matrix(msg.pose)
        except ValueError as exc:
            self.diag.drop("bad_pose", f"agent '{agent}': shared pose at "
                                       f"{stamp_ns(msg.header.stamp)} ns: {exc}")
            return
        t = now_ns(self)
        self._submit(lambda: self.core.on_shared_pose(agent, stamp_ns(msg.header.stamp), T, t),
                     f"shared pose of '{agent}'")

    def _submit(self, call: Callable[[], list[FusionOutput]], what: str) -> None:
        """Queue a core call (and the publishing of what it returns) on the worker."""
        self.worker.submit(lambda: self._publish(call()), what=what)

    @guarded
    def _on_poll(self) -> None:
        if self.active:
            self._publish(self.core.poll(now_ns(self)))

    @guarded
    def _on_idle(self) -> None:
        # The worker's queue is empty: fuse the due frames oldest first (FusionCore.flush),
        # and go back to the queue as soon as a message waits there.
        while self.active and not self.worker.queued:
            out = self.core.flush()
            if not out:
                return
            self._publish(out)

    @guarded
    def _on_diag(self) -> None:
        self.pub_diag.publish(diagnostic_array(self, self.diag, f"{self.params.ego_id}/fusion",
                                               {"mode": self.params.mode,
                                                "count/queued": str(self.worker.queued),
                                                "count/due": str(self.core.due_count)}))

    # -- outputs -------------------------------------------------------------------------------
    def _publish(self, outputs: list[FusionOutput]) -> None:
        from v2x_ahd_ros.convert.detections import fill_detection_array

        arr_cls, det_cls, hyp_cls = self._det_classes
        for o in outputs:
            k = len(o.boxes)
            self.pub_det.publish(fill_detection_array(
                arr_cls(), o.stamp_ns, o.frame_id, o.boxes, o.scores, ["vehicle"] * k, None,
                det_cls, hyp_cls))
            self.pub_markers.publish(build_marker_array(
                marker_dicts(o.boxes, o.scores, frame_id=o.frame_id, stamp_ns=o.stamp_ns,
                             lifetime_s=self.values.marker_lifetime_s),
                MarkerArray, Marker, Point))
            self.pub_latency.publish(Float64(data=(now_ns(self) - o.stamp_ns) / 1e6))
            self.pub_agents.publish(UInt32(data=len(o.agents)))
            self.pub_bytes.publish(UInt64(data=int(o.bytes_received)))


def main(args: list[str] | None = None) -> int:
    return run_node(FusionNode, args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
