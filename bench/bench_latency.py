#!/usr/bin/env python3
"""End-to-end latency of the cooperative pipeline on this machine (CPU), per stage, plus DDS.

1. In-process core pipeline (the same stages as bench/gpu_bench.py) for the compact and paper
   configs (random-init weights: latency does not depend on training) with 1, 2, 3 and 5 agents:
   pillars, encoder, compress, serialize (codec), decode, warp, fuse, head, NMS.
2. ROS 2 serialization of the CooperativeFeature (``serialize_message`` / ``deserialize_message``)
   and its DDS transport between two processes (FastDDS profile of config/fastdds.xml,
   localhost discovery; one-way = half the round trip of an echo process), next to a raw
   PointCloud2 of the same sweep (what early fusion would send).

End-to-end = agent side (one agent; agents encode in parallel on their own computers)
+ rclpy serialize + transport + deserialize + ego side with every agent's feature.

    .venv/bin/python bench/bench_latency.py                 # full table (a few minutes)
    .venv/bin/python bench/bench_latency.py --configs compact --agents 1,3 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import gpu_bench  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

ECHO = textwrap.dedent("""
    import sys, rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from v2x_ahd_msgs.msg import CooperativeFeature
    from sensor_msgs.msg import PointCloud2
    rclpy.init()
    n = Node("bench_echo")
    q = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    for cls, name in ((CooperativeFeature, "feature"), (PointCloud2, "cloud")):
        pub = n.create_publisher(cls, f"/bench/pong_{name}", q)
        n.create_subscription(cls, f"/bench/ping_{name}", lambda b, p=pub: p.publish(b), q,
                              raw=True)
    print("ready", flush=True)
    try:
        rclpy.spin(n)
    except (KeyboardInterrupt, Exception):
        pass
""")


def ros_stages(fields: dict, cloud: np.ndarray, repeats: int, domain: int) -> dict:
    """rclpy (de)serialization of one feature and the DDS one-way time of feature and cloud."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2, PointField
    from v2x_ahd_msgs.msg import CooperativeFeature

    from v2x_ahd_ros.convert.pointcloud import CloudClasses, cloud_msg
    from v2x_ahd_ros.features import fields_from_msg, fill_feature_msg
    from v2x_ahd_ros.nodes.testing import ros_test_env

    out: dict = {}
    ser, deser = [], []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        raw = serialize_message(fill_feature_msg(CooperativeFeature(), fields))
        t1 = time.perf_counter()
        fields_from_msg(deserialize_message(raw, CooperativeFeature))
        t2 = time.perf_counter()
        ser.append((t1 - t0) * 1e3)
        deser.append((t2 - t1) * 1e3)
    out["ros_serialize"] = float(np.median(ser[1:]))
    out["ros_deserialize"] = float(np.median(deser[1:]))
    out["feature_msg_bytes"] = len(raw)
    cmsg = cloud_msg(CloudClasses.from_message_classes(PointCloud2, PointField), cloud, 0,
                     "lidar")
    craw = serialize_message(cmsg)
    out["cloud_msg_bytes"] = len(craw)

    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    echo = subprocess.Popen([sys.executable, "-c", ECHO], env=env, stdout=subprocess.PIPE,
                            text=True)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Node("bench_ping", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        assert echo.stdout.readline().strip() == "ready"
        q = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        for cls, name, payload in ((CooperativeFeature, "feature", raw),
                                   (PointCloud2, "cloud", craw)):
            got: list[float] = []
            pub = node.create_publisher(cls, f"/bench/ping_{name}", q)
            node.create_subscription(cls, f"/bench/pong_{name}",
                                     lambda _b, g=got: g.append(time.perf_counter()), q, raw=True)
            deadline = time.monotonic() + 20
            while (pub.get_subscription_count() == 0 or node.count_publishers(
                    f"/bench/pong_{name}") == 0) and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
            ex.spin_once(timeout_sec=0.3)
            rtt = []
            for _ in range(repeats + 2):
                n0 = len(got)
                t0 = time.perf_counter()
                pub.publish(payload)
                end = time.monotonic() + 5
                while len(got) == n0 and time.monotonic() < end:
                    ex.spin_once(timeout_sec=0.001)
                if len(got) > n0:
                    rtt.append((got[-1] - t0) * 1e3)
            out[f"transport_{name}"] = float(np.median(rtt[2:]) / 2) if len(rtt) > 2 else np.nan
            out[f"transport_{name}_received"] = f"{len(rtt)}/{repeats + 2}"
    finally:
        echo.send_signal(2)
        echo.wait(10)
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    return out


def nodes_e2e(cfg_name: str, n_agents: int, frames: int, period_s: float, data: str | None,
              domain: int) -> dict:
    """Real encoder nodes + fusion node (separate processes, random-init checkpoint of
    ``cfg_name``): sweep stamp -> detections published, as the fusion node reports it."""
    import tempfile

    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float64
    from vision_msgs.msg import Detection3DArray

    from v2x_ahd_ros.config import load_config
    from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
    from v2x_ahd_ros.nodes.testing import NodeProcess, Probe, cloud_msg, pose_msg, ros_test_env
    from v2x_ahd_ros.runtime.profiling import bench_clouds
    from v2x_ahd_ros.runtime.testing import make_random_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="bench_nodes_"))
    ck = make_random_checkpoint(tmp / f"{cfg_name}.pt", load_config(ROOT / "config" /
                                                                     f"{cfg_name}.yaml"),
                                lively=False, with_teacher=False)
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    agents = [f"cav_{k}" for k in range(n_agents)]
    common = {"checkpoint": str(ck), "device": "cpu", "threads": 1}
    procs = [NodeProcess("encoder", {**common, "agent_id": a}, env, tmp, namespace=f"/{a}")
             for a in agents]
    procs.append(NodeProcess("fusion", {**common, "ego_id": "cav_0", "agents": agents,
                                        "wait_s": 1.0}, env, tmp, namespace="/cav_0"))
    probe = Probe(domain, "bench_probe")
    lat = probe.collect(Float64, "/cav_0/fusion_node/latency_ms")
    dets = probe.collect(Detection3DArray, "/cav_0/detections")
    pub_c = {a: probe.node.create_publisher(PointCloud2, f"/{a}/lidar/points", sensor_qos(2))
             for a in agents}
    pub_p = {a: probe.node.create_publisher(PoseStamped, f"/{a}/pose", reliable_qos(10))
             for a in agents}
    clouds, poses, _ = bench_clouds(n_agents, data_dir=data)
    try:
        probe.spin_until(lambda: all(p.get_subscription_count() for p in pub_c.values())
                         and all(p.get_subscription_count() for p in pub_p.values()), 180,
                         "nodes ready", tuple(procs))
        probe.spin_for(2.0)
        for _ in range(frames):
            stamp = time.time_ns()
            n0 = len(dets)
            for a, T in zip(agents, poses, strict=True):
                pub_p[a].publish(pose_msg(T, stamp))
            for a, c in zip(agents, clouds, strict=True):
                pub_c[a].publish(cloud_msg(c, stamp, f"{a}/lidar"))
            probe.spin_until(lambda n0=n0: len(dets) > n0, 60, "detections", tuple(procs))
            probe.spin_for(period_s)
        probe.spin_for(0.2)
    finally:
        codes = [p.stop() for p in procs]
        probe.close()
    v = np.array([m.data for m in lat[1:]])          # the first frame pays one-off costs
    return {"config": cfg_name, "agents": n_agents, "frames": len(v), "exit_codes": codes,
            "p50": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default="compact,paper")
    ap.add_argument("--agents", default="1,2,3,5")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--no-dds", action="store_true", help="skip the ROS/DDS measurements")
    ap.add_argument("--nodes", default="", help="also run the real nodes: 'compact:1,3' = "
                    "1 and 3 encoder nodes + the fusion node, sweep stamp -> detections")
    ap.add_argument("--node-frames", type=int, default=8)
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    dev = torch.device("cpu")
    print(f"bench_latency: CPU, torch {torch.__version__}, {a.threads} threads, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}", flush=True)
    data = a.data if Path(a.data).is_dir() else None
    rows = []
    for c in a.configs.split(","):
        rows += gpu_bench.run(c.strip(), [int(x) for x in a.agents.split(",")], dev, a.repeats,
                              a.warmup, data)
    print()
    print(f"core pipeline, median wall ms per stage ({a.repeats} repeats, CPU, {a.threads} "
          f"threads, load average now {os.getloadavg()[0]:.1f}); e2e_cpu = process CPU ms:")
    print(gpu_bench.table(rows))
    if not a.no_dds:
        from v2x_ahd_ros.config import load_config
        from v2x_ahd_ros.model.detector import V2XAHD
        from v2x_ahd_ros.runtime.profiling import StagedPipeline, StageTimes, bench_clouds

        clouds, poses, _ = bench_clouds(1, data_dir=data)
        print("\nROS 2 serialization and DDS transport (one-way, between two processes):")
        per_cfg = {}
        for i, c in enumerate(dict.fromkeys(r["config"] for r in rows)):
            cfg = load_config(ROOT / "config" / f"{c}.yaml")
            pipe = StagedPipeline(V2XAHD(cfg, with_teacher=False), cfg, dev)
            fields, _ = pipe.agent_side(clouds[0], poses[0], 1.8, StageTimes())
            r = ros_stages(fields, clouds[0], max(a.repeats, 10), 150 + os.getpid() % 50 + i)
            per_cfg[c] = r
            print(f"  {c}: feature msg {r['feature_msg_bytes'] / 1024:.1f} KiB: serialize "
                  f"{r['ros_serialize']:.2f} ms, deserialize {r['ros_deserialize']:.2f} ms, "
                  f"transport {r['transport_feature']:.2f} ms ({r['transport_feature_received']}"
                  f" echoed); raw PointCloud2 {r['cloud_msg_bytes'] / 1024:.0f} KiB: transport "
                  f"{r['transport_cloud']:.2f} ms")
        print("\nend-to-end with DDS (agent + serialize + transport + deserialize + ego side):")
        print(f"  {'config':8} {'A':>2} {'e2e ms':>8} {'bytes to ego':>13}")
        for r in rows:
            d = per_cfg[r["config"]]
            r["e2e_dds"] = (r["agent_side"] + d["ros_serialize"] + d["transport_feature"]
                            + d["ros_deserialize"] * r["agents"] + r["ego_side"])
            r["bytes_to_ego"] = d["feature_msg_bytes"] * (r["agents"] - 1)
            print(f"  {r['config']:8} {r['agents']:>2} {r['e2e_dds']:8.1f} "
                  f"{r['bytes_to_ego']:13d}")
    if a.nodes:
        cfg_name, counts = a.nodes.split(":")
        print(f"\nreal nodes over DDS ({cfg_name}, one process per encoder + fusion, "
              f"threads 1 each, {a.node_frames} sweeps, first dropped):")
        for i, n in enumerate(int(x) for x in counts.split(",")):
            r = nodes_e2e(cfg_name, n, a.node_frames, 0.5, data, 160 + os.getpid() % 40 + i)
            rows.append({"nodes_e2e": r})
            print(f"  {cfg_name} A={n}: latency p50 {r['p50']:.1f} ms, p95 {r['p95']:.1f} ms, "
                  f"max {r['max']:.1f} ms over {r['frames']} sweeps; exit codes {r['exit_codes']}",
                  flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
