"""``v2x-ahd-benchmark --quick`` end to end (real data generation, training, evaluation,
latency, report), its resume, the evaluation conditions and the 8-hour schedule."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.benchmark.cli import main as bench_main
from v2x_ahd_ros.benchmark.cli import schedule
from v2x_ahd_ros.benchmark.plan import METHODS, PRETRAIN_FACTOR, build_plan
from v2x_ahd_ros.data.conditions import delayed_samples, with_pose_noise
from v2x_ahd_ros.model.fusion import available_fusions

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags/sample_train_000"


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    t0 = time.process_time()
    assert bench_main(["--quick", "--out", str(out)]) == 0
    return out, time.process_time() - t0


def test_quick_benchmark_writes_every_table(quick):
    out, cpu_s = quick
    res = json.loads((out / "results.json").read_text())
    assert res["quick"] is True and res["iterations_per_run"] == 2
    evals = {e["id"]: e for e in res["evals"]}
    # Table 2: every method (Spare Pillar in quick mode) with AP in both sort modes.
    for method in METHODS:
        e = evals[method]
        assert set(e["ap"]) == {"per_frame", "global_sort"}
        assert all(0.0 <= v <= 1.0 for d in e["ap"].values() for v in d.values())
        assert e["frames"] > 0 and e["test_time_params"] > 0
        assert method in res["latency"] and res["latency"][method]["cpu_ms"] > 0
    # Every registered fusion method is in the benchmark (max as F-Cooper, msa as V2X-AHD).
    fusions = {json.loads((out / "runs" / t / "run.json").read_text())["id"]
               for t in res["trains"]}
    assert {"fcooper", "att", "v2vnet", "disconet", "v2xvit", "where2comm", "v2xahd"} <= fusions
    assert len(available_fusions()) == 7
    # Warm start: the pre_* runs trained first (PRETRAIN_FACTOR x the iterations), every
    # other run started from them (what it took is in its warm_start.json and its command).
    for tid, t in res["trains"].items():
        if tid.startswith("pre_"):
            assert t["iterations"] == 2 * PRETRAIN_FACTOR and "init_from" not in t["command"]
            continue
        assert t["iterations"] == 2 and "train.init_from=" in t["command"], tid
        ws = json.loads((out / "runs" / tid / "warm_start.json").read_text())
        assert ws["loaded"]["student.backbone"] > 0 and ws["loaded"]["compressor.encoder"] > 0
    ws = json.loads((out / "runs" / "v2xahd" / "warm_start.json").read_text())
    assert ws["loaded"]["teacher.backbone"] > 0           # the teacher from pre_early
    assert any(m.startswith("fusion.") for m in ws["kept"])     # MSA: nothing to take it from
    # Bytes: none shares nothing, where2comm's sparse messages are smaller than dense MSA's.
    assert evals["none"]["bytes_per_message"] == 0
    assert 0 < evals["where2comm"]["bytes_per_message"] < evals["v2xahd"]["bytes_per_message"]
    # Table 3, Table 4, robustness.
    assert {"temperature:1", "temperature:10"} <= set(evals)
    assert [e["id"] for e in res["evals"] if "table4" in e["tables"]] == [
        "ablation:baseline", "ablation:+spare_pillar", "ablation:+ahd", "ablation:+msa"]
    assert evals["ablation:baseline"]["backbone"] == "point_pillar"
    assert {"v2xvit@noise_0.2", "v2xvit@latency_100ms"} <= set(evals)
    md = (out / "results.md").read_text()
    assert "QUICK MODE" in md and "NOT the paper comparison" in md
    for title in ("Table 2", "Table 3", "Table 4", "Robustness", "Fig. 6"):
        assert f"## {title}" in md
    assert "python -m v2x_ahd_ros.train.cli --config" in md and "v2x_ahd_ros.eval.cli" in md
    png = (out / "fig6_params_ap.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert cpu_s < 120, f"quick benchmark took {cpu_s:.0f} CPU s"


def test_quick_benchmark_resumes_without_retraining(quick):
    out, _ = quick
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/last.pt")}
    assert bench_main(["--quick", "--out", str(out), "--latency-samples", "1"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert all(t["skipped"] for t in res["trains"].values())
    assert all(e.get("skipped") or e.get("same_as") for e in res["evals"])
    assert before == {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/last.pt")}


def test_pose_noise_moves_non_ego_poses_and_their_points():
    from v2x_ahd_ros.config import GridSpec
    from v2x_ahd_ros.data.view import iter_samples

    s = next(iter_samples(SAMPLE, GridSpec(x_range=(-51.2, 51.2), y_range=(-25.6, 25.6),
                                           voxel=(0.8, 0.8))))
    assert len(s.agents) >= 2
    same = with_pose_noise(s, np.random.default_rng(0), 0.0, 0.0)
    assert same is s
    noisy = with_pose_noise(s, np.random.default_rng(0), 0.2, 0.2)
    assert np.array_equal(noisy.T_ego_agent[0], s.T_ego_agent[0])
    shift = np.linalg.norm(noisy.T_ego_agent[1:, :2, 3] - s.T_ego_agent[1:, :2, 3], axis=1)
    assert (shift > 0).all() and (shift < 1.5).all()
    # The fused cloud is each agent's own cloud moved by its noisy pose (ego part unchanged).
    n0, n1 = len(s.clouds[0]), len(s.clouds[1])
    assert np.array_equal(noisy.fused[:n0], s.fused[:n0])
    T = noisy.T_ego_agent[1]
    own = s.clouds[1][:, :3].astype(np.float64)
    moved = own @ T[:3, :3].T + T[:3, 3]
    dz = s.fused[n0:n0 + n1, 2] - (s.clouds[1][:, :3].astype(np.float64)
                                   @ s.T_ego_agent[1][:3, :3].T + s.T_ego_agent[1][:3, 3])[:, 2]
    assert np.allclose(noisy.fused[n0:n0 + n1, :2], moved[:, :2], atol=1e-3)
    assert np.allclose(noisy.fused[n0:n0 + n1, 2] - moved[:, 2], dz, atol=1e-3)
    assert np.array_equal(noisy.gt_boxes, s.gt_boxes)


def test_latency_uses_older_sweeps_of_the_other_agents():
    from v2x_ahd_ros.config import load_config

    cfg = load_config(ROOT / "config/compact.yaml")

    def first(k):
        return next(delayed_samples([SAMPLE], cfg.grid, cfg.data.comm_range,
                                    cfg.data.max_agents, k, "first"))

    s0, s2 = first(0), first(2)
    assert np.allclose(s0.time_delay, 0.0)
    d2 = s2.time_delay
    assert d2[0] == 0.0 and np.allclose(d2[1:], 0.2, atol=1e-3)     # 2 sweeps of 100 ms
    assert s2.ego == s0.ego and s2.stamp_ns > s0.stamp_ns
    assert not np.allclose(s2.T_ego_agent[1:], s0.T_ego_agent[1:])  # agents moved meanwhile


def test_offline_intermediate_fusion_hands_the_delays_to_the_model(quick):
    """V2X-ViT reads the time delays: the offline strategy (benchmark and v2x-ahd-eval) passes
    a delayed sample's delays, so its output differs from the same sample at delay 0."""
    import dataclasses

    import torch

    from v2x_ahd_ros.data.dataset import collate
    from v2x_ahd_ros.model.checkpoint import load_checkpoint
    from v2x_ahd_ros.strategy import get_strategy

    out, _ = quick
    model, cfg, _ = load_checkpoint(out / "runs/v2xvit/last.pt")
    model.eval()
    s = next(delayed_samples([SAMPLE], cfg.grid, cfg.data.comm_range, cfg.data.max_agents, 1,
                             "first"))
    assert len(s.agents) >= 2 and (s.time_delay[1:] > 0).all()
    strategy = get_strategy("intermediate")
    # Compare the raw head maps (a 2-iteration model's boxes may all fall below the threshold).
    stages = model.ego_stages
    model.ego_stages = lambda **kw: stages(with_postprocess=False)
    with torch.no_grad():
        late = strategy.detect_batch(model, collate([s])).cls
        zero = strategy.detect_batch(model, collate([dataclasses.replace(
            s, time_delay=np.zeros_like(s.time_delay))])).cls
        none = strategy.detect_batch(model, collate([dataclasses.replace(
            s, time_delay=None)])).cls
    assert torch.equal(zero, none)
    assert not torch.allclose(late, zero)


def test_schedule_fits_eight_hours():
    plan = build_plan()
    pre = [t for t, r in plan.trains.items() if r.pretrain]
    assert sorted(pre) == ["pre_early", "pre_early_pointpillar", "pre_none",
                           "pre_none_pointpillar"]
    assert len(plan.trains) == 28 and len({e.id for e in plan.evals}) == len(plan.evals)
    runs = {t: {"loop_s_per_iter": 1.0, "startup_s": 10.0} for t in plan.trains}
    n_evals = len({(e.train, e.strategy, e.condition[0]) for e in plan.evals})
    assert n_evals < len(plan.evals)          # shared checkpoints are evaluated once
    for jobs in (1, 2):
        measured = {"jobs": jobs, "runs": runs, "eval_s_per_sample": 0.5}
        iters, text = schedule(measured, 200, 8 * 3600, data_s=1800)
        # every run's iterations (a warm-start source's PRETRAIN_FACTOR times as many) +
        # start-ups + evaluations, shared by `jobs` processes
        per_iter = (24 + 4 * PRETRAIN_FACTOR) / jobs
        evals_s = n_evals * 200 * 0.5 / jobs
        assert iters == int((8 * 3600 - 1800 - evals_s - 28 * 10.0 / jobs) / per_iter)
        assert f"{iters} iterations per run" in text
        assert f"of {PRETRAIN_FACTOR * iters} iterations each" in text
        wall = iters * per_iter + 28 * 10.0 / jobs + evals_s + 1800
        assert 8 * 3600 - per_iter <= wall <= 8 * 3600


def test_every_table_run_starts_from_the_warm_start_sources_of_its_backbone():
    plan = build_plan()
    for tid, run in plan.trains.items():
        if run.pretrain:
            assert run.init_from == () and tid.startswith("pre_")
            continue
        pp = "_pointpillar" if tid.endswith("_pointpillar") else ""
        teacher = "pre_early_pointpillar" if tid == "early_pointpillar" else "pre_early"
        # only the runs that build a teacher (early fusion, distillation) take one from it
        with_teacher = tid.split("_")[0] in ("early", "disconet", "v2xahd", "ablation")
        assert run.init_from == ((f"pre_none{pp}", teacher) if with_teacher
                                 else (f"pre_none{pp}",)), tid


def _quick_runs(*ids: str) -> list:
    """Runs of the quick plan, from scratch (no warm-start sources to wait for)."""
    plan = build_plan(quick=True)
    return [dataclasses.replace(plan.trains[i], init_from=()) for i in ids]


def test_parallel_trainings_resume_a_run_cut_short(quick, tmp_path):
    """--jobs: one-thread v2x-ahd-train processes side by side, each with its CPU time; a run
    that stops before its iterations (time budget) is not done, and the next call resumes it
    from its last.pt instead of starting over."""
    from v2x_ahd_ros.benchmark.runner import run_trainings, train_argv

    out, _ = quick
    data = out / "data"
    runs = _quick_runs("none", "fcooper")
    got = run_trainings(runs, data, tmp_path, 1, 2, "cpu", jobs=2)
    for r in runs:
        info = got[r.id]
        assert info["finished"] and info["iterations"] == 2 and info["cpu_s"] > 0
        assert (tmp_path / "runs" / r.id / "run.json").exists()
        assert "--resume" not in info["command"]
        log = (tmp_path / "runs" / r.id / "train.log").read_text()
        assert "training" in log
    # Done runs are skipped, nothing retrained.
    again = run_trainings(runs, data, tmp_path, 1, 2, "cpu", jobs=2)
    assert all(i["skipped"] for i in again.values())
    # A deadline already past: nothing starts, nothing is marked done.
    fresh = _quick_runs("v2vnet")
    assert run_trainings(fresh, data, tmp_path, 1, 2, "cpu", jobs=2, deadline=0.0) == {}
    assert not (tmp_path / "runs" / "v2vnet").exists()
    # An unfinished run (last.pt, no run.json): the next call resumes it.
    run_dir = tmp_path / "runs" / "fcooper"
    (run_dir / "run.json").unlink()
    argv = train_argv(runs[1], data, run_dir, 1, 3, 1, "cpu")
    assert argv[argv.index("--resume") + 1] == str(run_dir / "last.pt")
    res = run_trainings(runs[1:], data, tmp_path, 1000, 3, "cpu", jobs=2)["fcooper"]
    assert res["finished"] and res["iterations"] == 3
    assert "resumed from" in (run_dir / "train.log").read_text()


def test_time_budget_stops_resumably(quick, tmp_path, capsys):
    """A full call whose time budget ends before the plan: exit 3, the call recorded in
    legs.json, the iterations per run fixed in plan.json; a different --iters is refused."""
    out, _ = quick
    argv = ["--out", str(tmp_path), "--data", str(out / "data"), "--iters", "2",
            "--time-budget", "0", "--jobs", "2"]
    assert bench_main(argv) == 3
    assert "run the same command again" in capsys.readouterr().err
    legs = json.loads((tmp_path / "legs.json").read_text())
    assert legs[-1]["complete"] is False and legs[-1]["trains_done"] == 0
    assert json.loads((tmp_path / "plan.json").read_text())["iterations_per_run"] == 2
    assert bench_main(argv[:4] + ["--iters", "5", "--time-budget", "0"]) == 2
    assert "planned with 2 iterations" in capsys.readouterr().err


def _children(pid: int) -> list[int]:
    """The direct children of ``pid`` (Linux /proc: field 4 of /proc/<pid>/stat, after the
    parenthesized command name)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue                                  # exited meanwhile
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_sigterm_stops_parallel_trainings_resumably(quick, tmp_path):
    """SIGTERM to the benchmark (a service manager's stop; Ctrl-C reaches it the same way):
    its training processes save their last.pt, it records the call and exits 3 with a message,
    not a traceback, and leaves no child behind."""
    out, _ = quick
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "v2x_ahd_ros.benchmark.cli", "--out",
                             str(tmp_path), "--data", str(out / "data"), "--iters", "400",
                             "--jobs", "2"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        # until both training processes are in their loop (a train.log says "training")
        while len([p for p in (tmp_path / "runs").glob("*/train.log")
                   if "training" in p.read_text()]) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.5)
        children = _children(proc.pid)
        assert len(children) == 2, children
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 3, err
    assert "stopped by a signal" in err and "Traceback" not in err, err
    assert all(not Path(f"/proc/{c}").exists() for c in children), children
    started = [d for d in (tmp_path / "runs").iterdir() if (d / "train.log").exists()]
    assert len(started) == 2
    for d in started:                          # stopped short: last.pt to resume from, not done
        assert (d / "last.pt").exists() and not (d / "run.json").exists(), d
    legs = json.loads((tmp_path / "legs.json").read_text())
    assert legs[-1]["complete"] is False and legs[-1]["interrupted"] is True


def test_eval_cli_reproduces_a_row(quick, tmp_path, capsys):
    """The recorded ``v2x-ahd-eval`` command of a Table 2 row gives that row's numbers."""
    import shlex

    from v2x_ahd_ros.eval.cli import main as eval_main

    out, _ = quick
    res = json.loads((out / "results.json").read_text())
    for row in ("v2xvit", "late", "v2xvit@latency_100ms", "early@noise_0.2"):
        e = next(x for x in res["evals"] if x["id"] == row)
        argv = shlex.split(e["eval_command"].split("v2x_ahd_ros.eval.cli", 1)[1])
        assert eval_main(argv + ["--out-json", str(tmp_path / f"{row}.json")]) == 0
        got = json.loads((tmp_path / f"{row}.json").read_text())
        assert got["counts"]["frames"] == e["frames"] and got["counts"]["gt"] == e["gt"] > 0
        assert got["counts"]["predictions"] == e["predictions"]
        for sort in ("per_frame", "global_sort"):
            for thr in ("0.5", "0.7"):
                assert abs(got["ap"][sort][thr] - e["ap"][sort][thr]) < 1e-4, (row, sort, thr)
    capsys.readouterr()


def test_recipe_passes_through_to_the_simulator(tmp_path, capsys):
    from v2x_ahd_ros.benchmark.runner import sim_command

    cmd = sim_command(tmp_path, False, "v2", None, None)
    assert cmd[-2:] == ["--recipe", "v2"] and "benchmark" in cmd
    assert "--recipe" not in sim_command(tmp_path, True, None, None, None)
    # A generator that does not know the recipe: a clear error, exit status 2.
    rc = bench_main(["--quick", "--out", str(tmp_path / "o"), "--recipe", "no_such_recipe"])
    err = capsys.readouterr().err
    assert rc == 2 and "v2x-ahd-benchmark" in err and "recipe" in err


def test_late_bytes_count_the_boxes_each_agent_shares():
    """Late fusion's message size is what every agent detects on its own sweep (88 B a box),
    not the ego's merged output (which once gave 0 bytes when the ego kept nothing)."""
    import torch

    from v2x_ahd_ros.benchmark.runner import LATE_BYTES_PER_BOX, message_bytes
    from v2x_ahd_ros.data.dataset import collate
    from v2x_ahd_ros.data.view import iter_samples
    from v2x_ahd_ros.model.checkpoint import load_checkpoint
    from v2x_ahd_ros.strategy.intermediate import encode_batch, fuse_batch

    torch.set_num_threads(1)
    model, cfg, _ = load_checkpoint(ROOT / "checkpoints/compact.pt")
    s = next(iter_samples(SAMPLE, cfg.grid))
    batch = collate([s])
    n = len(s.agents)
    with torch.no_grad():
        own = fuse_batch(model, encode_batch(model, batch.points, n),
                         torch.ones(n, dtype=torch.long), torch.eye(4).expand(n, 4, 4),
                         batch.agent_types)
        counts = [len(d.boxes) for d in own]
        got = message_bytes(model, batch, "late")
    assert n >= 2 and sum(counts) > 0
    assert got == pytest.approx(np.mean(counts) * LATE_BYTES_PER_BOX)
    assert message_bytes(model, batch, "none") == 0.0


def test_eval_sample_agents_follow_the_mode_not_an_ego_only_checkpoint():
    from v2x_ahd_ros.config import Config, DataConfig
    from v2x_ahd_ros.eval.cli import EvalInputError, sample_max_agents

    solo = dataclasses.replace(Config(), data=dataclasses.replace(DataConfig(), max_agents=1))
    three = dataclasses.replace(Config(), data=dataclasses.replace(DataConfig(), max_agents=3))
    assert sample_max_agents(solo, "none") == 1
    assert sample_max_agents(solo, "late") == DataConfig().max_agents > 1
    assert sample_max_agents(three, "late") == 3 and sample_max_agents(three, "intermediate") == 3
    assert sample_max_agents(solo, "late", 2) == 2
    with pytest.raises(EvalInputError, match="--max-agents 0"):
        sample_max_agents(solo, "late", 0)


def test_set_reaches_every_training_run_and_is_fixed_by_the_plan(tmp_path, capsys):
    """--set KEY=VALUE: every run of the plan trains with it (under each run's own overrides);
    plan.json fixes it for the resumed calls; a key the config does not know stops the call
    before any data or training, naming the key."""
    from v2x_ahd_ros.benchmark.cli import _planned_iters

    common = {"anchors.matching": "rotated", "loss.kd_temperature": 3.0}
    plan = build_plan(common=common)
    assert all(r.overrides["anchors.matching"] == "rotated" for r in plan.trains.values())
    assert plan.trains["v2xahd_T1"].overrides["loss.kd_temperature"] == 1.0   # the row's own
    assert plan.trains["v2xahd"].overrides["loss.kd_temperature"] == 3.0
    assert "anchors.matching" not in build_plan().trains["v2xahd"].overrides
    assert _planned_iters(tmp_path, 50, True, {"head.dir_target": "anchor"}) == 50
    assert _planned_iters(tmp_path, 50, False, {"head.dir_target": "anchor"}) == 50
    with pytest.raises(ValueError, match="dir_target"):
        _planned_iters(tmp_path, 50, False, {})
    out = tmp_path / "o"
    rc = bench_main(["--out", str(out), "--iters", "2", "--set", "anchors.no_such_key=1"])
    err = capsys.readouterr().err
    assert rc == 2 and "no_such_key" in err and not (out / "data").exists()
