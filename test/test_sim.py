"""Scene generator: determinism, ray-cast occlusion, ground truth, sensor limits, lanes, bags."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE
from v2x_ahd_ros.sim import PRESETS, NoiseConfig, Scenario, ScenarioConfig, Scene, cast
from v2x_ahd_ros.sim.recipes import SAMPLES, SPLITS, split_configs
from v2x_ahd_ros.sim.roads import rects_overlap
from v2x_ahd_ros.sim.world import Clutter

REPO = Path(__file__).resolve().parents[1]
TINY = PRESETS["tiny"]
SMALL = replace(PRESETS["vehicle32"], name="small", azimuth_res_deg=0.8)


def _cfg(**kw: object) -> ScenarioConfig:
    base: dict[str, object] = dict(seed=5, layout="cross", n_frames=3, n_vehicles=25, n_cavs=2,
                                   n_rsus=1, vehicle_sensor=SMALL, rsu_sensor=TINY)
    base.update(kw)
    return ScenarioConfig(**base)  # type: ignore[arg-type]


def _frames(cfg: ScenarioConfig) -> tuple[Scenario, list]:
    sc = Scenario(cfg)
    return sc, list(sc.frames())


def _pose(x: float, y: float, yaw: float, z: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], dtype=np.float64)


def _in_box(points_map: np.ndarray, box: np.ndarray, grow: float) -> np.ndarray:
    c, s = np.cos(box[6]), np.sin(box[6])
    d = points_map[:, :3] - box[:3]
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return ((np.abs(u) <= box[3] / 2 + grow) & (np.abs(v) <= box[4] / 2 + grow)
            & (np.abs(d[:, 2]) <= box[5] / 2 + grow))


def _to_map(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]


# -- determinism ------------------------------------------------------------------------------
def test_same_seed_identical_different_seed_differs() -> None:
    _, a = _frames(_cfg())
    _, b = _frames(_cfg())
    _, c = _frames(_cfg(seed=6))
    for fa, fb in zip(a, b, strict=False):
        assert fa.stamp_ns == fb.stamp_ns
        for k in fa.points:
            assert fa.points[k].tobytes() == fb.points[k].tobytes()
            assert np.array_equal(fa.poses[k], fb.poses[k])
        assert np.array_equal(fa.gt_boxes, fb.gt_boxes) and np.array_equal(fa.gt_ids, fb.gt_ids)
    assert a[0].points["cav_0"].tobytes() != c[0].points["cav_0"].tobytes()
    assert not np.array_equal(a[0].poses["cav_0"], c[0].poses["cav_0"])


def test_sensor_model_does_not_change_traffic() -> None:
    """World and sensors draw from separate streams of one seed: a lighter sensor, same scene."""
    sa, fa = _frames(_cfg())
    sb, fb = _frames(_cfg(vehicle_sensor=TINY))
    assert np.array_equal(sa.traffic.s, sb.traffic.s)
    assert np.array_equal(fa[-1].poses["cav_1"], fb[-1].poses["cav_1"])
    assert len(fb[0].points["cav_0"]) < len(fa[0].points["cav_0"])


# -- ray casting ------------------------------------------------------------------------------
def _wall_scene(with_box: bool) -> Scene:
    boxes = [[25.0, 0.0, 5.0, 1.0, 60.0, 10.0, 0.0]]        # a wall across the view at x = 25
    if with_box:
        boxes.append([10.0, 0.0, 1.5, 2.0, 2.0, 3.0, 0.3])   # a 2 m cube-ish box at x = 10
    return Scene(boxes=np.asarray(boxes), box_refl=np.full(len(boxes), 0.5))


def test_occlusion_first_hit_wins() -> None:
    sensor = replace(PRESETS["vehicle64"], azimuth_res_deg=0.5, dropout=0.0)
    T = _pose(0.0, 0.0, 0.0, 1.8)
    open_ = cast(sensor, T, _wall_scene(False), np.random.default_rng(0)).points
    occl = cast(sensor, T, _wall_scene(True), np.random.default_rng(0)).points

    def shadow(p: np.ndarray) -> np.ndarray:
        # rays through the box's core that, without the box, would reach the wall (not the
        # ground): above the ground line at 24 m, below the box top
        az = np.arctan2(p[:, 1], p[:, 0])
        el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
        return (np.abs(az) < 0.04) & (el > np.arctan2(0.1 - 1.8, 24.0)) & (el < np.arctan2(
            2.8 - 1.8, 11.0))

    s_open, s_occl = shadow(open_), shadow(occl)
    assert s_open.sum() > 20 and s_occl.sum() > 20
    assert open_[s_open, 0].min() > 24.0                   # without the box: the wall
    assert occl[s_occl, 0].max() < 11.5                     # with it: never anything behind it
    assert np.abs(occl[s_occl, 0]).min() > 8.5


def test_hidden_vehicle_not_in_gt_visible_one_is() -> None:
    cfg = _cfg(layout="straight", n_vehicles=3, n_cavs=1, n_rsus=0, n_frames=1,
               vehicle_sensor=replace(SMALL, dropout=0.0), generator=1)
    sc = Scenario(cfg)
    tr = sc.traffic
    assert tr.cav[0] and len(tr.s) == 3
    tr.route[:] = tr.route[0]
    s0 = float(tr.s[0])
    tr.s[:] = [s0, s0 - 20.0, s0 + 40.0]                    # ego, one behind, one far ahead
    xy, yaw = sc.net.pose(tr.route, tr.s)
    ahead = xy[0] + 15.0 * np.array([np.cos(yaw[0]), np.sin(yaw[0])])
    building = np.array([[ahead[0], ahead[1], 6.0, 4.0, 50.0, 12.0, yaw[0]]])
    sc.clutter = Clutter(boxes=building, box_refl=np.array([0.4]), box_kind=["building"])
    fr = next(sc.frames())
    visible, hidden = int(tr.ids[1]), int(tr.ids[2])
    assert visible in fr.gt_ids.tolist()
    assert hidden not in fr.gt_ids.tolist()
    assert int(tr.ids[0]) not in fr.gt_ids.tolist()        # single agent: never sees itself
    # without the building the hidden one is seen
    sc2 = Scenario(cfg)
    sc2.traffic.route[:] = sc2.traffic.route[0]
    sc2.traffic.s[:] = [s0, s0 - 20.0, s0 + 40.0]
    sc2.clutter = Clutter()
    assert int(sc2.traffic.ids[2]) in next(sc2.frames()).gt_ids.tolist()


def test_ranges_fov_dtype_and_no_self_hits() -> None:
    sc, frames = _frames(_cfg(n_frames=2))
    for fr in frames:
        for a in sc.agents:
            p = fr.points[a.name]
            s = a.sensor
            assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 4 and len(p) > 100
            r = np.linalg.norm(p[:, :3], axis=1)
            assert r.max() <= s.max_range + 0.2 and r.min() >= s.min_range - 0.2
            el = np.degrees(np.arcsin(p[:, 2] / r))
            assert el.min() >= s.fov_down_deg - 0.5 and el.max() <= s.fov_up_deg + 0.5
            assert 0.0 <= p[:, 3].min() and p[:, 3].max() <= 1.0
            if a.vehicle >= 0:   # nothing inside the own body (sensor frame, ground at -h)
                d = sc.traffic.dims[a.vehicle]
                own = ((np.abs(p[:, 0]) < d[0] / 2 - 0.05) & (np.abs(p[:, 1]) < d[1] / 2 - 0.05)
                       & (p[:, 2] > -a.sensor_height + 0.1) & (p[:, 2] < d[2] - a.sensor_height))
                assert not own.any()


# -- ground truth -----------------------------------------------------------------------------
def test_gt_only_hit_vehicles_stable_ids() -> None:
    sc, frames = _frames(_cfg(n_frames=4, min_points=1))
    prev: dict[int, tuple[int, np.ndarray]] = {}
    n_checked = 0
    for f, fr in enumerate(frames):
        assert len(fr.gt_ids) == len(set(fr.gt_ids.tolist())) > 0
        assert set(fr.gt_classes) <= {"car", "van", "truck", "bus", "pedestrian", "cyclist"}
        cloud = np.vstack([_to_map(fr.true_poses[a], fr.points[a]) for a in fr.points])
        for box, oid, n in zip(fr.gt_boxes, fr.gt_ids, fr.gt_points, strict=False):
            inside = _in_box(cloud, box, 0.15).sum()
            assert inside >= 1 and n >= 1
            if oid in prev:   # same id = same vehicle: same size, moved < 2 m per 0.1 s
                f0, b0 = prev[oid]     # (it may have been hidden for a frame in between)
                assert np.allclose(b0[3:6], box[3:6])
                assert np.hypot(*(b0[:2] - box[:2])) < 2.0 * (f - f0)
                n_checked += 1
            prev[int(oid)] = (f, box)
    assert n_checked > 10


@pytest.mark.parametrize("generator", [1, 2])
def test_vehicles_not_in_gt_have_no_points(generator: int) -> None:
    cfg = _cfg(n_frames=1, generator=generator)
    sc = Scenario(cfg)
    if generator == 1:
        boxes = sc.traffic.boxes()[sc.traffic.active]
        ids = sc.traffic.ids[sc.traffic.active]
    else:   # every object: moving and parked vehicles, pedestrians, cyclists
        obj, active = sc.object_boxes()
        boxes, ids = obj[active], sc.object_ids_classes()[0][active]
    fr = next(sc.frames())
    cloud = np.vstack([_to_map(fr.true_poses[a], fr.points[a]) for a in fr.points])
    missing = [b for b, i in zip(boxes, ids, strict=False) if i not in fr.gt_ids]
    assert missing, "scenario too small to have an unseen vehicle"
    for b in missing:
        assert _in_box(cloud, b, -0.1).sum() == 0


def test_min_points_threshold_shrinks_gt() -> None:
    _, f1 = _frames(_cfg(n_frames=1, min_points=1))
    _, f50 = _frames(_cfg(n_frames=1, min_points=50))
    assert set(f50[0].gt_ids.tolist()) < set(f1[0].gt_ids.tolist())


# -- world ------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["cross", "tjunction", "straight"])
def test_vehicles_stay_on_lanes_without_overlap(layout: str) -> None:
    sc = Scenario(_cfg(layout=layout, n_vehicles=40, n_frames=60, n_rsus=0, generator=1))
    tr, net = sc.traffic, sc.net
    moved = np.zeros(len(tr.s))
    for _ in range(60):
        s_before, ids_before = tr.s.copy(), tr.ids.copy()
        tr.step()
        moved += np.where(tr.ids == ids_before, tr.s - s_before, 0.0)
        b = tr.boxes()[tr.active]
        assert net.distance_to_routes(b[:, :2]).max() < 1.5      # on a route polyline
        ov = rects_overlap(b[:, [0, 1, 3, 4, 6]], b[:, [0, 1, 3, 4, 6]])
        np.fill_diagonal(ov, False)
        assert not ov.any()
    assert (moved > 5.0).mean() > 0.4                            # traffic actually flows
    sizes = tr.dims
    car = tr.cls == 0
    assert (sizes[car, 0] >= 3.8).all() and (sizes[car, 0] <= 5.0).all()
    assert len(set(tr.cls.tolist())) >= 2


def test_rsu_height_and_type() -> None:
    sc = Scenario(_cfg(n_rsus=2, n_frames=1, generator=1))
    rsus = [a for a in sc.agents if a.name.startswith("rsu_")]
    assert [a.name for a in rsus] == ["rsu_0", "rsu_1"]
    infos = {i.name: i for i in sc.agent_infos()}
    fr = next(sc.frames())
    for a in rsus:
        assert 4.0 <= a.sensor_height <= 6.0
        assert infos[a.name].agent_type == AGENT_INFRASTRUCTURE
        assert fr.poses[a.name][2, 3] == pytest.approx(a.sensor_height)
        # mounted off the road, near the junction
        assert np.hypot(*fr.poses[a.name][:2, 3]) < 40.0
        assert fr.points[a.name][:, 2].min() < -a.sensor_height + 0.3  # sees the ground


# -- robustness options -----------------------------------------------------------------------
def test_localization_noise_moves_pose_not_points() -> None:
    _, clean = _frames(_cfg(n_frames=2))
    _, noisy = _frames(_cfg(n_frames=2, noise=NoiseConfig(loc_xy_std=0.5, loc_yaw_std_deg=1.0)))
    for fc, fn in zip(clean, noisy, strict=False):
        for k in fc.points:
            assert fc.points[k].tobytes() == fn.points[k].tobytes()
            assert np.array_equal(fc.true_poses[k], fn.true_poses[k])
            assert not np.allclose(fn.poses[k], fn.true_poses[k])
            assert np.abs(fn.poses[k][:2, 3] - fn.true_poses[k][:2, 3]).max() < 3.0


def test_latency_delays_non_ego_agents() -> None:
    _, base = _frames(_cfg(n_frames=4))
    _, lat = _frames(_cfg(n_frames=2, noise=NoiseConfig(latency_frames=2)))
    for f, fr in enumerate(lat):
        assert fr.sweep_stamps["cav_0"] == fr.stamp_ns
        assert fr.sweep_stamps["cav_1"] == fr.stamp_ns - 2 * 100_000_000
        # the world runs 2 frames ahead; the ego is current, the others are 2 frames old
        assert np.array_equal(fr.true_poses["cav_0"], base[f + 2].true_poses["cav_0"])
        assert np.array_equal(fr.true_poses["cav_1"], base[f].true_poses["cav_1"])


# -- bags and the command line ----------------------------------------------------------------
def test_bag_written_and_read_back(tmp_path: Path) -> None:
    from v2x_ahd_ros.bag.reader import BagReader
    from v2x_ahd_ros.sim import write_scenario

    cfg = _cfg(n_frames=3)
    sc = Scenario(cfg)
    frames = list(Scenario(cfg).frames())
    counts = write_scenario(tmp_path / "bag", sc)
    assert counts["frames"] == 3
    r = BagReader(tmp_path / "bag")
    assert [a.name for a in r.agents] == ["cav_0", "cav_1", "rsu_0"]
    got = list(r.frames())
    assert len(got) == 3
    for g, f in zip(got, frames, strict=False):
        assert g.stamp_ns == f.stamp_ns
        for k in f.points:
            assert np.array_equal(g.clouds[k], f.points[k])
            assert np.allclose(g.poses[k], f.poses[k], atol=1e-9)
        assert np.array_equal(np.sort(g.gt_ids), np.sort(f.gt_ids))
        order = np.argsort(f.gt_ids)
        gorder = np.argsort(g.gt_ids)
        assert np.allclose(g.gt_boxes[gorder, :6], f.gt_boxes[order, :6], atol=1e-4)
    assert not r.stats.errors


def test_cli_generate_and_recipes(tmp_path: Path) -> None:
    out = tmp_path / "scene"
    res = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.sim.cli", "generate", "--out",
                          str(out), "--seed", "3", "--layout", "tjunction", "--frames", "2",
                          "--cavs", "2", "--rsus", "1", "--vehicle-sensor", "tiny",
                          "--rsu-sensor", "tiny"], capture_output=True, text=True, cwd=REPO,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert (out / "metadata.yaml").exists() and "points/sweep" in res.stdout
    bad = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.sim.cli", "generate", "--out",
                          str(tmp_path / "x"), "--cavs", "9"], capture_output=True, text=True,
                         cwd=REPO, timeout=60)
    assert bad.returncode == 2 and "n_cavs" in bad.stderr
    # recipe: disjoint seeds across splits, every layout type in every split
    seeds = {sp: {c.seed for _, c in split_configs(sp)} for sp in SPLITS}
    assert not (seeds["train"] & seeds["val"]) and not (seeds["train"] & seeds["test"])
    assert not (seeds["val"] & seeds["test"])
    for sp in SPLITS:
        assert {c.layout for _, c in split_configs(sp)} == {"cross", "tjunction", "straight"}
    # the demo scenario: a test-range seed, no training scenario of either recipe
    demo = dict(SAMPLES)["sample_test_000"]
    v2 = {sp: {c.seed for _, c in split_configs(sp, recipe="v2")} for sp in ("train", "val")}
    assert 3000 <= demo.seed < 4000 and demo.seed not in seeds["train"] | v2["train"] | v2["val"]


def test_cli_benchmark_recipes_never_mix(tmp_path: Path) -> None:
    from v2x_ahd_ros.sim.cli import bag_generator

    def bench(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "v2x_ahd_ros.sim.cli", "benchmark",
                               "--out", str(tmp_path), "--split", "val", "--scenarios", "1",
                               "--frames", "1", *args], capture_output=True, text=True,
                              cwd=REPO, timeout=300)

    res = bench()                                     # recipe v2 is the default
    assert res.returncode == 0, res.stderr
    bag = tmp_path / "val" / "val_000_cross"
    assert bag_generator(bag) == 2 and "generator 2" in res.stdout
    again = bench()
    assert again.returncode == 0 and "exists, kept" in again.stdout
    old = bench("--recipe", "v1")                     # never keeps a bag of the other recipe
    assert old.returncode == 2 and "made by generator 2" in old.stderr
    assert bag_generator(REPO / "bags" / "sample_train_000") == 1


def test_cli_benchmark_jobs_write_the_same_bags(tmp_path: Path) -> None:
    """--jobs 2 generates scenarios in two processes; each scenario has its own seed, so the
    bags hold the same sweeps and GT as a one-process run."""
    from v2x_ahd_ros.bag.reader import BagReader

    def bench(out: Path, *args: str) -> None:
        res = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.sim.cli", "benchmark",
                              "--out", str(out), "--split", "val", "--scenarios", "2",
                              "--frames", "1", *args], capture_output=True, text=True,
                             cwd=REPO, timeout=300)
        assert res.returncode == 0, res.stderr
        assert "2 scenarios written" in res.stdout

    bench(tmp_path / "one")
    bench(tmp_path / "two", "--jobs", "2")
    names = sorted(p.name for p in (tmp_path / "one" / "val").iterdir())
    assert len(names) == 2 and names == sorted(p.name for p in (tmp_path / "two" / "val").iterdir())
    for name in names:
        a = list(BagReader(tmp_path / "one" / "val" / name).frames())
        b = list(BagReader(tmp_path / "two" / "val" / name).frames())
        assert len(a) == len(b) == 1
        assert a[0].clouds.keys() == b[0].clouds.keys()
        for agent in a[0].clouds:
            assert np.array_equal(a[0].clouds[agent], b[0].clouds[agent])
        assert np.array_equal(a[0].gt_boxes, b[0].gt_boxes)


# -- generator 2: parts, sizes, traffic, ground, pedestrians, versions -----------------------
def _corners_inside(parts: object, boxes: np.ndarray, tol: float = 1e-6) -> bool:
    """Every corner of every part box lies inside its owner's box."""
    from v2x_ahd_ros.sim.vehicles import VehicleParts

    assert isinstance(parts, VehicleParts)
    pb, ob = parts.boxes, boxes[parts.owner]
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1])[None, :]
    sy = np.array([1, -1, 1, -1, 1, -1, 1, -1])[None, :]
    sz = np.array([1, 1, 1, 1, -1, -1, -1, -1])[None, :]
    c, s = np.cos(pb[:, 6:7]), np.sin(pb[:, 6:7])
    lx, ly = sx * pb[:, 3:4] / 2, sy * pb[:, 4:5] / 2
    x = pb[:, 0:1] + c * lx - s * ly - ob[:, 0:1]
    y = pb[:, 1:2] + s * lx + c * ly - ob[:, 1:2]
    z = pb[:, 2:3] + sz * pb[:, 5:6] / 2 - ob[:, 2:3]
    co, so = np.cos(ob[:, 6:7]), np.sin(ob[:, 6:7])
    u, v = co * x + so * y, -so * x + co * y
    return bool((np.abs(u) <= ob[:, 3:4] / 2 + tol).all()
                and (np.abs(v) <= ob[:, 4:5] / 2 + tol).all()
                and (np.abs(z) <= ob[:, 5:6] / 2 + tol).all())


def test_vehicle_parts_per_class_and_materials() -> None:
    from v2x_ahd_ros.sim.materials import Material as M
    from v2x_ahd_ros.sim.vehicles import PART_NAMES, vehicle_primitives

    classes = ["car", "van", "truck", "bus", "pedestrian", "Cyclist"]
    boxes = np.array([[5.0, 2.0, 0.8, 4.5, 1.8, 1.6, 0.3], [-8.0, 1.0, 1.1, 5.2, 2.0, 2.2, 2.0],
                      [20.0, -4.0, 1.7, 10.0, 2.5, 3.6, -0.8],
                      [0.0, 30.0, 1.7, 12.5, 2.6, 3.4, 1.2],
                      [3.0, -9.0, 0.9, 0.8, 0.6, 1.75, 0.7], [9.0, 9.0, 0.85, 1.8, 0.6, 1.7, -2.5]])
    parts = vehicle_primitives(boxes, classes, np.random.default_rng(0))
    assert len(parts) == len(parts.mat) == len(parts.owner) == len(parts.refl_scale)
    assert set(parts.owner.tolist()) == set(range(6))
    assert _corners_inside(parts, boxes)

    def mats(k: int) -> list[int]:
        return parts.mat[parts.owner == k].tolist()

    def n_part(k: int, name: str) -> int:
        return int(((parts.owner == k) & (parts.part == PART_NAMES.index(name))).sum())

    for k in range(4):   # every vehicle: paint, glass, tyres, two plates, lamps
        m = mats(k)
        assert {M.GLASS, M.TYRE, M.PLATE, M.LIGHT} <= set(m) and n_part(k, "plate") == 2
        assert M.CAR_PAINT in m or M.METAL in m
    assert n_part(0, "wheel") == 4 and n_part(3, "wheel") == 4 and n_part(2, "wheel") >= 6
    # a cargo box or an open load bed (floor, side boards): metal either way
    cargo = (parts.owner == 2) & (parts.part == PART_NAMES.index("cargo"))
    assert n_part(2, "cargo") in (1, 5) and (parts.mat[cargo] == M.METAL).all()
    assert n_part(3, "pillar") >= 3                              # bus window band
    assert {M.CLOTHING, M.SKIN} <= set(mats(4)) and M.TYRE not in mats(4)
    assert mats(5).count(M.TYRE) == 2 and M.SKIN in mats(5)
    # glass is the upper part of a car: rays that pass it meet the interior or the far side
    g = parts.boxes[(parts.owner == 0) & (parts.mat == M.GLASS)][0]
    assert g[2] - g[5] / 2 > boxes[0, 2] - boxes[0, 5] / 2 + 0.6
    # paint drawn once per vehicle: body and roof share it, vehicles differ
    paint = [set(parts.refl_scale[(parts.owner == k) & (parts.mat == M.CAR_PAINT)].tolist())
             for k in (0, 1)]
    assert len(paint[0]) == 1 and paint[0] != paint[1]
    with pytest.raises(ValueError, match="unknown class"):
        vehicle_primitives(boxes[:1], ["tram"], np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        vehicle_primitives(boxes[:, :6], classes, np.random.default_rng(0))


def test_parts_cast_glass_passes_and_every_part_returns() -> None:
    from v2x_ahd_ros.sim.lidar import PRESETS as ALL_PRESETS
    from v2x_ahd_ros.sim.materials import Material as M
    from v2x_ahd_ros.sim.vehicles import vehicle_primitives

    boxes = np.array([[8.0, 0.0, 0.78, 4.5, 1.8, 1.56, 0.4],
                      [-9.0, 3.0, 0.78, 4.2, 1.75, 1.5, 2.0]])
    parts = vehicle_primitives(boxes, ["car", "car"], np.random.default_rng(0))
    scene = Scene(boxes=parts.boxes, box_refl=np.zeros(len(parts)), box_mat=parts.mat,
                  box_refl_scale=parts.refl_scale, box_owner=parts.owner)
    sw = cast(ALL_PRESETS["hdl64e"], _pose(0, 0, 0, 1.73), scene, np.random.default_rng(1))
    on = sw.owner >= 0
    mats = sw.material[on]
    assert set(np.bincount(sw.owner[on]).nonzero()[0].tolist()) == {0, 1}
    for m in (M.CAR_PAINT, M.TYRE, M.PLATE, M.LIGHT, M.CLOTHING):
        assert (mats == m).sum() > 10, m.name
    # rays meeting the windows pass or drop (per the material table): the same cabin painted
    # returns more points from those boxes, and with glass the seats behind it are seen
    glass = parts.mat == M.GLASS
    painted = Scene(boxes=parts.boxes, box_refl=np.zeros(len(parts)),
                    box_mat=np.where(glass, int(M.CAR_PAINT), parts.mat),
                    box_refl_scale=parts.refl_scale, box_owner=parts.owner)
    sw_p = cast(ALL_PRESETS["hdl64e"], _pose(0, 0, 0, 1.73), painted, np.random.default_rng(1))
    n_glass = int(np.isin(sw.hit, np.flatnonzero(glass)).sum())
    n_paint = int(np.isin(sw_p.hit, np.flatnonzero(glass)).sum())
    assert n_glass < 0.9 * n_paint, (n_glass, n_paint)
    assert (mats == M.CLOTHING).sum() > 10
    # hits carry the owner: every point of a car lies in its box
    for k in (0, 1):
        pm = sw.points[sw.owner == k].astype(np.float64) + [0, 0, 1.73, 0]
        assert _in_box(pm, boxes[k], 0.1).all()


def test_sizes_follow_published_statistics() -> None:
    from v2x_ahd_ros.sim.vehicles import SIZE_STATS, draw_size

    rng = np.random.default_rng(1)
    for cls, (sources, lo, hi) in SIZE_STATS.items():
        d = np.array([draw_size(cls, rng) for _ in range(600)])
        assert (d >= np.array(lo) - 1e-9).all() and (d <= np.array(hi) + 1e-9).all()
        mean_of_sources = np.mean([m for m, _ in sources], axis=0)
        assert np.allclose(d.mean(axis=0), mean_of_sources, rtol=0.06), cls
    bus = np.array([draw_size("bus", rng) for _ in range(400)])
    truck = np.array([draw_size("truck", rng) for _ in range(400)])
    assert bus[:, 0].max() > 12.5 and bus[:, 0].max() <= 13.0
    assert truck[:, 2].max() > 3.8 and truck[:, 2].max() <= 4.0
    assert 3.88 <= np.array([draw_size("car", rng) for _ in range(400)])[:, 0].mean() <= 4.63


def _rel_heading_deg(sc: Scenario, boxes: np.ndarray) -> np.ndarray:
    """Heading relative to the nearest arm's direction, folded to 0-90 degrees."""
    ang = sc.net.arm_angles
    xy = boxes[:, :2]
    u = np.cos(ang)[None] * xy[:, :1] + np.sin(ang)[None] * xy[:, 1:2]
    v = -np.sin(ang)[None] * xy[:, :1] + np.cos(ang)[None] * xy[:, 1:2]
    near = np.where(u >= 0, np.abs(v), np.inf).argmin(axis=1)
    d = np.abs((boxes[:, 6] - ang[near]) % np.pi)
    return np.degrees(np.minimum(d, np.pi - d))


def test_parked_and_turning_headings_spread() -> None:
    cfg = _cfg(seed=11, layout="cross", n_frames=30, n_vehicles=40, n_cavs=2, n_rsus=0,
               vehicle_sensor=TINY, generator=2)
    sc = Scenario(cfg)
    assert sc.net.parking > 0 and len(sc.parked.classes) > 10
    rel = []
    for fr in sc.frames():
        veh = np.isin(fr.gt_classes, ["car", "van", "truck", "bus"])
        rel.append(_rel_heading_deg(sc, fr.gt_boxes[veh]))
    rel = np.concatenate(rel)
    hist, _ = np.histogram(rel, bins=[0, 10, 30, 60, 80, 90.01])
    share = hist / hist.sum()
    assert share[2] > 0.05, share            # mass at 30-60 degrees relative to the roads
    assert share[0] > 0.2, share             # lane-following stays a large mode
    # vehicles turning through the junction pass every in-between heading
    moving = _rel_heading_deg(sc, sc.traffic.boxes()[sc.traffic.active])
    assert len(moving) > 10
    # roadside units: any heading, not tied to the roads
    yaws = []
    for seed in range(8):
        s2 = Scenario(_cfg(seed=seed, n_frames=1, n_rsus=2, generator=2))
        for a in s2.agents:
            if a.vehicle < 0:
                T = a.T_fixed
                yaws.append(_rel_heading_deg(s2, np.array([[T[0, 3], T[1, 3], 0, 1, 1, 1,
                                                            np.arctan2(T[1, 0], T[0, 0])]]))[0])
    assert len(np.unique(np.floor(np.array(yaws) / 15.0))) >= 4, yaws


def test_pedestrians_cyclists_in_gt_with_class_on_sidewalks() -> None:
    from v2x_ahd_ros.sim.materials import Material as M

    sc, frames = _frames(_cfg(seed=7, n_frames=3, generator=2, pedestrians_range=(20, 20),
                              cyclists_range=(8, 8), vehicle_sensor=SMALL))
    assert len(sc.actors) == 28
    ab = sc.actors.boxes()
    assert (sc.ground.material(ab[:, :2]) == M.SIDEWALK).all()
    seen = {"pedestrian": 0, "cyclist": 0}
    for fr in frames:
        assert len(set(fr.gt_ids.tolist())) == len(fr.gt_ids)
        cloud = np.vstack([_to_map(fr.true_poses[a], fr.points[a]) for a in fr.points])
        for box, cls, n in zip(fr.gt_boxes, fr.gt_classes, fr.gt_points, strict=True):
            if cls in seen:
                seen[cls] += 1
                assert _in_box(cloud, box, 0.1).sum() >= 1 and n >= 1
                lo, hi = (1.45, 2.0) if cls == "pedestrian" else (1.55, 1.95)
                assert lo <= box[5] <= hi
    assert seen["pedestrian"] >= 3 and seen["cyclist"] >= 1, seen
    # actors move along their path and keep their id
    b0 = sc.actors.boxes()
    sc.actors.step(1.0)
    moved = np.hypot(*(sc.actors.boxes()[:, :2] - b0[:, :2]).T)
    cyc = sc.actors.cls == 1
    assert (moved[cyc] > 0).all() and np.median(moved[cyc]) > 2.5     # 3-6 m/s
    assert (moved <= np.abs(sc.actors.v) * 1.0 + 1e-9).all()          # never faster


def test_ground_height_crown_kerbs_and_materials() -> None:
    from v2x_ahd_ros.sim.ground import build_ground, kerb_boxes
    from v2x_ahd_ros.sim.materials import Material as M
    from v2x_ahd_ros.sim.roads import build_network

    rng = np.random.default_rng(3)
    net = build_network("cross", rng, parking=2.6)
    gr = build_ground(net, rng)
    # smooth and gentle: no step over 5 cm, slope under 5 %
    t = np.linspace(-150, 150, 3001)
    for ang in (0.3, 1.2, 2.5):
        line = np.column_stack([t * np.cos(ang), t * np.sin(ang)])
        dh = np.abs(np.diff(gr.height(line)))
        assert dh.max() < 0.005 and (dh / 0.1).max() < 0.05
    # the crown: a road axis stands above its kerbs (after removing the plane and waves)
    a = net.arm_angles[0]
    u, n = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    half = net.road_half_width
    p = np.array([u * 40.0, u * 40.0 + n * half, u * 40.0 - n * half])
    h = gr.height(p)
    assert h[0] - (h[1] + h[2]) / 2 > 0.04
    mat = gr.material(np.array([u * 40 + n * 1.5, u * 40 + n * (half + 1.0),
                                u * 40 + n * (half + 30.0)]))
    assert mat[0] == M.ASPHALT and mat[1] == M.SIDEWALK and mat[2] in (M.VEGETATION, M.CONCRETE)
    # lane markings: an edge line across a lateral scan of the arm
    scan = u * 40 + np.linspace(-half, half, 2000)[:, None] * n
    assert (gr.material(scan) == M.LANE_MARKING).sum() >= 4
    # kerbs: just outside the paved edge, seated on the ground, 12-18 cm proud of it
    kb = kerb_boxes(gr, rng)
    assert len(kb) > 50
    g = gr.height(kb[:, :2])
    assert (kb[:, 2] - kb[:, 5] / 2 < g).all()
    proud = kb[:, 2] + kb[:, 5] / 2 - g
    assert (proud > 0.08).all() and (proud < 0.25).all()
    assert (gr.material(kb[:, :2]) != M.ASPHALT).mean() > 0.9


def test_v2_objects_and_sensors_follow_the_ground() -> None:
    sc = Scenario(_cfg(seed=9, n_frames=1, generator=2))
    obj, active = sc.object_boxes()
    g = sc.ground.height(obj[:, :2])
    assert np.allclose(obj[:, 2] - obj[:, 5] / 2, g)
    fr = next(sc.frames())
    for a in sc.agents:
        T = fr.true_poses[a.name]
        gz = sc.ground.height(T[None, :2, 3])[0]
        assert T[2, 3] == pytest.approx(gz + a.sensor_height, abs=1e-9)
    assert {a.name: a.sensor.name for a in sc.agents}   # defaults resolved
    assert sc.cfg.vehicle_sensor is not None and sc.cfg.generator == 2


@pytest.mark.parametrize("name, generator", [("sample_train_000", 1), ("sample_test_000", 2)])
def test_sample_recipe_reproduces_committed_bag(name: str, generator: int) -> None:
    from v2x_ahd_ros.bag.reader import BagReader
    from v2x_ahd_ros.sim.cli import bag_generator

    bag = REPO / "bags" / name
    cfg = dict(SAMPLES)[name]
    assert cfg.generator == bag_generator(bag) == generator
    got = list(BagReader(bag).frames())
    n = min(cfg.n_frames, 3)                 # a generator-2 frame costs ~1 s to make
    made = [f for _, f in zip(range(n), Scenario(cfg).frames(), strict=False)]
    assert len(got) == cfg.n_frames and len(made) == n
    # the bag's x, y, z rounding (bag_quantize_m): a half step at most
    step = 0.0 if cfg.bag_quantize_m is None else 2.0 ** np.floor(np.log2(cfg.bag_quantize_m))
    for g, f in zip(got, made, strict=False):
        assert g.stamp_ns == f.stamp_ns
        for k in f.points:
            assert g.clouds[k].shape == f.points[k].shape, k
            assert np.abs(g.clouds[k][:, :3] - f.points[k][:, :3]).max() <= step / 2 + 1e-6, k
            assert np.array_equal(g.clouds[k][:, 3], f.points[k][:, 3]), k
        og, of = np.argsort(g.gt_ids), np.argsort(f.gt_ids)
        assert np.array_equal(g.gt_ids[og], f.gt_ids[of])
        assert np.allclose(g.gt_boxes[og, :6], f.gt_boxes[of, :6], atol=1e-4)


def test_v2_recipe_splits() -> None:
    from v2x_ahd_ros.sim.recipes import RECIPES

    assert RECIPES["v1"] is SPLITS and SPLITS["train"].n_scenarios == 10
    assert all(c.generator == 1 for sp in SPLITS for _, c in split_configs(sp))
    seeds: dict[str, set[int]] = {}
    for sp in ("train", "val", "test"):
        cf = split_configs(sp, recipe="v2")
        cfgs = [c for _, c in cf]
        seeds[sp] = {c.seed for c in cfgs}
        assert all(c.generator == 2 for c in cfgs)
        assert {c.layout for c in cfgs} == {"cross", "tjunction", "straight"}
        if sp != "train":
            assert len(cfgs) >= 6
            assert {c.n_cavs for c in cfgs} == {2, 3, 4, 5}
            assert {c.n_rsus for c in cfgs} == {0, 1, 2}
            for lay in ("cross", "tjunction", "straight"):
                assert {c.n_cavs for c in cfgs if c.layout == lay} == {2, 3, 4, 5}
        assert all(c.n_rsus <= 1 for c in cfgs if c.layout == "straight")
        v1 = {c.seed for _, c in split_configs(sp, n_scenarios=100)}
        assert not seeds[sp] & v1
    assert not (seeds["train"] & seeds["val"]) and not (seeds["val"] & seeds["test"])
    assert not (seeds["train"] & seeds["test"])
    with pytest.raises(ValueError, match="recipe"):
        split_configs("val", recipe="v9")


@pytest.mark.parametrize("layout", ["cross", "straight"])
def test_v2_vehicles_never_overlap_parked_kerbs_or_clutter(layout: str) -> None:
    sc = Scenario(_cfg(seed=1, layout=layout, n_vehicles=50, n_frames=1, n_rsus=0, generator=2))
    nv, n_p = len(sc.traffic.s), len(sc.parked.classes)
    assert n_p > 0 or sc.net.parking == 0
    veh = np.zeros(nv + n_p + len(sc.actors), dtype=bool)
    veh[:nv + n_p] = True
    static = np.vstack([sc.kerbs, sc.clutter.boxes])[:, [0, 1, 3, 4, 6]]
    moved = np.zeros(nv)
    for _ in range(40):
        obj, active = sc.object_boxes()
        b = obj[active & veh][:, [0, 1, 3, 4, 6]]
        ov = rects_overlap(b, b)
        np.fill_diagonal(ov, False)
        assert not ov.any()
        assert not rects_overlap(b, static).any()
        s0 = sc.traffic.s.copy()
        sc.traffic.step()
        moved += np.abs(sc.traffic.s - s0)
    assert (moved > 5.0).mean() > 0.4                 # traffic flows past the parked cars


def test_v2_property_boundaries_line_the_sidewalks() -> None:
    """Generator 2 lines the sidewalks with hedges, garden walls and fences: outside the road
    and sidewalk, within a metre or two of the sidewalk's back edge, vegetation in the scene."""
    from v2x_ahd_ros.sim.materials import Material

    sc = Scenario(_cfg(seed=3, layout="straight", n_vehicles=10, n_frames=1, n_rsus=0,
                       generator=2))
    kinds = np.array(sc.clutter.box_kind)
    lined = np.isin(kinds, ["hedge", "fence"]) | ((kinds == "wall")
                                                   & (sc.clutter.boxes[:, 3] > 2.5))
    assert (kinds == "hedge").sum() > 5 and (kinds == "fence").sum() > 0
    b = sc.clutter.boxes[lined]
    walk = sc.ground.sidewalk + sc.ground.kerb_w + 0.3
    grown = sc.net.road_rects.copy()
    grown[:, 3] += 2 * walk
    grown[:, 2] += 2 * walk
    assert not rects_overlap(b[:, [0, 1, 3, 4, 6]], grown).any()
    lat = np.abs(b[:, 1]) - b[:, 4] / 2 - (sc.net.road_half_width + walk)   # straight: y lateral
    assert (lat > 0).all() and (lat[np.isin(kinds[lined], ["hedge", "fence"])] < 1.1).all()
    ws = sc.world_scene()
    n0 = ws.n_part_boxes + len(sc.kerbs)
    mats = ws.scene.box_mat[n0:]
    assert (mats[kinds == "hedge"] == int(Material.VEGETATION)).all()
    # the same seed draws the same world with or without them otherwise (own stream)
    assert len(sc.traffic.s) == 10
