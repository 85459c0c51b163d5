"""Signed features, keys, allowlist and plausibility checks (library level, no ROS)."""

from __future__ import annotations

import copy
import os
import stat
from types import SimpleNamespace as NS

import numpy as np
import pytest

from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.features import GRID_KEYS, FeatureSpec, encode_feature, fill_feature_msg
from v2x_ahd_ros.geometry import se3, yaw_to_quat
from v2x_ahd_ros.security import (
    KIND_CLOUD,
    KIND_DETECTIONS,
    KIND_FEATURE,
    AuthError,
    FeatureEnvelope,
    KeyFileError,
    PlausibilityError,
    Signer,
    TrustStore,
    Verifier,
    check_pose,
    cloud_digest,
    detections_digest,
    generate_key,
    load_private_key,
    nonfinite_intensities,
    signed_bytes,
)
from v2x_ahd_ros.security.attest import attested_digest, fill_attestation
from v2x_ahd_ros.security.keys import (
    public_raw,
    read_public_file,
    revoke,
    trust_path,
)
from v2x_ahd_ros.tools import keys as keys_cli

GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.8, 0.8))
SPEC = FeatureSpec.from_grid((4, 4, 8), GRID, 2, "m1")
NS_PER_S = 1_000_000_000


def blank_msg() -> NS:
    """A CooperativeFeature-shaped object (fill_feature_msg only uses attributes)."""
    pose = NS(position=NS(x=0.0, y=0.0, z=0.0), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0))
    return NS(header=NS(stamp=NS(sec=0, nanosec=0), frame_id=""), agent_id="", agent_type=0,
              sensor_pose=pose, world_frame_id="", sensor_height=0.0,
              grid=NS(**{k: 0 for k in GRID_KEYS}), shape=[], dtype=0, encoding=0, payload=b"",
              sequence=0, model_id="", auth_scheme="", auth_tag=b"")


def feature_msg(agent: str = "cav_1", seq: int = 10, stamp_ns: int = 5 * NS_PER_S,
                value: float = 0.5) -> NS:
    x = np.full(SPEC.shape, value, np.float32)
    T = se3([3.0, 1.0, 1.8], yaw_to_quat(0.1))
    f = encode_feature(x, SPEC, agent_id=agent, agent_type=0, stamp_ns=stamp_ns,
                       frame_id=f"{agent}/lidar", T_map_sensor=T, sensor_height=1.8, sequence=seq)
    return fill_feature_msg(blank_msg(), f)


@pytest.fixture()
def keydir(tmp_path):
    d = tmp_path / "keys"
    for a in ("cav_0", "cav_1"):
        generate_key(d, a, "vehicle")
    generate_key(d, "rsu_0", "infrastructure")
    return d


def signer(keydir, agent: str) -> Signer:
    return Signer.from_file(keydir / f"{agent}.key", agent)


def test_sign_verify_roundtrip_and_every_covered_field(keydir):
    trust = TrustStore.load(trust_path(keydir))
    s = signer(keydir, "cav_1")
    msg = s.sign(feature_msg())
    assert msg.auth_scheme == "ed25519/1" and len(bytes(msg.auth_tag)) == 72
    assert Verifier(trust).verify(copy.deepcopy(msg), 0).signed
    # Each covered field changed after signing -> bad_signature.
    edits = {
        "stamp": lambda m: setattr(m.header.stamp, "nanosec", 1),
        "frame": lambda m: setattr(m.header, "frame_id", "cav_0/lidar"),
        "sequence": lambda m: setattr(m, "sequence", 11),
        "pose": lambda m: setattr(m.sensor_pose.position, "x", 3.5),
        "quat": lambda m: setattr(m.sensor_pose.orientation, "w", 0.9),
        "height": lambda m: setattr(m, "sensor_height", 5.0),
        "grid": lambda m: setattr(m.grid, "x_max", 99.0),
        "stride": lambda m: setattr(m.grid, "stride", 4),
        "shape": lambda m: setattr(m, "shape", [4, 8, 4]),
        "dtype": lambda m: setattr(m, "dtype", 2),
        "encoding": lambda m: setattr(m, "encoding", 1),
        "model": lambda m: setattr(m, "model_id", "m2"),
        "payload": lambda m: setattr(m, "payload", bytes([1]) + bytes(m.payload)[1:]),
        "world": lambda m: setattr(m, "world_frame_id", "odom"),
    }
    for name, edit in edits.items():
        m = copy.deepcopy(msg)
        edit(m)
        with pytest.raises(AuthError) as ei:
            Verifier(trust).verify(m, 0)
        assert ei.value.reason == "bad_signature", name
    # agent id and type changes are caught before the signature (their own reasons)
    m = copy.deepcopy(msg)
    m.agent_type = 1
    with pytest.raises(AuthError, match="agent type") as ei:
        Verifier(trust).verify(m, 0)
    assert ei.value.reason == "agent_type"


def test_float32_fields_sign_the_same_bits_on_both_sides(keydir):
    # The sender's message holds float64 values, the receiver reads them back as float32.
    msg = feature_msg()
    recv = copy.deepcopy(msg)
    recv.sensor_height = float(np.float32(msg.sensor_height))
    recv.grid.cell_x = float(np.float32(msg.grid.cell_x))
    assert signed_bytes(msg) == signed_bytes(recv)
    assert msg.sensor_height != recv.sensor_height


def test_reasons_unsigned_unknown_revoked_replayed_stale(keydir, tmp_path):
    trust = TrustStore.load(trust_path(keydir))
    v = Verifier(trust, window_s=1.0, clock_window_s=2.0)

    def reason(m, now=0):
        with pytest.raises(AuthError) as ei:
            v.verify(m, now)
        return ei.value.reason

    assert reason(feature_msg()) == "unsigned"
    forged = signer(keydir, "cav_0").sign(feature_msg("cav_0"))
    forged.agent_id = "cav_9"
    assert reason(forged) == "unknown_agent"
    # a key that is not in the allowlist, claiming to be cav_1
    other = tmp_path / "other"
    generate_key(other, "cav_1")
    assert reason(signer(other, "cav_1").sign(feature_msg())) == "unknown_key"
    # cav_0's valid key used for a message naming cav_1
    m = feature_msg("cav_0")
    signer(keydir, "cav_0").sign(m)
    m.agent_id = "cav_1"
    assert reason(m) == "unknown_key"
    m = feature_msg()
    m.auth_scheme, m.auth_tag = "hmac-sha256", b"x" * 32
    assert reason(m) == "bad_scheme"
    s = signer(keydir, "cav_1")
    assert v.verify(s.sign(feature_msg(seq=10)), 0).signed
    assert reason(s.sign(feature_msg(seq=10, stamp_ns=6 * NS_PER_S))) == "replayed"
    assert reason(s.sign(feature_msg(seq=9, stamp_ns=6 * NS_PER_S))) == "replayed"
    # newer sequence but a stamp far behind the agent's newest
    assert reason(s.sign(feature_msg(seq=11, stamp_ns=3 * NS_PER_S))) == "stale"
    # behind the receiver's clock
    assert reason(s.sign(feature_msg(seq=12, stamp_ns=5 * NS_PER_S)), now=8 * NS_PER_S) == "stale"
    assert v.verify(s.sign(feature_msg(seq=13, stamp_ns=6 * NS_PER_S)), 7 * NS_PER_S).signed
    # kinds keep their own sequence streams
    att = fill_attestation(blank_msg(), stamp_sec=6, stamp_nanosec=0, frame_id="cav_1/lidar",
                           agent_id="cav_1", agent_type=0, sequence=1, T_map_sensor=np.eye(4),
                           digest=b"\0" * 32)
    assert v.verify(s.sign(att, KIND_DETECTIONS), 0, KIND_DETECTIONS).signed
    with pytest.raises(AuthError, match="bad_signature|does not verify"):
        v.verify(att, 0, KIND_FEATURE)          # a kind cannot be passed off as another
    revoke(keydir, "cav_1")
    v2 = Verifier(TrustStore.load(trust_path(keydir)))
    with pytest.raises(AuthError) as ei:
        v2.verify(s.sign(feature_msg(seq=20)), 0)
    assert ei.value.reason == "revoked_key"


def test_accept_unsigned_lab_mode_and_required_allowlist(keydir):
    with pytest.raises(ValueError, match="no trust file"):
        Verifier(None)
    v = Verifier(None, accept_unsigned=True)
    assert v.verify(feature_msg(), 0).signed is False
    v = Verifier(TrustStore.load(trust_path(keydir)), accept_unsigned=True)
    assert v.verify(feature_msg(), 0).signed is False
    bad = signer(keydir, "cav_1").sign(feature_msg())
    bad.sequence += 1
    with pytest.raises(AuthError):             # a signed message is still verified
        v.verify(bad, 0)


def test_private_key_permissions_and_no_key_material_in_output(keydir, capsys):
    key = keydir / "cav_1.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert stat.S_IMODE(keydir.stat().st_mode) == 0o700
    pem = key.read_text()
    os.chmod(key, 0o640)
    with pytest.raises(KeyFileError, match="too open.*chmod 600"):
        load_private_key(key)
    assert keys_cli.main(["--dir", str(keydir), "list"]) == 0
    out = capsys.readouterr().out
    assert "PRIVATE KEY REFUSED" in out and "cav_0" in out and "rsu_0" in out
    body = "".join(pem.splitlines()[1:-1])
    assert body[:20] not in out
    os.chmod(key, 0o600)
    s = Signer.from_file(key, "cav_1")
    assert body[:20] not in repr(s) and s.key_id in repr(s)
    (keydir / "junk.key").write_text("not a key")
    os.chmod(keydir / "junk.key", 0o600)
    with pytest.raises(KeyFileError, match="not an unencrypted PEM"):
        load_private_key(keydir / "junk.key")


def test_public_key_file_matches_the_private_key(tmp_path):
    generate_key(tmp_path, "rsu_3", "infrastructure")
    agent, code, pub = read_public_file(tmp_path / "rsu_3.pub")
    priv = load_private_key(tmp_path / "rsu_3.key")
    assert (agent, code) == ("rsu_3", 1)
    assert pub.public_bytes_raw() == public_raw(priv)
    bad = tmp_path / "bad.pub"
    bad.write_text("ed25519 00ff rsu_3 infrastructure\n")
    with pytest.raises(KeyFileError, match="64 hex"):
        read_public_file(bad)
    bad.write_text("rsa 00 rsu_3\n")
    with pytest.raises(KeyFileError, match="expected"):
        read_public_file(bad)


def test_keys_cli_generate_revoke_export(tmp_path, capsys):
    d = tmp_path / "k"
    assert keys_cli.main(["--dir", str(d), "generate", "cav_0", "rsu_0"]) == 0
    assert keys_cli.main(["--dir", str(d), "generate", "cav_0"]) == 2       # exists
    assert "exists" in capsys.readouterr().err
    store = TrustStore.load(d / "trust.yaml")
    assert store.agents["rsu_0"].agent_type == 1 and store.agents["cav_0"].agent_type == 0
    old = next(iter(store.agents["cav_0"].keys))
    assert keys_cli.main(["--dir", str(d), "generate", "--force", "cav_0"]) == 0
    store = TrustStore.load(d / "trust.yaml")
    assert len(store.agents["cav_0"].keys) == 2             # rotation: the old key stays
    assert keys_cli.main(["--dir", str(d), "revoke", old]) == 0
    out = tmp_path / "pub.yaml"
    assert keys_cli.main(["--dir", str(d), "export-public", "-o", str(out), "cav_0"]) == 0
    pub = TrustStore.load(out)
    assert set(pub.agents) == {"cav_0"} and old in pub.revoked
    assert "PRIVATE" not in out.read_text()
    assert keys_cli.main(["--dir", str(d), "revoke", "nobody"]) == 2
    assert keys_cli.main(["--dir", str(d), "export-public", "ghost"]) == 2
    os.chmod(out, 0o666)
    with pytest.raises(KeyFileError, match="rewrite the allowlist"):
        TrustStore.load(out)


def test_trust_file_errors_name_the_problem(tmp_path):
    with pytest.raises(KeyFileError, match="format"):
        TrustStore.from_dict({"agents": {}})
    with pytest.raises(KeyFileError, match="64 hex"):
        TrustStore.from_dict({"format": "v2x_ahd_trust/1",
                              "agents": {"cav_0": {"type": "vehicle", "keys": ["ed25519:abc"]}}})
    with pytest.raises(KeyFileError, match="agent type"):
        TrustStore.from_dict({"format": "v2x_ahd_trust/1", "agents": {"cav_0": {"type": "bus"}}})
    with pytest.raises(KeyFileError, match="ROS name"):
        TrustStore.from_dict({"format": "v2x_ahd_trust/1", "agents": {"../x": {}}})


def test_attestation_digests():
    from v2x_ahd_ros.convert.detections import boxes_to_rosbags_msg
    from v2x_ahd_ros.convert.pointcloud import xyzi_to_cloud_fields
    from v2x_ahd_ros.msgs import get_typestore

    boxes = np.array([[5.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.3], [9.0, -1.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    msg = boxes_to_rosbags_msg(get_typestore(), 5 * NS_PER_S, "cav_1/lidar", boxes, [0.9, 0.8])
    d1 = detections_digest(msg)
    assert detections_digest(msg) == d1 and len(d1) == 32
    msg.detections[1].bbox.center.position.x = 9.5
    assert detections_digest(msg) != d1
    from v2x_ahd_ros.convert.detections import detections_to_boxes
    from v2x_ahd_ros.security.canonical import boxes_digest, points_digest

    ds = detections_to_boxes(msg)
    assert boxes_digest(ds.boxes, ds.scores) == detections_digest(msg)
    pts = np.random.default_rng(0).random((10, 4)).astype(np.float32)
    cf = xyzi_to_cloud_fields(pts)
    cloud = NS(height=cf.height, width=cf.width, point_step=cf.point_step, row_step=cf.row_step,
               is_bigendian=False, fields=cf.fields, data=bytearray(cf.data))
    c1 = cloud_digest(cloud)
    assert c1 == points_digest(pts)            # the sender's array = what the receiver decodes
    cloud.data[0] ^= 1
    assert cloud_digest(cloud) != c1
    att = fill_attestation(blank_msg(), stamp_sec=5, stamp_nanosec=0, frame_id="cav_1/lidar",
                           agent_id="cav_1", agent_type=0, sequence=1, T_map_sensor=np.eye(4),
                           digest=c1)
    assert attested_digest(att) == c1
    att.payload = b"short"
    with pytest.raises(ValueError, match="32 bytes"):
        attested_digest(att)


def test_pose_plausibility():
    good = {"position": {"x": 1.0, "y": 2.0, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    check_pose(good)
    garbage = {"position": good["position"],
               "orientation": {"x": 1e-9, "y": 0.0, "z": 0.0, "w": 1e-9}}
    with pytest.raises(PlausibilityError, match="norm") as ei:
        check_pose(garbage)
    assert ei.value.reason == "bad_quaternion"
    slightly = {"position": good["position"],
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.002}}
    with pytest.raises(PlausibilityError):
        check_pose(slightly)
    check_pose({"position": good["position"],
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0005}})
    nan_q = {"position": good["position"], "orientation": {"x": np.nan, "y": 0, "z": 0, "w": 1}}
    with pytest.raises(PlausibilityError):
        check_pose(nan_q)
    far = {"position": {"x": 1e12, "y": 0.0, "z": 0.0}, "orientation": good["orientation"]}
    with pytest.raises(PlausibilityError) as ei:
        check_pose(far)
    assert ei.value.reason == "position_bound"


def test_envelope_refuses_extreme_and_scaled_maps_keeps_real_ones():
    rng = np.random.default_rng(0)
    real = rng.normal(0, 1, (4, 16, 32)).astype(np.float32)
    env = FeatureEnvelope.from_dict({"format": "v2x_ahd_envelope/1",
                                     "min": real.min(axis=(1, 2)).tolist(),
                                     "max": real.max(axis=(1, 2)).tolist()})
    env.check(real)
    env.check(rng.normal(0, 1, (4, 16, 32)).astype(np.float32))   # another real-like map
    for bad in (np.full_like(real, 65504.0), real * 1000, real * 3):
        with pytest.raises(PlausibilityError) as ei:
            env.check(bad)
        assert ei.value.reason == "envelope"
    spike = real.copy()
    spike[0, 0, 0] = 1e4                 # a single huge value is enough
    with pytest.raises(PlausibilityError, match="beyond"):
        env.check(spike)
    for v in (np.nan, np.inf):           # non-finite values never pass as "inside"
        odd = real.copy()
        odd[1, 2, 3] = v
        with pytest.raises(PlausibilityError, match="beyond"):
            env.check(odd)
    with pytest.raises(PlausibilityError, match="channels"):
        env.check(real[:3])
    with pytest.raises(ValueError):
        FeatureEnvelope.from_dict({"format": "other"})


def test_nonfinite_intensities_counted():
    pts = np.ones((5, 4), np.float32)
    pts[1, 3], pts[3, 3] = np.nan, np.inf
    assert nonfinite_intensities(pts) == 2
    assert nonfinite_intensities(np.zeros((0, 4))) == 0


def test_trust_gate_counts_each_refusal(keydir):
    from v2x_ahd_ros.runtime.diagnostics import Diagnostics
    from v2x_ahd_ros.security.canonical import boxes_digest, points_digest
    from v2x_ahd_ros.security.gate import TrustGate, TrustParams

    logs: list[str] = []
    diag = Diagnostics("fusion", logs.append, period_s=0.0)
    with pytest.raises(ValueError, match="trust_file"):
        TrustGate(TrustParams(), diag)
    env = {"format": "v2x_ahd_envelope/1", "min": [0.0] * 4, "max": [1.0] * 4}
    gate = TrustGate(TrustParams(trust_file=str(trust_path(keydir))), diag, env,
                     info=logs.append, warn=logs.append)
    assert set(gate.known_agents) == {"cav_0", "cav_1", "rsu_0"} and gate.signatures_required
    s = signer(keydir, "cav_1")
    assert gate.feature_msg(s.sign(feature_msg(seq=1)), 0, "cav_1")
    assert not gate.feature_msg(feature_msg(seq=2), 0, "cav_1")
    bad_q = feature_msg(seq=3)
    o = bad_q.sensor_pose.orientation
    o.x, o.y, o.z, o.w = 1e-9, 0.0, 0.0, 1e-9
    assert not gate.feature_msg(s.sign(bad_q), 0, "cav_1")
    assert gate.feature_tensor("cav_1", 5, np.full((4, 4, 8), 0.5, np.float32))
    assert not gate.feature_tensor("cav_1", 5, np.full((4, 4, 8), 65504.0, np.float32))
    boxes, scores = np.array([[5.0, 1, 0, 4, 2, 1.5, 0.3]]), np.array([0.9])
    att = fill_attestation(blank_msg(), stamp_sec=6, stamp_nanosec=0, frame_id="cav_1/lidar",
                           agent_id="cav_1", agent_type=0, sequence=5, T_map_sensor=np.eye(4),
                           digest=boxes_digest(boxes, scores))
    assert gate.attestation(s.sign(att, KIND_DETECTIONS), "detections", 0, "cav_1") == (
        "cav_1", 6 * NS_PER_S)
    assert gate.payload("cav_1", 6 * NS_PER_S, "detections", (boxes, scores))
    assert not gate.payload("cav_1", 6 * NS_PER_S, "detections", (boxes, scores))   # used up
    att.sequence, att.header.stamp.sec = 6, 7
    gate.attestation(s.sign(att, KIND_DETECTIONS), "detections", 0, "cav_1")
    assert not gate.payload("cav_1", 7 * NS_PER_S, "detections", (boxes + 1, scores))
    pts = np.ones((5, 4), np.float32)
    att2 = fill_attestation(blank_msg(), stamp_sec=8, stamp_nanosec=0, frame_id="cav_1/lidar",
                            agent_id="cav_1", agent_type=0, sequence=1, T_map_sensor=np.eye(4),
                            digest=points_digest(pts))
    assert gate.attestation(att2, "points", 0, "cav_1") is None            # unsigned
    assert gate.attestation(s.sign(att2, KIND_CLOUD), "points", 0, "cav_0") is None  # mismatch
    for reason in ("unsigned", "bad_quaternion", "envelope", "payload_mismatch",
                   "agent_mismatch"):
        assert diag.drops[reason] >= 1, (reason, diag.drops)
    assert diag.drops["unsigned"] >= 3
    lab = TrustGate(TrustParams(accept_unsigned=True), diag, None, info=logs.append,
                    warn=logs.append)
    assert lab.feature_msg(feature_msg(seq=9), 0) and diag.counts["unsigned_accepted"] == 1
    assert lab.payload("cav_1", 1, "points", pts)
    assert any("accept_unsigned is ON" in m for m in logs)
    assert any("no feature value envelopes" in m for m in logs)


def test_security_imports_neither_rclpy_nor_torch():
    import subprocess
    import sys

    mods = ("v2x_ahd_ros.security", "v2x_ahd_ros.security.gate", "v2x_ahd_ros.tools.keys")
    code = f"import sys, {', '.join(mods)}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    loaded = set(out.stdout.split())
    assert "rclpy" not in loaded and "torch" not in loaded
