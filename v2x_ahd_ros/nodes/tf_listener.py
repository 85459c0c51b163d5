"""ROS side of :class:`v2x_ahd_ros.tf.TfBuffer`: the ``/tf`` and ``/tf_static`` subscriptions.

As tf2_ros's ``TransformListener``: ``/tf`` reliable + volatile, keep last ``depth``;
``/tf_static`` reliable + **transient local** (a late joiner still gets every static transform
published before it started; the static publisher must offer transient local too, as
``StaticTransformBroadcaster`` does). Each refused transform is handed to ``on_error`` (the node
counts it under the error's reason) and the message's good transforms are stored regardless.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from v2x_ahd_ros.tf import TfBuffer, TfDataError

__all__ = ["TfListener", "static_qos", "tf_qos"]


def tf_qos(depth: int = 100) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def static_qos(depth: int = 100) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class TfListener:
    """Fills ``buffer`` from ``tf_topic`` / ``static_topic``; ``on_update()`` after each message."""

    def __init__(self, node: Node, buffer: TfBuffer, *, tf_topic: str = "/tf",
                 static_topic: str = "/tf_static", depth: int = 100,
                 on_update: Callable[[], None] | None = None,
                 on_error: Callable[[TfDataError], None] | None = None) -> None:
        from tf2_msgs.msg import TFMessage

        self.node, self.buffer = node, buffer
        self._on_update, self._on_error = on_update, on_error
        self.received = {"tf": 0, "tf_static": 0}
        self.subs = [
            node.create_subscription(TFMessage, tf_topic, lambda m: self._on(m, False),
                                     tf_qos(depth)),
            node.create_subscription(TFMessage, static_topic, lambda m: self._on(m, True),
                                     static_qos(depth)),
        ]

    def _on(self, msg: Any, static: bool) -> None:
        self.received["tf_static" if static else "tf"] += 1
        for err in self.buffer.add_tf_message(msg, static=static):
            if self._on_error is not None:
                self._on_error(err)
        if self._on_update is not None:
            self._on_update()

    def destroy(self) -> None:
        for s in self.subs:
            self.node.destroy_subscription(s)
        self.subs = []
