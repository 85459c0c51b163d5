"""encoder_node: one per vehicle / roadside unit. Cloud + pose -> what the agent shares.

Subscribes ``points_topic`` (PointCloud2, sensor-data QoS, keep last ``qos_depth``; raw bytes,
read by :mod:`v2x_ahd_ros.runtime.cloud_intake`: malformed or oversized clouds (``max_cloud_bytes``)
are refused before any conversion, big ones subsampled from the buffer; every cloud is counted as
``received``, and samples the middleware reports lost as ``dds_lost`` drops) and the pose
(``pose_source: pose`` -> PoseStamped on ``pose_topic``; ``tf`` -> TFMessage on ``tf_topic``,
``world_frame_id`` -> ``frame_id``). Publishes the payload of its cooperation strategy
(``mode``; ``v2x_ahd_ros.strategy``: message type and topic suffix are the strategy's):

* intermediate / none: ``/<agent>/feature`` (v2x_ahd_msgs/CooperativeFeature);
* late: ``/<agent>/detections_local`` (vision_msgs/Detection3DArray, sensor frame) +
  ``/<agent>/shared_pose``;
* early: ``/<agent>/shared_points`` (PointCloud2, sensor frame) + ``/<agent>/shared_pose``;

plus ``~/processing_time_ms`` (std_msgs/Float64) and ``/diagnostics`` (drop counters).
All the logic is in :class:`v2x_ahd_ros.runtime.encoder_core.EncoderCore`; this file only
converts between messages and the core (one converter per payload kind).

    python -m v2x_ahd_ros.nodes.encoder_node --ros-args --params-file config/nodes.yaml \
        -p agent_id:=cav_1 -p checkpoint:=checkpoints/compact.pt
"""

from __future__ import annotations

import array
import sys
from typing import Any

from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64

from v2x_ahd_ros.geometry import pose_to_matrix, set_pose
from v2x_ahd_ros.nodes import (
    declare_params,
    diagnostic_array,
    guarded,
    now_ns,
    reliable_qos,
    run_node,
    sensor_qos,
    stamp_ns,
)
from v2x_ahd_ros.pointcloud import PointCloudError, cloud_to_xyzi, xyzi_to_cloud_fields
from v2x_ahd_ros.runtime.cloud_intake import CloudRejected, parse_cloud, subsample_raw
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.runtime.encoder_core import EncoderCore, EncoderOutput, EncoderParams
from v2x_ahd_ros.runtime.worker import CoreWorker
from v2x_ahd_ros.strategy import get_strategy

DEFAULTS = {
    "agent_id": "", "agent_type": 0, "sensor_height": 1.8, "mode": "intermediate",
    "checkpoint": "", "device": "auto", "threads": 1,
    "points_topic": "", "pose_source": "pose", "pose_topic": "", "tf_topic": "/tf",
    "frame_id": "", "world_frame_id": "map",
    "feature_topic": "", "detections_topic": "", "shared_points_topic": "",
    "shared_pose_topic": "",
    "qos_depth": 32, "pose_qos_depth": 50, "out_qos_depth": 5,
    "max_points": 200000, "max_cloud_bytes": 64_000_000, "max_queued_clouds": 2,
    "pose_tolerance_s": 0.02,
    "pose_wait_s": 0.2,
    "future_tolerance_s": 0.5, "poll_period_s": 0.05, "diagnostics_period_s": 1.0,
    "warn_period_s": 2.0,
}


class EncoderNode(Node):
    def __init__(self) -> None:
        super().__init__("encoder_node")
        p = declare_params(self, DEFAULTS)
        agent = p["agent_id"]
        if not agent:
            raise ValueError("parameter agent_id is required (e.g. -p agent_id:=cav_1)")
        params = EncoderParams(
            agent_id=agent, agent_type=int(p["agent_type"]),
            sensor_height=float(p["sensor_height"]), mode=p["mode"], frame_id=p["frame_id"],
            world_frame_id=p["world_frame_id"], max_points=int(p["max_points"]),
            pose_tolerance_s=float(p["pose_tolerance_s"]), pose_wait_s=float(p["pose_wait_s"]),
            future_tolerance_s=float(p["future_tolerance_s"]))
        self.diag = Diagnostics(agent, self.get_logger().warning, float(p["warn_period_s"]))
        runner = None
        self.strategy = get_strategy(params.mode)
        if self.strategy.agent_needs_model:
            if not p["checkpoint"]:
                raise ValueError(f"mode '{params.mode}' needs the checkpoint parameter")
            from v2x_ahd_ros.runtime.model_runner import ModelRunner

            runner = ModelRunner.from_checkpoint(p["checkpoint"], device=p["device"],
                                                 threads=int(p["threads"]) or None)
        self.core = EncoderCore(params, runner, self.diag)
        if runner is not None:
            runner.warmup(self.strategy.agent_warmup)
        self.p = p
        self.params = params
        out_q = reliable_qos(p["out_qos_depth"])
        payload = self.strategy.payload
        # One message converter per payload kind (the strategy names the kind).
        msg_cls, topic_param, self._to_msg = {
            "feature": (self._feature_class(), "feature_topic", self._feature_msg),
            "detections": (self._detection_classes()[0], "detections_topic",
                           self._detections_msg),
            "points": (PointCloud2, "shared_points_topic", self._cloud_msg),
        }[payload.kind]
        self.pub_out = self.create_publisher(msg_cls, p[topic_param] or payload.topic(agent),
                                             out_q)
        self.pub_pose = None
        if payload.with_pose:
            self.pub_pose = self.create_publisher(
                PoseStamped, p["shared_pose_topic"] or f"/{agent}/shared_pose", out_q)
        self.pub_time = self.create_publisher(Float64, "~/processing_time_ms", 10)
        from diagnostic_msgs.msg import DiagnosticArray

        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._points_topic = p["points_topic"] or f"/{agent}/lidar/points"
        from rclpy.event_handler import SubscriptionEventCallbacks

        self._last_seq: int | None = None
        self._cloud_sub = self.create_subscription(
            PointCloud2, self._points_topic, self._on_cloud, sensor_qos(p["qos_depth"]),
            raw=True, event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_lost))
        if p["pose_source"] == "pose":
            self.create_subscription(PoseStamped, p["pose_topic"] or f"/{agent}/pose",
                                     self._on_pose, reliable_qos(p["pose_qos_depth"]))
        elif p["pose_source"] == "tf":
            from tf2_msgs.msg import TFMessage

            self.create_subscription(TFMessage, p["tf_topic"], self._on_tf,
                                     reliable_qos(p["pose_qos_depth"]))
        else:
            raise ValueError(f"pose_source must be 'pose' or 'tf', got '{p['pose_source']}'")
        # The core (model) runs on its own thread: callbacks only take, check and convert, so
        # the subscriptions are served while a sweep is encoded (runtime/worker.py).
        self.worker = CoreWorker(self._on_poll, self.diag.drop,
                                 poll_period_s=float(p["poll_period_s"]),
                                 max_clouds=int(p["max_queued_clouds"]), name=f"{agent} core")
        self.create_timer(float(p["diagnostics_period_s"]), self._on_diag)
        dev, mid = (runner.device, runner.model_id) if runner else ("none", "-")
        self.get_logger().info(f"encoder for '{agent}' ready: mode {params.mode}, device {dev}, "
                               f"model {mid}")

    # -- callbacks -----------------------------------------------------------------------------
    @guarded
    def _on_cloud(self, raw: bytes, info: dict[str, Any]) -> None:
        self.diag.count("received")
        self._count_gap(info.get("publication_sequence_number"))
        agent, topic = self.params.agent_id, self._points_topic
        try:
            cloud = parse_cloud(raw, max_bytes=int(self.p["max_cloud_bytes"]) or None)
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

    @guarded
    def _on_pose(self, msg: PoseStamped) -> None:
        self._pose(msg.header.frame_id, stamp_ns(msg.header.stamp), msg.pose)

    @guarded
    def _on_tf(self, msg: Any) -> None:   # tf2_msgs/TFMessage, imported lazily
        for t in msg.transforms:
            if t.child_frame_id == self.params.frame_id:
                self._pose(t.header.frame_id, stamp_ns(t.header.stamp), t.transform)

    def _pose(self, frame_id: str, stamp: int, pose: Any) -> None:
        if frame_id and frame_id != self.params.world_frame_id:
            self.diag.drop("pose_frame", f"{self.params.agent_id}: pose at {stamp} ns is in "
                                         f"'{frame_id}', expected '{self.params.world_frame_id}'")
            return
        try:
            T = pose_to_matrix(pose)
        except ValueError as exc:
            self.diag.drop("bad_pose", f"{self.params.agent_id}: pose at {stamp} ns: {exc}")
            return
        t = now_ns(self)
        self.worker.submit(lambda: self._publish(self.core.on_pose(stamp, T, t)),
                           what=f"pose at {stamp} ns")

    @guarded
    def _on_poll(self) -> None:
        self._publish(self.core.poll(now_ns(self)))

    @guarded
    def _on_diag(self) -> None:
        self.pub_diag.publish(diagnostic_array(self, self.diag, self.params.agent_id,
                                               {"mode": self.params.mode,
                                                "count/queued": str(
                                                    self.core.pending_count
                                                    + self.worker.queued_clouds)}))

    def destroy_node(self) -> None:
        self.worker.stop()
        super().destroy_node()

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
        from v2x_ahd_ros.features import fill_feature_msg

        return fill_feature_msg(self._feature_cls(), o.feature)

    def _detections_msg(self, o: EncoderOutput) -> Any:
        from v2x_ahd_ros.bag.detections import fill_detection_array

        arr_cls, det_cls, hyp_cls = self._det_classes
        return fill_detection_array(arr_cls(), o.stamp_ns, self.params.frame_id, o.boxes,
                                    o.scores, ["vehicle"] * len(o.boxes), None, det_cls, hyp_cls)

    def _cloud_msg(self, o: EncoderOutput) -> PointCloud2:
        sec, nsec = divmod(o.stamp_ns, 1_000_000_000)
        cf = xyzi_to_cloud_fields(o.points)
        msg = PointCloud2()
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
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
            self.pub_out.publish(self._to_msg(o))
            if self.pub_pose is not None:
                sec, nsec = divmod(o.stamp_ns, 1_000_000_000)
                ps = PoseStamped()
                ps.header.stamp.sec, ps.header.stamp.nanosec = sec, nsec
                ps.header.frame_id = self.params.world_frame_id
                set_pose(ps.pose, o.T_map_sensor)
                self.pub_pose.publish(ps)
            self.pub_time.publish(Float64(data=float(o.processing_ms)))


def main(args: list[str] | None = None) -> int:
    return run_node(EncoderNode, args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
