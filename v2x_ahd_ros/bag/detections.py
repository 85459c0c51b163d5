"""Shim: this module moved to :mod:`v2x_ahd_ros.convert.detections` (the one ROS boundary).

The old import path is an alias of the new module (same object, private names included), kept
while code written against it is migrated; import from ``v2x_ahd_ros.convert.detections``.
"""

import sys

from v2x_ahd_ros.convert import detections as _impl

sys.modules[__name__] = _impl
