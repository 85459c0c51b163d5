"""Soak: 5 agents (4 CAVs + 1 RSU) at 10 Hz from a looping bag through the real node suite.

Five encoder nodes and the ego's fusion node (cav_0), each its own process over DDS, with the
shipped compact checkpoint on the CPU, are fed by ``v2x-ahd-play --loop --restamp`` (stamps keep
running forward across loops) for ``--minutes``. Every ``--sample-s`` the resident memory
(VmRSS) of every process is read from /proc. At the end the player stops, the nodes drain, the
last /diagnostics of each node is read and the nodes are stopped with SIGINT. Printed:

* memory: RSS at warm-up end and at the end, and the least-squares slope (MB/min) after warm-up
  (``--warmup-s``; the first minute by default: allocator pools, caches, DDS history fill up);
* crashes: nodes that exited on their own, or not with status 0 after SIGINT;
* a ledger per agent: clouds played = clouds the encoder received + ``dds_lost`` (counted by
  the node from gaps in the publisher's sequence numbers); received = features published +
  dropped (by reason, e.g. ``queue_overflow`` when the CPU cannot keep up, ``missing_pose``) +
  still queued at the end; and the fusion node's frames and drops. ``unaccounted`` must be 0.

    PYTHONPATH=. .venv/bin/python bench/soak.py --minutes 10 > /tmp/soak10.txt   # ~11 min
    PYTHONPATH=. .venv/bin/python bench/soak.py --minutes 1 --warmup-s 20        # ~1.5 min

The bag is generated once by the simulator (seed 5, 4 CAVs + 1 RSU, 40 frames = 4 s) into the
work directory unless ``--bag`` is given. test/test_soak.py runs the 1-minute version.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
print = functools.partial(print, flush=True)  # noqa: A001 - progress when piped to a file

AGENTS = ("cav_0", "cav_1", "cav_2", "cav_3", "rsu_0")
EGO = "cav_0"


@dataclass
class SoakResult:
    minutes: float
    wall_s: float
    rss_mb: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # t_s, MB
    slope_mb_per_min: dict[str, float] = field(default_factory=dict)
    crashed: dict[str, int] = field(default_factory=dict)       # label -> exit code
    exit_codes: dict[str, int] = field(default_factory=dict)
    played: dict[str, int] = field(default_factory=dict)        # agent -> clouds played
    diag: dict[str, dict[str, str]] = field(default_factory=dict)
    detections: int = 0
    ledger: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def unaccounted(self) -> int:
        return sum(abs(v.get("unaccounted", 0)) for v in self.ledger.values())


def make_bag(path: Path, frames: int = 40, seed: int = 5) -> Path:
    """The soak's 5-agent scene (4 CAVs + 1 RSU), generated once by the simulator."""
    if not (path / "metadata.yaml").is_file():
        subprocess.run([sys.executable, "-m", "v2x_ahd_ros.sim.cli", "generate", "--out",
                        str(path), "--seed", str(seed), "--frames", str(frames), "--cavs", "4",
                        "--rsus", "1", "--force"], check=True, cwd=REPO,
                       stdout=subprocess.DEVNULL)
    return path


def rss_mb(pid: int) -> float:
    """Resident set size of a process in MB (VmRSS from /proc; nan when gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        pass
    return float("nan")


def slope_per_min(series: list[tuple[float, float]], after_s: float) -> float:
    """Least-squares slope (MB/min) of the samples taken after ``after_s``."""
    pts = np.array([(t, v) for t, v in series if t >= after_s and np.isfinite(v)])
    if len(pts) < 3:
        return float("nan")
    return float(np.polyfit(pts[:, 0] / 60.0, pts[:, 1], 1)[0])


def _ival(d: dict[str, str], key: str) -> int:
    try:
        return int(d.get(key, "0"))
    except ValueError:
        return 0


def ledger(played: dict[str, int], diag: dict[str, dict[str, str]]) -> dict[str, dict[str, int]]:
    """Every cloud of every agent and every ego sweep, by where it ended (see module doc)."""
    out: dict[str, dict[str, int]] = {}
    for a, n_played in played.items():
        d = diag.get(a, {})
        received = _ival(d, "count/received")
        drops = {k[5:]: _ival(d, k) for k in d if k.startswith("drop/")}
        lost = drops.pop("dds_lost", 0)         # never reached the node (counted by gaps)
        published = _ival(d, "count/published")
        queued = _ival(d, "count/queued")
        row = {"played": n_played, "received": received, "dds_lost": lost,
               "published": published, "dropped": sum(drops.values()), "queued": queued}
        row["unaccounted"] = (n_played - received - lost) + (
            received - published - row["dropped"] - queued)
        row.update({f"drop:{k}": v for k, v in drops.items()})
        out[a] = row
    f = diag.get(f"{EGO}/fusion", {})
    fdrops = {k[5:]: _ival(f, k) for k in f if k.startswith("drop/")}
    out["fusion"] = {"frames": _ival(f, "count/frames"), "dropped": sum(fdrops.values()),
                     **{f"drop:{k}": v for k, v in fdrops.items()}}
    return out


def run_soak(minutes: float, *, workdir: Path, bag: Path | None = None,
             checkpoint: Path = REPO / "checkpoints" / "compact.pt", warmup_s: float = 60.0,
             sample_s: float = 5.0, domain: int | None = None, rate: float = 1.0,
             extra_player_args: tuple[str, ...] = ()) -> SoakResult:
    """Run the soak (see the module docstring) and return its figures."""
    from diagnostic_msgs.msg import DiagnosticArray
    from vision_msgs.msg import Detection3DArray

    from v2x_ahd_ros.nodes.testing import NodeProcess, Probe, ros_test_env

    workdir.mkdir(parents=True, exist_ok=True)
    bag = make_bag(workdir / "soak_bag") if bag is None else bag
    from v2x_ahd_ros.bag.reader import BagReader

    infos = {a.name: a for a in BagReader(bag).agents}
    missing = [a for a in AGENTS if a not in infos]
    if missing:
        raise SystemExit(f"{bag}: agents {missing} missing (has {sorted(infos)})")
    domain = domain if domain is not None else 60 + os.getpid() % 100
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]               # the probe joins the same graph
    common = {"checkpoint": str(checkpoint), "device": "cpu", "threads": 1}
    procs: dict[str, NodeProcess] = {}
    for a in AGENTS:
        i = infos[a]
        procs[a] = NodeProcess("encoder", {**common, "agent_id": a, "agent_type": i.agent_type,
                                           "sensor_height": float(i.sensor_height)},
                               env, workdir, namespace=f"/{a}")
    procs[f"{EGO}/fusion"] = NodeProcess(
        "fusion", {**common, "ego_id": EGO, "agents": list(AGENTS)}, env, workdir,
        namespace=f"/{EGO}")
    probe = Probe(domain, "soak_probe")
    diags = probe.collect(DiagnosticArray, "/diagnostics")
    dets = probe.collect(Detection3DArray, f"/{EGO}/detections")
    res = SoakResult(minutes=minutes, wall_s=0.0)
    player = None
    try:
        def ready() -> bool:
            seen = {st.hardware_id for arr in diags for st in arr.status}
            return set(procs) <= seen
        probe.spin_until(ready, 180, "all nodes ready", tuple(procs.values()))
        topics = [*(infos[a].points_topic for a in AGENTS),
                  *(infos[a].pose_topic for a in AGENTS)]
        plog = open(workdir / "player.log", "w")  # noqa: SIM115 - closed below
        player = subprocess.Popen(
            [sys.executable, "-m", "v2x_ahd_ros.tools.play", str(bag), "--loop", "--restamp",
             "--rate", str(rate), "--topics", *topics, "--wait-for-subscribers", "30",
             "--duration", str(minutes * 60.0), *extra_player_args],
            env=env, cwd=REPO, stdout=plog, stderr=subprocess.STDOUT)
        labels = {**{k: p.proc.pid for k, p in procs.items()}, "player": player.pid}
        t0 = time.monotonic()
        next_sample = t0
        while player.poll() is None:
            now = time.monotonic()
            if now >= next_sample:
                for k, pid in labels.items():
                    res.rss_mb.setdefault(k, []).append((now - t0, rss_mb(pid)))
                next_sample += sample_s
            for k, p in procs.items():
                if not p.alive() and k not in res.crashed:
                    res.crashed[k] = int(p.proc.returncode)
            probe.spin_for(0.2)
            if now - t0 > minutes * 60.0 + 120:
                player.send_signal(signal.SIGINT)
        res.wall_s = time.monotonic() - t0
        plog.close()
        # Drain: queued sweeps finish, then two diagnostics periods for the final counters.
        probe.spin_for(3.0)
        n0 = len(diags)
        probe.spin_until(lambda: len(diags) >= n0 + 2 * len(procs), 10, "final diagnostics")
        for arr in diags:
            for st in arr.status:
                res.diag[st.hardware_id] = {kv.key: kv.value for kv in st.values}
        res.played = _played(workdir / "player.log", infos)
        res.detections = len(dets)
    finally:
        if player is not None and player.poll() is None:
            player.kill()
        for k, p in procs.items():
            alive = p.alive()
            code = p.stop()
            res.exit_codes[k] = code
            if not alive and k not in res.crashed:
                res.crashed[k] = code
            elif alive and code != 0:
                res.crashed[k] = code
        probe.close()
    for k, series in res.rss_mb.items():
        res.slope_mb_per_min[k] = slope_per_min(series, warmup_s)
    res.ledger = ledger(res.played, res.diag)
    return res


def _played(log: Path, infos: dict[str, Any]) -> dict[str, int]:
    """Clouds published per agent, from the player's summary table."""
    counts: dict[str, int] = {}
    for line in log.read_text(errors="replace").splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    return {a: counts.get(infos[a].points_topic, 0) for a in AGENTS}


def report(res: SoakResult, warmup_s: float) -> str:
    lines = [f"soak: {len(AGENTS)} agents at 10 Hz, {res.minutes:g} min requested, "
             f"{res.wall_s:.0f} s played; {res.detections} ego detection messages"]
    lines.append(f"| process | RSS at {warmup_s:.0f} s (MB) | RSS at end (MB) | "
                 f"slope after warm-up (MB/min) |")
    lines.append("|---|---|---|---|")
    for k, series in res.rss_mb.items():
        after = [v for t, v in series if t >= warmup_s and np.isfinite(v)]
        first = after[0] if after else float("nan")
        last = after[-1] if after else float("nan")
        lines.append(f"| {k} | {first:.1f} | {last:.1f} | {res.slope_mb_per_min[k]:+.2f} |")
    lines.append(f"crashes: {res.crashed or 0}; exit codes after SIGINT: {res.exit_codes}")
    lines.append("ledger (clouds per agent; frames for the fusion node):")
    for k, row in res.ledger.items():
        lines.append(f"  {k}: " + ", ".join(f"{kk}={vv}" for kk, vv in row.items()))
    lines.append(f"unaccounted: {res.unaccounted}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--warmup-s", type=float, default=60.0)
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--bag", type=Path, default=None)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="soak_") as tmp:
        workdir = args.workdir or Path(tmp)
        res = run_soak(args.minutes, workdir=workdir, bag=args.bag, warmup_s=args.warmup_s,
                       sample_s=args.sample_s)
        print(report(res, args.warmup_s))
        if args.json:
            args.json.write_text(json.dumps(res.__dict__, default=str, indent=1))
    ok = not res.crashed and res.unaccounted == 0 and all(
        s < 1.0 for s in res.slope_mb_per_min.values() if np.isfinite(s))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
