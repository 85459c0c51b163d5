"""v2x-ahd-launch and its Launcher class with real processes.

Mechanics (log forwarding, readiness from the ROS graph, SIGINT -> SIGTERM escalation, a dying
node) are exercised with a tiny real rclpy node written to a temp dir, which starts in about a
second; the CLI is exercised with the real encoder/fusion nodes on a tiny random-init checkpoint.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from v2x_ahd_ros.tools import ros_environment
from v2x_ahd_ros.tools.launch import Launcher, NodeDied, NodeSpec, node_specs_for_bag

REPO = Path(__file__).resolve().parents[1]

STUB = textwrap.dedent('''
    """A minimal real node: echoes /<ns>/in to /<ns>/out; behaviour set by parameters."""
    import signal, sys, time
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_msgs.msg import String

    def main():
        rclpy.init(args=sys.argv)
        node = rclpy.create_node("stub_node")
        die_after = node.declare_parameter("die_after", 0.0).value
        if node.declare_parameter("stubborn", False).value:   # after rclpy's own handlers
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        pub = node.create_publisher(String, "out", 10)
        node.create_subscription(String, "in", lambda m: pub.publish(m), 10)
        print("stub up", node.get_namespace(), flush=True)
        t0 = time.monotonic()
        try:
            while rclpy.ok():
                rclpy.spin_once(node, timeout_sec=0.05)
                if die_after and time.monotonic() - t0 > die_after:
                    print("stub dying on purpose", flush=True)
                    sys.exit(3)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        print("stub clean exit", flush=True)
        node.destroy_node()
        rclpy.try_shutdown()

    main()
''')


def _domain(offset: int) -> int:
    return 120 + (os.getpid() * 7 + 50 + offset) % 100


@pytest.fixture
def stub_env(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "stub_node.py").write_text(STUB)
    env = ros_environment(for_child=True)
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), str(REPO), env.get("PYTHONPATH", "")])
    return env


def _stub(label: str, ns: str, **params: object) -> NodeSpec:
    return NodeSpec(label=label, module="stub_node", namespace=ns, node_name="stub_node",
                    params=dict(params), publishes=(f"{ns}/out",), subscribes=(f"{ns}/in",))


class _Lines:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, line: str) -> None:
        with self.lock:
            self.lines.append(line)

    def text(self) -> str:
        with self.lock:
            return "\n".join(self.lines)


def test_launcher_ready_forwards_logs_and_stops_cleanly(stub_env: dict[str, str]) -> None:
    log = _Lines()
    # c must subscribe to a topic of a: true only once its input is remapped to a's output.
    unlinked = NodeSpec(label="stub c", module="stub_node", namespace="/c",
                        node_name="stub_node", listens_to=("stub a",), publishes=("/c/out",))
    specs = [_stub("stub a", "/a"), _stub("stub b", "/b"), unlinked]
    launcher = Launcher(specs, domain_id=_domain(0), env=stub_env, log=log)
    launcher.start()
    try:
        with pytest.raises(TimeoutError, match="stub c: not yet subscribed to any topic of"):
            launcher.wait_ready(timeout=5.0)
    finally:
        codes = launcher.stop(grace=5.0)
    assert codes == {"stub a": 0, "stub b": 0, "stub c": 0}, log.text()
    text = log.text()
    assert "[stub a] stub up /a" in text and "[stub b] stub up /b" in text
    assert "[stub a] stub clean exit" in text       # SIGINT reached rclpy: orderly shutdown

    log2 = _Lines()
    specs[2] = NodeSpec(label="stub c", module="stub_node", namespace="/c",
                        node_name="stub_node", listens_to=("stub a",), publishes=("/c/out",),
                        extra_args=("-r", "in:=/a/out"))
    launcher = Launcher(specs, domain_id=_domain(1), env=stub_env, log=log2)
    launcher.start()
    try:
        waited = launcher.wait_ready(timeout=30.0)
    finally:
        codes = launcher.stop(grace=5.0)
    assert waited < 30.0
    assert set(codes.values()) == {0}, log2.text()


def test_launcher_escalates_sigint_sigterm_sigkill(stub_env: dict[str, str]) -> None:
    log = _Lines()
    launcher = Launcher([_stub("stubborn", "/s", stubborn=True), _stub("polite", "/p")],
                        domain_id=_domain(2), env=stub_env, log=log)
    launcher.start()
    launcher.wait_ready(timeout=30.0)
    t0 = time.monotonic()
    codes = launcher.stop(grace=1.0)
    assert codes == {"stubborn": -signal.SIGKILL, "polite": 0}, log.text()
    assert time.monotonic() - t0 < 8.0
    text = log.text()
    assert "[launch] stubborn still running: sending SIGTERM" in text
    assert "[launch] stubborn still running: sending SIGKILL" in text
    assert "polite still running" not in text


def test_launcher_reports_a_dying_node(stub_env: dict[str, str]) -> None:
    log = _Lines()
    launcher = Launcher([_stub("ok", "/ok"), _stub("dies", "/d", die_after=0.5)],
                        domain_id=_domain(3), env=stub_env, log=log)
    launcher.start()
    try:
        with pytest.raises(NodeDied) as exc:
            launcher.wait_ready(timeout=30.0)
            deadline = time.monotonic() + 10.0     # ready before it died: a later check must
            while time.monotonic() < deadline:     # catch it
                launcher.check_alive()
                time.sleep(0.05)
    finally:
        codes = launcher.stop(grace=5.0)
    assert exc.value.label == "dies" and exc.value.returncode == 3
    assert "stub dying on purpose" in str(exc.value)
    assert codes["ok"] == 0


class _Unstartable(NodeSpec):
    """A spec whose executable does not exist: Popen raises for it."""

    def command(self, python: str = sys.executable) -> list[str]:
        return ["/nonexistent/v2x_ahd_python", "-m", self.module]


def test_launcher_stops_started_children_when_a_later_one_cannot_start(
        stub_env: dict[str, str]) -> None:
    log = _Lines()
    bad = _Unstartable(label="bad", module="stub_node", namespace="/x", node_name="stub_node")
    launcher = Launcher([_stub("first", "/f"), bad], domain_id=_domain(4), env=stub_env, log=log)
    with pytest.raises(FileNotFoundError):
        with launcher:                  # __enter__ raises, so __exit__ never runs
            pass
    first = launcher.children["first"].proc
    # Before the fix the first node kept running until this (test) process ended.
    # (Its exit code depends on whether SIGINT came before rclpy installed its handler.)
    assert first.poll() is not None, "the first child was left running: " + log.text()


# -- the CLI with the real nodes ------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_bag_and_ckpt(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from v2x_ahd_ros.bag.writer import ScenarioWriter
    from v2x_ahd_ros.runtime.testing import make_random_checkpoint, toy_frame

    d = tmp_path_factory.mktemp("launch")
    frame, infos = toy_frame(seed=1, agents=(("cav_0", 0, 1.8, (0.0, 0.0, 0.0)),
                                             ("rsu_0", 1, 4.0, (-9.0, -6.0, -0.6))))
    bag = d / "tiny"
    with ScenarioWriter(bag, infos) as w:
        w.write_agents()
        for a in infos:
            w.write_sweep(a.name, frame.stamp_ns, frame.clouds[a.name], frame.poses[a.name])
        w.write_ground_truth(frame.stamp_ns, frame.gt_boxes, frame.gt_ids, frame.gt_classes)
    ckpt = make_random_checkpoint(d / "tiny.pt")
    return bag, ckpt


def _launch_cli(*args: str, domain: int) -> subprocess.Popen:
    env = ros_environment(domain_id=domain, for_child=True)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONUNBUFFERED"] = "1"
    return subprocess.Popen([sys.executable, "-m", "v2x_ahd_ros.tools.launch", *args,
                             "--domain-id", str(domain)], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _pump_until(proc: subprocess.Popen, needle: str, timeout: float
                ) -> tuple[list[str], threading.Thread]:
    """Collect the output lines in a thread; return once ``needle`` was printed (or timeout)."""
    lines: list[str] = []
    seen = threading.Event()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())
            if needle in line:
                seen.set()
        seen.set()

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    seen.wait(timeout)
    return lines, thread


def test_specs_for_bag(tiny_bag_and_ckpt: tuple[Path, Path], tmp_path: Path) -> None:
    bag, ckpt = tiny_bag_and_ckpt
    specs = node_specs_for_bag(bag, ckpt, mode="late")
    assert [s.label for s in specs] == ["encoder cav_0", "encoder rsu_0", "fusion cav_0"]
    enc = specs[1].command()
    assert enc[1:3] == ["-m", "v2x_ahd_ros.nodes.encoder_node"]
    assert "__ns:=/rsu_0" in enc and "sensor_height:=4.0" in enc and "agent_type:=1" in enc
    fus = specs[2].command()
    assert "agents:=[cav_0,rsu_0]" in fus and "mode:=late" in fus and "ego_id:=cav_0" in fus
    with pytest.raises(ValueError, match="not in the bag's agent list"):
        node_specs_for_bag(bag, ckpt, egos=["cav_9"])
    # The ego alone ("none" strategy): only the ego's encoder is started, fusing nobody else.
    specs = node_specs_for_bag(bag, ckpt, mode="none")
    assert [s.label for s in specs] == ["encoder cav_0", "fusion cav_0"]
    assert "agents:=[cav_0]" in specs[1].command() and "mode:=none" in specs[1].command()
    with pytest.raises(ValueError, match="valid: early, intermediate, late, none"):
        node_specs_for_bag(bag, ckpt, mode="mid")
    # keys_dir: each agent signs with its own 0600 key, made there; the fusion node verifies
    # against the trust file listing exactly the launched agents.
    from v2x_ahd_ros.security import TrustStore

    specs = node_specs_for_bag(bag, ckpt, keys_dir=tmp_path / "keys")
    keys = [Path(s.params["signing_key"]) for s in specs[:2]]
    assert [k.name for k in keys] == ["cav_0.key", "rsu_0.key"]
    assert all(k.is_file() and k.stat().st_mode & 0o777 == 0o600 for k in keys)
    trust = TrustStore.load(specs[2].params["trust_file"])
    assert sorted(trust.agents) == ["cav_0", "rsu_0"] and "signing_key" not in specs[2].params


def test_specs_wait_for_the_points_topic_the_params_file_sets(
        tiny_bag_and_ckpt: tuple[Path, Path], tmp_path: Path) -> None:
    bag, ckpt = tiny_bag_and_ckpt
    specs = node_specs_for_bag(bag, ckpt)
    assert [s.subscribes for s in specs[:2]] == [("/cav_0/lidar/points",),
                                                ("/rsu_0/lidar/points",)]
    # A relative name for every encoder, an absolute one for rsu_0 alone (the later entry wins).
    pfile = tmp_path / "p.yaml"
    pfile.write_text("/**/encoder_node:\n  ros__parameters:\n    points_topic: lidar/raw\n"
                     "/rsu_0/encoder_node:\n  ros__parameters:\n    points_topic: /velodyne\n"
                     "/**/fusion_node:\n  ros__parameters:\n    points_topic: /not_mine\n")
    specs = node_specs_for_bag(bag, ckpt, params_file=pfile)
    assert [s.subscribes for s in specs[:2]] == [("/cav_0/lidar/raw",), ("/velodyne",)]
    assert "points_topic" not in specs[0].params          # the file's value is left to the file
    # -p on the command line beats the file, as rcl applies it after --params-file.
    specs = node_specs_for_bag(bag, ckpt, params_file=pfile,
                               encoder_params={"points_topic": "~/pts"})
    assert [s.subscribes for s in specs[:2]] == [("/cav_0/encoder_node/pts",),
                                                ("/rsu_0/encoder_node/pts",)]


def test_launch_cli_real_nodes_sigint_exit_0(tiny_bag_and_ckpt: tuple[Path, Path],
                                            tmp_path: Path) -> None:
    bag, ckpt = tiny_bag_and_ckpt
    # points_topic renamed in the params file: --wait-ready waits for the renamed subscription
    # (it used to wait for the bag's /<agent>/lidar/points until the timeout).
    pfile = tmp_path / "p.yaml"
    pfile.write_text("/**/encoder_node:\n  ros__parameters:\n    points_topic: lidar/renamed\n")
    proc = _launch_cli("--bag", str(bag), "--checkpoint", str(ckpt), "--wait-ready", "150",
                       "--params", str(pfile), "--keys", str(tmp_path / "keys"),
                       domain=_domain(4))
    lines, pump = _pump_until(proc, "[launch] ready:", 160)
    text = "\n".join(lines)
    assert "[launch] ready: 3 nodes" in text, text
    proc.send_signal(signal.SIGINT)
    try:
        # The launcher's own escalation (grace 10 s, SIGTERM, SIGKILL) ends well inside this.
        rc = proc.wait(timeout=40)
    except subprocess.TimeoutExpired:
        rc = None
    finally:
        proc.kill()
    pump.join(timeout=5)
    text = "\n".join(lines)
    assert rc == 0, f"launcher exit {rc} (None: still running 40 s after SIGINT):\n{text}"
    assert "[launch] exit codes: encoder cav_0=0, encoder rsu_0=0, fusion cav_0=0" in text, text


def test_launch_cli_exits_nonzero_when_a_node_dies(tiny_bag_and_ckpt: tuple[Path, Path],
                                                   tmp_path: Path) -> None:
    bag, _ = tiny_bag_and_ckpt
    # --plain: each node loads its checkpoint at start and dies on failure (the managed default,
    # where configure fails instead, is tested in test_lifecycle_nodes.py).
    proc = _launch_cli("--bag", str(bag), "--checkpoint", str(tmp_path / "missing.pt"),
                       "--plain", "--keys", str(tmp_path / "keys"), domain=_domain(5))
    lines, pump = _pump_until(proc, "[launch] exit codes:", 120)
    try:
        rc = proc.wait(timeout=30)
    finally:
        proc.kill()
    pump.join(timeout=5)
    text = "\n".join(lines)
    assert rc != 0, text
    assert "died (exit code" in text, text
    # The node's own reason, forwarded with its prefix.
    assert any(line.startswith(("[encoder ", "[fusion ")) and "missing.pt" in line
               for line in lines), text
