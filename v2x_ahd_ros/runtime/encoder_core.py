"""Encoder core: one agent's cloud + pose -> what it shares (plain Python, no rclpy).

Per sweep, in order: stamp checks (future / out of order / repeated), point checks (non-finite
points removed, empty clouds dropped, clouds beyond ``max_points`` subsampled deterministically
to ``max_points`` -- every k-th point on an evenly spaced index grid, so the node keeps publishing
and the result is reproducible), pose matching by stamp (exact or nearest within a tolerance; a
cloud whose pose has not arrived yet waits up to ``pose_wait_s``), then the cooperation
strategy's agent side (``v2x_ahd_ros.strategy``, ``Strategy.share``), e.g. intermediate:
pillars + student encoder + compressor -> CooperativeFeature fields; late: the single-agent
detector -> boxes in its sensor frame; early: the (cleaned) cloud itself.

Every refusal is a :class:`~v2x_ahd_ros.runtime.diagnostics.Diagnostics` drop with a reason.
"""

from __future__ import annotations

import bisect
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import NS_PER_S
from v2x_ahd_ros.features import FeatureError, FeatureSpec
from v2x_ahd_ros.geometry import is_rigid_transform
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.strategy import AgentSweep, Strategy, get_strategy

__all__ = ["EncoderCore", "EncoderOutput", "EncoderParams", "PoseBuffer", "subsample"]

NS = NS_PER_S


@dataclass
class EncoderParams:
    agent_id: str
    agent_type: int = 0
    sensor_height: float = 1.8
    mode: str = "intermediate"
    frame_id: str = ""                  # default <agent>/lidar
    world_frame_id: str = "map"
    max_points: int = 300_000           # beyond: deterministic subsample (128 beams fit)
    min_points: int = 1
    pose_tolerance_s: float = 0.02      # |cloud stamp - pose stamp| accepted for a match
    pose_wait_s: float = 0.2            # how long a cloud waits for its pose
    future_tolerance_s: float = 0.5     # stamps further ahead of the clock are refused (<0: off)
    # Clouds waiting for a pose, at most. The wait is measured on the node clock, which may not
    # advance (use_sim_time without /clock): the cap keeps memory bounded even then.
    max_pending: int = 16
    # A stamp this far behind the last sweep is a clock jump (a bag looping, a restarted
    # simulator), not a late sweep: the state is reset and processing resumes (< 0: never).
    clock_jump_s: float = 1.0
    # A pose further than this from where the previous two predict (constant velocity; the
    # bound grows with 0.5 * 15 m/s^2 * dt^2 for sparse poses) is a jump (localization failure,
    # spoofing): the sweep of that stamp is not shared (``pose_jump``); later poses continue
    # from the new position (a re-localization is accepted after one sweep). < 0: no check.
    max_pose_jump_m: float = 2.0

    def __post_init__(self) -> None:
        get_strategy(self.mode)          # an unknown mode fails here, listing the valid ones
        if not self.frame_id:
            self.frame_id = f"{self.agent_id}/lidar"
        if self.max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {self.max_points}")


@dataclass
class EncoderOutput:
    stamp_ns: int
    T_map_sensor: np.ndarray
    mode: str
    feature: dict[str, Any] | None = None        # intermediate: CooperativeFeature fields
    own_feature: dict[str, Any] | None = None    # the whole map for its own ego (selective)
    boxes: np.ndarray | None = None              # late: (K, 7) sensor frame
    scores: np.ndarray | None = None
    points: np.ndarray | None = None             # early: (N, 4) sensor frame
    n_points: int = 0
    sequence: int = 0                            # the agent's message counter (signed)
    processing_ms: float = 0.0
    stages_ms: dict[str, float] = field(default_factory=dict)


def subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """Deterministic, order-preserving subsample to ``max_points`` (evenly spaced indices)."""
    n = points.shape[0]
    if n <= max_points:
        return points
    idx = np.linspace(0, n - 1, max_points).astype(np.int64)
    return points[idx]


class PoseBuffer:
    """The last ``size`` poses of one agent, sorted by stamp; nearest-stamp lookup."""

    def __init__(self, size: int = 64) -> None:
        self.size = size
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            self._poses[i] = T                    # a repeated stamp: the newest pose wins
        else:
            self._stamps.insert(i, stamp_ns)
            self._poses.insert(i, T)
        if len(self._stamps) > self.size:
            del self._stamps[0], self._poses[0]

    def match(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """The pose nearest to ``stamp_ns`` if within ``tolerance_ns``, else None."""
        if not self._stamps:
            return None
        i = bisect.bisect_left(self._stamps, stamp_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self._stamps)),
                   key=lambda j: abs(self._stamps[j] - stamp_ns))
        if abs(self._stamps[best] - stamp_ns) <= tolerance_ns:
            return self._poses[best]
        return None

    @property
    def latest_stamp(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def __len__(self) -> int:
        return len(self._stamps)


class EncoderCore:
    """See the module docstring. ``runner`` is a :class:`ModelRunner` (None only in early mode)."""

    def __init__(self, params: EncoderParams, runner: Any | None, diag: Diagnostics,
                 spec: FeatureSpec | None = None) -> None:
        self.p = params
        self.runner = runner
        self.diag = diag
        self.strategy: Strategy = get_strategy(params.mode)
        if self.strategy.agent_needs_model and runner is None:
            raise ValueError(f"mode '{params.mode}' needs a model (checkpoint)")
        if spec is None and runner is not None:
            spec = runner.feature_spec()
        self.spec = spec
        self.poses = PoseBuffer()
        # Starts at wall-clock microseconds: a restarted encoder continues above the numbers it
        # used before, so receivers' replay checks (sequence must rise) accept it at once.
        from v2x_ahd_ros.security.verify import initial_sequence

        self.sequence = initial_sequence()
        self._last_stamp: int | None = None
        self._pending: list[tuple[int, np.ndarray, int]] = []   # (stamp, points, arrival ns)
        self._jumped: deque[tuple[int, str]] = deque(maxlen=16)  # pose stamps that jumped
        self._kin: tuple[int, np.ndarray, np.ndarray | None] | None = None

    # -- inputs --------------------------------------------------------------------------------
    def on_pose(self, stamp_ns: int, T_map_sensor: np.ndarray, now_ns: int) -> list[EncoderOutput]:
        """Store a pose; process clouds that were waiting for it."""
        if not is_rigid_transform(T_map_sensor):
            self.diag.drop("bad_pose", f"{self.p.agent_id}: pose at stamp {stamp_ns} ns is not a "
                                       "finite rigid transform")
            return []
        if self._future(stamp_ns, now_ns):
            self.diag.drop("future_stamp", f"{self.p.agent_id}: pose stamp {stamp_ns} ns is "
                                           f"{(stamp_ns - now_ns) / 1e9:.3f} s in the future")
            return []
        last = self.poses.latest_stamp
        if last is not None and last - stamp_ns > self._jump_ns:
            self._reset(f"pose stamp {stamp_ns} ns is {(last - stamp_ns) / 1e9:.1f} s behind "
                        f"the last one")
            last = None
        self._check_jump(stamp_ns, np.asarray(T_map_sensor, np.float64)[:3, 3])
        self.poses.add(stamp_ns, np.asarray(T_map_sensor, np.float64))
        return self._drain(now_ns)

    def _check_jump(self, stamp_ns: int, pos: np.ndarray) -> None:
        kin = self._kin                        # (stamp, position, velocity or None)
        if kin is not None and stamp_ns <= kin[0]:
            return                             # an older or repeated pose: no kinematics
        if kin is None or stamp_ns - kin[0] > NS or self.p.max_pose_jump_m < 0:
            self._kin = (stamp_ns, pos, None)
            return
        dt = (stamp_ns - kin[0]) / NS
        if kin[2] is not None:
            dev = float(np.linalg.norm(pos - (kin[1] + kin[2] * dt)))
            bound = max(self.p.max_pose_jump_m, 7.5 * dt * dt)
            if dev > bound:
                self._jumped.append((stamp_ns, f"pose is {dev:.1f} m from where its motion "
                                               f"predicts (max {bound:.1f} m)"))
                self._kin = (stamp_ns, pos, kin[2])          # re-localize, keep the velocity
                return
        self._kin = (stamp_ns, pos, (pos - kin[1]) / dt)

    @property
    def _jump_ns(self) -> float:
        return self.p.clock_jump_s * NS if self.p.clock_jump_s >= 0 else float("inf")

    def _reset(self, why: str) -> None:
        """Forget stamps, poses and waiting clouds after a backwards clock jump (counted)."""
        self.diag.count("clock_jump_back")
        self.diag.log("clock_jump_back", f"{self.p.agent_id}: clock jumped back ({why}): "
                                         f"state reset, {len(self._pending)} waiting cloud(s) "
                                         "dropped")
        for stamp, _, _ in self._pending:
            self.diag.drop("clock_jump_back", f"{self.p.agent_id}: cloud at {stamp} ns "
                                              "dropped by the reset")
        self._pending = []
        self._last_stamp = None
        self._kin = None
        self._jumped.clear()
        self.poses = PoseBuffer(self.poses.size)

    @property
    def pending_count(self) -> int:
        """Clouds waiting for their pose (the soak's ledger counts them as queued)."""
        return len(self._pending)

    def on_cloud(self, points: np.ndarray, stamp_ns: int, now_ns: int,
                 frame_id: str | None = None, nonfinite_dropped: int = 0) -> list[EncoderOutput]:
        """A converted sweep ((N, 4) float32, sensor frame). Returns 0..n outputs."""
        where = f"{self.p.agent_id}: cloud at stamp {stamp_ns} ns"
        if frame_id is not None and frame_id != self.p.frame_id:
            self.diag.note("frame_id_mismatch", f"{where} has frame_id '{frame_id}', expected "
                                                f"'{self.p.frame_id}' (used anyway)")
        if self._future(stamp_ns, now_ns):
            self.diag.drop("future_stamp", f"{where} is {(stamp_ns - now_ns) / 1e9:.3f} s ahead "
                                           "of the node clock")
            return []
        if self._last_stamp is not None and self._last_stamp - stamp_ns > self._jump_ns:
            self._reset(f"cloud stamp {stamp_ns} ns is "
                        f"{(self._last_stamp - stamp_ns) / 1e9:.1f} s behind the last sweep")
        if self._last_stamp is not None and stamp_ns <= self._last_stamp:
            reason = "repeated_stamp" if stamp_ns == self._last_stamp else "out_of_order"
            self.diag.drop(reason, f"{where} is not newer than the last sweep "
                                   f"({self._last_stamp} ns)")
            return []
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < 4:
            self.diag.drop("malformed_cloud", f"{where}: points of shape {pts.shape}, need (N, 4)")
            return []
        # Extra columns (ring, time...) would otherwise reach the shared cloud of early mode.
        pts = pts[:, :4]
        finite = np.isfinite(pts[:, :3]).all(axis=1)
        n_bad = int((~finite).sum()) + int(nonfinite_dropped)
        if n_bad:
            pts = pts[finite]
            self.diag.note("nonfinite_points", f"{where}: removed {n_bad} non-finite points")
        bad_i = ~np.isfinite(pts[:, 3])
        if bad_i.any():
            pts = pts.copy()            # never write into the caller's array
            pts[bad_i, 3] = 0.0
            self.diag.note("nonfinite_intensity", f"{where}: {int(bad_i.sum())} non-finite "
                                                  "intensities set to 0")
        if pts.shape[0] < self.p.min_points:
            self.diag.drop("empty_cloud", f"{where} has {pts.shape[0]} usable points "
                                          f"(min {self.p.min_points})")
            return []
        if pts.shape[0] > self.p.max_points:
            self.diag.note("subsampled", f"{where} has {pts.shape[0]} points > max_points "
                                         f"{self.p.max_points}: subsampled deterministically")
            pts = subsample(pts, self.p.max_points)
        if any(c[0] == stamp_ns for c in self._pending):
            # Same rule as for a processed stamp, but the newer copy replaces the waiting one.
            self.diag.drop("repeated_stamp", f"{where} is already waiting for its pose (the "
                                             "newer copy replaces it)")
            self._pending = [c for c in self._pending if c[0] != stamp_ns]
        self._pending.append((stamp_ns, pts, now_ns))
        self._pending.sort(key=lambda c: c[0])
        while len(self._pending) > self.p.max_pending:
            old = self._pending.pop(0)[0]
            self.diag.drop("missing_pose", f"{self.p.agent_id}: cloud at stamp {old} ns dropped, "
                                           f"{self.p.max_pending} newer clouds wait for a pose")
        return self._drain(now_ns)

    def poll(self, now_ns: int) -> list[EncoderOutput]:
        """Expire clouds that waited longer than ``pose_wait_s`` for their pose."""
        return self._drain(now_ns)

    # -- internals -----------------------------------------------------------------------------
    def _future(self, stamp_ns: int, now_ns: int) -> bool:
        tol = self.p.future_tolerance_s
        return tol >= 0 and stamp_ns - now_ns > tol * NS

    def _drain(self, now_ns: int) -> list[EncoderOutput]:
        out: list[EncoderOutput] = []
        keep: list[tuple[int, np.ndarray, int]] = []
        tol = int(self.p.pose_tolerance_s * NS)
        for stamp, pts, arrived in self._pending:
            if self._last_stamp is not None and stamp <= self._last_stamp:
                self.diag.drop("out_of_order", f"{self.p.agent_id}: cloud at stamp {stamp} ns "
                                               "was overtaken by a newer sweep")
                continue
            T = self.poses.match(stamp, tol)
            if T is None:
                if now_ns - arrived > self.p.pose_wait_s * NS:
                    latest = self.poses.latest_stamp
                    self.diag.drop("missing_pose", f"{self.p.agent_id}: no pose within "
                                   f"{self.p.pose_tolerance_s * 1e3:.0f} ms of cloud stamp "
                                   f"{stamp} ns after {self.p.pose_wait_s:.2f} s (latest pose "
                                   f"stamp: {latest})")
                else:
                    keep.append((stamp, pts, arrived))
                continue
            jump = next((why for s, why in self._jumped if abs(s - stamp) <= tol), None)
            if jump is not None:
                self.diag.drop("pose_jump", f"{self.p.agent_id}: cloud at stamp {stamp} ns not "
                                            f"shared: {jump}")
                self._last_stamp = stamp
                continue
            res = self._process(stamp, pts, T)
            if res is not None:
                self._last_stamp = stamp
                out.append(res)
        self._pending = keep
        return out

    def _process(self, stamp_ns: int, pts: np.ndarray, T: np.ndarray) -> EncoderOutput | None:
        from v2x_ahd_ros.model.stages import Timings

        t0 = time.perf_counter()
        timings = Timings()
        sweep = AgentSweep(self.p.agent_id, self.p.agent_type, stamp_ns, pts, T,
                           self.p.sensor_height, self.p.frame_id, self.p.world_frame_id,
                           self.sequence)
        try:
            shared = self.strategy.share(self.runner, sweep, self.spec, timings)
        except FeatureError as exc:
            self.diag.drop(exc.reason, str(exc))
            return None
        for reason, n in timings.counts.items():     # post-processing drops (late mode)
            self.diag.count(reason, n)
        seq, self.sequence = self.sequence, self.sequence + 1
        res = EncoderOutput(stamp_ns=stamp_ns, T_map_sensor=T, mode=self.p.mode,
                            feature=shared.feature, own_feature=shared.own_feature,
                            boxes=shared.boxes, scores=shared.scores,
                            points=shared.points, n_points=int(pts.shape[0]), sequence=seq)
        res.processing_ms = (time.perf_counter() - t0) * 1e3
        res.stages_ms = dict(timings.ms)
        self.diag.time("processing_ms", res.processing_ms)
        self.diag.count("published")
        return res
