"""Signatures for late (Detection3DArray) and early (PointCloud2) payloads: attestations.

Neither vision_msgs/Detection3DArray nor sensor_msgs/PointCloud2 has a field for a signature, and
changing upstream message types would break every tool and bag. So each payload gets a companion
*attestation* on ``/<agent>/shared_auth``, a ``v2x_ahd_msgs/CooperativeFeature`` with an empty
tensor (``shape = []``) that the bag layout and readers already know:

* ``header`` = the payload's header (stamp, frame), ``agent_id``/``agent_type``/``sequence``;
* ``sensor_pose`` = the agent's pose at that stamp (the one ``/<agent>/shared_pose`` carries),
  so the pose is signed too and a receiver that requires signatures takes the pose from here;
* ``model_id`` = the sender's model id (late) or empty (early);
* ``payload`` = the 32-byte digest of the payload's content
  (:func:`~v2x_ahd_ros.security.canonical.detections_digest` / ``cloud_digest``);
* ``auth_scheme``/``auth_tag`` as for features, with kind ``KIND_DETECTIONS`` or ``KIND_CLOUD``.

The receiver pairs a payload and its attestation by (agent, stamp) and checks that the payload's
digest equals the attested one (reason ``payload_mismatch`` otherwise). The signed bytes cover the
digest (payload bytes = the digest), so changing either is a ``bad_signature``.
"""

from __future__ import annotations

import array
from typing import Any

from v2x_ahd_ros.geometry import set_pose
from v2x_ahd_ros.security.canonical import payload_bytes

__all__ = ["ATTEST_SUFFIX", "attest_payload", "attested_digest", "fill_attestation"]

ATTEST_SUFFIX = "shared_auth"


def fill_attestation(msg: Any, *, stamp_sec: int, stamp_nanosec: int, frame_id: str,
                     agent_id: str, agent_type: int, sequence: int, T_map_sensor: Any,
                     digest: bytes, world_frame_id: str = "map", sensor_height: float = 0.0,
                     model_id: str = "") -> Any:
    """Fill a CooperativeFeature-shaped ``msg`` as the attestation of one payload (unsigned;
    sign it with :meth:`Signer.sign` and the payload's kind)."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(stamp_sec), int(stamp_nanosec)
    msg.header.frame_id = frame_id
    msg.agent_id, msg.agent_type, msg.sequence = agent_id, int(agent_type), int(sequence)
    set_pose(msg.sensor_pose, T_map_sensor)
    msg.world_frame_id, msg.sensor_height = world_frame_id, float(sensor_height)
    msg.shape = array.array("I")
    msg.dtype, msg.encoding = 0, 0
    msg.payload = array.array("B", bytes(digest))
    msg.model_id = model_id
    return msg


def attested_digest(msg: Any) -> bytes:
    """The payload digest an attestation carries (32 bytes, else ValueError)."""
    d = bytes(payload_bytes(msg.payload))
    if len(d) != 32 or len(list(msg.shape)) != 0:
        raise ValueError(f"attestation of agent '{msg.agent_id}' carries a {len(d)}-byte digest "
                         f"and shape {list(msg.shape)}, expected 32 bytes and []")
    return d


def attest_payload(att_msg: Any, payload_msg: Any, payload_kind: str, signer: Any, *,
                   agent_type: int, sequence: int, T_map_sensor: Any,
                   world_frame_id: str = "map", model_id: str = "") -> Any:
    """The signed attestation of a built late (``"detections"``) or early (``"points"``) payload
    message; the digest is taken from the message itself, decoded as the receiver decodes it."""
    from v2x_ahd_ros.security.canonical import (
        KIND_CLOUD,
        KIND_DETECTIONS,
        cloud_digest,
        detections_digest,
    )

    kind, digest = ((KIND_DETECTIONS, detections_digest(payload_msg))
                    if payload_kind == "detections" else (KIND_CLOUD, cloud_digest(payload_msg)))
    st = payload_msg.header.stamp
    fill_attestation(att_msg, stamp_sec=st.sec, stamp_nanosec=st.nanosec,
                     frame_id=payload_msg.header.frame_id, agent_id=signer.agent_id,
                     agent_type=agent_type, sequence=sequence, T_map_sensor=T_map_sensor,
                     digest=digest, world_frame_id=world_frame_id, model_id=model_id)
    return signer.sign(att_msg, kind)
