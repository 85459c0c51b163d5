"""Fault injection against the real node suite, every part its own process over DDS.

Three encoder nodes (cav_0 = ego, cav_1, rsu_0) and the ego's fusion node on a tiny random-init
checkpoint; cav_1's features travel through ``v2x-ahd-relay`` (a separate process) so the V2X
link can be delayed, and clouds can be sent through a lossy best-effort relay. The test process
plays 10 Hz sweeps. Faults:

* an encoder killed (SIGKILL) and restarted: fusion degrades to the agents left and fuses the
  restarted one again within one frame of its first feature that reaches it in time;
* 300 ms of extra link delay: frames keep coming at the ego's pace without the late agent,
  whose late features are counted (stale), and it is fused again once the delay is gone;
* 20 % loss on the best-effort cloud topics: every ego sweep that arrives gives one frame,
  encoders process what arrives, nothing stalls;
* a 5 m pose jump: that agent's sweep is not shared (counted, pose_jump), the next ones are;
* the clock jumping backwards (a bag loop): nodes reset (counted) and fuse again.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt32
from v2x_ahd_msgs.msg import CooperativeFeature
from vision_msgs.msg import Detection3DArray

from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
from v2x_ahd_ros.nodes.testing import (
    NodeProcess,
    Probe,
    cloud_msg,
    diag_values,
    pose_msg,
    ros_test_env,
)
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, toy_frame

REPO = Path(__file__).resolve().parents[1]
AGENTS = ("cav_0", "cav_1", "rsu_0")
STEP = 100_000_000
WAIT_S = 0.25         # the fusion node's window for the other agents after the ego's feature


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        domain = 20 + (os.getpid() * 17) % 70
        self.env = ros_test_env(domain)
        for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                  "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
                  "RMW_FASTRTPS_USE_QOS_FROM_XML"):
            os.environ[k] = self.env[k]
        self.ck = make_random_checkpoint(tmp / "tiny.pt")
        frame, infos = toy_frame(0)
        self.frame, self.info = frame, {i.name: i for i in infos}
        self.common = {"checkpoint": str(self.ck), "device": "cpu", "threads": 1,
                       "future_tolerance_s": 30.0, "diagnostics_period_s": 0.5,
                       "warn_period_s": 5.0, "max_queued_clouds": 8}   # small clouds: queue
        self.enc = {a: self._encoder(a) for a in AGENTS}
        self.fusion = NodeProcess("fusion", {**self.common, "ego_id": "cav_0",
                                             "agents": list(AGENTS), "wait_s": WAIT_S,
                                             "max_age_s": 0.15, "ego_sensor_height": 1.8,
                                             # These tests count one frame per ego sweep: a
                                             # fusion slower than 10 Hz on a loaded CPU lags
                                             # here instead of dropping `behind` (that policy
                                             # is tested in the core tests and the soak).
                                             "max_lag_s": 30.0},
                                  self.env, tmp, namespace="/cav_0")
        self.relay = self._relay("feature", ["--map", "/cav_1/feature_tx:/cav_1/feature"])
        self.probe = Probe(domain, "faults_probe")
        self.diag = self.probe.collect(DiagnosticArray, "/diagnostics")
        self.dets = self.probe.collect(Detection3DArray, "/cav_0/detections", reliable_qos(100))
        self.fused = self.probe.collect(UInt32, "/cav_0/fusion_node/agents_fused",
                                        reliable_qos(100))
        self.f1 = self.probe.collect(CooperativeFeature, "/cav_1/feature_tx", reliable_qos(100))
        # When each sweep was sent and when cav_1's feature of it left the relay (the fusion
        # node's input), both on this process's monotonic clock.
        self.t_sent: dict[int, float] = {}
        self.t_relayed: dict[int, float] = {}
        self.probe.node.create_subscription(
            CooperativeFeature, "/cav_1/feature",
            lambda m: self.t_relayed.setdefault(_ns(m.header.stamp), time.monotonic()),
            reliable_qos(100))
        self.pub_pose = {a: self.probe.node.create_publisher(PoseStamped, f"/{a}/pose",
                                                             reliable_qos(50)) for a in AGENTS}
        self.pub_cloud = {a: self.probe.node.create_publisher(
            PointCloud2, f"/{a}/lidar/points", sensor_qos(5)) for a in AGENTS}
        self.pub_cloud_tx = {a: self.probe.node.create_publisher(
            PointCloud2, f"/{a}/lidar/points_tx", sensor_qos(5)) for a in AGENTS}
        self.stamp = (time.time_ns() // 1_000_000_000) * 1_000_000_000
        try:
            self.wait_ready()
        except BaseException:
            self.close()
            raise

    @property
    def procs(self) -> tuple[NodeProcess, ...]:
        return (*self.enc.values(), self.fusion)

    def _encoder(self, agent: str) -> NodeProcess:
        i = self.info[agent]
        extra = {"feature_topic": "/cav_1/feature_tx"} if agent == "cav_1" else {}
        return NodeProcess("encoder", {**self.common, "agent_id": agent,
                                       "agent_type": i.agent_type,
                                       "sensor_height": float(i.sensor_height),
                                       "pose_wait_s": 0.5, **extra},
                           self.env, self.tmp, namespace=f"/{agent}")

    def _relay(self, tag: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"relay_{tag}.log", "a")  # noqa: SIM115 - closed with the process
        return subprocess.Popen([sys.executable, "-m", "v2x_ahd_ros.tools.relay", *args],
                                env=self.env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)

    def restart_relay(self, *extra: str) -> None:
        self.stop_relay(self.relay)
        self.relay = self._relay("feature", ["--map", "/cav_1/feature_tx:/cav_1/feature",
                                             *extra])
        node = self.probe.node
        # the probe itself also listens on feature_tx: 2 subscribers = probe + relay
        self.probe.spin_until(lambda: node.count_publishers("/cav_1/feature") == 1
                              and node.count_subscribers("/cav_1/feature_tx") == 2, 30,
                              "feature relay up", self.procs)

    @staticmethod
    def stop_relay(proc: subprocess.Popen) -> None:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)

    def wait_ready(self) -> None:
        node = self.probe.node
        ids = set(AGENTS) | {"cav_0/fusion"}

        def ready() -> bool:
            seen = {st.hardware_id for arr in self.diag for st in arr.status}
            return (ids <= seen and node.count_publishers("/cav_1/feature") == 1
                    and all(p.get_subscription_count() > 0 for p in self.pub_cloud.values()))
        self.probe.spin_until(ready, 120, "nodes and relay ready", self.procs)

    def step(self, n: int = 1, *, jump_back_s: float = 0.0, via_tx: bool = False,
             pose_offset: dict[str, np.ndarray] | None = None) -> list[int]:
        """Publish ``n`` sweeps of every agent at 10 Hz; returns their stamps."""
        stamps = []
        clouds = self.pub_cloud_tx if via_tx else self.pub_cloud
        self.stamp -= int(jump_back_s * 1e9)
        for _ in range(n):
            self.stamp += STEP
            t = time.monotonic()
            for a in AGENTS:
                T = self.frame.poses[a].copy()
                if pose_offset and a in pose_offset:
                    T[:3, 3] += pose_offset[a]
                self.pub_pose[a].publish(pose_msg(T, self.stamp))
            self.probe.spin_for(0.01)
            for a in AGENTS:
                clouds[a].publish(cloud_msg(self.frame.clouds[a], self.stamp, f"{a}/lidar"))
            stamps.append(self.stamp)
            self.t_sent[self.stamp] = time.monotonic()
            self.probe.spin_for(max(0.0, 0.1 - (time.monotonic() - t)))
        return stamps

    def settle(self, s: float = 1.0) -> None:
        self.probe.spin_for(s)

    def wait_for(self, stamp: int, timeout: float = 5.0) -> None:
        """Until the frame of ``stamp`` (and its agent count) came back, then a short settle."""
        # A loaded CPU may drop that very sweep at the encoder (counted there): then the time
        # out just ends the wait; the assertions look at what came back.
        deadline = time.monotonic() + timeout
        while stamp not in self.by_stamp() and time.monotonic() < deadline:
            self.probe.spin_for(0.05)
            dead = [p for p in self.procs if not p.alive() and p.proc.returncode != -9]
            assert not dead, [p.log()[-2000:] for p in dead]
        self.probe.spin_for(0.3)

    def by_stamp(self) -> dict[int, int]:
        """Fused agent count per detection stamp (both topics are published in that order)."""
        n = min(len(self.dets), len(self.fused))
        return {d.header.stamp.sec * 1_000_000_000 + d.header.stamp.nanosec: f.data
                for d, f in zip(self.dets[:n], self.fused[:n], strict=True)}

    def values(self, hw: str) -> dict[str, str]:
        n = len(self.diag)
        self.probe.spin_until(lambda: len(self.diag) >= n + 2 * len(self.procs), 10,
                              "fresh diagnostics")
        return diag_values(self.diag, hw)

    def settled_values(self, timeout: float = 15.0) -> dict[str, dict[str, str]]:
        """Diagnostics of every encoder once each has dealt with every cloud it received
        (published or dropped): a loaded CPU may still be working off queued sweeps, whose
        late features would otherwise count in the next measurement."""
        deadline = time.monotonic() + timeout
        while True:
            vals = {a: self.values(a) for a in AGENTS}
            if all(_n(v, "count/received") == _n(v, "count/published") + sum(
                    _n(v, k) for k in v if k.startswith("drop/")) for v in vals.values()):
                return vals
            assert time.monotonic() < deadline, vals
            self.probe.spin_for(0.3)

    def close(self) -> list[int]:
        codes = [p.stop() for p in self.procs]
        self.stop_relay(self.relay)
        self.probe.close()
        return codes


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("faults"))
    try:
        # Running in full before any fault: three frames in a row with every agent (the first
        # sweeps after start-up may come late while the processes settle).
        r.wait_for(r.step(10)[-1], 30)
        for _ in range(6):
            if list(r.by_stamp().values())[-3:] == [3, 3, 3]:
                break
            r.wait_for(r.step(5)[-1])
        assert list(r.by_stamp().values())[-3:] == [3, 3, 3], (
            r.by_stamp(), {h: r.values(h) for h in (*AGENTS, "cav_0/fusion")})
    except BaseException:
        r.close()            # a failed set-up never reaches the teardown below
        raise
    yield r
    codes = r.close()
    assert codes == [0] * len(codes), [p.log()[-1500:] for p in r.procs]


def _n(v: dict[str, str], key: str) -> int:
    return int(v.get(key, "0"))


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_encoder_killed_and_restarted(rig: Rig) -> None:
    rig.enc["cav_1"].proc.send_signal(signal.SIGKILL)
    rig.enc["cav_1"].proc.wait(10)
    rig.enc["cav_1"].stop()
    dead = rig.step(10)
    rig.wait_for(dead[-1])
    fused = rig.by_stamp()
    got = [fused.get(s) for s in dead[3:]]
    # degraded, not stalled: every frame out, none with the dead agent (a loaded CPU may make
    # another agent's sweep stale for a frame)
    assert None not in got and max(got) <= 2 and got.count(2) >= 5, (
        [fused.get(s) for s in dead], len(rig.dets), len(rig.fused), rig.values("cav_0/fusion"),
        rig.values("cav_0"))
    rig.enc["cav_1"] = rig._encoder("cav_1")
    n_f1 = len(rig.f1)
    deadline = time.monotonic() + 90
    while len(rig.f1) == n_f1:                                   # until its first feature
        assert time.monotonic() < deadline, rig.enc["cav_1"].log()[-2000:]
        assert rig.enc["cav_1"].alive(), rig.enc["cav_1"].log()[-2000:]
        rig.step(1)
    first = _ns(rig.f1[n_f1].header.stamp)
    last = rig.step(14)[-1]
    rig.wait_for(last, 15.0)          # the restart's start-up load may have delayed everyone
    fused = rig.by_stamp()
    later = sorted(s for s in fused if s >= first)
    # How late cav_1's feature reached the fusion node's input after its sweep was sent: one
    # that came later than the fusion window (wait_s) cannot be fused and is counted stale.
    late = {s: rig.t_relayed.get(s, float("inf")) - rig.t_sent[s] for s in later}
    print(f"fault kill/restart: agents fused while cav_1 dead {[fused.get(s) for s in dead]}, "
          f"from its first feature on {[fused[s] for s in later]}, its features reached the "
          f"fusion node after (s) {[round(late[s], 3) for s in later]}")
    # Fused from its first feature that reached the fusion node in time, and from then on: the
    # restarted agent is believed at once (no lock-out of a new publisher, its sequence or
    # pose history). A freshly started process and its discovery by the relay may make its
    # first features late on a loaded CPU; those are not the fusion node's to fuse.
    timely = [s for s in later if late[s] < WAIT_S]
    assert timely, ({s: fused[s] for s in later}, late)
    in_time = later.index(timely[0])
    back_in = next((i for i, s in enumerate(later) if fused[s] == 3), None)
    print(f"fault kill/restart: cav_1's first feature in time {in_time} frames after its first "
          f"one, fused again {back_in} frames after its first one")
    # (one frame of slack: a fusion node busy with the previous frame may take the feature just
    # after the window's timer fired)
    assert back_in is not None and back_in <= in_time + 1, (
        {s: fused[s] for s in later}, late, rig.values("cav_0"), rig.values("cav_0/fusion"))
    # and stays fused (a freshly started process may still be slow on one sweep, then stale)
    assert sum(fused[s] == 3 for s in later[back_in + 1:back_in + 4]) >= 2, (
        {s: fused[s] for s in later}, late)


def test_link_delay_300ms(rig: Rig) -> None:
    rig.restart_relay("--delay-ms", "300")
    v0, e0 = rig.values("cav_0/fusion"), rig.values("cav_0")
    n_det = len(rig.dets)
    stamps = rig.step(20)
    rig.wait_for(stamps[-1])
    v1, e1 = rig.values("cav_0/fusion"), rig.values("cav_0")
    fused = rig.by_stamp()
    # the ego's pace is kept: one frame per ego feature (a loaded CPU may drop ego sweeps at
    # the encoder, counted there), none lost waiting for the late agent
    ego = _n(e1, "count/published") - _n(e0, "count/published")
    assert ego >= 10 and len(rig.dets) - n_det == ego, (len(rig.dets) - n_det, ego, v0, v1)
    # without the late agent; when the ego's own encoder lags by more than the delay margin
    # a late feature is within max_age of the ego sweep again and rightly fused
    got = [fused[s] for s in stamps[5:] if s in fused]
    print(f"fault 300 ms delay: {len(rig.dets) - n_det} frames for {ego} ego features, agents "
          f"fused {[fused.get(s) for s in stamps]}, stale drops "
          f"+{_n(v1, 'drop/stale') - _n(v0, 'drop/stale')}")
    assert got.count(2) >= 0.6 * len(got), {s: fused.get(s) for s in stamps}
    # every late feature of cav_1 is counted (stale: older than max_age behind the ego)
    assert _n(v1, "drop/stale") - _n(v0, "drop/stale") >= 8, (v0, v1)
    rig.restart_relay()
    # The new relay's writer must also be matched by the fusion node's reader (DDS discovery,
    # slower on a loaded machine): step until three agents fuse again, for at most 3 s.
    ok: list[int] = []
    for _ in range(5):
        ok += rig.step(6)
        rig.wait_for(ok[-1])
        fused = rig.by_stamp()
        if [fused.get(s) for s in ok[-5:]].count(3) >= 3:
            break
    assert [fused.get(s) for s in ok[-5:]].count(3) >= 3, {s: fused.get(s) for s in ok}


def test_loss_20pct_on_best_effort_clouds(rig: Rig) -> None:
    maps = [x for a in AGENTS for x in ("--map", f"/{a}/lidar/points_tx:/{a}/lidar/points")]
    relay = rig._relay("clouds", [*maps, "--best-effort", "--loss", "0.2", "--seed", "3"])
    node = rig.probe.node
    try:
        rig.probe.spin_until(lambda: all(node.count_subscribers(f"/{a}/lidar/points_tx") == 1
                                         for a in AGENTS), 30, "cloud relay up", rig.procs)
        rig.settle(1.0)
        before = rig.settled_values()
        n_det = len(rig.dets)
        stamps = rig.step(40, via_tx=True)
        rig.settle(1.5)
    finally:
        relay.send_signal(signal.SIGINT)
        relay.wait(10)
    table = (rig.tmp / "relay_clouds.log").read_text()
    # Encoders first (a loaded CPU may still work off queued sweeps), then the fusion: the ego
    # feature published last fires its frame wait_s later, after `after` was read. A frame
    # that never comes still fails the exact count below, only 10 s later.
    after = rig.settled_values()
    want = _n(after["cav_0"], "count/published") - _n(before["cav_0"], "count/published")
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and not (len(rig.dets) - n_det >= want
                                               and len(rig.fused) >= len(rig.dets)):
        rig.probe.spin_for(0.1)
    forwarded, dropped = {}, {}
    for line in table.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[0].endswith("/lidar/points"):
            forwarded[parts[0]], dropped[parts[0]] = int(parts[2]), int(parts[3])
    assert sum(dropped.values()) >= 0.1 * 3 * 40, table            # the loss is real
    ego_pub = {a: _n(after[a], "count/published") - _n(before[a], "count/published")
               for a in AGENTS}
    for a in AGENTS:
        got = _n(after[a], "count/received") - _n(before[a], "count/received")
        assert got == forwarded[f"/{a}/lidar/points"], (a, got, table)   # nothing else lost
        drops = sum(_n(after[a], k) - _n(before[a], k) for k in after[a] if k.startswith("drop/"))
        assert ego_pub[a] + drops == got, (a, before[a], after[a])      # each one accounted
    fused = rig.by_stamp()
    frames = [s for s in stamps if s in fused]
    print(f"fault 20% cloud loss: relay forwarded {forwarded}, dropped {dropped}; ego frames "
          f"{len(frames)} = ego features {ego_pub['cav_0']}; agents fused "
          f"{[fused[s] for s in frames]}")
    # every ego sweep that arrived gave exactly one frame, with whoever else arrived
    assert len(rig.dets) - n_det == ego_pub["cav_0"] == len(frames)
    assert {fused[s] for s in frames} <= {1, 2, 3} and 3 in {fused[s] for s in frames}


def test_pose_jump_5m(rig: Rig) -> None:
    v0 = rig.values("cav_1")
    n_f1 = len(rig.f1)
    ok = rig.step(3)
    jumped = rig.step(6, pose_offset={"cav_1": np.array([5.0, 0.0, 0.0])})
    rig.wait_for(jumped[-1])
    v1 = rig.values("cav_1")
    n_jump = _n(v1, "drop/pose_jump") - _n(v0, "drop/pose_jump")
    assert n_jump == 1, v1
    sent = {m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec: m
            for m in rig.f1[n_f1:]}
    assert jumped[0] not in sent                 # the jump's sweep is not shared
    assert all(s in sent for s in ok + jumped[1:])
    print(f"fault 5 m pose jump: pose_jump drops +{n_jump}; cav_1 features sent for "
          f"{sum(s in sent for s in ok + jumped)} of {len(ok + jumped)} sweeps (not the jump's)")
    # later sweeps carry the new position (a re-localization is believed after one sweep)
    x = sent[jumped[-1]].sensor_pose.position.x
    assert abs(x - (rig.frame.poses["cav_1"][0, 3] + 5.0)) < 1e-6
    fused = rig.by_stamp()
    # fusion goes on (that frame may use cav_1's previous sweep, within max_age); afterwards
    # cav_1 is fused at its new position
    present = [s for s in jumped[1:] if s in fused]        # an ego sweep may be dropped (load)
    assert len(present) >= 4 and 3 in [fused[s] for s in present[-3:]], [
        fused.get(s) for s in jumped]


def test_clock_jumps_backwards(rig: Rig) -> None:
    v0 = {h: rig.values(h) for h in ("cav_0", "cav_0/fusion")}
    rig.step(3)
    back = rig.step(10, jump_back_s=5.0)        # a bag loop restarting 5 s earlier
    rig.wait_for(back[-1])
    v1 = {h: rig.values(h) for h in ("cav_0", "cav_0/fusion")}
    for h in v0:
        assert _n(v1[h], "count/clock_jump_back") - _n(v0[h], "count/clock_jump_back") == 1, v1
    fused = rig.by_stamp()
    resets = {h: _n(v1[h], "count/clock_jump_back") - _n(v0[h], "count/clock_jump_back")
              for h in v0}
    print(f"fault clock 5 s back: clock_jump_back counts {resets}, agents fused after the "
          f"jump {[fused.get(s) for s in back]}")
    assert all(s in fused for s in back[1:]), [s in fused for s in back]
    tail = [fused[s] for s in back[3:]]
    assert tail.count(3) >= len(tail) - 2, {s: fused[s] for s in back}
