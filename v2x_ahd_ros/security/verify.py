"""Sign what an agent shares; verify what a receiver gets against an allowlist (no ROS).

``auth_scheme`` = ``"ed25519/1"``; ``auth_tag`` = 8-byte key id (the first 8 bytes of the
16-hex key id) + 64-byte Ed25519 signature over :func:`~v2x_ahd_ros.security.canonical.signed_bytes`
(which covers ``auth_scheme`` too, so a tag cannot be moved to another scheme).

:class:`Verifier` refuses, each with its own :class:`AuthError` reason (a drop counter key):

* ``unsigned``: no scheme/tag (unless ``accept_unsigned``, a lab mode that logs loudly);
* ``bad_scheme``: a scheme other than ``ed25519/1`` or a tag of the wrong length;
* ``unknown_agent``: the agent is not in the allowlist;
* ``agent_type``: the message's agent type differs from the allowlist's;
* ``unknown_key``: the key id is not one of the agent's keys; ``revoked_key``: it is revoked;
* ``malformed``: a field that cannot be packed into the signed bytes (e.g. out of range);
* ``bad_signature``: the signature does not verify (any covered field or the payload changed);
* ``replayed``: the sequence does not rise above the last accepted one of that agent and kind;
* ``stale``: the stamp is more than ``window_s`` older than the newest accepted stamp of that
  agent and kind, or (``clock_window_s >= 0``) more than ``clock_window_s`` behind the receiver's
  clock. The clock check is for live sensors; a replayed bag keeps its old stamps, so tools that
  play bags turn it off (-1).

Sequence numbers only advance on fully verified messages, so a forged message cannot block the
real agent. Encoders start their sequence at wall-clock microseconds (:func:`initial_sequence`),
so a restarted encoder continues above the numbers it used before.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature

from v2x_ahd_ros.convert.stamps import NS_PER_S, stamp_to_ns
from v2x_ahd_ros.security.canonical import KIND_FEATURE, KINDS, payload_bytes, signed_bytes
from v2x_ahd_ros.security.keys import TrustStore, key_id, load_private_key

__all__ = ["AUTH_SCHEME", "AuthError", "Signer", "Verdict", "Verifier", "initial_sequence"]

AUTH_SCHEME = "ed25519/1"
_KID_BYTES = 8
_TAG_BYTES = _KID_BYTES + 64
NS = NS_PER_S


class AuthError(ValueError):
    """A message refused by the verifier; ``reason`` is a short drop-counter key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def initial_sequence() -> int:
    """First sequence number of a (re)started sender: wall-clock microseconds, so it exceeds
    every number the previous run used at any rate below 1 MHz."""
    return time.time_ns() // 1000


class Signer:
    """Signs messages of one agent with its private key (loaded from a 0600 PEM file)."""

    def __init__(self, key: Any, agent_id: str) -> None:
        self._key = key
        self.agent_id = agent_id
        self.key_id = key_id(key)
        self._kid = bytes.fromhex(self.key_id)[:_KID_BYTES]

    @classmethod
    def from_file(cls, path: str | Path, agent_id: str) -> Signer:
        return cls(load_private_key(path), agent_id)

    def __repr__(self) -> str:          # never show key material
        return f"Signer(agent={self.agent_id!r}, key_id={self.key_id})"

    def sign(self, msg: Any, kind: int = KIND_FEATURE, digest: bytes | None = None) -> Any:
        """Set ``auth_scheme``/``auth_tag`` of a filled CooperativeFeature-shaped message."""
        import array

        if msg.agent_id != self.agent_id:
            raise ValueError(f"signer of '{self.agent_id}' asked to sign for '{msg.agent_id}'")
        msg.auth_scheme = AUTH_SCHEME
        sig = self._key.sign(signed_bytes(msg, kind, digest))
        msg.auth_tag = array.array("B", self._kid + sig)
        return msg


@dataclass
class Verdict:
    agent_id: str
    signed: bool                 # False: accepted unsigned (lab mode)
    key_id: str = ""


class Verifier:
    """Checks signatures, keys, sequence and age; see the module docstring for the reasons."""

    def __init__(self, trust: TrustStore | None, *, accept_unsigned: bool = False,
                 window_s: float = 2.0, clock_window_s: float = -1.0) -> None:
        if trust is None and not accept_unsigned:
            raise ValueError("signatures are required but no trust file (allowlist) was given")
        self.trust, self.accept_unsigned = trust, accept_unsigned
        self.window_ns = int(window_s * NS)
        self.clock_window_ns = int(clock_window_s * NS) if clock_window_s >= 0 else -1
        self._last_seq: dict[tuple[str, int], int] = {}
        self._newest: dict[tuple[str, int], int] = {}
        self._kid_index: dict[bytes, str] = {}
        if trust is not None:
            for ta in trust.agents.values():
                for kid in ta.keys:
                    self._kid_index[bytes.fromhex(kid)[:_KID_BYTES]] = kid

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(sorted(self.trust.agents)) if self.trust is not None else ()

    def verify(self, msg: Any, now_ns: int, kind: int = KIND_FEATURE,
               digest: bytes | None = None) -> Verdict:
        """Raise AuthError, or return the verdict of an accepted message."""
        agent = str(msg.agent_id)
        what = f"{KINDS.get(kind, kind)} of agent '{agent}' seq {int(msg.sequence)}"
        scheme = str(msg.auth_scheme)
        tag = bytes(payload_bytes(msg.auth_tag))
        if not scheme and not tag:
            if self.accept_unsigned:
                return Verdict(agent, signed=False)
            raise AuthError("unsigned", f"{what}: unsigned (signatures are required)")
        if self.trust is None:            # lab mode without an allowlist: nothing to check
            return Verdict(agent, signed=False)
        if scheme != AUTH_SCHEME or len(tag) != _TAG_BYTES:
            raise AuthError("bad_scheme", f"{what}: auth scheme {scheme[:32]!r} with a "
                                          f"{len(tag)}-byte tag, expected {AUTH_SCHEME!r} "
                                          f"with {_TAG_BYTES} bytes")
        ta = self.trust.agents.get(agent)
        if ta is None:
            raise AuthError("unknown_agent", f"{what}: agent not in the allowlist "
                                             f"{self.trust.source}")
        if int(msg.agent_type) != ta.agent_type:
            raise AuthError("agent_type", f"{what}: agent type {int(msg.agent_type)} != "
                                          f"{ta.agent_type} in the allowlist")
        kid = self._kid_index.get(tag[:_KID_BYTES])
        if kid is None or kid not in ta.keys:
            raise AuthError("unknown_key", f"{what}: key id {tag[:_KID_BYTES].hex()} is not a "
                                           f"key of '{agent}' in the allowlist")
        if kid in self.trust.revoked:
            raise AuthError("revoked_key", f"{what}: key {kid} is revoked")
        try:
            covered = signed_bytes(msg, kind, digest)
        except (struct.error, ValueError, TypeError, AttributeError, OverflowError) as exc:
            raise AuthError("malformed", f"{what}: fields cannot be packed for the signature "
                                         f"check ({exc})") from None
        try:
            ta.keys[kid].verify(tag[_KID_BYTES:], covered)
        except InvalidSignature:
            raise AuthError("bad_signature", f"{what}: signature does not verify with key "
                                             f"{kid}") from None
        seq = int(msg.sequence)
        last = self._last_seq.get((agent, kind))
        if last is not None and seq <= last:
            raise AuthError("replayed", f"{what}: sequence does not rise above {last}")
        stamp = stamp_to_ns(msg.header.stamp)
        newest = self._newest.get((agent, kind))
        if newest is not None and newest - stamp > self.window_ns:
            raise AuthError("stale", f"{what}: stamp {stamp} ns is {(newest - stamp) / 1e9:.3f} s "
                                     f"older than the agent's newest ({newest} ns; window "
                                     f"{self.window_ns / 1e9:.3f} s)")
        if self.clock_window_ns >= 0 and now_ns > 0 and now_ns - stamp > self.clock_window_ns:
            raise AuthError("stale", f"{what}: stamp {stamp} ns is {(now_ns - stamp) / 1e9:.3f} s "
                                     f"behind the clock (window "
                                     f"{self.clock_window_ns / 1e9:.3f} s)")
        self._last_seq[(agent, kind)] = seq
        self._newest[(agent, kind)] = max(stamp, newest if newest is not None else stamp)
        return Verdict(agent, signed=True, key_id=kid)
