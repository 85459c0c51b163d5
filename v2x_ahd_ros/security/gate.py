"""The trust gate of a fusion core: signatures, allowlist and plausibility, with drop counters.

Plain Python (no rclpy). The fusion core hands each received message to the gate before it
believes anything in it; every refusal is a ``Diagnostics.drop`` under the verifier's or the
plausibility check's reason, with a log line naming agent, stamp and problem:

* features (intermediate, none): :meth:`TrustGate.feature_msg` (signature, allowlist, replay,
  raw pose plausibility) then, after decoding, :meth:`TrustGate.feature_tensor` (envelopes);
* late/early payloads: :meth:`TrustGate.attestation` verifies the companion attestation
  (:mod:`.attest`) and returns the signed pose; :meth:`TrustGate.payload` checks the payload's
  digest against it (``payload_mismatch``) or, without an attestation, refuses it (``unsigned``)
  unless the gate accepts unsigned input.

``TrustParams.accept_unsigned`` is the lab mode: unsigned input is accepted and counted
(``count/unsigned_accepted``), and the gate logs a loud warning when it is built.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import stamp_to_ns
from v2x_ahd_ros.security.attest import attested_digest
from v2x_ahd_ros.security.canonical import (
    KIND_CLOUD,
    KIND_DETECTIONS,
    KIND_FEATURE,
    KINDS,
    boxes_digest,
    points_digest,
)
from v2x_ahd_ros.security.keys import TrustStore
from v2x_ahd_ros.security.plausibility import (
    MAX_POSITION_M,
    QUAT_TOL,
    FeatureEnvelope,
    PlausibilityError,
    check_pose,
)
from v2x_ahd_ros.security.verify import AuthError, Verifier

__all__ = ["TrustGate", "TrustParams", "boxes_digest", "points_digest"]

_KIND_OF_PAYLOAD = {"detections": KIND_DETECTIONS, "points": KIND_CLOUD, "feature": KIND_FEATURE}


@dataclass
class TrustParams:
    trust_file: str = ""                  # allowlist (v2x-ahd-keys); "" only with accept_unsigned
    accept_unsigned: bool = False         # lab mode: unsigned input accepted (logged loudly)
    replay_window_s: float = 2.0          # stamps this far behind an agent's newest: stale
    clock_window_s: float = -1.0          # stamps this far behind the node clock: stale (<0 off)
    max_position_m: float = MAX_POSITION_M
    quat_tol: float = QUAT_TOL
    envelope_margin: float = 0.5
    envelope_max_outside: float = 1e-3


class TrustGate:
    """See the module docstring. ``envelopes``: the checkpoint's entry (None: no envelope check,
    logged once through ``info``)."""

    def __init__(self, params: TrustParams, diag: Any, envelopes: dict[str, Any] | None = None,
                 info: Callable[[str], None] = print, warn: Callable[[str], None] = print,
                 trust: TrustStore | None = None) -> None:
        self.p, self.diag = params, diag
        if trust is None and params.trust_file:
            trust = TrustStore.load(params.trust_file)
        if trust is None and not params.accept_unsigned:
            raise ValueError("signatures are required but no trust_file (allowlist) is set: "
                             "create one with `v2x-ahd-keys --dir keys generate <agents>` and "
                             "pass -p trust_file:=keys/trust.yaml (or accept_unsigned:=true in "
                             "a lab)")
        self.trust = trust
        self.verifier = Verifier(trust, accept_unsigned=params.accept_unsigned,
                                 window_s=params.replay_window_s,
                                 clock_window_s=params.clock_window_s)
        self.envelope = None
        if envelopes:
            self.envelope = FeatureEnvelope.from_dict(
                envelopes, margin=params.envelope_margin,
                max_outside_frac=params.envelope_max_outside)
        else:
            info("the checkpoint has no feature value envelopes: features are not checked "
                 "against training ranges (add them: python -m v2x_ahd_ros.model.checkpoint "
                 "envelopes CKPT BAG)")
        if params.accept_unsigned:
            warn("!!! accept_unsigned is ON: UNSIGNED input from anyone on the network is "
                 "believed (lab mode only; never on a vehicle) !!!")
        self._attested: dict[tuple[str, int], dict[int, bytes]] = {}

    @property
    def known_agents(self) -> tuple[str, ...]:
        return self.verifier.agents

    @property
    def signatures_required(self) -> bool:
        return not self.p.accept_unsigned

    # -- features --------------------------------------------------------------------------
    def _verify(self, msg: Any, now_ns: int, kind: int, topic_agent: str | None) -> bool:
        try:
            v = self.verifier.verify(msg, now_ns, kind)
        except AuthError as exc:
            self.diag.drop(exc.reason, f"{exc} (topic agent: {topic_agent})")
            return False
        if not v.signed:
            self.diag.count("unsigned_accepted")
        return self._pose_ok(msg.sensor_pose, f"{KINDS[kind]} of agent '{msg.agent_id}'")

    def _pose_ok(self, pose: Any, what: str) -> bool:
        try:
            check_pose(pose, quat_tol=self.p.quat_tol, max_position_m=self.p.max_position_m,
                       what=what)
        except PlausibilityError as exc:
            self.diag.drop(exc.reason, str(exc))
            return False
        return True

    def feature_msg(self, msg: Any, now_ns: int, topic_agent: str | None = None) -> bool:
        """A received CooperativeFeature: True when it may be decoded and used."""
        return self._verify(msg, now_ns, KIND_FEATURE, topic_agent)

    def feature_tensor(self, agent: str, stamp_ns: int, tensor: np.ndarray) -> bool:
        """The decoded map against the training envelopes (True without envelopes)."""
        if self.envelope is None:
            return True
        try:
            self.envelope.check(tensor, f"feature of agent '{agent}' stamp {stamp_ns} ns")
        except PlausibilityError as exc:
            self.diag.drop(exc.reason, str(exc))
            return False
        return True

    def pose(self, pose: Any, what: str) -> bool:
        """A pose message as received (PoseStamped/Pose/Transform-like): quaternion, position."""
        return self._pose_ok(pose, what)

    # -- late / early ------------------------------------------------------------------------
    def attestation(self, msg: Any, payload_kind: str, now_ns: int,
                    topic_agent: str | None = None) -> tuple[str, int] | None:
        """A received attestation of a late/early payload: (agent, stamp) when it verifies (its
        ``sensor_pose`` is then the agent's signed pose), else None (counted)."""
        kind = _KIND_OF_PAYLOAD[payload_kind]
        try:
            digest = attested_digest(msg)
        except ValueError as exc:
            self.diag.drop("malformed", f"{exc} (topic agent: {topic_agent})")
            return None
        if topic_agent is not None and msg.agent_id != topic_agent:
            self.diag.drop("agent_mismatch", f"attestation naming '{msg.agent_id}' arrived on "
                                             f"the topic of '{topic_agent}'")
            return None
        if not self._verify(msg, now_ns, kind, topic_agent):
            return None
        stamp = stamp_to_ns(msg.header.stamp)
        held = self._attested.setdefault((msg.agent_id, kind), {})
        held[stamp] = digest
        while len(held) > 32:                     # bounded: old attestations are never used
            del held[min(held)]
        return msg.agent_id, stamp

    def payload(self, agent: str, stamp_ns: int, payload_kind: str, content: Any) -> bool:
        """A late (boxes, scores) or early (N, 4) payload paired with its pose: its digest must
        equal the attested one. Without signatures required, unattested payloads pass."""
        kind = _KIND_OF_PAYLOAD[payload_kind]
        held = self._attested.get((agent, kind), {})
        want = held.pop(stamp_ns, None)
        if want is None:
            if self.signatures_required:
                self.diag.drop("unsigned", f"{KINDS[kind]} of agent '{agent}' stamp {stamp_ns} "
                                           "ns has no verified attestation")
                return False
            self.diag.count("unsigned_accepted")
            return True
        got = boxes_digest(*content) if kind == KIND_DETECTIONS else points_digest(content)
        if got != want:
            self.diag.drop("payload_mismatch", f"{KINDS[kind]} of agent '{agent}' stamp "
                                               f"{stamp_ns} ns does not match its signed "
                                               "attestation")
            return False
        return True
