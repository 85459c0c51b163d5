"""encoder_node: one per vehicle / roadside unit. Cloud + pose -> what the agent shares.

A managed (lifecycle) node (``nodes.ManagedNode``): configure loads the checkpoint and makes the
core, publishers and subscriptions; it publishes only while active; cleanup releases it all.
Parameters: ``runtime/params.py`` ``EncoderNodeParams`` (declared with descriptors).

Subscribes ``points_topic`` (PointCloud2, sensor-data QoS, keep last ``qos_depth``; raw bytes,
read by :mod:`v2x_ahd_ros.runtime.cloud_intake`: malformed or oversized clouds
(``max_cloud_bytes``) are refused before any conversion, big ones subsampled from the buffer;
every cloud is counted as ``received``, clouds the middleware lost as ``dds_lost`` drops) and
the pose:

* ``pose_source: pose``: PoseStamped on ``pose_topic`` (in ``world_frame``);
* ``pose_source: tf``: ``tf_topic`` (volatile) and ``tf_static_topic`` (transient local) into a
  :class:`v2x_ahd_ros.tf.TfBuffer`; for each cloud the chain ``world_frame`` -> ``sensor_frame``
  (e.g. map -> odom -> base_link -> lidar) is looked up at the cloud's stamp (interpolated
  between /tf stamps). A cloud whose chain is not available yet waits (re-tried on every tf
  message) up to ``pose_wait_s``, then is dropped (``missing_pose``, with the tf error counted
  under its reason, e.g. ``count/tf_extrapolation``).

The core (model) runs on a worker thread behind a bounded queue (``max_queued_clouds``;
:mod:`v2x_ahd_ros.runtime.worker`), so subscriptions are served while a sweep is encoded.

Publishes the payload of its cooperation strategy (``mode``; ``v2x_ahd_ros.strategy``):

* intermediate / none: ``/<agent>/feature`` (v2x_ahd_msgs/CooperativeFeature); with a fusion
  method that shares only some cells (Where2comm, intermediate) also ``/<agent>/feature_own``,
  the agent's whole map, which only its own ego's fusion node reads (the ego fuses its own map
  whole; the others receive the selected cells);
* late: ``/<agent>/detections_local`` (vision_msgs/Detection3DArray, sensor frame) +
  ``/<agent>/shared_pose``;
* early: ``/<agent>/shared_points`` (PointCloud2, sensor frame) + ``/<agent>/shared_pose``;

signed with the agent's ``signing_key`` (loaded at configure; ``v2x_ahd_ros.security``): a
feature carries its signature, a late/early payload gets a signed attestation on
``/<agent>/shared_auth``. Poses (topic or tf chain) with a quaternion off unit norm or a position
beyond ``max_position_m`` are refused. Also published: ``~/processing_time_ms``
(std_msgs/Float64) and ``/diagnostics`` (drop counters).
All the logic is in :class:`v2x_ahd_ros.runtime.encoder_core.EncoderCore`; this file only
converts between messages and the core (one converter per payload kind).

    python -m v2x_ahd_ros.nodes.encoder_node --ros-args --params-file config/nodes.yaml \
        -p agent_id:=cav_1 -p checkpoint:=checkpoints/compact.pt
"""

from __future__ import annotations

import array
import sys
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64

from v2x_ahd_ros.convert.pointcloud import PointCloudError, cloud_to_xyzi, xyzi_to_cloud_fields
from v2x_ahd_ros.convert.stamps import set_stamp
from v2x_ahd_ros.geometry import pose_to_matrix, set_pose
from v2x_ahd_ros.nodes import (
    ManagedNode,
    diagnostic_array,
    guarded,
    now_ns,
    reliable_qos,
    run_node,
    sensor_qos,
    stamp_ns,
    watch_params,
)
from v2x_ahd_ros.runtime.cloud_intake import CloudRejected, parse_cloud, subsample_raw
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.runtime.encoder_core import NS, EncoderCore, EncoderOutput, EncoderParams
from v2x_ahd_ros.runtime.params import EncoderNodeParams, footprint_of
from v2x_ahd_ros.runtime.worker import CoreWorker
from v2x_ahd_ros.security.plausibility import PlausibilityError, check_pose
from v2x_ahd_ros.strategy import get_strategy
from v2x_ahd_ros.tf import TfBuffer, TfError

# Clouds waiting for their tf chain, at most (as the core's max_pending: bounded memory even
# when the node clock stands still).
MAX_TF_WAITING = 16


class EncoderNode(ManagedNode):
    schema = EncoderNodeParams
    label = "encoder"
    node_name = "encoder_node"

    def setup(self) -> None:
        v = self.values
        if not v.agent_id:
            raise ValueError("parameter agent_id is required (e.g. -p agent_id:=cav_1)")
        self.strategy = get_strategy(v.mode)      # unknown mode: fails listing the valid ones
        if self.strategy.agent_needs_model and not v.checkpoint:
            raise ValueError(f"mode '{v.mode}' needs the checkpoint parameter")
        self.label = f"encoder {v.agent_id}"
        self.params = EncoderParams(
            agent_id=v.agent_id, agent_type=v.agent_type, sensor_height=v.sensor_height,
            mode=v.mode, frame_id=v.sensor_frame, world_frame_id=v.world_frame,
            max_points=v.max_points, pose_tolerance_s=v.pose_tolerance_s,
            pose_wait_s=v.pose_wait_s, future_tolerance_s=v.future_tolerance_s,
            clock_jump_s=v.clock_jump_s, max_pose_jump_m=v.max_pose_jump_m)
        self.diag = Diagnostics(v.agent_id, self.get_logger().warning, v.warn_period_s)
        self.core: EncoderCore | None = None
        self.worker: CoreWorker | None = None    # runs the core's calls, made at configure
        self.signer: Any = None          # security.verify.Signer, loaded at configure
        self.pub_auth: Any = None        # late/early: the signed attestations
        self.pub_own: Any = None         # selective methods: the whole map for our own ego
        self.tf: TfBuffer | None = None
        self._tf_listener: Any = None
        # stamp -> (arrived: node clock ns, the core's own arrival stamp for the cloud, why, text)
        self._tf_waiting: dict[int, tuple[int, str, str]] = {}
        watch_params(self, self.schema, self.values, self._apply)

    def _apply(self, name: str, value: Any) -> None:
        """A changeable parameter was set: the core reads it from its params at once."""
        field = {s.name: s.core_field for s in _specs()}.get(name)
        if field:
            setattr(self.params, field, value)

    # -- lifecycle ------------------------------------------------------------------------------
    def build(self) -> str:
        v, agent = self.values, self.values.agent_id
        # The key first: a missing or too open key file fails configure before the model loads.
        self.signer = self._signer(agent)
        runner = None
        if self.strategy.agent_needs_model:
            from v2x_ahd_ros.runtime.model_runner import ModelRunner

            runner = ModelRunner.from_checkpoint(v.checkpoint, device=v.device,
                                                 threads=int(v.threads) or None,
                                                 ego_footprint=footprint_of(v))
        self.core = EncoderCore(self.params, runner, self.diag)
        if runner is not None:
            runner.warmup(self.strategy.agent_warmup)
        out_q = reliable_qos(v.out_qos_depth)
        payload = self.strategy.payload
        # One message converter per payload kind (the strategy names the kind).
        msg_cls, topic, self._to_msg = {
            "feature": (self._feature_class(), v.feature_topic, self._feature_msg),
            "detections": (self._detection_classes()[0], v.detections_topic,
                           self._detections_msg),
            "points": (PointCloud2, v.shared_points_topic, self._cloud_msg),
        }[payload.kind]
        self.pub_out = self.publisher(msg_cls, topic or payload.topic(agent), out_q)
        # A method that shares only some cells (Where2comm): the whole map for our own ego.
        own_topic = self.strategy.own_topic(agent, runner.model) if runner is not None else None
        self.pub_own = (self.publisher(msg_cls, own_topic, out_q) if own_topic else None)
        self.pub_pose = None
        if payload.with_pose:
            self.pub_pose = self.publisher(PoseStamped, v.shared_pose_topic
                                           or f"/{agent}/shared_pose", out_q)
            if self.signer is not None:
                from v2x_ahd_ros.security.attest import ATTEST_SUFFIX

                self.pub_auth = self.publisher(self._feature_class(), f"/{agent}/{ATTEST_SUFFIX}",
                                               out_q)
        self.pub_time = self.publisher(Float64, "~/processing_time_ms", 10)
        from diagnostic_msgs.msg import DiagnosticArray

        self.pub_diag = self.publisher(DiagnosticArray, "/diagnostics", 10)
        self._points_topic = v.points_topic or f"/{agent}/lidar/points"
        from rclpy.event_handler import SubscriptionEventCallbacks

        self._last_seq: int | None = None
        self._cloud_sub = self.subscription(
            PointCloud2, self._points_topic, self._on_cloud, sensor_qos(v.qos_depth),
            raw=True, event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_lost))
        if v.pose_source == "pose":
            self.subscription(PoseStamped, v.pose_topic or f"/{agent}/pose", self._on_pose,
                              reliable_qos(v.pose_qos_depth))
        else:
            from v2x_ahd_ros.nodes.tf_listener import TfListener

            self.tf = TfBuffer(cache_time_s=v.tf_cache_s,
                               max_extrapolation_s=v.tf_max_extrapolation_s)
            self._tf_listener = TfListener(self, self.tf, tf_topic=v.tf_topic,
                                           static_topic=v.tf_static_topic,
                                           depth=v.pose_qos_depth, on_update=self._on_tf,
                                           on_error=self._on_tf_error)
            self._made += [("sub", s) for s in self._tf_listener.subs]
        # The core (model) runs on its own thread: callbacks only take, check and convert, so
        # the subscriptions are served while a sweep is encoded (runtime/worker.py). The worker
        # also polls the core every poll_period_s.
        self.worker = CoreWorker(self._on_poll, self.diag.drop,
                                 poll_period_s=v.poll_period_s,
                                 max_clouds=v.max_queued_clouds,
                                 trim_period_s=v.malloc_trim_period_s, name=f"{agent} core")
        self.timer(v.diagnostics_period_s, self._on_diag)
        dev, mid = (runner.device, runner.model_id) if runner else ("none", "-")
        pose = (f"tf {v.world_frame} -> {self.params.frame_id}" if v.pose_source == "tf"
                else "pose topic")
        self.get_logger().info(f"encoder for '{agent}' ready: mode {v.mode}, device {dev}, "
                               f"model {mid}, pose from {pose}")
        return f"mode {v.mode}, model {mid}, device {dev}"

    def _signer(self, agent: str) -> Any:
        """The agent's Signer (key file 0600), or None (unsigned, logged as an error)."""
        if not self.values.signing_key:
            self.get_logger().error(f"!!! no signing_key: '{agent}' publishes UNSIGNED data, "
                                    "which fusion nodes requiring signatures refuse !!!")
            return None
        from v2x_ahd_ros.security.verify import Signer

        signer = Signer.from_file(self.values.signing_key, agent)
        self.get_logger().info(f"signing as '{agent}' with key {signer.key_id}")
        return signer

    def release(self) -> None:
        if self.worker is not None:     # first: no core call may run once the core is gone
            self.worker.stop()
            self.worker = None
        super().release()
        self.core = None             # the model goes with it
        self.signer, self.pub_auth, self.pub_own = None, None, None
        self.tf, self._tf_listener = None, None
        self._tf_waiting.clear()

    def on_deactivate(self, state: Any) -> Any:
        self._tf_waiting.clear()     # clouds waiting for their chain are not processed later
        return super().on_deactivate(state)

    # -- callbacks -----------------------------------------------------------------------------
    @guarded
    def _on_cloud(self, raw: bytes, info: dict[str, Any]) -> None:
        if self.inactive_input():
            return
        self.diag.count("received")
        self._count_gap(info.get("publication_sequence_number"))
        agent, topic = self.params.agent_id, self._points_topic
        try:
            cloud = parse_cloud(raw, max_bytes=int(self.values.max_cloud_bytes) or None)
        except CloudRejected as exc:
            self.diag.drop(exc.reason, f"{agent}: cloud of {len(raw)} bytes on {topic}: {exc}")
            return
        cloud = subsample_raw(cloud, self.params.max_points)
        del raw
        where = f"{agent}: cloud at stamp {cloud.stamp_ns} ns on {topic}"
        if cloud.subsampled_from:
            self.diag.note("subsampled", f"{where} has {cloud.subsampled_from} points > "
                                         f"max_points {self.params.max_points}: subsampled "
                                         "deterministically before conversion")
        try:
            pts, stats = cloud_to_xyzi(cloud)
        except PointCloudError as exc:
            self.diag.drop("malformed_cloud", f"{where}: {exc}")
            return
        t, stamp, frame = now_ns(self), cloud.stamp_ns, cloud.frame_id
        if self.tf is not None:
            # The pose first (exact stamp; queued before the cloud), so the core matches at once.
            self._tf_pose(stamp, arrived_ns=t)
        self.worker.submit(lambda: self._publish(self.core.on_cloud(
            pts, stamp, t, frame, stats.nonfinite_dropped)), cloud=True, what=where)

    def _count_gap(self, seq: int | None) -> None:
        # With one publisher, a jump in its sequence numbers is clouds lost on the way (history
        # overwritten before we took them, which DDS does not report as lost).
        if seq is None or self._cloud_sub.get_publisher_count() != 1:
            self._last_seq = None
            return
        last, self._last_seq = self._last_seq, int(seq)
        if last is not None and seq > last + 1:
            self.diag.drops["dds_lost"] += int(seq - last - 1)
            self.diag.log("dds_lost", f"dropped (dds_lost): {seq - last - 1} cloud(s) on "
                                      f"{self._points_topic} never reached the node")

    def _on_lost(self, info: Any) -> None:
        # Samples the middleware dropped before we could take them (e.g. history overflow).
        n = int(info.total_count_change)
        self.diag.drops["dds_lost"] += n
        self.diag.log("dds_lost", f"dropped (dds_lost): {n} cloud(s) on {self._points_topic} "
                                  f"lost in the middleware")

    def _tf_pose(self, stamp: int, arrived_ns: int | None = None) -> bool:
        """Look the chain up at ``stamp``; on success hand the pose to the core (True). On
        failure a new cloud (``arrived_ns`` given: the node-clock arrival the core also gets) is
        put on the waiting list, with the reason kept for the log."""
        new_cloud = arrived_ns is not None
        try:
            T = self.tf.lookup(self.params.world_frame_id, self.params.frame_id, stamp)
        except TfError as exc:
            if new_cloud:
                while len(self._tf_waiting) >= MAX_TF_WAITING:
                    del self._tf_waiting[min(self._tf_waiting)]
            if new_cloud or stamp in self._tf_waiting:
                since = self._tf_waiting.get(stamp, (arrived_ns,))[0]
                self._tf_waiting[stamp] = (since, exc.reason, str(exc))
            return False
        self._tf_waiting.pop(stamp, None)
        d = float(np.linalg.norm(T[:3, 3]))
        if not d <= self.values.max_position_m:     # the cloud goes on to missing_pose
            self.diag.drop("position_bound", f"{self.params.agent_id}: tf pose at {stamp} ns is "
                                             f"{d:.4g} m from the map origin, beyond "
                                             f"{self.values.max_position_m:g} m")
            return True
        t = now_ns(self)
        self.worker.submit(lambda: self._publish(self.core.on_pose(stamp, T, t)),
                           what=f"tf pose at {stamp} ns")
        return True

    @guarded
    def _on_tf(self) -> None:
        # New transforms: retry the clouds waiting for their chain (oldest first).
        if self.core is None:
            return
        for stamp in sorted(self._tf_waiting):
            self._tf_pose(stamp)

    def _on_tf_error(self, err: TfError) -> None:
        self.diag.drop(err.reason, f"{self.params.agent_id}: transform refused: {err}")

    @guarded
    def _on_pose(self, msg: PoseStamped) -> None:
        if self.inactive_input():
            return
        stamp, frame_id = stamp_ns(msg.header.stamp), msg.header.frame_id
        if frame_id and frame_id != self.params.world_frame_id:
            self.diag.drop("pose_frame", f"{self.params.agent_id}: pose at {stamp} ns is in "
                                         f"'{frame_id}', expected '{self.params.world_frame_id}'")
            return
        try:        # refused, never normalized: (1e-9, 0, 0, 1e-9) is not a rotation
            check_pose(msg.pose, max_position_m=self.values.max_position_m,
                       what=f"{self.params.agent_id}: pose at {stamp} ns")
        except PlausibilityError as exc:
            self.diag.drop(exc.reason, str(exc))
            return
        try:
            T = pose_to_matrix(msg.pose)
        except ValueError as exc:
            self.diag.drop("bad_pose", f"{self.params.agent_id}: pose at {stamp} ns: {exc}")
            return
        t = now_ns(self)
        self.worker.submit(lambda: self._publish(self.core.on_pose(stamp, T, t)),
                           what=f"pose at {stamp} ns")

    @guarded
    def _on_poll(self) -> None:
        if not self.active:
            return
        wait = self.params.pose_wait_s
        # One clock reading and the core's own test, so the reason is logged in the same poll
        # as (and before) the core's missing_pose drop, never a poll later.
        now = now_ns(self)
        for stamp, (since, reason, text) in list(self._tf_waiting.items()):
            if now - since > wait * NS:
                # The core drops the cloud as missing_pose; say why tf could not give it.
                self._tf_waiting.pop(stamp, None)     # (the executor thread may too)
                self.diag.note(reason or "tf_lookup", f"{self.params.agent_id}: no transform "
                               f"for the cloud at {stamp} ns after {wait:.2f} s: {text}")
        self._publish(self.core.poll(now))

    @guarded
    def _on_diag(self) -> None:
        extra = {"mode": self.params.mode,
                 "count/queued": str(self.core.pending_count + self.worker.queued_clouds)}
        if self._tf_listener is not None:
            extra["tf_frames"] = " ".join(self.tf.frames())
        self.pub_diag.publish(diagnostic_array(self, self.diag, self.params.agent_id, extra))

    # -- outputs -------------------------------------------------------------------------------
    def _feature_class(self) -> type:
        from v2x_ahd_msgs.msg import CooperativeFeature

        self._feature_cls = CooperativeFeature
        return CooperativeFeature

    def _detection_classes(self) -> tuple[type, type, type]:
        from vision_msgs.msg import Detection3D, Detection3DArray, ObjectHypothesisWithPose

        self._det_classes = (Detection3DArray, Detection3D, ObjectHypothesisWithPose)
        return self._det_classes

    def _feature_msg(self, o: EncoderOutput) -> Any:
        return self._signed_feature(o.feature)

    def _signed_feature(self, fields: dict[str, Any]) -> Any:
        from v2x_ahd_ros.features import fill_feature_msg

        msg = fill_feature_msg(self._feature_cls(), fields)
        return self.signer.sign(msg) if self.signer is not None else msg

    def _detections_msg(self, o: EncoderOutput) -> Any:
        from v2x_ahd_ros.convert.detections import fill_detection_array

        arr_cls, det_cls, hyp_cls = self._det_classes
        return fill_detection_array(arr_cls(), o.stamp_ns, self.params.frame_id, o.boxes,
                                    o.scores, ["vehicle"] * len(o.boxes), None, det_cls, hyp_cls)

    def _cloud_msg(self, o: EncoderOutput) -> PointCloud2:
        cf = xyzi_to_cloud_fields(o.points)
        msg = PointCloud2()
        set_stamp(msg.header.stamp, o.stamp_ns)
        msg.header.frame_id = self.params.frame_id
        msg.height, msg.width = cf.height, cf.width
        msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype,
                                 count=f.count) for f in cf.fields]
        msg.is_bigendian, msg.point_step, msg.row_step = False, cf.point_step, cf.row_step
        msg.data = array.array("B", cf.data)     # array: skips rclpy's per-byte check
        msg.is_dense = cf.is_dense
        return msg

    def _publish(self, outputs: list[EncoderOutput]) -> None:
        for o in outputs:
            msg = self._to_msg(o)
            if self.pub_auth is not None:      # late/early: the signed companion attestation
                from v2x_ahd_ros.security.attest import attest_payload

                self.pub_auth.publish(attest_payload(
                    self._feature_cls(), msg, self.strategy.payload.kind, self.signer,
                    agent_type=self.params.agent_type, sequence=o.sequence,
                    T_map_sensor=o.T_map_sensor, world_frame_id=self.params.world_frame_id))
            self.pub_out.publish(msg)
            if self.pub_own is not None and o.own_feature is not None:
                self.pub_own.publish(self._signed_feature(o.own_feature))
            if self.pub_pose is not None:
                ps = PoseStamped()
                set_stamp(ps.header.stamp, o.stamp_ns)
                ps.header.frame_id = self.params.world_frame_id
                set_pose(ps.pose, o.T_map_sensor)
                self.pub_pose.publish(ps)
            self.pub_time.publish(Float64(data=float(o.processing_ms)))


def _specs() -> tuple:
    from v2x_ahd_ros.runtime.params import schema

    return schema(EncoderNodeParams)


def main(args: list[str] | None = None) -> int:
    return run_node(EncoderNode, args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
