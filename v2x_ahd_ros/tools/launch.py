"""v2x-ahd-launch: start the cooperative-perception nodes of a bag's agents as separate processes.

One encoder node per agent of the bag's agent list and one fusion node per chosen ego, each a
``python -m v2x_ahd_ros.nodes.<node>`` child in namespace ``/<agent>``, all with the same ROS
environment (FastDDS profile, localhost-only discovery, one domain id). Their output is forwarded
line by line with a ``[encoder cav_0]`` style prefix.

Managed nodes (default): the nodes are lifecycle nodes; they start unconfigured
(``autostart:=false``) and :meth:`Launcher.bring_up` takes them all through configure (each
loads its checkpoint; in parallel) and activate over the lifecycle services
(``tools/lifecycle.py``); a node whose configure fails stops the launch, naming it. ``--plain``:
each node configures and activates itself at start (``autostart:=true``), no services used.

Keys (``--keys DIR``, default ``./keys``): every launched agent signs with its key there
(``signing_key``; generated with ``security.keys.ensure_keys`` when missing, mode 0600) and the
fusion nodes verify against ``DIR/trust.yaml`` (``trust_file``): the shipped config requires
signatures.

Shutdown (SIGINT/SIGTERM to the launcher, or :meth:`Launcher.stop`): SIGINT to every child, wait
``grace`` seconds, then SIGTERM, then SIGKILL (this package's nodes first get SIGUSR1, which
makes them print all threads' tracebacks: a hang at shutdown shows where it is). A child that
dies on its own makes the launcher stop the rest and exit non-zero. Children get
PR_SET_PDEATHSIG so none outlives a killed launcher.

Library use (the demo):

    with Launcher(specs, domain_id=42) as launcher:
        launcher.bring_up(timeout=120)       # managed nodes: configure + activate
        launcher.wait_ready(timeout=120)
        ...
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from v2x_ahd_ros.strategy import available_strategies, get_strategy
from v2x_ahd_ros.tools import configure_ros_environment, repo_root, ros_environment
from v2x_ahd_ros.tools.stop_request import StopRequest

__all__ = ["CLEAN_EXIT_CODES", "HOUSEKEEPING_TOPICS", "Launcher", "NodeDied", "NodeSpec",
           "node_specs_for_bag",
           "main"]

HOUSEKEEPING_TOPICS = frozenset({"/rosout", "/parameter_events"})
ENCODER_MODULE = "v2x_ahd_ros.nodes.encoder_node"
FUSION_MODULE = "v2x_ahd_ros.nodes.fusion_node"
# Exit codes that mean "stopped as asked": 0, killed by / exited after SIGINT or SIGTERM.
CLEAN_EXIT_CODES = frozenset({0, -signal.SIGINT, -signal.SIGTERM, 130, 143})


class NodeDied(RuntimeError):
    """A launched node exited while it should be running; carries its label and exit code."""

    def __init__(self, label: str, returncode: int, tail: Sequence[str]) -> None:
        self.label, self.returncode, self.tail = label, returncode, list(tail)
        last = "\n  ".join(self.tail[-15:]) or "(no output)"
        super().__init__(f"node '{label}' exited with code {returncode}; last output:\n  {last}")


@dataclass
class NodeSpec:
    """One child process: ``python -m module --ros-args -r __ns:=namespace -p k:=v ...``."""

    label: str                                   # log prefix, e.g. "encoder cav_0"
    module: str
    namespace: str                               # "/cav_0"
    node_name: str                               # node name inside the namespace
    params: dict[str, Any] = field(default_factory=dict)
    params_file: Path | None = None
    publishes: tuple[str, ...] = ()              # ready once these are advertised by the node
    subscribes: tuple[str, ...] = ()             # ... and these are subscribed by it
    listens_to: tuple[str, ...] = ()             # labels of nodes it must subscribe to (links)
    extra_args: tuple[str, ...] = ()             # more --ros-args (e.g. "-r", "in:=/x")
    managed: bool = False                        # a lifecycle node the launcher brings up

    @property
    def full_name(self) -> str:
        return f"{self.namespace.rstrip('/')}/{self.node_name}"

    @property
    def dumps_tracebacks(self) -> bool:
        """This project's nodes (``nodes.run_node``) print all threads' tracebacks on SIGUSR1;
        for any other program SIGUSR1 would be fatal, so it is not sent."""
        return self.module.startswith("v2x_ahd_ros.nodes.")

    def command(self, python: str = sys.executable) -> list[str]:
        cmd = [python, "-m", self.module, "--ros-args", "-r", f"__ns:={self.namespace}"]
        if self.params_file is not None:
            cmd += ["--params-file", str(self.params_file)]
        for key, value in self.params.items():
            cmd += ["-p", f"{key}:={_param_literal(value)}"]
        return cmd + list(self.extra_args)


def _param_literal(value: Any) -> str:
    # -p values are YAML: floats keep a decimal point so a double parameter is never an int.
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_param_literal(v) for v in value) + "]"
    return str(value)


_PR_SET_PDEATHSIG = 1


def _load_prctl() -> Any:
    try:
        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None


# Loaded once in the parent: dlopen() between fork and exec can deadlock when another thread
# (a log pump) held the loader lock at fork time; the child then only makes the syscall.
_PRCTL = _load_prctl()


def _pdeathsig_hook() -> Callable[[], None]:
    """preexec_fn for one child: PR_SET_PDEATHSIG(SIGTERM), bound to the current process."""
    parent = os.getpid()

    def hook() -> None:
        # The signal fires when the *thread* that started the child ends, so call
        # Launcher.start from a thread that lives as long as the nodes.
        if _PRCTL is not None:
            _PRCTL(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:     # the launcher died before prctl took effect
            os._exit(1)

    return hook


class _Child:
    def __init__(self, spec: NodeSpec, proc: subprocess.Popen, sink: Callable[[str], None],
                 tail_lines: int = 40) -> None:
        self.spec, self.proc, self.sink = spec, proc, sink
        self.tail: list[str] = []
        self._tail_lines = tail_lines
        self.thread = threading.Thread(target=self._pump, name=f"log {spec.label}", daemon=True)
        self.thread.start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for raw in iter(self.proc.stdout.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            self.tail = (self.tail + [line])[-self._tail_lines:]
            self.sink(f"[{self.spec.label}] {line}")


class Launcher:
    """Starts, watches and stops a set of node processes (see the module docstring)."""

    def __init__(self, specs: Iterable[NodeSpec], *, domain_id: int | None = None,
                 env: dict[str, str] | None = None, python: str = sys.executable,
                 log: Callable[[str], None] | None = None, grace: float = 10.0,
                 graph_node: Any = None) -> None:
        self.specs = list(specs)
        labels = [s.label for s in self.specs]
        if len(set(labels)) != len(labels):
            raise ValueError(f"duplicate node labels {labels}")
        self.env = ros_environment(env, domain_id=domain_id, for_child=True)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        # glibc malloc thrashes on large tensors on this CPU (see shared notes/compute.md).
        self.env.setdefault("MALLOC_MMAP_MAX_", "0")
        self.env.setdefault("MALLOC_TRIM_THRESHOLD_", "100000000000")
        self.python = python
        self.grace = grace
        self._print_lock = threading.Lock()
        self.log = log or self._print
        self._graph_node = graph_node
        self.children: dict[str, _Child] = {}

    def _print(self, line: str) -> None:
        with self._print_lock:
            print(line, flush=True)

    # -- life cycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Start every child; if one cannot be started, stop those already running and raise."""
        hook = _pdeathsig_hook()
        try:
            for spec in self.specs:
                cmd = spec.command(self.python)
                proc = subprocess.Popen(cmd, env=self.env, stdin=subprocess.DEVNULL,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        start_new_session=True, preexec_fn=hook)
                self.children[spec.label] = _Child(spec, proc, self.log)
                self.log(f"[launch] started {spec.label} (pid {proc.pid}): {' '.join(cmd[1:])}")
        except BaseException:
            # A library caller's `with Launcher(...)` never reaches __exit__ when __enter__
            # raises, and PDEATHSIG only fires when this process ends: stop them here.
            self.stop(grace=2.0)
            raise

    def dead(self) -> list[tuple[str, int]]:
        """Children that have exited: (label, returncode)."""
        return [(label, c.proc.returncode) for label, c in self.children.items()
                if c.proc.poll() is not None]

    def check_alive(self) -> None:
        """Raise :class:`NodeDied` for the first child that exited."""
        for label, code in self.dead():
            child = self.children[label]
            child.thread.join(timeout=1.0)   # collect its last words
            raise NodeDied(label, code, child.tail)

    def stop(self, grace: float | None = None) -> dict[str, int]:
        """SIGINT all, wait ``grace`` s, then SIGTERM (and SIGKILL 3 s later). Returns the codes."""
        grace = self.grace if grace is None else grace
        for c in self.children.values():
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGINT)
        for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 3.0), (None, 3.0)):
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(c.proc.poll() is None
                                                      for c in self.children.values()):
                time.sleep(0.05)
            if sig is None:
                break
            for c in self.children.values():
                if c.proc.poll() is None:
                    if sig == signal.SIGKILL and c.spec.dumps_tracebacks:
                        # Nodes dump all their threads' tracebacks on SIGUSR1 (run_node), so the
                        # log shows where a node hung before it is killed.
                        self.log(f"[launch] {c.spec.label} ignored SIGINT and SIGTERM: asking "
                                 "for its tracebacks (SIGUSR1)")
                        c.proc.send_signal(signal.SIGUSR1)
                        time.sleep(0.5)
                    self.log(f"[launch] {c.spec.label} still running: sending {sig.name}")
                    c.proc.send_signal(sig)
        codes = {}
        for label, c in self.children.items():
            c.thread.join(timeout=2.0)
            codes[label] = c.proc.poll()
            if c.proc.stdout is not None:
                c.proc.stdout.close()
        return codes

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- managed nodes --------------------------------------------------------------------------
    def bring_up(self, timeout: float = 120.0,
                 transitions: Sequence[str] = ("configure", "activate"),
                 alive: Callable[[], None] | None = None) -> float:
        """Drive every managed node through ``transitions`` (all nodes of a step in parallel)
        over the lifecycle services; returns the seconds taken. Raises
        :class:`~v2x_ahd_ros.tools.lifecycle.LifecycleError` naming the nodes that failed and
        :class:`NodeDied` if a node exits meanwhile. Nothing to do without managed nodes."""
        managed = [s for s in self.specs if s.managed]
        if not managed:
            return 0.0
        return self._lifecycle([s.full_name for s in managed], transitions, timeout,
                               alive or self.check_alive)

    def _lifecycle(self, targets: list[str], transitions: Sequence[str], timeout: float,
                   alive: Callable[[], None]) -> float:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from v2x_ahd_ros.tools.lifecycle import drive

        t0 = time.monotonic()
        # Own context and executor: a caller's graph node may belong to its own executor.
        context = Context()
        rclpy.init(context=context, domain_id=int(self.env.get("ROS_DOMAIN_ID", "0")),
                   signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("v2x_ahd_launch_lifecycle", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            for step in transitions:
                self.log(f"[launch] lifecycle: {step} ({len(targets)} nodes)")
                drive(node, targets, [step], timeout=max(1.0, timeout - (time.monotonic() - t0)),
                      alive=alive, executor=executor)
        finally:
            executor.shutdown()
            node.destroy_node()
            rclpy.shutdown(context=context)
        waited = time.monotonic() - t0
        self.log(f"[launch] lifecycle: {len(targets)} nodes active after {waited:.1f} s")
        return waited

    # -- readiness ------------------------------------------------------------------------------
    def wait_ready(self, timeout: float = 120.0, poll: float = 0.2) -> float:
        """Wait until every node advertises its ``publishes``, subscribes to its ``subscribes``
        and to a topic of each node in ``listens_to``. Returns the seconds waited.

        Raises :class:`NodeDied` if a node exits meanwhile and TimeoutError naming what is
        missing otherwise.
        """
        own = self._graph_node is None
        node = self._graph_node
        if own:
            import rclpy
            from rclpy.context import Context
            from rclpy.signals import SignalHandlerOptions

            context = Context()
            # Own context, no signal handlers: the caller owns SIGINT (it stops the children).
            rclpy.init(context=context, domain_id=int(self.env.get("ROS_DOMAIN_ID", "0")),
                       signal_handler_options=SignalHandlerOptions.NO)
            node = rclpy.create_node("v2x_ahd_launch_graph", context=context)
        t0 = time.monotonic()
        try:
            while True:
                self.check_alive()
                missing = self._missing(node)
                if not missing:
                    return time.monotonic() - t0
                if time.monotonic() - t0 > timeout:
                    raise TimeoutError(f"nodes not ready after {timeout:.0f} s: "
                                       + "; ".join(missing))
                time.sleep(poll)
        finally:
            if own:
                node.destroy_node()
                rclpy.shutdown(context=context)

    def _missing(self, node: Any) -> list[str]:
        by_label = {s.label: s for s in self.specs}
        pubs: dict[str, set[str]] = {}
        subs: dict[str, set[str]] = {}
        present = {(ns, name) for name, ns in node.get_node_names_and_namespaces()}
        missing = []
        for s in self.specs:
            if (s.namespace, s.node_name) not in present:
                missing.append(f"{s.label}: node {s.namespace.rstrip('/')}/{s.node_name} not "
                               "in the graph")
                continue
            pubs[s.label] = {t for t, _ in node.get_publisher_names_and_types_by_node(
                s.node_name, s.namespace)} - HOUSEKEEPING_TOPICS
            subs[s.label] = {t for t, _ in node.get_subscriber_names_and_types_by_node(
                s.node_name, s.namespace)} - HOUSEKEEPING_TOPICS
        for s in self.specs:
            if s.label not in pubs:
                continue
            lack = [t for t in s.publishes if t not in pubs[s.label]]
            lack += [t for t in s.subscribes if t not in subs[s.label]]
            if lack:
                missing.append(f"{s.label}: topics {lack} not yet advertised/subscribed")
            for other in s.listens_to:
                if other in pubs and not (pubs[other] & subs[s.label]):
                    missing.append(f"{s.label}: not yet subscribed to any topic of "
                                   f"{by_label[other].label} ({sorted(pubs[other])})")
        return missing


def _key_matches(key: str, fqn: str) -> bool:
    """Does a params-file node key match the node's fully qualified name? As rcl reads them:
    a key without a leading slash is absolute, ``/**`` stands for any namespaces, ``*`` for one
    token (``/**``, ``/**/encoder_node``, ``/cav_0/encoder_node``)."""
    import re

    toks = key.strip().strip("/").split("/")
    pat = "".join("(/[^/]+)*" if t == "**" else "/[^/]+" if t == "*" else "/" + re.escape(t)
                  for t in toks)
    return re.fullmatch(pat, fqn) is not None


def params_file_value(path: str | Path | None, namespace: str, node_name: str,
                      name: str) -> Any:
    """The value a node (``namespace``/``node_name``) gets for parameter ``name`` from a ROS
    params file (later matching entries win, as in rcl), or None when the file does not set it."""
    if path is None:
        return None
    import yaml

    doc = yaml.safe_load(Path(path).read_text()) or {}
    fqn = namespace.rstrip("/") + "/" + node_name
    value = None
    for key, body in (doc.items() if isinstance(doc, dict) else ()):
        if not isinstance(body, dict) or not _key_matches(str(key), fqn):
            continue
        values = body.get("ros__parameters") or {}
        if isinstance(values, dict) and name in values:
            value = values[name]
    return value


def resolve_topic(topic: str, namespace: str, node_name: str) -> str:
    """A topic name as the node resolves it: absolute, ``~/x`` (private) or relative."""
    ns = namespace.rstrip("/")
    if topic.startswith("/"):
        return topic
    if topic.startswith("~"):
        return f"{ns}/{node_name}/{topic[1:].lstrip('/')}"
    return f"{ns}/{topic}"


def node_specs_for_bag(bag: str | Path, checkpoint: str | Path, *, egos: Sequence[str] = (),
                       mode: str = "intermediate", params_file: str | Path | None = None,
                       only_agents: Sequence[str] | None = None,
                       encoder_params: dict[str, Any] | None = None,
                       fusion_params: dict[str, Any] | None = None,
                       managed: bool = True,
                       keys_dir: str | Path | None = None) -> list[NodeSpec]:
    """Encoder per agent of the bag's agent list + fusion node per ego (default: first vehicle).

    ``only_agents`` restricts the agents launched (the egos are always among them; a strategy
    that fuses the ego alone, ``none``, launches only the egos' encoders). Parameters
    given to the nodes (names of H7's nodes): encoder ``agent_id, agent_type, sensor_height,
    mode, checkpoint``; fusion ``ego_id, mode, checkpoint, agents``; plus the extra dicts.
    ``managed``: the nodes wait unconfigured for :meth:`Launcher.bring_up` (``autostart``
    false); otherwise they bring themselves up (plain mode).
    ``keys_dir``: every launched agent gets a key there (generated when missing) and signs with
    it (``signing_key``); the fusion nodes verify against its ``trust.yaml`` (``trust_file``).
    """
    from v2x_ahd_ros.bag.reader import BagReader

    agents = BagReader(bag).agents
    names = [a.name for a in agents]
    if not egos:
        vehicles = [a.name for a in agents if a.is_vehicle]
        if not vehicles:
            raise ValueError(f"{bag}: no vehicle in the agent list {names} to act as ego")
        egos = [vehicles[0]]
    unknown = [e for e in list(egos) + list(only_agents or []) if e not in names]
    if unknown:
        raise ValueError(f"{bag}: agent(s) {unknown} not in the bag's agent list {names}")
    if get_strategy(mode).ego_only:
        only_agents = list(egos)
    if only_agents is not None:
        keep = set(only_agents) | set(egos)
        agents = [a for a in agents if a.name in keep]
        names = [a.name for a in agents]
    ckpt = str(Path(checkpoint).resolve())
    pfile = None if params_file is None else Path(params_file).resolve()
    keys: dict[str, Any] = {}
    trust: dict[str, Any] = {}
    if keys_dir is not None:
        from v2x_ahd_ros.security.keys import ensure_keys, trust_path

        keys = {n: {"signing_key": str(k.resolve())} for n, k in ensure_keys(
            keys_dir, [(a.name, int(a.agent_type)) for a in agents]).items()}
        trust = {"trust_file": str(trust_path(keys_dir).resolve())}
    specs = []
    for a in agents:
        # The cloud topic the encoder will really subscribe to (what --wait-ready waits for):
        # -p points_topic (encoder_params) > the params file > the bag's agent list. The node's
        # own default is /<agent>/lidar/points, so a bag naming another topic passes it on.
        ns = f"/{a.name}"
        extra: dict[str, Any] = {}
        topic = (encoder_params or {}).get("points_topic") or params_file_value(
            pfile, ns, "encoder_node", "points_topic")
        if not topic:
            topic = a.points_topic
            if topic != f"/{a.name}/lidar/points":
                extra["points_topic"] = topic
        topic = resolve_topic(str(topic), ns, "encoder_node")
        specs.append(NodeSpec(
            label=f"encoder {a.name}", module=ENCODER_MODULE, namespace=ns,
            node_name="encoder_node", params_file=pfile,
            params={"agent_id": a.name, "agent_type": int(a.agent_type),
                    "sensor_height": float(a.sensor_height), "mode": mode,
                    "checkpoint": ckpt, "autostart": not managed, **extra,
                    **keys.get(a.name, {}), **(encoder_params or {})},
            subscribes=(topic,), managed=managed))
    for ego in egos:
        specs.append(NodeSpec(
            label=f"fusion {ego}", module=FUSION_MODULE, namespace=f"/{ego}",
            node_name="fusion_node", params_file=pfile,
            params={"ego_id": ego, "mode": mode, "checkpoint": ckpt, "agents": names,
                    "autostart": not managed, **trust, **(fusion_params or {})},
            managed=managed,
            publishes=(f"/{ego}/detections",),
            listens_to=tuple(f"encoder {n}" for n in names)))
    return specs


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v2x-ahd-launch", description=__doc__.split("\n\n")[0])
    p.add_argument("--bag", type=Path, required=True, help="bag whose agent list is launched")
    p.add_argument("--checkpoint", type=Path, required=True, help="model checkpoint (.pt)")
    p.add_argument("--egos", nargs="+", default=[], metavar="AGENT",
                   help="agents that run a fusion node (default: the first vehicle)")
    p.add_argument("--mode", choices=available_strategies(), default="intermediate",
                   help="cooperation strategy of every node (v2x_ahd_ros.strategy)")
    default_params = repo_root() / "config" / "nodes.yaml"
    p.add_argument("--params", type=Path, default=default_params if default_params.is_file()
                   else None, help="ROS parameter file for all nodes (default config/nodes.yaml)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: env)")
    p.add_argument("--keys", type=Path, default=Path("keys"),
                   help="key directory: each agent signs with its key there, generated when "
                        "missing (v2x-ahd-keys); the fusion nodes verify against its trust.yaml "
                        "(default: ./keys)")
    p.add_argument("--wait-ready", type=float, nargs="?", const=120.0, default=None, metavar="S",
                   help="wait (up to S s, default 120) until every node's topics exist, then "
                        "print 'ready'; exit non-zero if they do not come up")
    p.add_argument("--grace", type=float, default=10.0,
                   help="seconds between SIGINT and SIGTERM at shutdown")
    p.add_argument("--plain", action="store_true",
                   help="no lifecycle management: every node configures and activates itself "
                        "at start (default: the launcher drives configure + activate)")
    p.add_argument("--bring-up-timeout", type=float, default=300.0, metavar="S",
                   help="seconds for the managed nodes' configure + activate (checkpoint loads)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_ros_environment(args.domain_id)
    if not args.checkpoint.is_file():
        print(f"v2x-ahd-launch: warning: checkpoint {args.checkpoint} does not exist (the nodes "
              "will fail to load it)", file=sys.stderr)
    if args.params is not None:
        from v2x_ahd_ros.runtime.params import check_params_file

        problems = check_params_file(args.params)
        if problems:
            print(f"v2x-ahd-launch: {args.params} does not match the nodes' parameters:\n  "
                  + "\n  ".join(problems), file=sys.stderr)
            return 2
    try:
        specs = node_specs_for_bag(args.bag, args.checkpoint, egos=args.egos, mode=args.mode,
                                   params_file=args.params, managed=not args.plain,
                                   keys_dir=args.keys)
    except (OSError, ValueError, RuntimeError) as e:      # KeyFileError is a ValueError
        print(f"v2x-ahd-launch: {e}", file=sys.stderr)
        return 2
    stop = StopRequest().install()     # not threading.Event: see stop_request.py
    launcher = Launcher(specs, domain_id=args.domain_id, grace=args.grace)
    try:
        launcher.start()
        rc = _bring_up(launcher, stop, args.bring_up_timeout)
        if rc == 0:
            rc = _supervise(launcher, stop, args.wait_ready, len(specs))
    finally:
        codes = launcher.stop()
    launcher.log("[launch] exit codes: " + ", ".join(f"{k}={v}" for k, v in codes.items()))
    if rc == 0 and any(v not in CLEAN_EXIT_CODES for v in codes.values()):
        rc = 1    # a node failed while shutting down
    return rc


class _Stopped(Exception):
    pass


def _bring_up(launcher: Launcher, stop: threading.Event, timeout: float) -> int:
    """Configure + activate the managed nodes; 0, or non-zero when that failed / was stopped."""
    from v2x_ahd_ros.tools.lifecycle import LifecycleError

    def alive() -> None:
        launcher.check_alive()
        if stop.is_set():
            raise _Stopped

    try:
        launcher.bring_up(timeout=timeout, alive=alive)
    except _Stopped:
        return 0                     # asked to stop during bring-up: a clean stop
    except NodeDied as e:
        launcher.log(f"[launch] {e}")
        return e.returncode or 1
    except LifecycleError as e:
        launcher.log(f"[launch] {e}")
        return 1
    return 0


def _supervise(launcher: Launcher, stop: threading.Event, wait_ready: float | None,
               n_nodes: int) -> int:
    """Run until ``stop`` (0) or until a node dies (its exit code, at least 1)."""
    if stop.is_set():
        return 0
    if wait_ready is not None:
        try:
            waited = launcher.wait_ready(timeout=wait_ready)
        except NodeDied as e:
            launcher.log(f"[launch] {e}")
            return e.returncode or 1
        except TimeoutError as e:
            launcher.log(f"[launch] {e}")
            return 1
        launcher.log(f"[launch] ready: {n_nodes} nodes after {waited:.1f} s")
    while not stop.wait(0.2):
        died = launcher.dead()
        if died:
            label, code = died[0]
            launcher.children[label].thread.join(timeout=1.0)
            launcher.log(f"[launch] node '{label}' died (exit code {code}); stopping all")
            return code or 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
