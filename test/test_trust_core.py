"""Gathering rules of the fusion core that the trust work changed (no ROS, late mode: no model
runs on the ego): a future ego stamp never moves the ordering, and the trust gate guards the
late-mode pose pairing."""

from __future__ import annotations

import numpy as np
import pytest

from v2x_ahd_ros.geometry import se2_to_matrix
from v2x_ahd_ros.model.checkpoint import load_checkpoint
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.runtime.fusion_core import FusionCore, FusionParams
from v2x_ahd_ros.runtime.testing import make_random_checkpoint
from v2x_ahd_ros.security import KIND_DETECTIONS, Signer, generate_key
from v2x_ahd_ros.security.attest import fill_attestation
from v2x_ahd_ros.security.canonical import boxes_digest
from v2x_ahd_ros.security.gate import TrustGate, TrustParams
from v2x_ahd_ros.security.keys import trust_path

MS = 1_000_000
T0 = 1_000 * 1_000_000_000
BOX = np.array([[12.0, 5.0, -1.0, 4.0, 1.8, 1.5, 0.2]])


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    return load_checkpoint(make_random_checkpoint(tmp_path_factory.mktemp("ck") / "r.pt"))[1]


def _late(fus, agent, stamp, now, T=None):
    out = fus.on_detections(agent, stamp, BOX, np.array([0.9]), 100, now)
    return out + fus.on_shared_pose(agent, stamp, se2_to_matrix(0, 0, 0, 1.8) if T is None
                                    else T, now)


def test_future_ego_stamp_is_fused_but_never_orders(cfg):
    diag = Diagnostics("f", lambda m: None, 0.0)
    fus = FusionCore(FusionParams(ego_id="cav_0", mode="late", agents=("cav_0", "cav_1"),
                                  wait_s=0.05, future_tolerance_s=1.0), None, diag, cfg=cfg)
    now = T0
    out = _late(fus, "cav_0", now + 500 * MS, now)          # 0.5 s ahead of the clock
    out += fus.poll(now + 100 * MS)
    assert [o.stamp_ns for o in out] == [T0 + 500 * MS]
    # cav_1's real contribution for the next real sweep survives the ahead frame
    out = _late(fus, "cav_1", now + 100 * MS, now + 100 * MS, se2_to_matrix(10, 0, 0, 1.8))
    for k in (1, 2, 3):                                     # the ego's next real sweeps
        t = now + k * 100 * MS
        out += _late(fus, "cav_0", t, t + 5 * MS) + fus.poll(t + 100 * MS)
    assert [o.stamp_ns for o in out] == [T0 + k * 100 * MS for k in (1, 2, 3)]
    assert out[0].agents == ["cav_0", "cav_1"]
    assert diag.drops["out_of_order"] == 0 and diag.drops["stale"] == 0, diag.drops
    assert diag.counts["ego_ahead_of_clock"] == 1
    # real ordering still works: an older real ego stamp is refused
    _late(fus, "cav_0", now + 150 * MS, now + 400 * MS)
    assert diag.drops["out_of_order"] == 1


def test_gate_takes_late_poses_from_signed_attestations_only(cfg, tmp_path):
    keys = tmp_path / "keys"
    generate_key(keys, "cav_0")
    s = Signer.from_file(keys / "cav_0.key", "cav_0")
    diag = Diagnostics("f", lambda m: None, 0.0)
    gate = TrustGate(TrustParams(trust_file=str(trust_path(keys))), diag, None,
                     info=lambda m: None, warn=lambda m: None)
    fus = FusionCore(FusionParams(ego_id="cav_0", mode="late", wait_s=0.0), None, diag,
                     cfg=cfg, gate=gate)
    assert fus.p.agents == ("cav_0",)                   # the allowlist became the agents list
    # an unsigned shared pose is ignored; the payload expires as unsigned
    assert _late(fus, "cav_0", T0, T0) == []
    assert fus.poll(T0 + 600 * MS) == [] and diag.drops["unsigned"] == 1
    assert diag.counts["shared_pose_ignored"] == 1

    def attestation(stamp, seq, boxes):
        from types import SimpleNamespace as NS

        from v2x_ahd_ros.features import GRID_KEYS

        m = NS(header=NS(stamp=NS(sec=0, nanosec=0), frame_id=""), sensor_pose=NS(
            position=NS(x=0.0, y=0.0, z=0.0), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0)),
            grid=NS(**{k: 0 for k in GRID_KEYS}), auth_scheme="", auth_tag=b"")
        sec, nsec = divmod(stamp, 1_000_000_000)
        fill_attestation(m, stamp_sec=sec, stamp_nanosec=nsec, frame_id="cav_0/lidar",
                         agent_id="cav_0", agent_type=0, sequence=seq,
                         T_map_sensor=se2_to_matrix(0, 0, 0, 1.8),
                         digest=boxes_digest(boxes, np.array([0.9])))
        return s.sign(m, KIND_DETECTIONS)

    t = T0 + 1_000 * MS
    out = fus.on_attestation(attestation(t, 1, BOX), t, "cav_0")
    out += fus.on_detections("cav_0", t, BOX, np.array([0.9]), 100, t)
    out += fus.poll(t + 10 * MS)
    assert [o.stamp_ns for o in out] == [t] and len(out[0].boxes) == 1
    t2 = t + 100 * MS                                   # payload changed after attestation
    fus.on_attestation(attestation(t2, 2, BOX), t2, "cav_0")
    assert fus.on_detections("cav_0", t2, BOX + 1.0, np.array([0.9]), 100, t2) == []
    assert diag.drops["payload_mismatch"] == 1
