"""v2x-ahd-bag-repair BAG: rebuild summary, footer and metadata.yaml of a truncated mcap bag.

The work is done by :mod:`v2x_ahd_ros.bag.repair` (no ROS needed); this is the console entry.
"""

from __future__ import annotations

import sys

from v2x_ahd_ros.bag.repair import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
