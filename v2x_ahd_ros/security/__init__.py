"""Trust in what agents share: Ed25519 signatures, an allowlist of agent keys, plausibility checks.

No ROS and no torch: the runtime cores call these on message objects (rclpy, rosbags or plain).

* :mod:`.canonical` - the signed byte layout ``v2x-ahd-sig/1`` (documented there);
* :mod:`.keys` - key directory, 0600 private keys, trust file (allowlist + revocations);
* :mod:`.verify` - :class:`Signer`, :class:`Verifier` (reasons: unsigned, bad_scheme,
  unknown_agent, agent_type, unknown_key, revoked_key, bad_signature, replayed, stale);
* :mod:`.attest` - companion attestations that sign late/early payloads;
* :mod:`.plausibility` - quaternion/position bounds, feature value envelopes, NaN intensities.
"""

from v2x_ahd_ros.security.canonical import (
    KIND_CLOUD,
    KIND_DETECTIONS,
    KIND_FEATURE,
    cloud_digest,
    detections_digest,
    signed_bytes,
)
from v2x_ahd_ros.security.keys import KeyFileError, TrustStore, generate_key, load_private_key
from v2x_ahd_ros.security.plausibility import (
    FeatureEnvelope,
    PlausibilityError,
    check_pose,
    nonfinite_intensities,
)
from v2x_ahd_ros.security.verify import AUTH_SCHEME, AuthError, Signer, Verifier, initial_sequence

__all__ = [
    "AUTH_SCHEME", "AuthError", "FeatureEnvelope", "KIND_CLOUD", "KIND_DETECTIONS",
    "KIND_FEATURE", "KeyFileError", "PlausibilityError", "Signer", "TrustStore", "Verifier",
    "check_pose", "cloud_digest", "detections_digest", "generate_key", "initial_sequence",
    "load_private_key", "nonfinite_intensities", "signed_bytes",
]
