"""Datasheet sensor models, materials and the height-field cast (sim/sensors.py, lidar.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from v2x_ahd_ros.sim.lidar import PRESETS, Scene, cast
from v2x_ahd_ros.sim.materials import MATERIALS, Material, draw_object_reflectance
from v2x_ahd_ros.sim.sensors import DEFAULT_RSU_SENSOR, DEFAULT_VEHICLE_SENSOR, SensorModel

# name -> (beams, lowest, highest elevation in degrees) from the datasheets / the sample
TABLES = {"hdl64e": (64, -24.8, 2.0), "vlp32c": (32, -25.0, 15.0), "vlp16": (16, -15.0, 15.0),
          "os1_64": (64, -22.5, 22.5), "os1_128": (128, -22.5, 22.5),
          "pandar40": (40, -25.0, 15.0), "hesai40": (40, -16.0, 7.0),
          "pandar128": (128, -25.0, 15.0)}


@pytest.mark.parametrize("name", sorted(TABLES))
def test_beam_tables(name: str) -> None:
    s = PRESETS[name]
    n, lo, hi = TABLES[name]
    el = np.rad2deg(s.elevations())
    assert s.physics and len(el) == s.n_beams == n
    assert el[0] == pytest.approx(lo, abs=0.01) and el[-1] == pytest.approx(hi, abs=0.01)
    assert (np.diff(el) > 0).all()                       # ring 0 = lowest, strictly rising
    assert len(s.beam_azimuth_offsets()) == n


def test_table_details() -> None:
    hdl = np.rad2deg(PRESETS["hdl64e"].elevations())
    upper = np.diff(hdl[32:])                            # upper block: 1/3 deg
    assert np.allclose(upper, 1 / 3, atol=0.002)
    assert np.all(np.diff(hdl[:32]) > 0.45)              # lower block: about 1/2 deg
    assert np.allclose(np.diff(np.rad2deg(PRESETS["vlp16"].elevations())), 2.0)
    v32 = PRESETS["vlp32c"]
    assert set(np.round(np.abs(np.rad2deg(v32.beam_azimuth_offsets())), 1)) == {1.4, 4.2}
    assert np.diff(np.rad2deg(v32.elevations())).min() == pytest.approx(1 / 3, abs=0.002)
    h40 = np.rad2deg(PRESETS["hesai40"].elevations())
    band = h40[(h40 >= -6.01) & (h40 <= 2.01)]
    assert len(band) == 25 and np.allclose(np.diff(band), 1 / 3, atol=0.002)
    assert DEFAULT_VEHICLE_SENSOR in PRESETS and DEFAULT_RSU_SENSOR in PRESETS
    assert PRESETS[DEFAULT_RSU_SENSOR].n_beams == 128


def test_legacy_presets_unchanged() -> None:
    for name, (n, lo, hi, res) in {"vehicle32": (32, -25, 15, 0.2), "rsu64": (64, -35, 10, 0.2),
                                   "vehicle32_lite": (32, -25, 15, 0.4), "tiny": (16, -20, 10, 1),
                                   "vehicle64": (64, -25, 15, 0.2), "rsu128": (128, -35, 10, 0.2),
                                   "rsu64_lite": (64, -35, 10, 0.5)}.items():
        s = PRESETS[name]
        assert not s.physics and s.elevation_table is None and s.azimuth_res_deg == res
        assert np.allclose(s.elevations(), np.deg2rad(np.linspace(lo, hi, n)))


def test_bad_tables_rejected() -> None:
    with pytest.raises(ValueError, match="elevations"):
        SensorModel("x", 4, -1, 1, elevation_table=(0.0, 1.0, 2.0))
    with pytest.raises(ValueError, match="duplicate"):
        SensorModel("x", 3, -1, 1, elevation_table=(0.0, 1.0, 1.0))


def _wall(d: float, mat: Material, scale: float = 1.0, yaw: float = 0.0) -> Scene:
    """A 40 x 40 m wall facing the sensor at distance d (its near face at x = d)."""
    return Scene(boxes=np.array([[d + 0.5, 0.0, 0.0, 1.0, 40.0, 40.0, yaw]]),
                 box_refl=np.zeros(1), box_mat=np.array([int(mat)]),
                 box_refl_scale=np.array([scale]))


def _pose(z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def _head_on(sw, half_deg: float = 3.0) -> np.ndarray:  # noqa: ANN001
    p = sw.points
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    return (np.abs(az) < half_deg) & (np.abs(el) < half_deg) & (sw.hit == 0)


def test_range_noise_grows_with_distance() -> None:
    s = replace(PRESETS["hdl64e"], range_res=0.0)
    rng = np.random.default_rng(0)
    stds = {}
    for d in (8.0, 60.0):
        sw = cast(s, _pose(), _wall(d, Material.BUILDING, 3.0), rng)
        m = _head_on(sw)
        r = np.linalg.norm(sw.points[m, :3], axis=1).astype(np.float64)
        true_r = d / (np.cos(np.arctan2(sw.points[m, 1], sw.points[m, 0]))
                      * np.cos(np.arcsin(sw.points[m, 2] / r)))
        stds[d] = float(np.std(r - true_r))
        assert m.sum() > 200
    # sigma = 0.008 + 0.0004 r (times a weak-signal factor): ~0.011 m at 8 m, >= 0.032 at 60 m
    assert 0.008 < stds[8.0] < 0.02
    assert stds[60.0] > 2.5 * stds[8.0]


def test_range_quantized() -> None:
    s = PRESETS["vlp32c"]                                 # 4 mm distance granularity
    sw = cast(s, _pose(), _wall(10.0, Material.BUILDING), np.random.default_rng(1))
    r = np.linalg.norm(sw.points[:, :3].astype(np.float64), axis=1)
    k = r / s.range_res
    assert np.abs(k - np.round(k)).max() < 0.01


def _return_share(sensor: SensorModel, scene: Scene, T: np.ndarray, seed: int = 0) -> float:
    sw = cast(sensor, T, scene, np.random.default_rng(seed))
    m = _head_on(sw)
    return m.sum()


def test_drop_depends_on_range_reflectance_and_incidence() -> None:
    s = PRESETS["vlp32c"]
    # Same angular window at 20 m and 150 m: counts of the same rays (normal incidence).
    near = _return_share(s, _wall(20.0, Material.ASPHALT), _pose())
    far = _return_share(s, _wall(150.0, Material.ASPHALT), _pose())
    bright_far = _return_share(s, _wall(150.0, Material.LANE_MARKING, 2.0), _pose())
    assert far < 0.6 * near                     # range: a dark target fades out far away
    assert bright_far > 1.3 * far               # reflectance: a bright one lasts longer
    # Incidence: a dark glossy wall turned 75 degrees returns less than head-on at 90 m.
    s2 = replace(PRESETS["vlp32c"], dropout=0.0)
    head = cast(s2, _pose(), _wall(90.0, Material.TYRE), np.random.default_rng(2))
    turned = cast(s2, _pose(), _wall(90.0, Material.TYRE, yaw=np.deg2rad(75)),
                  np.random.default_rng(2))
    win = lambda sw: (np.abs(np.degrees(np.arctan2(sw.points[:, 1], sw.points[:, 0]))) < 2)  # noqa: E731
    assert win(turned).sum() < 0.7 * win(head).sum()


def test_material_intensity_ordering() -> None:
    s = replace(PRESETS["hdl64e"], beam_gain_spread=0.0)
    mean = {}
    for m in (Material.PLATE, Material.LANE_MARKING, Material.ASPHALT, Material.CAR_PAINT,
              Material.TYRE, Material.VEGETATION):
        sw = cast(s, _pose(), _wall(12.0, m), np.random.default_rng(3))
        sel = _head_on(sw)
        mean[m] = float(sw.points[sel, 3].mean())
    assert mean[Material.PLATE] > mean[Material.LANE_MARKING] > mean[Material.ASPHALT]
    assert mean[Material.ASPHALT] > mean[Material.CAR_PAINT] > mean[Material.TYRE]
    assert mean[Material.PLATE] > 0.9 and mean[Material.TYRE] < 0.05
    # table: retro-reflectors above any diffuse surface; glass mostly passes
    assert MATERIALS[Material.PLATE].refl_mean > 1.0 > MATERIALS[Material.CONCRETE].refl_mean
    assert MATERIALS[Material.GLASS].pass_prob > 0 and MATERIALS[Material.ASPHALT].pass_prob == 0
    paint = draw_object_reflectance(np.full(4000, int(Material.CAR_PAINT)),
                                    np.random.default_rng(0))
    # dark and varied: most cars darker than the mean, a tail of bright ones
    assert np.median(paint) < paint.mean() and np.percentile(paint, 95) > 3 * np.median(paint)


def test_zero_intensity_and_floor() -> None:
    s = PRESETS["hdl64e"]
    sw = cast(s, _pose(1.73), Scene(ground=_Slope(0.0, 0.0)), np.random.default_rng(4))
    r = np.linalg.norm(sw.points[:, :3], axis=1)
    inten = sw.points[:, 3]
    # weak returns read exactly 0; nothing is reported between 0 and the floor
    assert not ((inten > 0) & (inten < s.intensity_floor - 1e-6)).any()
    assert (inten[r > 40] == 0).mean() > 0.3 > (inten[r < 15] == 0).mean()
    assert np.allclose(inten * 100, np.round(inten * 100), atol=1e-4)   # 100 levels (KITTI)
    legacy = cast(PRESETS["vehicle64"], _pose(1.73), Scene(), np.random.default_rng(4))
    assert (legacy.points[:, 3] == 0).mean() < 0.01


class _Slope:
    """z = a x + b sin(y / 7): a gentle slope and a crown-like wave; asphalt / marking."""

    def __init__(self, a: float, b: float) -> None:
        self.a, self.b = a, b

    def height(self, xy: np.ndarray) -> np.ndarray:
        return self.a * xy[:, 0] + self.b * np.sin(xy[:, 1] / 7.0)

    def material(self, xy: np.ndarray) -> np.ndarray:
        return np.where(np.abs(xy[:, 1] - 3.0) < 0.15, int(Material.LANE_MARKING),
                        int(Material.ASPHALT)).astype(np.int64)


def test_height_field_ground() -> None:
    s = replace(PRESETS["vlp32c"], range_noise_std=0.0, range_noise_per_m=0.0, range_res=0.0)
    g = _Slope(0.04, 0.3)
    T = _pose(1.8 + g.height(np.zeros((1, 2)))[0])
    sw = cast(s, T, Scene(ground=g), np.random.default_rng(5))
    assert sw.ground.all() and len(sw.points) > 5000
    xyz = sw.points[:, :3].astype(np.float64) + T[:3, 3]
    err = xyz[:, 2] - g.height(xyz[:, :2])
    assert np.abs(err).max() < 0.02                     # hits lie on the height field
    uphill = xyz[:, 0] > 0
    assert np.median(xyz[uphill, 2]) > np.median(xyz[~uphill, 2])
    on_line = sw.material == int(Material.LANE_MARKING)
    assert on_line.any() and (np.abs(xyz[on_line, 1] - 3.0) < 0.2).all()
    assert sw.points[on_line, 3].mean() > sw.points[~on_line, 3].mean()


def test_sweep_time_ring_owner() -> None:
    s = PRESETS["vlp16"]
    scene = Scene(boxes=np.array([[10.0, 0, 1.0, 2, 2, 2, 0], [-10.0, 0, 1.0, 2, 2, 2, 0]]),
                  box_refl=np.zeros(2), box_mat=np.full(2, int(Material.CONCRETE)),
                  box_owner=np.array([7, -1]))
    sw = cast(s, _pose(1.0), scene, np.random.default_rng(6))
    assert sw.time.min() >= 0 and sw.time.max() < 1 / s.rotation_hz
    front, back = sw.hit == 0, sw.hit == 1
    # clockwise from the rear: the front (azimuth 0) fires half a turn in
    assert np.allclose(sw.time[front], 0.05, atol=0.002)
    assert (np.minimum(sw.time[back], 0.1 - sw.time[back]) < 0.003).all()
    assert (sw.owner[front] == 7).all() and (sw.owner[back] == -1).all()
    assert sw.ring.min() >= 0 and sw.ring.max() < 16


def test_motion_during_sweep_skews_points() -> None:
    """A sensor driving forward at 15 m/s: a wall ahead (fired mid-sweep) stays put, a wall
    behind (fired at the start / end of the sweep) is displaced by v * 0.05 s = 0.75 m."""
    s = replace(PRESETS["vlp16"], range_noise_std=0.0, range_noise_per_m=0.0, range_res=0.0)
    walls = Scene(boxes=np.array([[20.5, 0, 0, 1, 40, 40, 0], [-20.5, 0, 0, 1, 40, 40, 0]]),
                  box_refl=np.zeros(2), box_mat=np.full(2, int(Material.BUILDING)))
    still = cast(s, _pose(), walls, np.random.default_rng(7))
    moving = cast(s, _pose(), walls, np.random.default_rng(7), motion=(15.0, 0.0, 0.0))
    assert np.array_equal(still.hit, moving.hit)
    ahead = (still.hit == 0) & (np.abs(still.points[:, 1]) < 0.5)
    behind = (still.hit == 1) & (np.abs(still.points[:, 1]) < 0.5)
    assert np.allclose(moving.points[ahead, 0], still.points[ahead, 0], atol=0.02)
    shift = moving.points[behind, 0] - still.points[behind, 0]
    assert np.allclose(np.abs(shift), 0.75, atol=0.03)
    # just after the start (rear, left side) the sensor is still 0.75 m short of its mid-sweep
    # position, so the rear wall reads nearer; just before the end (rear, right side), farther
    left = behind & (still.points[:, 1] > 0)
    right = behind & (still.points[:, 1] < 0)
    assert left.any() and right.any()
    assert (moving.points[left, 0] > still.points[left, 0] + 0.7).all()
    assert (moving.points[right, 0] < still.points[right, 0] - 0.7).all()


@pytest.mark.parametrize("name", ["vlp32c", "hesai40", "pandar40"])
def test_offset_beam_windows_cover_every_hit(name: str) -> None:
    """The per-offset-group azimuth windows hold every (ray, box) pair that really intersects:
    brute force over all rays of the sensor against a few boxes, near and far, all around."""
    from v2x_ahd_ros.sim.lidar import _directions, _hit_boxes, _windows

    s = PRESETS[name]
    boxes = np.array([[6.0, 0.5, 0.0, 4.0, 1.8, 1.5, 0.4], [-3.0, 2.5, -0.5, 0.6, 0.6, 1.8, 0.0],
                      [0.2, -30.0, 0.5, 10.0, 2.5, 3.2, 1.3],
                      [-45.0, -44.0, 1.0, 4.5, 1.8, 1.5, 2.0],
                      [1.0, 80.0, 3.0, 20.0, 10.0, 12.0, -0.7]])
    o = np.array([0.0, 0.0, 1.8])
    yaw = 0.7
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = o
    d_s = _directions(s)
    dirs = d_s @ T[:3, :3].T
    n = len(dirs)
    ray_all = np.tile(np.arange(n), len(boxes))
    prim_all = np.repeat(np.arange(len(boxes)), n)
    hit = np.isfinite(_hit_boxes(o, dirs, ray_all, prim_all, boxes))
    want = set(zip(ray_all[hit].tolist(), prim_all[hit].tolist(), strict=True))
    assert len(want) > 500
    r, p = _windows(s, o, yaw, boxes[:, :2], 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]),
                    boxes[:, 2] - boxes[:, 5] / 2, boxes[:, 2] + boxes[:, 5] / 2)
    assert want <= set(zip(r.tolist(), p.tolist(), strict=True))
    # and the windows are not the whole sweep: far fewer pairs than rays x boxes
    assert len(r) < 0.2 * n * len(boxes)


def test_beam_origins_raise_the_lasers() -> None:
    # Lasers mounted above the frame origin: flat-ground returns still lie on the ground in the
    # frame, but each ring meets it farther out (by dz / tan|el|).
    base = replace(PRESETS["hdl64e"], range_noise_std=0.0, range_noise_per_m=0.0, range_res=0.0,
                   dropout=0.0)
    high = replace(base, beam_origin_z=(0.2,) * 64)
    pose = np.eye(4)
    pose[2, 3] = 1.73
    r0 = cast(base, pose, Scene(ground_refl=lambda xy: np.full(len(xy), 0.9)),
              np.random.default_rng(0))
    r1 = cast(high, pose, Scene(ground_refl=lambda xy: np.full(len(xy), 0.9)),
              np.random.default_rng(0))
    for sw in (r0, r1):
        assert np.allclose(sw.points[:, 2], -1.73, atol=1e-3)
    ring = 0
    el = abs(base.elevations()[ring])
    d0 = np.hypot(*r0.points[r0.ring == ring, :2].T).mean()
    d1 = np.hypot(*r1.points[r1.ring == ring, :2].T).mean()
    assert d1 - d0 == pytest.approx(0.2 / np.tan(el), rel=0.02)
    with pytest.raises(ValueError, match="beam origins"):
        replace(base, beam_origin_z=(0.2,) * 3)



def test_glass_cabin_has_two_panes() -> None:
    # A ray through a glazed box crosses two panes (pass 0.6 each): about 0.36 of the rays in
    # its window reach the wall behind, not 0.6 as through a single pane.
    s = replace(PRESETS["hdl64e"], dropout=0.0)
    glass = [10.0, 0.0, 1.73, 2.0, 3.0, 1.0, 0.0]
    wall = [20.0, 0.0, 1.73, 0.5, 20.0, 4.0, 0.0]
    pose = np.eye(4)
    pose[2, 3] = 1.73

    def wall_hits(boxes: list[list[float]], mats: list[Material]) -> int:
        scene = Scene(boxes=np.array(boxes), box_refl=np.zeros(len(boxes)),
                      box_mat=np.array([int(m) for m in mats]))
        sw = cast(s, pose, scene, np.random.default_rng(0))
        p = sw.points
        el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
        az = np.arctan2(p[:, 1], p[:, 0])
        win = (np.abs(az) < 0.1) & (np.abs(el) < 0.04)      # behind the glass box's sides
        return int((win & (sw.hit == len(boxes) - 1)).sum())

    free = wall_hits([wall], [Material.CONCRETE])
    through = wall_hits([glass, wall], [Material.GLASS, Material.CONCRETE])
    assert free > 500
    assert through / free == pytest.approx(0.36, abs=0.06), (through, free)


def test_car_has_underbody_and_door_panels() -> None:
    # Far cars' lowest rows and their belt line return in real sweeps: a car's parts include a
    # dark under-body between the axles and painted door panels above the bonnet.
    from v2x_ahd_ros.sim.vehicles import PART_NAMES, vehicle_primitives

    box = np.array([[10.0, 0.0, 0.75, 4.4, 1.8, 1.5, 0.0]])
    parts = vehicle_primitives(box, ["car"], np.random.default_rng(3))
    body = parts.part == PART_NAMES.index("body")
    z0 = parts.boxes[:, 2] - parts.boxes[:, 5] / 2 - (box[0, 2] - box[0, 5] / 2)
    under = body & (parts.mat == int(Material.TYRE))
    assert under.sum() == 1 and z0[under][0] == pytest.approx(0.08, abs=1e-6)
    paint = body & (parts.mat == int(Material.CAR_PAINT))
    assert paint.sum() == 3                                   # lower body + two door panels
    top = parts.boxes[paint, 2] + parts.boxes[paint, 5] / 2
    assert np.ptp(top) == pytest.approx(0.08 * 1.5, abs=1e-6)  # panels rise 0.08 H above it
