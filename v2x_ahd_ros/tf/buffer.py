"""A small tf2-style transform buffer: plain Python, no rclpy (no tf2_ros wheel exists).

Frames form a forest: every child frame has one parent, set by the transforms it receives
(``TransformStamped``: ``header.frame_id`` = parent, ``child_frame_id`` = child, the transform
maps child points into the parent, ``T_parent_child``). Two kinds of edges, as in tf2:

* dynamic (``/tf``, volatile): a time series per edge, kept for ``cache_time_s`` behind the
  newest stamp of that edge; a lookup between two stamps interpolates (translation linearly,
  rotation by slerp); outside the stored span it is an :class:`ExtrapolationError`, unless the
  stamp is within ``max_extrapolation_s`` of the nearest end (that end's value is then held);
* static (``/tf_static``, transient local): one value, valid at every stamp, never expires.

:meth:`TfBuffer.lookup` composes the chain through the tree (``map -> odom -> base_link ->
lidar``): up from both frames to their common ancestor, each edge at the requested stamp.
``stamp_ns=None`` asks for the latest time at which every dynamic edge of the chain has data
(tf2's ``Time(0)``). With ``timeout_s > 0`` a lookup waits (on a condition variable, for another
thread filling the buffer) until it succeeds or the timeout passes, then raises the last error.

Errors name the problem: :class:`FrameUnknownError` (which frame; the known ones),
:class:`ConnectivityError` (the two trees' roots), :class:`ExtrapolationError` (which edge,
past or future, by how many seconds), :class:`TfDataError` (a transform refused on insertion:
empty or equal frames, non-finite values, a quaternion that is not unit, data older than the
cache). Each carries a short ``reason`` for diagnostics counters.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import NS_PER_S, stamp_to_ns
from v2x_ahd_ros.geometry import inv_se3, quat_to_rot

__all__ = ["ConnectivityError", "ExtrapolationError", "FrameUnknownError", "TfBuffer",
           "TfDataError", "TfError", "slerp"]

NS = NS_PER_S
# tf2 refuses quaternions whose squared norm is further than this from 1 (TF_DENORMALIZED_...).
QUAT_NORM_TOLERANCE = 1e-2


class TfError(Exception):
    """Base of every tf error; ``reason`` is a short counter key."""

    reason = "tf_error"


class FrameUnknownError(TfError):
    reason = "tf_frame_unknown"


class ConnectivityError(TfError):
    reason = "tf_no_connection"


class ExtrapolationError(TfError):
    """A stamp outside an edge's stored span; ``direction`` 'past'/'future', ``by_s`` > 0."""

    reason = "tf_extrapolation"

    def __init__(self, message: str, direction: str, by_s: float) -> None:
        super().__init__(message)
        self.direction, self.by_s = direction, by_s


class TfDataError(TfError, ValueError):
    """A transform refused by :meth:`TfBuffer.set_transform` (the buffer is unchanged)."""

    reason = "tf_bad_transform"

    def __init__(self, message: str, reason: str = "tf_bad_transform") -> None:
        super().__init__(message)
        self.reason = reason


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions xyzw (shortest arc), unit result."""
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    d = float(q0 @ q1)
    if d < 0.0:              # q and -q are one rotation: take the short way round
        q1, d = -q1, -d
    if d > 0.9995:           # nearly equal: sin(theta) ~ 0, normalized lerp is exact enough
        q = q0 + alpha * (q1 - q0)
    else:
        theta = np.arccos(min(d, 1.0))
        s = np.sin(theta)
        q = (np.sin((1.0 - alpha) * theta) / s) * q0 + (np.sin(alpha * theta) / s) * q1
    return q / np.linalg.norm(q)


def _matrix(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(q)
    T[:3, 3] = t
    return T


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)   # sorted; static: one entry, stamp unused
    values: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)   # (t, q)
    authority: str = ""


def _fmt_s(ns: int) -> str:
    return f"{ns / NS:.3f} s"


class TfBuffer:
    """See the module docstring. Thread-safe (one lock); lookups may wait for data."""

    def __init__(self, cache_time_s: float = 10.0, max_extrapolation_s: float = 0.0) -> None:
        if cache_time_s <= 0:
            raise ValueError(f"cache_time_s must be > 0, got {cache_time_s}")
        if max_extrapolation_s < 0:
            raise ValueError(f"max_extrapolation_s must be >= 0, got {max_extrapolation_s}")
        self.cache_ns = int(round(cache_time_s * NS))
        self.max_extrapolation_ns = int(round(max_extrapolation_s * NS))
        self._edges: dict[str, _Edge] = {}                  # child -> edge to its parent
        self._cond = threading.Condition()

    # -- insertion ------------------------------------------------------------------------------
    def set_transform(self, parent: str, child: str, stamp_ns: int, translation: Any,
                      quat_xyzw: Any, *, static: bool = False, authority: str = "") -> None:
        """Store ``T_parent_child`` at ``stamp_ns``; raises :class:`TfDataError` if refused."""
        parent, child = self._clean(parent, "parent"), self._clean(child, "child")
        if parent == child:
            raise TfDataError(f"transform from '{parent}' to itself", "tf_self_transform")
        t = np.asarray(translation, np.float64).reshape(-1)
        q = np.asarray(quat_xyzw, np.float64).reshape(-1)
        what = f"'{parent}' -> '{child}' at {stamp_ns} ns"
        if t.shape != (3,) or q.shape != (4,):
            raise TfDataError(f"{what}: translation {t.shape} / quaternion {q.shape}, need 3 / 4")
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise TfDataError(f"{what}: non-finite translation or rotation", "tf_nonfinite")
        n2 = float(q @ q)
        if abs(n2 - 1.0) > QUAT_NORM_TOLERANCE:
            raise TfDataError(f"{what}: quaternion of norm {np.sqrt(n2):.4f} is not unit",
                              "tf_denormalized")
        q = q / np.sqrt(n2)
        with self._cond:
            edge = self._edges.get(child)
            if edge is not None and (edge.static != static or edge.parent != parent):
                # A frame has one parent; a re-parented or re-typed frame starts a new history.
                edge = None
            if edge is None:
                edge = _Edge(parent=parent, static=static, authority=authority)
                self._edges[child] = edge
            if static:
                edge.stamps, edge.values = [int(stamp_ns)], [(t, q)]
            else:
                self._insert(edge, int(stamp_ns), t, q, what)
            edge.authority = authority or edge.authority
            self._cond.notify_all()

    def _insert(self, edge: _Edge, stamp: int, t: np.ndarray, q: np.ndarray, what: str) -> None:
        if edge.stamps and stamp < edge.stamps[-1] - self.cache_ns:
            raise TfDataError(f"{what}: {_fmt_s(edge.stamps[-1] - stamp)} older than the newest "
                              f"data of this edge ({edge.stamps[-1]} ns), beyond the "
                              f"{_fmt_s(self.cache_ns)} cache", "tf_old_data")
        i = bisect.bisect_left(edge.stamps, stamp)
        if i < len(edge.stamps) and edge.stamps[i] == stamp:
            edge.values[i] = (t, q)                 # a repeated stamp: the newest value wins
        else:
            edge.stamps.insert(i, stamp)
            edge.values.insert(i, (t, q))
        cut = bisect.bisect_left(edge.stamps, edge.stamps[-1] - self.cache_ns)
        if cut:
            del edge.stamps[:cut], edge.values[:cut]

    def set_transform_matrix(self, parent: str, child: str, stamp_ns: int, T: np.ndarray, *,
                             static: bool = False, authority: str = "") -> None:
        """As :meth:`set_transform`, from a 4x4 rigid transform ``T_parent_child``."""
        from v2x_ahd_ros.geometry import is_rigid_transform, se3_to_tq

        if not is_rigid_transform(T):
            raise TfDataError(f"'{parent}' -> '{child}' at {stamp_ns} ns: not a finite rigid "
                              "transform")
        t, q = se3_to_tq(T)
        self.set_transform(parent, child, stamp_ns, t, q, static=static, authority=authority)

    def set_transform_stamped(self, ts: Any, *, static: bool = False,
                              authority: str = "") -> None:
        """A ``geometry_msgs/TransformStamped``-like object (rclpy, rosbags or duck-typed)."""
        try:
            st = ts.header.stamp
            stamp = stamp_to_ns(st)
            tr, rot = ts.transform.translation, ts.transform.rotation
            t = (tr.x, tr.y, tr.z)
            q = (rot.x, rot.y, rot.z, rot.w)
            parent, child = ts.header.frame_id, ts.child_frame_id
        except AttributeError as exc:
            raise TfDataError(f"not a TransformStamped: {exc}", "tf_malformed") from exc
        self.set_transform(parent, child, stamp, t, q, static=static, authority=authority)

    def add_tf_message(self, msg: Any, *, static: bool = False,
                       authority: str = "") -> list[TfDataError]:
        """Every transform of a ``tf2_msgs/TFMessage``-like object; returns the refused ones'
        errors (the good transforms of the message are stored regardless)."""
        errors = []
        for ts in getattr(msg, "transforms", ()):
            try:
                self.set_transform_stamped(ts, static=static, authority=authority)
            except TfDataError as exc:
                errors.append(exc)
        return errors

    @staticmethod
    def _clean(frame: Any, role: str) -> str:
        if not isinstance(frame, str) or not frame.strip("/"):
            raise TfDataError(f"empty {role} frame id", "tf_empty_frame")
        # tf2 strips a leading '/' (ROS 1 style names) and so do we, so 'map' == '/map'.
        return frame.lstrip("/")

    # -- queries --------------------------------------------------------------------------------
    def frames(self) -> list[str]:
        """Every frame the buffer knows (as child or as parent), sorted."""
        with self._cond:
            names = set(self._edges) | {e.parent for e in self._edges.values()}
        return sorted(names)

    def parent_of(self, frame: str) -> str | None:
        with self._cond:
            e = self._edges.get(frame.lstrip("/"))
            return e.parent if e else None

    def is_static(self, child: str) -> bool:
        with self._cond:
            e = self._edges.get(child.lstrip("/"))
            return bool(e and e.static)

    def can_transform(self, target: str, source: str, stamp_ns: int | None = None) -> bool:
        try:
            self.lookup(target, source, stamp_ns)
        except TfError:
            return False
        return True

    def lookup(self, target: str, source: str, stamp_ns: int | None = None, *,
               timeout_s: float = 0.0) -> np.ndarray:
        """``T_target_source`` (4x4 float64: maps ``source`` points into ``target``) at
        ``stamp_ns`` (None: the chain's latest common time). Raises a :class:`TfError`."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while True:
                try:
                    return self._lookup(target.lstrip("/"), source.lstrip("/"), stamp_ns)
                except TfError as exc:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        if timeout_s > 0:
                            exc.args = (f"{exc.args[0]} (after waiting {timeout_s:.3f} s)",)
                        raise
                    self._cond.wait(left)

    def _chain(self, frame: str) -> list[str]:
        """[frame, parent, ..., root]; a loop in the parents is an error."""
        out = [frame]
        seen = {frame}
        while frame in self._edges:
            frame = self._edges[frame].parent
            if frame in seen:
                raise ConnectivityError(f"the parents of '{out[0]}' form a loop: "
                                        + " -> ".join([*out, frame]))
            out.append(frame)
            seen.add(frame)
        return out

    def _known(self, frame: str) -> bool:
        return frame in self._edges or any(e.parent == frame for e in self._edges.values())

    def _lookup(self, target: str, source: str, stamp: int | None) -> np.ndarray:
        for f in (target, source):
            if not f:
                raise FrameUnknownError("empty frame id in lookup")
            if not self._known(f):
                known = sorted(set(self._edges) | {e.parent for e in self._edges.values()})
                raise FrameUnknownError(f"frame '{f}' does not exist (known frames: "
                                        f"{', '.join(known) or 'none'})")
        if target == source:
            return np.eye(4)
        up_s, up_t = self._chain(source), self._chain(target)
        if up_s[-1] != up_t[-1]:
            raise ConnectivityError(f"'{target}' and '{source}' are not connected: they lie in "
                                    f"two trees with roots '{up_t[-1]}' and '{up_s[-1]}'")
        in_t = set(up_t)
        anc = next(f for f in up_s if f in in_t)
        path_s = up_s[:up_s.index(anc)]                   # frames below the common ancestor
        path_t = up_t[:up_t.index(anc)]
        if stamp is None:
            stamp = self._latest_common(path_s + path_t)
        what = f"looking up '{source}' in '{target}' at {stamp} ns"
        T_anc_s = self._compose(path_s, stamp, what)
        T_anc_t = self._compose(path_t, stamp, what)
        return inv_se3(T_anc_t) @ T_anc_s

    def _latest_common(self, children: Iterable[str]) -> int:
        dyn = [self._edges[c].stamps[-1] for c in children if not self._edges[c].static]
        return min(dyn) if dyn else 0

    def _compose(self, path: list[str], stamp: int, what: str) -> np.ndarray:
        T = np.eye(4)
        for child in path:                     # bottom up: T_anc_src = E(k) @ ... @ E(src)
            T = self._edge_at(child, stamp, what) @ T
        return T

    def _edge_at(self, child: str, stamp: int, what: str) -> np.ndarray:
        e = self._edges[child]
        if e.static:
            return _matrix(*e.values[0])
        st = e.stamps
        name = f"'{e.parent}' -> '{child}'"
        i = bisect.bisect_left(st, stamp)
        if i < len(st) and st[i] == stamp:
            return _matrix(*e.values[i])
        if i == 0 or i == len(st):
            end = 0 if i == 0 else len(st) - 1
            gap = abs(stamp - st[end])
            if gap <= self.max_extrapolation_ns:
                return _matrix(*e.values[end])     # held within the allowed extrapolation
            direction = "past" if i == 0 else "future"
            span = f"data from {st[0]} to {st[-1]} ns"
            raise ExtrapolationError(
                f"{what}: extrapolation {_fmt_s(gap)} into the {direction} on edge {name} "
                f"({span}; limit {_fmt_s(self.max_extrapolation_ns)})", direction, gap / NS)
        s0, s1 = st[i - 1], st[i]
        alpha = (stamp - s0) / (s1 - s0)
        (t0, q0), (t1, q1) = e.values[i - 1], e.values[i]
        return _matrix(t0 + alpha * (t1 - t0), slerp(q0, q1, alpha))

    def describe(self) -> str:
        """One line per edge: parent -> child, static or the stored span (for error logs)."""
        with self._cond:
            lines = []
            for child, e in sorted(self._edges.items()):
                span = "static" if e.static else f"{len(e.stamps)} stamps {e.stamps[0]}.." \
                                                 f"{e.stamps[-1]} ns"
                lines.append(f"{e.parent} -> {child}: {span}")
        return "\n".join(lines)
