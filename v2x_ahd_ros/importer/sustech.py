"""SUSTechPOINTS example data: binary PCD sweeps of a 40-ring LiDAR and their ``psr`` box labels.

The PCD header of these files declares ``SIZE 4 4 4 1 4 1 8 1 2 1`` / ``COUNT 1 1 1 4 1 0 1 6 1
12``: summed, 46 bytes a point, but a ``COUNT 0`` pad hides an alignment gap and the real record is
48 bytes (x, y, z float32 at 0/4/8, intensity float32 at 16, timestamp float64 at 24, ring uint16
at 32), followed by a zero tail. A generic reader that trusts the header misreads the file, so this
module reads exactly that layout and checks it (record size from the byte count, ring range).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["SustechFrame", "list_frames", "read_frame", "read_labels", "read_sustech_pcd"]

_RECORD = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_a", "V4"), ("intensity", "<f4"),
                    ("_b", "V4"), ("timestamp", "<f8"), ("ring", "<u2"), ("_c", "V14")])
assert _RECORD.itemsize == 48


@dataclass(frozen=True)
class SustechFrame:
    name: str
    points: np.ndarray       # (N, 4) float32 x, y, z, intensity (raw 0-255)
    ring: np.ndarray         # (N,) int64, 0..39
    time: np.ndarray         # (N,) float64 seconds since the sweep's first point
    boxes: np.ndarray        # (K, 7) x, y, z (centre), l, w, h, yaw (LiDAR frame)
    classes: list[str]


def read_sustech_pcd(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (N,4) x,y,z,intensity, ring (N,), time (N,)) from one SUSTech example PCD."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"DATA binary\n")
    if end < 0:
        raise ValueError(f"{path}: not a binary PCD (no 'DATA binary' line)")
    header = data[:end].decode("ascii", "replace").splitlines()
    fields = {ln.split()[0]: ln.split()[1:] for ln in header if ln and not ln.startswith("#")}
    if fields.get("FIELDS") != ["x", "y", "z", "_", "intensity", "_", "timestamp", "_", "ring",
                                "_"]:
        raise ValueError(f"{path}: FIELDS {fields.get('FIELDS')} is not the SUSTech 40-ring layout")
    n = int(fields["POINTS"][0])
    body = data[end + len(b"DATA binary\n"):]
    if len(body) < n * 48:
        raise ValueError(f"{path}: {len(body)} data bytes < {n} points x 48-byte records "
                         f"(the header's sizes sum to 46: is this the padded layout?)")
    tail = body[n * 48:]
    if tail.strip(b"\0"):
        raise ValueError(f"{path}: {len(tail)} bytes after {n} 48-byte records are not zero pad")
    rec = np.frombuffer(body, dtype=_RECORD, count=n)
    ring = rec["ring"].astype(np.int64)
    if n and (ring.max() >= 64):
        raise ValueError(f"{path}: ring up to {ring.max()}: record layout misread")
    pts = np.column_stack([rec["x"], rec["y"], rec["z"], rec["intensity"]]).astype(np.float32)
    fin = np.isfinite(pts).all(axis=1)
    t = rec["timestamp"].astype(np.float64)
    t = t - t[fin].min() if fin.any() else t
    return pts[fin], ring[fin], t[fin]


def read_labels(path: str | Path) -> tuple[np.ndarray, list[str]]:
    path = Path(path)
    try:
        items = json.loads(path.read_text())
        rows = [[o["psr"]["position"][k] for k in "xyz"] + [o["psr"]["scale"][k] for k in "xyz"]
                + [o["psr"]["rotation"]["z"]] for o in items]
        cls = [str(o["obj_type"]) for o in items]
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a SUSTechPOINTS psr label list ({e})") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7), cls


def list_frames(root: str | Path) -> list[str]:
    names = sorted(p.stem for p in (Path(root) / "lidar").glob("*.pcd"))
    if not names:
        raise ValueError(f"{root}: no lidar/*.pcd (is this a SUSTechPOINTS folder?)")
    return names


def read_frame(root: str | Path, name: str) -> SustechFrame:
    root = Path(root)
    pts, ring, t = read_sustech_pcd(root / "lidar" / f"{name}.pcd")
    lab = root / "label" / f"{name}.json"
    boxes, cls = read_labels(lab) if lab.exists() else (np.zeros((0, 7)), [])
    return SustechFrame(name, pts, ring, t, boxes, cls)
