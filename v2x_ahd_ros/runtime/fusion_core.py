"""Ego fusion core: gather what the agents shared for each ego sweep, then fuse and detect.

Plain Python (no rclpy). One ``Contribution`` per (agent, sweep): a decoded feature
(intermediate, none), boxes in the agent's sensor frame (late) or its cloud (early), always with
the agent's pose ``T_map_sensor``. What a fired frame computes is the cooperation strategy's ego
side (``Strategy.combine``, ``v2x_ahd_ros.strategy``). Gathering rules (every refusal is a
counted, throttled drop):

* the ego's own contribution opens a frame; the frame fires ``wait_s`` after it arrived (from
  :meth:`FusionCore.poll`, driven by a timer) or as soon as every expected agent has delivered;
* an agent's contribution is used for the frame when ``|stamp - ego stamp| <= max_age_s``
  (nearest stamp wins); older ones are dropped as ``stale``;
* agents farther than ``comm_range`` (planar distance of the sensor poses) are ``out_of_range``;
  beyond ``max_agents`` the farthest are dropped (``over_max_agents``);
* a second contribution of the same agent for the same stamp is a ``duplicate_agent`` (the first
  is kept); an agent not in the configured list is ``unknown_agent``; a contribution whose
  ``agent_id`` disagrees with the topic it came on is ``agent_mismatch``;
* with an ego-only strategy (``none``) every other agent's contribution is ``ego_only`` and a
  frame fires as soon as the ego's own contribution arrives;
* ego stamps that do not advance are ``out_of_order``; stamps ahead of the clock ``future_stamp``;
  an ego stamp ahead of the clock but inside the tolerance is fused, yet never becomes the
  reference of the ordering or of ``stale`` (so it cannot make the next real sweeps look old);
* with a trust gate (``security.gate.TrustGate``), nothing is believed before it passed the gate:
  features are verified (signature, allowlist, replay, pose) before decoding and checked against
  the value envelopes after; late/early payloads need a verified attestation whose signed pose
  replaces ``/<agent>/shared_pose`` and whose digest must match the payload; without an agents
  list the allowlist's agents are the expected ones;
* an agent holding more than ``buffer_per_agent`` unused contributions loses its oldest one
  (``buffer_overflow``), so an agent running ahead of a silent ego cannot grow the buffer.

Order of the fused agents: ego first, then the others by planar distance (ties by name), the
order of ``data/view.py``'s samples, so live and offline results agree (early fusion's pillars
keep the first points of a cell, so order matters there).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import NS_PER_S
from v2x_ahd_ros.features import FeatureError, FeatureSpec, decode_feature, fields_from_msg
from v2x_ahd_ros.geometry import inv_se3, is_rigid_transform, pose_to_matrix
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.strategy import Contribution, Strategy, get_strategy

__all__ = ["Contribution", "FusionCore", "FusionOutput", "FusionParams", "PosePairer"]

NS = NS_PER_S


@dataclass
class FusionParams:
    ego_id: str
    mode: str = "intermediate"
    agents: tuple[str, ...] = ()        # expected agents (incl. or excl. the ego); () = accept any
    wait_s: float = 0.05
    max_age_s: float = 0.15
    comm_range: float = 70.0
    max_agents: int = 5
    future_tolerance_s: float = 0.5     # < 0: no check
    ego_sensor_height: float = 1.8      # early mode (the ego's cloud carries no height)
    frame_id: str = ""                  # default <ego>/lidar
    # Unused contributions kept per agent (oldest dropped). It bounds how far the ego may lag
    # behind an agent and still fuse it: 32 = 3.2 s at 10 Hz. With 8, an ego encoder catching up
    # on queued sweeps after a CPU hiccup (another process starting) lost the contributions it
    # needed next, and a restarted agent was fused again only 4-6 frames after its return.
    buffer_per_agent: int = 32
    clock_jump_s: float = 1.0           # an ego stamp this far back is a clock jump: reset (<0 off)
    # False: a frame is fused as soon as it is due (offline use, tests). True (the node, whose
    # worker thread calls flush() whenever its input queue is empty): due frames wait for
    # flush(), which fuses them one at a time, oldest first, and drops those more than
    # max_lag_s older than the newest due one (`behind`): a node that falls behind its input
    # for longer than that fuses recent sweeps, not a growing backlog.
    deferred: bool = False
    max_lag_s: float = 1.0

    def __post_init__(self) -> None:
        get_strategy(self.mode)          # an unknown mode fails here, listing the valid ones
        if not self.frame_id:
            self.frame_id = f"{self.ego_id}/lidar"
        self.agents = tuple(self.agents)


@dataclass
class FusionOutput:
    stamp_ns: int
    frame_id: str
    boxes: np.ndarray
    scores: np.ndarray
    agents: list[str]
    bytes_received: int
    compute_ms: float
    stages_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class _Frame:
    ego: Contribution
    deadline_ns: int
    ahead: bool = False          # the ego stamp was ahead of the clock when it arrived
    # What it fuses, chosen when the frame became due (what arrives later is not its input).
    group: list[Contribution] = field(default_factory=list)


class PosePairer:
    """Pairs payloads with poses published separately (late/early modes) by exact stamp."""

    def __init__(self, diag: Diagnostics, wait_s: float = 0.5, size: int = 16,
                 missing: tuple[str, str] = ("missing_pose", "shared pose")) -> None:
        self.diag, self.wait_ns, self.size = diag, int(wait_s * NS), size
        # (reason, what) of a payload whose pose never came; with signatures required the pose
        # comes from the signed attestation: ("unsigned", "verified attestation").
        self.missing_reason, self.missing_what = missing
        self._poses: dict[str, dict[int, np.ndarray]] = {}
        self._items: dict[str, dict[int, tuple[Any, int, int]]] = {}

    def add_pose(self, agent: str, stamp_ns: int, T: np.ndarray, now_ns: int
                 ) -> list[tuple[str, int, Any, int, np.ndarray]]:
        """Store a shared pose; returns the (agent, stamp, payload, nbytes, T) now paired."""
        if not is_rigid_transform(T):
            self.diag.drop("bad_pose", f"{agent}: shared pose at {stamp_ns} ns is not a finite "
                                       "rigid transform")
            return []
        poses = self._poses.setdefault(agent, {})
        poses[stamp_ns] = np.asarray(T, np.float64)
        while len(poses) > self.size:
            del poses[min(poses)]
        return self._match(agent, now_ns)

    def add_item(self, agent: str, stamp_ns: int, payload: Any, nbytes: int, now_ns: int
                 ) -> list[tuple[str, int, Any, int, np.ndarray]]:
        """Store a payload until its pose arrives; returns what is now paired."""
        items = self._items.setdefault(agent, {})
        if stamp_ns in items:
            self.diag.drop("duplicate_agent", f"agent '{agent}' sent two payloads for stamp "
                                              f"{stamp_ns} ns (kept the first)")
            return []
        items[stamp_ns] = (payload, nbytes, now_ns)
        # The wait runs on the node clock, which may stand still (use_sim_time, no /clock):
        # cap the payloads held so memory stays bounded regardless.
        while len(items) > self.size:
            old = min(items)
            del items[old]
            self.diag.drop("missing_pose", f"agent '{agent}': payload at {old} ns dropped, "
                                           f"{self.size} newer ones wait for their shared pose")
        return self._match(agent, now_ns)

    def _match(self, agent: str, now_ns: int) -> list[tuple[str, int, Any, int, np.ndarray]]:
        poses, items = self._poses.get(agent, {}), self._items.get(agent, {})
        out = []
        for stamp in sorted(items):
            payload, nbytes, arrived = items[stamp]
            if stamp in poses:
                out.append((agent, stamp, payload, nbytes, poses.pop(stamp)))
                del items[stamp]
            elif now_ns - arrived > self.wait_ns:
                self.diag.drop(self.missing_reason, f"agent '{agent}': no {self.missing_what} "
                                                    f"for stamp {stamp} ns within "
                                                    f"{self.wait_ns / 1e9:.2f} s")
                del items[stamp]
        return out

    def poll(self, now_ns: int) -> list[tuple[str, int, Any, int, np.ndarray]]:
        """Expire payloads that waited longer than the pose wait."""
        out = []
        for agent in list(self._items):
            out += self._match(agent, now_ns)
        return out


class FusionCore:
    """See the module docstring. ``runner``: ModelRunner (None allowed when the strategy runs
    no model on the ego, i.e. late: then ``cfg`` gives the head thresholds and grid)."""

    def __init__(self, params: FusionParams, runner: Any | None, diag: Diagnostics,
                 spec: FeatureSpec | None = None, cfg: Any | None = None,
                 gate: Any | None = None) -> None:
        self.p, self.runner, self.diag, self.gate = params, runner, diag, gate
        if gate is not None and not params.agents and gate.known_agents:
            params.agents = tuple(gate.known_agents)     # the allowlist is the agents list
        self.strategy: Strategy = get_strategy(params.mode)
        if self.strategy.ego_needs_model and runner is None:
            raise ValueError(f"mode '{params.mode}' needs a model (checkpoint)")
        if spec is None and runner is not None:
            spec = runner.feature_spec()
        self.spec = spec
        self.cfg = cfg if cfg is not None else (runner.cfg if runner is not None else None)
        if self.cfg is None:
            raise ValueError(f"mode '{params.mode}' needs the model config (head thresholds, "
                             "grid)")
        self._buf: dict[str, dict[int, Contribution]] = {}
        self._frames: list[_Frame] = []
        self._ready: list[_Frame] = []              # due, waiting for flush() (deferred)
        self._last_ego_stamp: int | None = None
        self._order_ref: int | None = None          # newest ego stamp not ahead of the clock
        self._used: dict[str, deque[int]] = {}      # stamps already fused, per agent
        secure = gate is not None and gate.signatures_required
        self.pairer = PosePairer(diag, missing=("unsigned", "verified attestation") if secure
                                 else ("missing_pose", "shared pose"))

    # -- inputs --------------------------------------------------------------------------------
    def on_feature_msg(self, msg: Any, now_ns: int, topic_agent: str | None = None,
                       nbytes: int | None = None) -> list[FusionOutput]:
        """A received CooperativeFeature message: through the trust gate, then decoded."""
        if self.gate is not None and not self.gate.feature_msg(msg, now_ns, topic_agent):
            return []
        try:
            fields = fields_from_msg(msg)
        except FeatureError as exc:
            self.diag.drop(exc.reason, f"agent '{topic_agent}': {exc}")
            return []
        return self.on_feature(fields, now_ns, topic_agent, nbytes)

    def on_feature(self, fields: dict[str, Any], now_ns: int, topic_agent: str | None = None,
                   nbytes: int | None = None) -> list[FusionOutput]:
        """A CooperativeFeature's fields (intermediate mode); ``nbytes``: serialized size."""
        try:
            f = decode_feature(fields, self.spec)
        except FeatureError as exc:
            self.diag.drop(exc.reason, f"{exc} (topic agent: {topic_agent})")
            return []
        if not self._check_agent(f.agent_id, topic_agent, f.stamp_ns):
            return []
        if self.gate is not None and not self.gate.feature_tensor(f.agent_id, f.stamp_ns,
                                                                  f.tensor):
            return []
        c = Contribution(f.agent_id, f.stamp_ns, f.T_map_sensor, f.tensor,
                         f.nbytes if nbytes is None else int(nbytes), f.sensor_height, now_ns,
                         int(f.agent_type))
        return self.add(c, now_ns)

    def on_detections(self, agent: str, stamp_ns: int, boxes: np.ndarray, scores: np.ndarray,
                      nbytes: int, now_ns: int, frame_id: str = "") -> list[FusionOutput]:
        """An agent's detections_local (late mode); paired with its shared pose by stamp."""
        b = np.asarray(boxes, np.float64).reshape(-1, 7)
        s = np.asarray(scores, np.float64).reshape(-1)
        if not (np.isfinite(b).all() and np.isfinite(s).all()) or len(s) != len(b):
            self.diag.drop("malformed_detections", f"agent '{agent}' detections at {stamp_ns} ns "
                                                   "are non-finite or inconsistent")
            return []
        if not self._check_agent(agent, agent, stamp_ns, frame_id):
            return []
        return self._paired(self.pairer.add_item(agent, stamp_ns, (b, s), nbytes, now_ns), now_ns)

    def on_points(self, agent: str, stamp_ns: int, points: np.ndarray, nbytes: int,
                  now_ns: int, frame_id: str = "") -> list[FusionOutput]:
        """An agent's shared cloud (early mode, sensor frame); paired with its shared pose."""
        if not self._check_agent(agent, agent, stamp_ns, frame_id):
            return []
        pts = np.asarray(points, np.float32)
        if pts.ndim != 2 or pts.shape[1] < 4:
            self.diag.drop("malformed_cloud", f"agent '{agent}' shared cloud at {stamp_ns} ns has "
                                              f"shape {pts.shape}, need (N, 4)")
            return []
        pts = pts[:, :4]
        pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
        if len(pts) == 0:
            self.diag.drop("empty_cloud", f"agent '{agent}' shared an empty cloud at {stamp_ns} ns")
            return []
        return self._paired(self.pairer.add_item(agent, stamp_ns, pts, nbytes, now_ns), now_ns)

    def on_shared_pose(self, agent: str, stamp_ns: int, T: np.ndarray, now_ns: int
                       ) -> list[FusionOutput]:
        """An agent's shared pose (late/early modes); pairs it with the payload of its stamp.
        Ignored when signatures are required: the signed attestation carries the pose."""
        if self.gate is not None and self.gate.signatures_required:
            self.diag.count("shared_pose_ignored")
            return []
        if not self._check_agent(agent, agent, stamp_ns):
            return []
        return self._paired(self.pairer.add_pose(agent, stamp_ns, T, now_ns), now_ns)

    def on_attestation(self, msg: Any, now_ns: int, topic_agent: str | None = None
                       ) -> list[FusionOutput]:
        """A late/early payload's signed attestation (``/<agent>/shared_auth``): its pose pairs
        with the payload of its stamp once the signature verified."""
        if self.gate is None:
            return []
        got = self.gate.attestation(msg, self.strategy.payload.kind, now_ns, topic_agent)
        if got is None:
            return []
        agent, stamp = got
        if not self._check_agent(agent, topic_agent, stamp):
            return []
        try:
            T = pose_to_matrix(msg.sensor_pose)
        except ValueError as exc:
            self.diag.drop("bad_pose", f"attestation of '{agent}' at {stamp} ns: {exc}")
            return []
        return self._paired(self.pairer.add_pose(agent, stamp, T, now_ns), now_ns)

    def add(self, c: Contribution, now_ns: int) -> list[FusionOutput]:
        """A validated contribution of any mode; may fire frames."""
        tol = self.p.future_tolerance_s
        if tol >= 0 and c.stamp_ns - now_ns > tol * NS:
            ahead = (c.stamp_ns - now_ns) / 1e9
            self.diag.drop("future_stamp", f"agent '{c.agent_id}' stamp {c.stamp_ns} ns is "
                                           f"{ahead:.3f} s ahead of the clock")
            return []
        if c.agent_id == self.p.ego_id:
            return self._add_ego(c, now_ns)
        if self.strategy.ego_only:
            self.diag.drop("ego_only", f"agent '{c.agent_id}' (stamp {c.stamp_ns} ns): mode "
                                       f"'{self.p.mode}' fuses the ego alone")
            return []
        buf = self._buf.setdefault(c.agent_id, {})
        if c.stamp_ns in buf or c.stamp_ns in self._used.get(c.agent_id, ()):
            self.diag.drop("duplicate_agent", f"agent '{c.agent_id}' sent twice for stamp "
                                              f"{c.stamp_ns} ns (kept the first)")
            return []
        if (self._last_ego_stamp is not None
                and c.stamp_ns < self._last_ego_stamp - self.p.max_age_s * NS):
            self.diag.drop("stale", f"agent '{c.agent_id}' stamp {c.stamp_ns} ns is older than "
                                    f"the last ego sweep ({self._last_ego_stamp} ns) by more than "
                                    f"max_age {self.p.max_age_s:.3f} s")
            return []
        buf[c.stamp_ns] = c
        while len(buf) > self.p.buffer_per_agent:
            old = min(buf)
            del buf[old]
            self.diag.drop("buffer_overflow", f"agent '{c.agent_id}': {len(buf) + 1} contributions "
                                              f"waiting for an ego sweep (max "
                                              f"{self.p.buffer_per_agent}); dropped stamp {old} ns")
        return self._fire_complete(now_ns)

    def poll(self, now_ns: int) -> list[FusionOutput]:
        """Fire frames whose wait window has passed (call from a timer)."""
        out = self._paired(self.pairer.poll(now_ns), now_ns)
        while self._frames and self._frames[0].deadline_ns <= now_ns:
            out += self._emit(self._frames.pop(0))
        return out

    def flush(self) -> list[FusionOutput]:
        """(``deferred``) Fuse the oldest due frame; first drop, as ``behind``, the due frames
        more than ``max_lag_s`` older than the newest due one. Call until it returns []."""
        if not self._ready:
            return []
        newest = max(fr.ego.stamp_ns for fr in self._ready)
        lag = int(self.p.max_lag_s * NS)
        keep = []
        for fr in self._ready:
            if newest - fr.ego.stamp_ns > lag:
                self.diag.drop("behind", f"ego sweep at stamp {fr.ego.stamp_ns} ns not fused "
                                         f"(with {len(fr.group) - 1} other agent(s)): "
                                         f"{(newest - fr.ego.stamp_ns) / 1e6:.0f} ms older than "
                                         f"the newest due sweep (max_lag {self.p.max_lag_s:g} s)")
            else:
                keep.append(fr)
        self._ready = keep[1:]
        return [self._compute(keep[0])]

    @property
    def due_count(self) -> int:
        """Frames due and waiting for :meth:`flush` (deferred mode)."""
        return len(self._ready)

    # -- internals -----------------------------------------------------------------------------
    def _check_agent(self, agent: str, topic_agent: str | None, stamp_ns: int,
                     frame_id: str = "") -> bool:
        if topic_agent is not None and agent != topic_agent:
            self.diag.drop("agent_mismatch", f"agent_id '{agent}' arrived on the topic of agent "
                                             f"'{topic_agent}' (stamp {stamp_ns} ns)")
            return False
        known = self.p.agents
        if known and agent not in known and agent != self.p.ego_id:
            self.diag.drop("unknown_agent", f"agent '{agent}' is not in the agents list "
                                            f"{list(known)} (stamp {stamp_ns} ns)")
            return False
        if frame_id and frame_id != f"{agent}/lidar":
            self.diag.note("frame_id_mismatch", f"agent '{agent}': frame_id '{frame_id}', "
                                                f"expected '{agent}/lidar' (used anyway)")
        return True

    def _paired(self, items: list[tuple[str, int, Any, int, np.ndarray]], now_ns: int
                ) -> list[FusionOutput]:
        out: list[FusionOutput] = []
        # Late/early payloads carry no sensor height; only the ego's is ever read (the frame's
        # height normalization), and that is the ego_sensor_height parameter.
        h = self.p.ego_sensor_height
        kind = self.strategy.payload.kind
        for agent, stamp, payload, nbytes, T in items:
            if self.gate is not None and not self.gate.payload(agent, stamp, kind, payload):
                continue
            out += self.add(Contribution(agent, stamp, T, payload, nbytes, h, now_ns), now_ns)
        return out

    def _add_ego(self, c: Contribution, now_ns: int) -> list[FusionOutput]:
        # Ordering reference: the newest ego stamp that was not ahead of the clock (pending or
        # fired). A stamp ahead of the clock (inside the tolerance) is fused but never moves it.
        pending = [f.ego.stamp_ns for f in self._frames if not f.ahead]
        last = max(pending) if pending else self._order_ref
        jump = self.p.clock_jump_s
        if last is not None and jump >= 0 and last - c.stamp_ns > jump * NS:
            # A looping bag or restarted simulator: start over instead of refusing every
            # sweep until the clock catches up. Waiting frames and contributions are dropped.
            self.diag.count("clock_jump_back")
            self.diag.log("clock_jump_back", f"ego '{c.agent_id}' stamp {c.stamp_ns} ns is "
                                             f"{(last - c.stamp_ns) / 1e9:.1f} s behind: state "
                                             "reset")
            n = len(self._frames) + len(self._ready) + sum(len(b) for b in self._buf.values())
            if n:
                self.diag.drops["clock_jump_back"] += n
            self._frames, self._ready, self._buf, self._used = [], [], {}, {}
            self._last_ego_stamp = self._order_ref = last = None
        if last is not None and c.stamp_ns <= last or any(
                f.ego.stamp_ns == c.stamp_ns for f in self._frames + self._ready):
            same = c.stamp_ns == last or any(f.ego.stamp_ns == c.stamp_ns
                                             for f in self._frames + self._ready)
            reason = "duplicate_agent" if same else "out_of_order"
            self.diag.drop(reason, f"ego '{c.agent_id}' stamp {c.stamp_ns} ns does not advance "
                                   f"past {last} ns")
            return []
        ahead = c.stamp_ns > now_ns
        if ahead:
            self.diag.note("ego_ahead_of_clock", f"ego '{c.agent_id}' stamp {c.stamp_ns} ns is "
                                                 f"{(c.stamp_ns - now_ns) / 1e9:.3f} s ahead of "
                                                 "the clock: fused, not used for ordering")
        out = []
        # A newer ego sweep closes the frames still waiting: their window cannot be useful now.
        while self._frames:
            out += self._emit(self._frames.pop(0))
        self._frames.append(_Frame(c, now_ns + int(self.p.wait_s * NS), ahead))
        return out + self._fire_complete(now_ns)

    def _expected_others(self) -> set[str]:
        if self.strategy.ego_only:
            return set()
        return {a for a in self.p.agents if a != self.p.ego_id}

    def _fire_complete(self, now_ns: int) -> list[FusionOutput]:
        """Fire the oldest frame early when every expected agent has delivered for it."""
        expected = self._expected_others()
        # Discovery (no agents list): only the window fires, unless nobody else is ever fused.
        if not self._frames or not (self.p.agents or self.strategy.ego_only):
            return []
        fr = self._frames[0]
        tol = self.p.max_age_s * NS
        have = {a for a in expected
                if any(abs(s - fr.ego.stamp_ns) <= tol for s in self._buf.get(a, {}))}
        if have == expected:
            self._frames.pop(0)
            return self._emit(fr)
        return []

    def _select(self, ego: Contribution, ahead: bool = False) -> list[Contribution]:
        chosen: list[tuple[float, Contribution]] = []
        tol = self.p.max_age_s * NS
        p_ego = ego.T_map_sensor[:2, 3]
        for agent in sorted(self._buf):
            buf = self._buf[agent]
            if not buf:
                continue
            # An ego frame ahead of the clock must not purge what the next real frames need.
            for s in [s for s in buf if s < ego.stamp_ns - tol and not ahead]:
                del buf[s]
                self.diag.drop("stale", f"agent '{agent}': stamp {s} ns is "
                                        f"{(ego.stamp_ns - s) / 1e9:.3f} s older than the ego "
                                        f"sweep {ego.stamp_ns} ns (max_age "
                                        f"{self.p.max_age_s:.3f} s)")
            if not buf:
                continue
            best = min(buf, key=lambda s: abs(s - ego.stamp_ns))
            if abs(best - ego.stamp_ns) > tol:      # only newer ones left: keep for later frames
                continue
            c = buf.pop(best)
            self._used.setdefault(agent, deque(maxlen=32)).append(best)
            d = float(np.linalg.norm(c.T_map_sensor[:2, 3] - p_ego))
            if d > self.p.comm_range:
                self.diag.drop("out_of_range", f"agent '{agent}' is {d:.1f} m from the ego "
                                               f"(comm_range {self.p.comm_range:.0f} m)")
                continue
            chosen.append((d, c))
        if len(chosen) > self.p.max_agents - 1:
            # Known agents (agents list / allowlist) first: unknown ones never evict them.
            known = set(self.p.agents) | set(self.gate.known_agents if self.gate else ())
            chosen.sort(key=lambda dc: (dc[1].agent_id not in known, dc[0]))
            for _, c in chosen[self.p.max_agents - 1:]:
                self.diag.drop("over_max_agents", f"agent '{c.agent_id}' is beyond the "
                                                  f"{self.p.max_agents} nearest agents")
            chosen = chosen[: self.p.max_agents - 1]
        # Ego first, then by distance (ties by name), as data/view.py orders a CoopSample.
        return [ego] + [c for _, c in sorted(chosen, key=lambda dc: (dc[0], dc[1].agent_id))]

    def _emit(self, fr: _Frame) -> list[FusionOutput]:
        """A frame is due: it moves the ordering reference and takes its contributions now;
        fused now or at flush()."""
        if not fr.ahead:
            self._last_ego_stamp = fr.ego.stamp_ns
            self._order_ref = max(fr.ego.stamp_ns, self._order_ref or fr.ego.stamp_ns)
        fr.group = self._select(fr.ego, fr.ahead)
        if self.p.deferred:
            self._ready.append(fr)
            return []
        return [self._compute(fr)]

    def _compute(self, fr: _Frame) -> FusionOutput:
        ego, group = fr.ego, fr.group
        t0 = time.perf_counter()
        T_map_ego = ego.T_map_sensor
        T_ego = np.stack([inv_se3(T_map_ego) @ c.T_map_sensor for c in group])
        T_ego[0] = np.eye(4)            # exact identity for the ego, as the offline samples
        from v2x_ahd_ros.model.stages import Timings

        tm = Timings()
        boxes, scores = self.strategy.combine(self.runner, self.cfg, group, T_ego,
                                              self.p.ego_sensor_height, tm)
        for reason, n in tm.counts.items():          # post-processing drops (on_ego_footprint)
            self.diag.count(reason, n)
        stages = dict(tm.ms)
        ms = (time.perf_counter() - t0) * 1e3
        self.diag.time("compute_ms", ms)
        self.diag.count("frames")
        return FusionOutput(ego.stamp_ns, self.p.frame_id, boxes, scores,
                            [c.agent_id for c in group], int(sum(c.nbytes for c in group)), ms,
                            stages)
