"""Trust at the real nodes (separate processes over DDS), with the shipped requirement of
signatures: a hostile publisher in the test process tries each category of issue 10 and every
attempt is refused under its own reason counter in /diagnostics, while the real, signed
detections keep coming.

Rig: a fusion node for ego cav_0 (trust file from ``v2x-ahd-keys``, no agents list, so the
allowlist is the list; max_agents 2) and a real encoder node for cav_1 (signs with its key). The
test process holds cav_0's private key and publishes the ego's features itself.
"""

from __future__ import annotations

import copy
import os
import time

import numpy as np
import pytest
import torch
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt32
from v2x_ahd_msgs.msg import CooperativeFeature
from vision_msgs.msg import Detection3DArray

from v2x_ahd_ros.features import decode_feature, fill_feature_msg
from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
from v2x_ahd_ros.nodes.testing import (
    NodeProcess,
    Probe,
    cloud_msg,
    diag_values,
    pose_msg,
    ros_test_env,
)
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.runtime.encoder_core import EncoderCore, EncoderParams
from v2x_ahd_ros.runtime.model_runner import ModelRunner
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, toy_frame
from v2x_ahd_ros.security import Signer, generate_key
from v2x_ahd_ros.security.keys import load_private_key, trust_path

MS = 1_000_000
FUSION = "cav_0/fusion"


def _add_envelopes(ck, runner: ModelRunner) -> None:
    """Training-time envelopes of the random checkpoint, from its own maps of toy scenes (what
    the trainer records from training samples)."""
    maps = []
    for seed in range(3):
        frame, infos = toy_frame(0, seed=seed)
        for info in infos:
            maps.append(runner.encode(frame.clouds[info.name], info.sensor_height))
    x = np.stack(maps)                                          # (n, C, H, W)
    blob = torch.load(ck, weights_only=True)
    blob["envelopes"] = {"format": "v2x_ahd_envelope/1", "channels": x.shape[1],
                         "min": x.min(axis=(0, 2, 3)).tolist(),
                         "max": x.max(axis=(0, 2, 3)).tolist(), "samples": len(maps)}
    torch.save(blob, ck)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("trust")
    ck = make_random_checkpoint(tmp / "tiny.pt")
    runner = ModelRunner.from_checkpoint(ck, device="cpu")
    _add_envelopes(ck, runner)
    keys = tmp / "keys"
    for a in ("cav_0", "cav_1", "cav_2"):      # cav_2: trusted, its key held by the test
        generate_key(keys, a)
    generate_key(tmp / "rogue", "cav_0")               # a key nobody trusts, claiming cav_0
    generate_key(tmp / "rogue", "rsu_9", "infrastructure")
    domain = 100 + (os.getpid() * 7 + 29) % 100
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    common = {"checkpoint": str(ck), "device": "cpu", "threads": 1, "warn_period_s": 0.2,
              "diagnostics_period_s": 0.3}
    enc = NodeProcess("encoder", {**common, "agent_id": "cav_1", "pose_wait_s": 0.3,
                                  "signing_key": str(keys / "cav_1.key")},
                      env, tmp, namespace="/cav_1")
    # No agents list and no accept_unsigned: the shipped defaults, with the allowlist.
    fus = NodeProcess("fusion", {**common, "ego_id": "cav_0", "trust_file": str(trust_path(keys)),
                                 "wait_s": 0.4, "max_age_s": 0.15, "future_tolerance_s": 1.0,
                                 "max_agents": 2, "discovery_period_s": 0.3},
                      env, tmp, namespace="/cav_0")
    probe = Probe(domain)
    r = type("Rig", (), {})()
    r.enc, r.fus, r.probe, r.procs = enc, fus, probe, (enc, fus)
    r.runner, r.enc_env, r.tmp = runner, env, tmp
    r.diag = probe.collect(DiagnosticArray, "/diagnostics")
    r.feat = probe.collect(CooperativeFeature, "/cav_1/feature")
    r.dets = probe.collect(Detection3DArray, "/cav_0/detections")
    r.fused = probe.collect(UInt32, "/cav_0/fusion_node/agents_fused")
    r.pub_cloud = probe.node.create_publisher(PointCloud2, "/cav_1/lidar/points", sensor_qos(5))
    r.pub_pose = probe.node.create_publisher(PoseStamped, "/cav_1/pose", reliable_qos(20))
    q = reliable_qos(20)
    r.pub = {a: probe.node.create_publisher(CooperativeFeature, f"/{a}/feature", q)
             for a in ("cav_0", "cav_1", "cav_2", "rsu_9", "fake_1", "fake_2")}
    r.ego_signer = Signer.from_file(keys / "cav_0.key", "cav_0")
    r.cav1_signer = Signer.from_file(keys / "cav_1.key", "cav_1")
    r.rogue_ego = Signer.from_file(tmp / "rogue" / "cav_0.key", "cav_0")
    r.rogue_rsu = Signer.from_file(tmp / "rogue" / "rsu_9.key", "rsu_9")
    r.cav2_signer = Signer.from_file(keys / "cav_2.key", "cav_2")
    # cav_1's real key, used for a message that names the ego
    r.cav1_as_ego = Signer(load_private_key(keys / "cav_1.key"), "cav_0")
    r.rogue_fake = Signer(load_private_key(tmp / "rogue" / "rsu_9.key"), "fake_2")
    r.frame, infos = toy_frame(0)
    r.infos = {i.name: i for i in infos}
    r.seq = 1
    probe.spin_until(lambda: {"cav_1", FUSION} <= {st.hardware_id for a in r.diag
                                                   for st in a.status}
                     and r.pub_cloud.get_subscription_count() > 0
                     and r.pub["cav_0"].get_subscription_count() > 0,
                     90, "encoder and fusion nodes ready", r.procs)
    yield r
    codes = [p.stop() for p in r.procs]
    probe.close()
    assert codes == [0, 0], [p.log()[-2000:] for p in r.procs]


def fields(rig, agent, stamp, T=None):
    core = EncoderCore(EncoderParams(agent_id=agent), rig.runner, Diagnostics(agent, print))
    core.on_pose(stamp, rig.frame.poses[agent] if T is None else T, stamp)
    (o,) = core.on_cloud(rig.frame.clouds[agent], stamp, stamp)
    rig.spec = core.spec               # to decode what the encoder chose (dense, cells, mask)
    return o.feature


def ego_msg(rig, stamp, signer=None, **over):
    """The ego's feature for ``stamp``, signed by ``signer`` (default: the real ego key)."""
    f = fields(rig, "cav_0", stamp)
    rig.seq += 1
    f.update(sequence=rig.seq, **over)
    msg = fill_feature_msg(CooperativeFeature(), f)
    return (signer or rig.ego_signer).sign(msg) if signer is not False else msg


def drops(rig, key):
    return int(diag_values(rig.diag, FUSION).get(f"drop/{key}", 0))


def wait_drops(rig, keys, what, hw=FUSION, timeout=20):
    def ok():
        v = diag_values(rig.diag, hw)
        return all(int(v.get(f"drop/{k}", 0)) >= n for k, n in keys.items())
    try:
        rig.probe.spin_until(ok, timeout, what, rig.procs)
    except AssertionError as exc:
        raise AssertionError(f"{what}: {diag_values(rig.diag, hw)}\n{exc}") from None


def fused_frame(rig, stamp, n_agents=None, timeout=30):
    """Wait for the detections of ``stamp``; returns agents_fused of that frame."""
    def have():
        return any(d.header.stamp.sec * 10**9 + d.header.stamp.nanosec == stamp
                   for d in rig.dets)
    rig.probe.spin_until(have, timeout, f"detections of stamp {stamp}", rig.procs)
    rig.probe.spin_for(0.1)
    if n_agents is not None:
        assert rig.fused[-1].data == n_agents, [m.data for m in rig.fused[-5:]]
    return rig.fused[-1].data


def real_cav1(rig, stamp):
    """cav_1's real encoder gets its cloud + pose for ``stamp`` (it signs the feature)."""
    n = len(rig.feat)
    rig.pub_pose.publish(pose_msg(rig.frame.poses["cav_1"], stamp))
    rig.probe.spin_for(0.05)
    rig.pub_cloud.publish(cloud_msg(rig.frame.clouds["cav_1"], stamp, "cav_1/lidar"))
    rig.probe.spin_until(lambda: len(rig.feat) > n, 30, f"cav_1 feature {stamp}", rig.procs)
    return rig.feat[-1]


def now_stamp():
    return (time.time_ns() // MS) * MS


def test_signed_features_fuse_and_hostile_publishers_are_refused(rig):
    t = now_stamp()
    f1 = real_cav1(rig, t)
    assert f1.auth_scheme == "ed25519/1" and len(f1.auth_tag) == 72
    good = ego_msg(rig, t)
    rig.pub["cav_0"].publish(good)
    fused_frame(rig, t, 2)                       # signed ego + signed cav_1 (real encoder)

    t2 = t + 100 * MS
    hostile = [
        ego_msg(rig, t2, signer=False),                          # unsigned, naming the ego
        ego_msg(rig, t2, signer=rig.rogue_ego),                  # a key nobody trusts
        ego_msg(rig, t2, signer=rig.cav1_as_ego),                # a trusted key of another agent
    ]
    tampered = ego_msg(rig, t2)
    tampered.payload[10] = (tampered.payload[10] + 1) % 256      # after signing
    hostile.append(tampered)                                     # bad signature
    restamped = copy.deepcopy(good)                              # old feature, new stamp,
    restamped.header.stamp.sec, restamped.header.stamp.nanosec = divmod(t2, 10**9)   # old seq
    hostile.append(restamped)
    for m in hostile:
        rig.pub["cav_0"].publish(m)
    rig.pub["cav_0"].publish(good)                               # exact replay
    rsu = fill_feature_msg(CooperativeFeature(), {**fields(rig, "cav_1", t2),
                                                  "agent_id": "rsu_9", "agent_type": 1})
    rig.pub["rsu_9"].publish(rig.rogue_rsu.sign(rsu))            # unknown agent, own key
    wait_drops(rig, {"unsigned": 1, "unknown_key": 2, "bad_signature": 2, "replayed": 1,
                     "unknown_agent": 1}, "hostile features refused")
    assert not any(d.header.stamp.sec * 10**9 + d.header.stamp.nanosec == t2
                   for d in rig.dets), "a hostile feature became the ego's sweep"
    log = rig.fus.log()
    for words in ("unsigned (signatures are required)", "does not verify", "not a key of",
                  "sequence does not rise", "not in the allowlist"):
        assert words in log, words
    assert "accept_unsigned is ON" not in log
    # real detections continue
    t3 = t + 200 * MS
    real_cav1(rig, t3)
    rig.pub["cav_0"].publish(ego_msg(rig, t3))
    fused_frame(rig, t3, 2)
    assert rig.fus.alive() and rig.enc.alive()


def test_fake_agents_next_to_the_ego_do_not_evict_the_real_one(rig):
    n_unsigned, n_unknown = drops(rig, "unsigned"), drops(rig, "unknown_agent")
    t = now_stamp()
    real_cav1(rig, t)
    T_near = rig.frame.poses["cav_0"].copy()
    T_near[0, 3] += 1.0                                  # 1 m from the ego (cav_1 is farther)
    for k, name in enumerate(("fake_1", "fake_2")):
        f = fields(rig, "cav_1", t, T_near)
        f.update(agent_id=name, sequence=10**18 + k)
        msg = fill_feature_msg(CooperativeFeature(), f)
        rig.pub[name].publish(msg if k == 0 else rig.rogue_fake.sign(msg))
    rig.probe.spin_for(0.1)
    rig.pub["cav_0"].publish(ego_msg(rig, t))
    assert fused_frame(rig, t) == 2                      # ego + the real cav_1 (max_agents 2)
    wait_drops(rig, {"unsigned": n_unsigned + 1, "unknown_agent": n_unknown + 1},
               "fake agents refused")
    log = rig.fus.log()
    assert "fake_1" in log and "fake_2" in log


def test_extreme_but_finite_feature_is_refused_by_the_envelope(rig):
    n_env = drops(rig, "envelope")
    t = now_stamp()
    shape = None
    for k, scale in enumerate((None, 1000.0)):
        tk = t + k * 100 * MS
        f = fields(rig, "cav_1", tk)
        shape = f["shape"]
        x = np.full(shape, 65504.0, np.float32) if scale is None else (
            decode_feature(f, rig.spec).tensor * scale)
        f.update(payload=x.astype("<f2").tobytes(), sequence=1 + k, agent_id="cav_2",
                 encoding=0)
        # signed with cav_2's real key: the signature is fine, the values are not
        rig.pub["cav_2"].publish(rig.cav2_signer.sign(fill_feature_msg(CooperativeFeature(), f)))
        rig.probe.spin_for(0.1)
        rig.pub["cav_0"].publish(ego_msg(rig, tk))
        assert fused_frame(rig, tk) == 1                 # the ego's detections, without cav_1
    wait_drops(rig, {"envelope": n_env + 2}, "envelope refusals")
    assert "outside the training envelope" in rig.fus.log()
    assert shape is not None


def test_a_slightly_future_ego_stamp_does_not_poison_the_ordering(rig):
    n_ooo = drops(rig, "out_of_order")
    t = now_stamp()
    future = t + 600 * MS                                # inside future_tolerance_s (1.0)
    rig.pub["cav_0"].publish(ego_msg(rig, future))
    fused_frame(rig, future)
    for _ in range(3):                                   # the ego's next real sweeps
        tk = now_stamp()
        rig.pub["cav_0"].publish(ego_msg(rig, tk))
        fused_frame(rig, tk)
        rig.probe.spin_for(0.05)
    assert drops(rig, "out_of_order") == n_ooo
    v = diag_values(rig.diag, FUSION)
    assert int(v.get("count/ego_ahead_of_clock", 0)) >= 1, v


def test_garbage_quaternions_are_refused_not_normalized(rig):
    n_q = drops(rig, "bad_quaternion")
    t = now_stamp()
    msg = ego_msg(rig, t, signer=False)
    o = msg.sensor_pose.orientation
    o.x, o.y, o.z, o.w = 1e-9, 0.0, 0.0, 1e-9
    rig.pub["cav_0"].publish(rig.ego_signer.sign(msg))
    wait_drops(rig, {"bad_quaternion": n_q + 1}, "fusion refuses the quaternion")
    assert not any(d.header.stamp.sec * 10**9 + d.header.stamp.nanosec == t for d in rig.dets)
    # the encoder refuses it as its own pose input too: no feature for that sweep
    t2 = t + 100 * MS
    bad = pose_msg(rig.frame.poses["cav_1"], t2)
    bad.pose.orientation.x, bad.pose.orientation.w = 1e-9, 1e-9
    bad.pose.orientation.y = bad.pose.orientation.z = 0.0
    rig.pub_pose.publish(bad)
    rig.probe.spin_for(0.05)
    rig.pub_cloud.publish(cloud_msg(rig.frame.clouds["cav_1"], t2, "cav_1/lidar"))
    wait_drops(rig, {"bad_quaternion": 1, "missing_pose": 1}, "encoder refuses the pose",
               hw="cav_1")
    assert all(f.header.stamp.sec * 10**9 + f.header.stamp.nanosec != t2 for f in rig.feat)
    assert "not 1 within 0.001" in rig.enc.log()
    # and real detections continue
    t3 = now_stamp()
    real_cav1(rig, t3)
    rig.pub["cav_0"].publish(ego_msg(rig, t3))
    assert fused_frame(rig, t3) == 2


def test_fusion_without_an_allowlist_and_encoder_with_an_open_key_refuse_to_start(tmp_path):
    ck = make_random_checkpoint(tmp_path / "r.pt")
    env = ros_test_env(100 + (os.getpid() * 7 + 41) % 100)
    generate_key(tmp_path / "k", "cav_0")
    key = tmp_path / "k" / "cav_0.key"
    key.chmod(0o644)
    fus = NodeProcess("fusion", {"ego_id": "cav_0", "checkpoint": str(ck), "device": "cpu",
                                 "accept_unsigned": False}, env, tmp_path)
    enc = NodeProcess("encoder", {"agent_id": "cav_0", "checkpoint": str(ck), "device": "cpu",
                                  "signing_key": str(key)}, env, tmp_path)
    fus.proc.wait(90)
    enc.proc.wait(90)
    assert fus.stop() == 2 and "signatures are required" in fus.log(), fus.log()
    assert enc.stop() == 2 and "too open for a private key" in enc.log(), enc.log()
    assert "BEGIN PRIVATE KEY" not in enc.log()


def test_managed_nodes_without_trust_fail_configure_and_stay_unconfigured(tmp_path):
    """Under a lifecycle manager (v2x-ahd-launch's default) "refuses to start" is a failed
    configure: the node says why, stays unconfigured (nothing published) and keeps running."""
    from v2x_ahd_ros.tools.lifecycle import LifecycleClient, LifecycleError

    ck = make_random_checkpoint(tmp_path / "r.pt")
    domain = 100 + (os.getpid() * 7 + 43) % 100
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]          # the probe joins the same graph
    generate_key(tmp_path / "k", "cav_1")
    key = tmp_path / "k" / "cav_1.key"
    key.chmod(0o644)
    common = {"checkpoint": str(ck), "device": "cpu", "autostart": False}
    fus = NodeProcess("fusion", {**common, "ego_id": "cav_0", "accept_unsigned": False}, env,
                      tmp_path, namespace="/cav_0")
    enc = NodeProcess("encoder", {**common, "agent_id": "cav_1", "signing_key": str(key)}, env,
                      tmp_path, namespace="/cav_1")
    probe = Probe(domain)
    clients = [LifecycleClient(probe.node, f"/{ns}", probe.executor)
               for ns in ("cav_0/fusion_node", "cav_1/encoder_node")]
    try:
        for lc, node, why in zip(clients, (fus, enc), ("signatures are required",
                                                      "too open for a private key"), strict=True):
            lc.wait_for_services(60.0)
            with pytest.raises(LifecycleError, match="'configure' failed"):
                lc.change("configure", timeout=120.0)
            assert lc.get_state() == "unconfigured"
            assert node.alive() and why in node.log(), node.log()
        assert probe.node.count_publishers("/cav_0/detections") == 0
        assert probe.node.count_publishers("/cav_1/feature") == 0
    finally:
        for lc in clients:
            lc.destroy()
        codes = [fus.stop(), enc.stop()]
        probe.close()
    assert codes == [0, 0], (fus.log()[-2000:], enc.log()[-2000:])
    assert "BEGIN PRIVATE KEY" not in enc.log()


def test_a_flood_on_one_agent_does_not_delay_the_others(rig):
    """510 badly signed features of cav_2 (each costs the node a signature check) interleaved
    with three real frames: every real frame is fused with both real agents within 10 s."""
    n_bad = drops(rig, "bad_signature")
    t0 = now_stamp()
    f = fields(rig, "cav_1", t0)
    f.update(agent_id="cav_2", sequence=10)
    junk = rig.cav2_signer.sign(fill_feature_msg(CooperativeFeature(), f))
    junk.payload[0] = (junk.payload[0] + 1) % 256            # breaks the signature
    for k in range(3):
        tk = now_stamp()
        real_cav1(rig, tk)
        for _ in range(170):
            rig.pub["cav_2"].publish(junk)
        rig.pub["cav_0"].publish(ego_msg(rig, tk))
        assert fused_frame(rig, tk, timeout=10) == 2, k
    # The subscription keeps the last qos_depth (10) messages per topic: most of the flood is
    # overwritten in the middleware queue before the node takes it; what it takes is refused.
    wait_drops(rig, {"bad_signature": n_bad + 20}, "flood refused")


def test_a_restarted_encoder_is_accepted_at_once(rig):
    """Its sequence restarts at wall-clock microseconds, above every number it used before, so
    the replay check does not lock it out (a counter restarting at 0 would be 'replayed')."""
    n_replayed = drops(rig, "replayed")
    old_seq = rig.feat[-1].sequence
    assert rig.enc.stop() == 0
    # The old encoder's endpoints leave the graph with it (a clean stop), so the matches below
    # are the new one's: the one cloud sent is not lost to a subscription not yet discovered
    # (a fixed 1 s wait lost it in about 1 run of 4 on 2 busy cores).
    rig.probe.spin_until(lambda: rig.pub_cloud.get_subscription_count() == 0, 30,
                         "the old encoder leaving the graph")
    params = yaml.safe_load(rig.enc.params_file.read_text())["/**/encoder_node"]
    rig.enc = NodeProcess("encoder", params["ros__parameters"], rig.enc_env, rig.tmp,
                          namespace="/cav_1")
    rig.procs = (rig.enc, rig.fus)
    rig.probe.spin_until(lambda: "ready" in rig.enc.log(), 90, "encoder restarted", rig.procs)
    rig.probe.spin_until(lambda: rig.pub_cloud.get_subscription_count() > 0
                         and rig.pub_pose.get_subscription_count() > 0, 30,
                         "the new encoder's subscriptions matched", rig.procs)
    rig.probe.spin_for(0.5)
    t = now_stamp()
    f = real_cav1(rig, t)
    assert f.sequence > old_seq
    rig.pub["cav_0"].publish(ego_msg(rig, t))
    assert fused_frame(rig, t) == 2
    assert drops(rig, "replayed") == n_replayed
