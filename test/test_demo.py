"""v2x-ahd-demo end to end: real nodes in separate processes on a tiny simulated scenario and a
tiny random-init checkpoint (scores are meaningless; the plumbing and the report are tested)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from v2x_ahd_ros.tools import ros_environment

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 3


@pytest.fixture(scope="module")
def tiny_scenario(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from v2x_ahd_ros.runtime.testing import make_random_checkpoint
    from v2x_ahd_ros.sim import PRESETS, Scenario, ScenarioConfig, write_scenario

    d = tmp_path_factory.mktemp("demo")
    cfg = ScenarioConfig(seed=5, layout="cross", n_frames=N_FRAMES, n_vehicles=8, n_cavs=2,
                         n_rsus=1, vehicle_sensor=PRESETS["tiny"], rsu_sensor=PRESETS["tiny"],
                         clutter_density=0.3)
    bag = d / "tiny_scenario"
    write_scenario(bag, Scenario(cfg))
    return bag, make_random_checkpoint(d / "tiny.pt")


def _demo(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    env = ros_environment(for_child=True)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONUNBUFFERED"] = "1"
    env["MPLBACKEND"] = "Agg"
    return subprocess.run([sys.executable, "-m", "v2x_ahd_ros.tools.demo", *args], env=env,
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_demo_end_to_end(tiny_scenario: tuple[Path, Path], tmp_path: Path) -> None:
    bag, ckpt = tiny_scenario
    out = tmp_path / "out"
    domain = 120 + (os.getpid() * 7 + 90) % 100
    p = _demo("--bag", str(bag), "--checkpoint", str(ckpt), "--out", str(out),
              "--pictures", "2", "--domain-id", str(domain), "--frame-timeout", "20")
    text = p.stdout + p.stderr
    assert p.returncode == 0, text
    for field in ("v2x-ahd-demo summary", "frames", f"played {N_FRAMES}", "AP (bev IoU)",
                  "per_frame (OpenCOOD)", "global_sort", "latency e2e [ms]", "p50", "p95",
                  "bytes / message", "feature msg", "vs raw cloud", "pictures", "wall time"):
        assert field in text, f"{field!r} missing from the summary:\n{text}"
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"]["played"] == N_FRAMES
    assert s["frames"]["with_detections"] + s["frames"]["lost"] == N_FRAMES
    assert s["frames"]["lost"] == 0, text          # lock-step: no frame may go missing
    assert set(s["eval"]["ap"]) == {"per_frame", "global_sort"}
    assert {"0.5", "0.7"} <= set(s["eval"]["ap"]["per_frame"])
    assert s["eval"]["counts"]["gt"] > 0
    assert s["latency_e2e"]["p50_ms"] > 0
    bw = s["bandwidth"]
    assert bw["payload_messages"] >= N_FRAMES * 3 - 1     # 3 agents share every sweep
    assert bw["payload_bytes_mean"] > 0 and bw["cloud_bytes_mean"] > 0
    pics = sorted(out.glob("frame_*.png"))
    assert len(pics) == 2 and all(p.stat().st_size > 10_000 for p in pics)
    assert (out / "detections" / "metadata.yaml").is_file()
    assert set(s["exit_codes"].values()) == {0}, s["exit_codes"]
    # Every agent signed with its own 0600 key under <out>/keys and the fusion node required
    # signatures (no lab mode): the frames above were fused from verified features only.
    keys = sorted(out.glob("keys/*.key"))
    assert [k.stem for k in keys] == ["cav_0", "cav_1", "rsu_0"]
    assert all(k.stat().st_mode & 0o777 == 0o600 for k in keys)
    assert (out / "keys" / "trust.yaml").is_file() and "accept_unsigned is ON" not in text
    # The recorded detections bag is what the AP was computed from: one message per sweep.
    from v2x_ahd_ros.bag.reader import BagReader

    r = BagReader(out / "detections")
    stamps = [r.decode(m).header.stamp for m in r.messages(["/cav_0/detections"])]
    assert len(stamps) == N_FRAMES
    # ... and scored as v2x-ahd-eval --detections-bag scores it (protocol v2 by default: the
    # scene's pedestrians and cyclists don't care, the ego's own car not a target).
    from v2x_ahd_ros.eval.cli import detection_bag_frames
    from v2x_ahd_ros.eval.evaluator import evaluate
    from v2x_ahd_ros.model.checkpoint import load_checkpoint

    assert s["protocol"] == "v2" and "protocol v2" in text
    ref_h = load_checkpoint(ckpt)[1].grid.ref_sensor_height
    ref = evaluate(list(detection_bag_frames(out / "detections", ["cav_0"], s["eval_range"],
                                             ref_h, protocol="v2")))
    assert s["eval"]["counts"]["gt"] == ref.n_gt
    assert s["eval"]["ap"]["per_frame"]["0.5"] == pytest.approx(ref.ap(0.5), abs=1e-9)


def test_demo_bad_checkpoint_fails_clearly(tiny_scenario: tuple[Path, Path],
                                           tmp_path: Path) -> None:
    bag, _ = tiny_scenario
    p = _demo("--bag", str(bag), "--checkpoint", str(tmp_path / "nope.pt"),
              "--out", str(tmp_path / "o"), timeout=60)
    assert p.returncode == 1
    assert "checkpoint" in p.stdout and "nope.pt" in p.stdout, p.stdout + p.stderr
