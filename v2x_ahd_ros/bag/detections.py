"""Alias of convert.detections, kept only for nodes/encoder_node.py and nodes/fusion_node.py."""

import sys

from v2x_ahd_ros.convert import detections as _impl

sys.modules[__name__] = _impl
