"""kitti.py / sustech.py folder helpers agree with independent parses of the shared samples.

The helpers are thin layers over labels.py and pcd.py (one parser per format); these checks
re-read the raw files by hand (the SUSTech 48-byte record, KITTI's .bin and label text) so a
change in either shared parser that alters what the realism report reads fails here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.importer import kitti, sustech
from v2x_ahd_ros.importer.labels import LabelError, map_classes, read_kitti_calib, read_kitti_labels

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("V2X_AHD_SHARED_DATA", REPO.parent / "shared" / "data"))
KITTI = DATA / "kitti_sample"
SUSTECH = DATA / "sustech_sample"

# x, y, z f4 at 0/4/8, intensity f4 at 16, timestamp f8 at 24, ring u2 at 32 (48-byte record)
_REC = np.dtype({"names": ["x", "y", "z", "i", "t", "ring"],
                 "formats": ["<f4", "<f4", "<f4", "<f4", "<f8", "<u2"],
                 "offsets": [0, 4, 8, 16, 24, 32], "itemsize": 48})


def test_sustech_frames_match_a_hand_parse_of_the_48_byte_records() -> None:
    names = sustech.list_frames(SUSTECH)
    assert len(names) == 4
    for name in names:
        raw = (SUSTECH / "lidar" / f"{name}.pcd").read_bytes()
        pos = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
        n = int(raw[raw.index(b"POINTS ") + 7:].split(b"\n", 1)[0])
        rec = np.frombuffer(raw, _REC, n, pos)
        pts = np.column_stack([rec["x"], rec["y"], rec["z"], rec["i"]]).astype(np.float32)
        fin = np.isfinite(pts).all(axis=1)
        f = sustech.read_frame(SUSTECH, name)
        assert np.array_equal(f.points, pts[fin]) and f.points.dtype == np.float32
        assert np.array_equal(f.ring, rec["ring"][fin].astype(np.int64))
        assert np.array_equal(f.time, rec["t"][fin] - rec["t"][fin].min())
        items = json.loads((SUSTECH / "label" / f"{name}.json").read_text())
        want = np.array([[o["psr"]["position"][k] for k in "xyz"]
                         + [o["psr"]["scale"][k] for k in "xyz"] + [o["psr"]["rotation"]["z"]]
                         for o in items])
        assert np.array_equal(f.boxes, want)             # yaw as written: no wrapping here
        assert f.classes == [o["obj_type"] for o in items]


def test_kitti_frames_match_the_raw_files_and_keep_every_class() -> None:
    for name in kitti.list_frames(KITTI):
        f = kitti.read_frame(KITTI, name)
        raw = np.fromfile(KITTI / "velodyne" / f"{name}.bin", dtype="<f4").reshape(-1, 4)
        assert np.array_equal(f.points, raw)
        lines = [ln.split() for ln in (KITTI / "label_2" / f"{name}.txt").read_text().splitlines()
                 if ln.split() and ln.split()[0] != "DontCare"]
        assert [o.cls for o in f.objects] == [p[0] for p in lines]         # Pedestrian etc. too
        assert [(o.truncated, o.occluded) for o in f.objects] == \
            [(float(p[1]), int(p[2])) for p in lines]
        assert np.allclose([o.box[3:6] for o in f.objects],
                           [[float(p[10]), float(p[9]), float(p[8])] for p in lines])
    # the mapped reader (bag importer) gives the same boxes for the classes it keeps
    calib = read_kitti_calib(KITTI / "calib" / "000001.txt")
    ls, dropped = read_kitti_labels(KITTI / "label_2" / "000001.txt", calib)
    objs = kitti.read_labels(KITTI / "label_2" / "000001.txt", calib)
    keep = [o for o in objs if o.cls.lower() in ("car", "van", "truck")]
    assert dropped == len(objs) - len(keep)
    assert np.array_equal(ls.boxes, np.array([o.box for o in keep]).reshape(-1, 7))


def test_raw_class_option_and_errors(tmp_path: Path) -> None:
    keep, cls = map_classes(["Car", "Pedestrian"], "raw")
    assert keep.tolist() == [True, True] and cls == ["Car", "Pedestrian"]
    with pytest.raises(ValueError, match="class_map"):
        map_classes(["Car"], "all")
    calib = kitti.read_calib(KITTI / "calib" / "000000.txt")
    (tmp_path / "l.txt").write_text("Car 0.0 x 0 0 0 0 0 1.5 1.6 4.0 1 1 10 0\n")
    with pytest.raises(LabelError, match="l.txt:1"):
        kitti.read_labels(tmp_path / "l.txt", calib)
    (tmp_path / "s.json").write_text('[{"psr": {"position": {"x": 1}}}]')
    with pytest.raises(LabelError, match="object 0"):
        sustech.read_labels(tmp_path / "s.json")
