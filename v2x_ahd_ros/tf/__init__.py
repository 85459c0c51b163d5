"""Transforms from a tf tree without rclpy: :class:`TfBuffer` (see ``buffer.py``)."""

from v2x_ahd_ros.tf.buffer import (
    ConnectivityError,
    ExtrapolationError,
    FrameUnknownError,
    TfBuffer,
    TfDataError,
    TfError,
    slerp,
)

__all__ = ["ConnectivityError", "ExtrapolationError", "FrameUnknownError", "TfBuffer",
           "TfDataError", "TfError", "slerp"]
