"""The realism report (sim/realism.py), the KITTI and SUSTech readers, legacy reproducibility."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.importer import kitti, sustech
from v2x_ahd_ros.sim import realism as R
from v2x_ahd_ros.sim.cli import main as sim_main

REPO = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout (as CI has it); a worktree elsewhere names it explicitly.
DATA = Path(os.environ.get("V2X_AHD_SHARED_DATA", REPO.parent / "shared" / "data"))
KITTI = DATA / "kitti_sample"
SUSTECH = DATA / "sustech_sample"


def _calib_by_hand(path: Path) -> np.ndarray:
    """T_velo_cam from the calib text, parsed and inverted independently of the reader."""
    rows = dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
    R0 = np.eye(4)
    R0[:3, :3] = np.array(rows["R0_rect"].split(), float).reshape(3, 3)
    Tv = np.eye(4)
    Tv[:3, :] = np.array(rows["Tr_velo_to_cam"].split(), float).reshape(3, 4)
    return np.linalg.solve(R0 @ Tv, np.eye(4))


def test_kitti_label_to_lidar_on_real_calib() -> None:
    calib = kitti.read_calib(KITTI / "calib" / "000003.txt")
    objs = kitti.read_labels(KITTI / "label_2" / "000003.txt", calib)
    assert [o.cls for o in objs] == ["Car"]                  # DontCare dropped
    b = objs[0].box
    # label: h w l = 1.57 1.73 4.15, bottom centre (1.00, 1.75, 13.22), rotation_y 1.62
    T = _calib_by_hand(KITTI / "calib" / "000003.txt")
    centre = T @ np.array([1.00, 1.75 - 1.57 / 2, 13.22, 1.0])
    assert np.allclose(b[:3], centre[:3], atol=1e-9)
    assert np.allclose(b[3:6], [4.15, 1.73, 1.57])
    # camera y-rotation -> LiDAR yaw is -ry - pi/2 up to the calibration's small rotation
    assert abs(np.angle(np.exp(1j * (b[6] - (-1.62 - np.pi / 2))))) < 0.02
    # hand check of the frames: forward distance ~ camera z + 0.27 m, left ~ -camera x
    assert b[0] == pytest.approx(13.22 + 0.27, abs=0.05) and b[1] == pytest.approx(-1.0, abs=0.05)
    pts = kitti.read_velodyne(KITTI / "velodyne" / "000003.bin")
    assert (R.points_in_boxes(pts[:, :3].astype(float), b[None]) == 0).sum() == 674


def test_kitti_reader_errors(tmp_path: Path) -> None:
    (tmp_path / "x.bin").write_bytes(b"\0" * 18)
    with pytest.raises(ValueError, match="16-byte"):
        kitti.read_velodyne(tmp_path / "x.bin")
    (tmp_path / "c.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError, match="R0_rect"):
        kitti.read_calib(tmp_path / "c.txt")
    with pytest.raises(ValueError, match="velodyne"):
        kitti.list_frames(tmp_path)


def test_sustech_reader_48_byte_records(tmp_path: Path) -> None:
    f = sustech.read_frame(SUSTECH, "000950")
    assert len(f.points) == 68242 and f.ring.min() == 0 and f.ring.max() == 39
    assert 0 <= f.points[:, 3].min() and f.points[:, 3].max() <= 255
    assert 0.09 < f.time.max() < 0.11
    r = np.linalg.norm(f.points[:, :3], axis=1)
    assert 15 < np.median(r) < 20 and r.min() > 2.0
    # the ring's elevation falls with the ring index (+7 deg at ring 0): read right
    el = np.degrees(np.arctan2(f.points[:, 2], np.hypot(f.points[:, 0], f.points[:, 1])))
    med = [np.median(el[f.ring == k]) for k in (0, 20, 39)]
    assert med[0] > 6 and -4 < med[1] < -2 and med[2] < -15
    assert f.classes.count("Car") > 5 and f.boxes.shape[1] == 7
    raw = (SUSTECH / "lidar" / "000950.pcd").read_bytes()
    (tmp_path / "cut.pcd").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="48-byte"):
        sustech.read_sustech_pcd(tmp_path / "cut.pcd")


def test_measures_against_independent_computation() -> None:
    rng = np.random.default_rng(0)
    n = 5000
    xy = rng.uniform(-30, 30, (n, 2))
    z = np.where(rng.random(n) < 0.6, -1.7 + rng.normal(0, 0.02, n), rng.uniform(-1, 3, n))
    inten = np.where(rng.random(n) < 0.1, 0.0, rng.uniform(0, 1, n))
    pts = np.column_stack([xy, z, inten]).astype(np.float32)
    box = np.array([[10.0, 5.0, 0.0, 6.0, 4.0, 3.0, 0.3]])
    st = R.sweep_stats(pts, box)
    g = pts[:, 2] < -1.7 + 0.25                      # the estimator's ground: mode + 0.25 m
    c, s = np.cos(0.3), np.sin(0.3)
    d = pts[:, :3].astype(float) - box[0, :3]
    inb = (np.abs(c * d[:, 0] + s * d[:, 1]) <= 3) & (np.abs(-s * d[:, 0] + c * d[:, 1]) <= 2) \
        & (np.abs(d[:, 2]) <= 1.5)
    assert st.n_ground == int(g.sum()) and st.n_zero == int((inten == 0).sum())
    assert st.mean_std("vehicle")[0] == pytest.approx(float(pts[inb, 3].mean()), abs=1e-6)
    assert st.mean_std("ground")[1] == pytest.approx(float(pts[g, 3].std()), abs=1e-6)
    other = R.sweep_stats(pts[: n // 2], box)
    ms = {m.name: m for m in R.sweep_measures(st, other)}
    assert ms["points per sweep"].sim == n // 2 and not ms["points per sweep"].passed
    h1 = np.histogram(np.linalg.norm(pts[:, :3], axis=1), R.RANGE_BINS)[0]
    h2 = np.histogram(np.linalg.norm(pts[: n // 2, :3], axis=1), R.RANGE_BINS)[0]
    tv = 0.5 * np.abs(h1 / h1.sum() - h2 / h2.sum()).sum()
    assert ms["range histogram, total-variation distance (0 = identical)"].sim == \
        pytest.approx(tv)
    assert ms["zero-intensity share"].real == pytest.approx((inten == 0).mean())
    assert ms["intensity mean, overall"].passed                    # same distribution
    assert R.Measure("x", 100, 130, 0.35, relative=True).passed
    assert not R.Measure("x", 100, 136, 0.35, relative=True).passed
    assert not R.Measure("x", 0.2, 0.26, 0.05).passed


@pytest.mark.parametrize("root", [KITTI, SUSTECH], ids=["kitti", "sustech"])
def test_realism_cli_on_real_data(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert sim_main(["realism", "--real", str(root), "--sim-sweeps", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    m = re.fullmatch(r"realism: (\d+)/(\d+) within tolerance", lines[-1])
    assert m, lines[-1]
    body = lines[1:-1]
    assert int(m.group(2)) == len(body) and int(m.group(1)) == sum(ln.endswith("pass")
                                                                   for ln in body)
    names = " ".join(body)
    for key in ("points per sweep", "ground share", "intensity mean, ground",
                "intensity std, vehicles", "zero-intensity share", "range histogram"):
        assert key in names
    n_obj = sum(ln.startswith("points on ") for ln in body)
    assert n_obj == (5 if root == KITTI else 42)       # KITTI Cars / SUSTech Car+Truck+Bus
    if root == KITTI:
        line = next(ln for ln in body if ln.startswith("points on Car 000003"))
        assert "real 674," in line                       # README: a car at 13.5 m, 674 points


def test_realism_cli_bad_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert sim_main(["realism", "--real", str(tmp_path)]) == 2
    assert "neither a KITTI folder" in capsys.readouterr().err


def test_legacy_sample_regenerates_identically(tmp_path: Path) -> None:
    from v2x_ahd_ros.bag.reader import BagReader

    assert sim_main(["samples", "--only", "sample_train_000", "--out", str(tmp_path)]) == 0
    new = list(BagReader(tmp_path / "sample_train_000").frames())
    old = list(BagReader(REPO / "bags" / "sample_train_000").frames())
    assert len(new) == len(old) == 15
    for a, b in zip(new, old, strict=True):
        assert a.clouds.keys() == b.clouds.keys()
        for k in a.clouds:
            assert np.array_equal(np.asarray(a.clouds[k]), np.asarray(b.clouds[k]))


def test_real_ground_follows_the_road_beside_objects() -> None:
    """The per-object ground comes from the sweep's own road points beside each labelled box
    (a road rising 0.3 m at 40 m), not from the box bottoms or a flat plane."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-60, 60, (40000, 2))
    road = lambda p: -1.7 + 0.0075 * p[:, 0]                       # noqa: E731
    pts = np.column_stack([xy, road(xy) + rng.normal(0, 0.01, len(xy)), rng.uniform(0, 1, len(xy))])
    # one labelled car at 40 m whose label bottom sits 8 cm under the real road
    box = np.array([40.0, 3.0, road(np.array([[40.0, 3.0]]))[0] - 0.08 + 0.75, 4.2, 1.8, 1.5, 0.2])
    box2 = np.array([-20.0, -5.0, road(np.array([[-20.0, -5.0]]))[0] + 0.75, 4.0, 1.7, 1.5, 0.0])
    sw = R.RealSweep("synthetic", pts.astype(np.float32), np.stack([box, box2]), ["Car", "Car"])
    h = R.local_ground_heights(sw.points, sw.boxes)
    assert h == pytest.approx(road(sw.boxes[:, :2]), abs=0.03)
    g = R.real_ground(sw)
    assert g.height(sw.boxes[:, :2]) == pytest.approx(road(sw.boxes[:, :2]), abs=0.03)
    assert g.height(np.array([[0.0, 0.0]]))[0] == pytest.approx(-1.7, abs=0.03)
    # no road points beside a box (hidden, far): its label bottom is used
    far = np.array([[200.0, 0.0, 0.0, 4.0, 1.8, 1.5, 0.0]])
    assert R.local_ground_heights(sw.points, far)[0] == pytest.approx(-0.75)
