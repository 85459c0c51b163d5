"""Boxes (K, 7) <-> vision_msgs/Detection3DArray (rosbags messages, rclpy messages, dicts).

Reading is duck-typed (attributes or dict keys). Building: :func:`boxes_to_rosbags_msg` for a
rosbags typestore, :func:`fill_detection_array` for default-constructible messages (rclpy).
One detection per box: ``bbox.center`` = box centre + yaw quaternion, ``bbox.size`` = (l, w, h),
``results[0].hypothesis`` = (class_id, score), ``id`` = object id as a string.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import ns_to_stamp
from v2x_ahd_ros.geometry import quat_to_yaw, yaw_to_quat

__all__ = ["DetectionSet", "boxes_to_rosbags_msg", "detections_to_boxes", "fill_detection_array"]


@dataclass
class DetectionSet:
    """Decoded Detection3DArray: one row / entry per detection, in the message's frame."""

    boxes: np.ndarray          # (K, 7) float64
    scores: np.ndarray         # (K,) float64
    classes: list[str]
    ids: list[str]


def _g(obj: Any, name: str) -> Any:
    return obj[name] if isinstance(obj, dict) else getattr(obj, name)


def detections_to_boxes(msg: Any) -> DetectionSet:
    """Detection3DArray-like -> boxes, scores, classes, ids. Missing results -> '' / score 0."""
    dets = list(_g(msg, "detections"))
    k = len(dets)
    arr = np.zeros((k, 12))  # x y z l w h qx qy qz qw score
    classes, ids = [], []
    for i, d in enumerate(dets):  # per-object message walk; boxes are few per frame
        bb = _g(d, "bbox")
        c, s = _g(bb, "center"), _g(bb, "size")
        p, q = _g(c, "position"), _g(c, "orientation")
        arr[i, :10] = (_g(p, "x"), _g(p, "y"), _g(p, "z"), _g(s, "x"), _g(s, "y"), _g(s, "z"),
                       _g(q, "x"), _g(q, "y"), _g(q, "z"), _g(q, "w"))
        results = list(_g(d, "results"))
        if results:
            h = _g(results[0], "hypothesis")
            classes.append(str(_g(h, "class_id")))
            arr[i, 11] = float(_g(h, "score"))
        else:
            classes.append("")
        ids.append(str(_g(d, "id")))
    boxes = np.zeros((k, 7))
    boxes[:, :6] = arr[:, :6]
    if k:
        boxes[:, 6] = quat_to_yaw(arr[:, 6:10])
    return DetectionSet(boxes=boxes, scores=arr[:, 11].copy(), classes=classes, ids=ids)


def _norm_inputs(boxes: np.ndarray, scores: Any, classes: Any, ids: Any
                 ) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    k = b.shape[0]
    sc = np.ones(k) if scores is None else np.asarray(scores, dtype=np.float64).reshape(-1)
    cl = ["vehicle"] * k if classes is None else [str(c) for c in classes]
    idl = [str(i) for i in range(k)] if ids is None else [str(i) for i in ids]
    if not (len(sc) == len(cl) == len(idl) == k):
        raise ValueError(f"{k} boxes but {len(sc)} scores, {len(cl)} classes, {len(idl)} ids")
    if not np.isfinite(b).all():
        raise ValueError("boxes contain non-finite values")
    return b, sc, cl, idl


def boxes_to_rosbags_msg(typestore: Any, stamp_ns: int, frame_id: str, boxes: np.ndarray,
                         scores: Sequence[float] | np.ndarray | None = None,
                         classes: Sequence[str] | None = None,
                         ids: Sequence[Any] | None = None) -> Any:
    """Build a rosbags Detection3DArray message (typestore must know vision_msgs)."""
    t = typestore.types
    Header, Time = t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]
    Pose, Point, Quat = (t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/Point"],
                         t["geometry_msgs/msg/Quaternion"])
    Vec, PwC = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/PoseWithCovariance"]
    Hyp, HypP = t["vision_msgs/msg/ObjectHypothesis"], t["vision_msgs/msg/ObjectHypothesisWithPose"]
    BB, Det, Arr = (t["vision_msgs/msg/BoundingBox3D"], t["vision_msgs/msg/Detection3D"],
                    t["vision_msgs/msg/Detection3DArray"])
    b, sc, cl, idl = _norm_inputs(boxes, scores, classes, ids)
    sec, nsec = ns_to_stamp(stamp_ns)
    header = Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)
    q = yaw_to_quat(b[:, 6]) if len(b) else np.zeros((0, 4))
    dets = []
    for i in range(len(b)):
        pose = Pose(position=Point(x=b[i, 0], y=b[i, 1], z=b[i, 2]),
                    orientation=Quat(x=q[i, 0], y=q[i, 1], z=q[i, 2], w=q[i, 3]))
        hyp = HypP(hypothesis=Hyp(class_id=cl[i], score=float(sc[i])),
                   pose=PwC(pose=pose, covariance=np.zeros(36)))
        dets.append(Det(header=header, results=[hyp],
                        bbox=BB(center=pose, size=Vec(x=b[i, 3], y=b[i, 4], z=b[i, 5])),
                        id=idl[i]))
    return Arr(header=header, detections=dets)


def fill_detection_array(msg: Any, stamp_ns: int, frame_id: str, boxes: np.ndarray,
                         scores: Sequence[float] | np.ndarray | None,
                         classes: Sequence[str] | None, ids: Sequence[Any] | None,
                         detection_cls: type, hypothesis_cls: type) -> Any:
    """Fill a default-constructed Detection3DArray (e.g. rclpy) in place and return it.

    ``detection_cls`` / ``hypothesis_cls`` are the Detection3D / ObjectHypothesisWithPose classes.
    """
    b, sc, cl, idl = _norm_inputs(boxes, scores, classes, ids)
    sec, nsec = ns_to_stamp(stamp_ns)
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    msg.header.frame_id = frame_id
    q = yaw_to_quat(b[:, 6]) if len(b) else np.zeros((0, 4))
    dets = []
    for i in range(len(b)):
        d = detection_cls()
        d.header.stamp.sec, d.header.stamp.nanosec, d.header.frame_id = sec, nsec, frame_id
        c = d.bbox.center
        c.position.x, c.position.y, c.position.z = map(float, b[i, :3])
        c.orientation.x, c.orientation.y, c.orientation.z, c.orientation.w = map(float, q[i])
        d.bbox.size.x, d.bbox.size.y, d.bbox.size.z = map(float, b[i, 3:6])
        h = hypothesis_cls()
        h.hypothesis.class_id, h.hypothesis.score = cl[i], float(sc[i])
        h.pose.pose = d.bbox.center
        d.results = [h]
        d.id = idl[i]
        dets.append(d)
    msg.detections = dets
    return msg
