"""The one place that converts ROS time: ``builtin_interfaces/Time``/``Duration`` <-> int ns.

Messages are duck-typed (rclpy, rosbags, or a dict with ``sec``/``nanosec``), so this imports
no ROS. Integer nanoseconds throughout: float seconds lose nanoseconds past 2**53 ns (104 days).
"""

from __future__ import annotations

import struct
from typing import Any

__all__ = ["NS_PER_S", "cdr_header_stamp", "duration_to_ns", "ns_to_stamp", "seconds_to_ns",
           "set_duration", "set_stamp", "stamp_to_ns"]

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time``-like (object or dict with sec/nanosec) -> int nanoseconds."""
    if isinstance(stamp, dict):
        return int(stamp["sec"]) * NS_PER_S + int(stamp["nanosec"])
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


#: A Duration has the same two fields (sec may be negative).
duration_to_ns = stamp_to_ns


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    """int nanoseconds -> (sec, nanosec) with 0 <= nanosec < 1e9.

    Raises ValueError for a negative stamp (ROS Time is unsigned) or one past uint32 seconds.
    """
    ns = int(stamp_ns)
    if ns < 0:
        raise ValueError(f"negative stamp {ns} ns (ROS time is unsigned)")
    sec, nsec = divmod(ns, NS_PER_S)
    if sec >= 2**31:
        raise ValueError(f"stamp {ns} ns is past the int32 seconds of builtin_interfaces/Time")
    return int(sec), int(nsec)


def seconds_to_ns(seconds: float) -> int:
    """Seconds (float) -> int ns, rounded (int(0.3 * 1e9) would give 299999999)."""
    return int(round(float(seconds) * NS_PER_S))


def set_stamp(stamp: Any, stamp_ns: int) -> Any:
    """Write ``stamp_ns`` into a Time-like object in place (e.g. ``msg.header.stamp``)."""
    stamp.sec, stamp.nanosec = ns_to_stamp(stamp_ns)
    return stamp


def set_duration(duration: Any, seconds: float) -> Any:
    """Write a Duration in place from seconds (rounded to the nanosecond; may be negative)."""
    duration.sec, duration.nanosec = divmod(seconds_to_ns(seconds), NS_PER_S)
    return duration


def cdr_header_stamp(data: bytes | memoryview) -> int:
    """Stamp of the std_msgs/Header that starts a serialized message, read from the CDR bytes
    (no deserialization: bags are grouped and matched by it cheaply). Raises ValueError."""
    if len(data) < 12:
        raise ValueError(f"{len(data)} bytes is too short for a header")
    # Encapsulation id: 0x0000 = CDR BE, 0x0001 = CDR LE (what rosbags decodes). Anything else
    # (XCDR2, parameter lists, garbage) would give a bogus stamp and a frame of its own.
    if data[0] != 0 or data[1] not in (0, 1):
        raise ValueError(f"unsupported CDR encapsulation 0x{data[0]:02x}{data[1]:02x}")
    sec, nsec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
    return sec * NS_PER_S + nsec
