"""PCD reader: ascii, binary, binary_compressed, padded records, the real sustech/OPV2V files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.importer.pcd import PcdError, lzf_decompress, read_pcd, read_pcd_fields

# ../shared/data beside the checkout (CI), or beside the worktrees' parent (helpers' worktrees).
_REPO = Path(__file__).resolve().parents[1]
DATA = next((p for p in (_REPO.parent / "shared" / "data", _REPO.parents[1] / "shared" / "data")
             if p.is_dir()), _REPO.parent / "shared" / "data")
SUSTECH = DATA / "sustech_sample" / "lidar"
OPV2V = DATA / "opv2v_pcd_sample"

# The real record of a 48-byte point (x y z, intensity, timestamp, ring), as a driver lays it out.
REC48 = np.dtype({"names": ["x", "y", "z", "intensity", "timestamp", "ring"],
                  "formats": ["<f4", "<f4", "<f4", "<f4", "<f8", "<u2"],
                  "offsets": [0, 4, 8, 16, 24, 32], "itemsize": 48})


def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.zeros(n, REC48)
    a["x"], a["y"], a["z"] = rng.uniform(-50, 50, (3, n)).astype(np.float32)
    a["intensity"] = rng.integers(0, 256, n)
    a["timestamp"] = 1700000000.0 + np.sort(rng.uniform(0, 0.1, n))
    a["ring"] = rng.integers(0, 40, n)
    return a


def _head(fields: str, size: str, typ: str, count: str, n: int, data: str) -> bytes:
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\n"
            f"SIZE {size}\nTYPE {typ}\nCOUNT {count}\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


def _garbage_pads(a: np.ndarray, seed: int = 1) -> bytes:
    """The records' bytes with the pad bytes filled with noise (as uninitialised memory is)."""
    raw = np.random.default_rng(seed).integers(0, 256, (len(a), 48), dtype=np.uint8)
    b = np.frombuffer(a.tobytes(), np.uint8).reshape(len(a), 48)
    for off, ln in ((0, 16), (16, 4), (24, 8), (32, 2)):
        raw[:, off:off + ln] = b[:, off:off + ln]
    return raw.tobytes()


def test_real_sustech_sweeps_read_with_the_real_record() -> None:
    files = sorted(SUSTECH.glob("*.pcd"))
    assert len(files) == 4, f"sustech sample expected in {SUSTECH}"
    for f in files:
        c = read_pcd_fields(f)
        assert c.layout == "inverted-pad-writer"
        assert "COUNT 0" in c.note and "'timestamp'" in c.note
        assert 66_000 < len(c) < 68_500
        ring, t, inten = c.fields["ring"], c.fields["timestamp"], c.fields["intensity"]
        assert ring.min() == 0 and ring.max() == 39 and len(np.unique(ring)) == 40
        assert 0.09 < np.ptp(t) < 0.11 and 1000 < t.min() < 3000
        assert inten.min() == 0 and inten.max() == 255 and 5 <= np.median(inten) <= 20
        p = read_pcd(f)
        r = np.linalg.norm(p[:, :3], axis=1)
        assert 2.0 < r.min() and 150 < r.max() < 210 and 14 < np.median(r) < 22
        assert p[:, 3].min() == 0.0 and p[:, 3].max() == 1.0


def test_real_opv2v_scans_read_by_the_header() -> None:
    for f in sorted(OPV2V.glob("*.pcd")):
        c = read_pcd_fields(f)
        assert c.layout == "header" and c.data == "ascii" and list(c.fields) == ["x", "y", "z",
                                                                                  "rgb"]
        p = read_pcd(f)
        assert p[:, 3].min() == pytest.approx(0.62, abs=0.01)


def test_old_import_path_still_works() -> None:
    from v2x_ahd_ros.importer.opv2v import PcdError as E2
    from v2x_ahd_ros.importer.opv2v import read_pcd as r2
    assert r2 is read_pcd and E2 is PcdError


def test_padded_header_of_the_buggy_writer_reads_the_true_record(tmp_path: Path) -> None:
    # The header the sustech files carry: pads computed with the next field's size.
    a = _points(500)
    p = tmp_path / "buggy.pcd"
    p.write_bytes(_head("x y z _ intensity _ timestamp _ ring _", "4 4 4 1 4 1 8 1 2 1",
                        "F F F U F U F U U U", "1 1 1 4 1 0 1 6 1 12", 500, "binary")
                  + _garbage_pads(a) + bytes(3848))
    c = read_pcd_fields(p)
    assert c.layout == "inverted-pad-writer"
    for k in REC48.names:
        np.testing.assert_array_equal(c.fields[k], a[k])
    np.testing.assert_allclose(read_pcd(p)[:, 3], a["intensity"] / 255.0, rtol=1e-6)


def test_correct_pcl_padding_is_read_by_the_header(tmp_path: Path) -> None:
    # The same record with a correct header (pads 4, 4, 14): no guessing needed.
    a = _points(300, seed=3)
    p = tmp_path / "ok.pcd"
    p.write_bytes(_head("x y z _ intensity _ timestamp ring _", "4 4 4 1 4 1 8 2 1",
                        "F F F U F U F U U", "1 1 1 4 1 4 1 1 14", 300, "binary")
                  + _garbage_pads(a))
    c = read_pcd_fields(p)
    assert c.layout == "header" and c.note == ""
    for k in REC48.names:
        np.testing.assert_array_equal(c.fields[k], a[k])


def test_unresolvable_header_is_refused_naming_the_inconsistency(tmp_path: Path) -> None:
    # A float64 at byte 12 of a 20-byte record: neither layout fits; never return garbage.
    p = tmp_path / "bad.pcd"
    p.write_bytes(_head("x y z _ t", "4 4 4 1 8", "F F F U F", "1 1 1 0 1", 10, "binary")
                  + bytes(200))
    with pytest.raises(PcdError, match=r"bad.pcd: inconsistent header: pad field #4 has COUNT 0"
                       r".*'t' \(F8\) would start at byte 12"):
        read_pcd_fields(p)


def test_inconsistent_header_with_garbage_under_every_layout_is_refused(tmp_path: Path) -> None:
    # The buggy header over records whose float bytes are noise: every candidate reads garbage.
    raw = np.random.default_rng(9).integers(0, 256, 48 * 400, dtype=np.uint8).tobytes()
    p = tmp_path / "noise.pcd"
    p.write_bytes(_head("x y z _ intensity _ timestamp _ ring _", "4 4 4 1 4 1 8 1 2 1",
                        "F F F U F U F U U U", "1 1 1 4 1 0 1 6 1 12", 400, "binary") + raw)
    with pytest.raises(PcdError, match="noise.pcd: inconsistent header.*infinite/denormal/huge"):
        read_pcd(p)


def test_non_zero_bytes_after_the_points_are_an_error(tmp_path: Path) -> None:
    a = _points(20)
    p = tmp_path / "tail.pcd"
    p.write_bytes(_head("x y z _ intensity _ timestamp ring _", "4 4 4 1 4 1 8 2 1",
                        "F F F U F U F U U", "1 1 1 4 1 4 1 1 14", 20, "binary")
                  + a.tobytes() + b"\x00\x01")
    with pytest.raises(PcdError, match="tail.pcd: 2 bytes after 20 points of 48 bytes"):
        read_pcd(p)


def test_ascii_with_integer_fields_and_a_count_zero_pad(tmp_path: Path) -> None:
    a = _points(15, seed=4)
    rows = [f"{r['x']:.9g} {r['y']:.9g} {r['z']:.9g} {r['intensity']:.9g} {r['timestamp']:.17g}"
            f" {r['ring']}" for r in a]
    p = tmp_path / "a.pcd"
    p.write_bytes(_head("x y z intensity _ timestamp ring", "4 4 4 4 1 8 2", "F F F F U F U",
                        "1 1 1 1 0 1 1", 15, "ascii") + ("\n".join(rows) + "\n").encode())
    c = read_pcd_fields(p)
    for k in REC48.names:
        np.testing.assert_array_equal(c.fields[k], a[k])
    assert c.fields["ring"].dtype == np.uint16


def _lzf(data: bytes) -> bytes:
    """A small LZF encoder for the fixture: byte runs as back references, the rest literal."""
    out, i, n = bytearray(), 0, len(data)
    lit = bytearray()

    def flush() -> None:
        while lit:
            chunk = lit[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del lit[:32]

    while i < n:
        j = i + 1
        while j < n and data[j] == data[i] and j - i < 265:
            j += 1
        if j - i >= 4:               # one literal byte, then copy it (distance 1, overlapping)
            lit.append(data[i])
            flush()
            ln = j - i - 1 - 2
            if ln < 7:
                out.append(ln << 5)
            else:
                out += bytes([7 << 5, ln - 7])
            out.append(0)
            i = j
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def test_binary_compressed_column_major(tmp_path: Path) -> None:
    a = _points(700, seed=6)
    a["intensity"][:300] = 0.0          # long zero runs -> back references in the stream
    cols = b"".join(np.ascontiguousarray(a[k]).tobytes() for k in REC48.names)
    comp = _lzf(cols)
    assert len(comp) < len(cols)        # the fixture really uses back references
    assert lzf_decompress(comp, len(cols)) == cols
    p = tmp_path / "c.pcd"
    body = np.array([len(comp), len(cols)], "<u4").tobytes() + comp
    p.write_bytes(_head("x y z intensity timestamp ring", "4 4 4 4 8 2", "F F F F F U",
                        "1 1 1 1 1 1", 700, "binary_compressed") + body)
    c = read_pcd_fields(p)
    assert c.data == "binary_compressed"
    for k in REC48.names:
        np.testing.assert_array_equal(c.fields[k], a[k])
    p.write_bytes(_head("x y z intensity timestamp ring", "4 4 4 4 8 2", "F F F F F U",
                        "1 1 1 1 1 1", 700, "binary_compressed") + body[:8] + b"\xff" + body[9:])
    with pytest.raises(PcdError, match="c.pcd: corrupt LZF data"):
        read_pcd(p)


def test_lzf_back_references_near_and_far() -> None:
    # literal "abcdef"; copy 5 from distance 6 (no overlap); copy 9 from distance 3 (overlap,
    # period 3); copy 12 (long form) from distance 1; literal "Z"
    stream = (bytes([5]) + b"abcdef" + bytes([(5 - 2) << 5, 5]) + bytes([(7 << 5), 9 - 9, 2])
              + bytes([7 << 5, 12 - 9, 0]) + bytes([0]) + b"Z")
    want = b"abcdef" + b"abcde" + b"cdecdecde" + b"e" * 12 + b"Z"
    assert lzf_decompress(stream, len(want)) == want
    with pytest.raises(ValueError, match="outside the output"):
        lzf_decompress(bytes([0]) + b"a" + bytes([1 << 5, 5]), 4)      # distance 6 from 1 byte


def test_field_errors_are_named(tmp_path: Path) -> None:
    p = tmp_path / "z.pcd"
    p.write_bytes(_head("x y z", "4 4 4", "F F F", "1 0 1", 1, "binary") + bytes(8))
    with pytest.raises(PcdError, match="z.pcd: malformed header \\(field 'y' has COUNT 0\\)"):
        read_pcd(p)
    p.write_bytes(_head("x y z", "4 4 2", "F F F", "1 1 1", 1, "binary") + bytes(10))
    with pytest.raises(PcdError, match="field 'z': unsupported TYPE F SIZE 2"):
        read_pcd(p)
    p.write_bytes(_head("x y", "4 4", "F F", "1 1", 1, "binary") + bytes(8))
    with pytest.raises(PcdError, match=r"no field\(s\) \['z'\]"):
        read_pcd(p)


@pytest.mark.parametrize("kind", ["binary", "binary_compressed", "ascii"])
def test_mutated_files_give_a_pcd_error_or_a_sane_cloud(tmp_path: Path, kind: str) -> None:
    """Seeded byte mutations of a padded-header file: never another exception, never garbage."""
    import tracemalloc

    rng = np.random.default_rng(11)
    a = _points(40)
    if kind == "ascii":
        body = "\n".join(f"{r['x']} {r['y']} {r['z']} {r['intensity']}" for r in a).encode()
        head = _head("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 40, kind)
    elif kind == "binary":
        body = _garbage_pads(a)
        head = _head("x y z _ intensity _ timestamp _ ring _", "4 4 4 1 4 1 8 1 2 1",
                     "F F F U F U F U U U", "1 1 1 4 1 0 1 6 1 12", 40, kind)
    else:
        cols = b"".join(np.ascontiguousarray(a[k]).tobytes() for k in REC48.names)
        comp = _lzf(cols)
        body = np.array([len(comp), len(cols)], "<u4").tobytes() + comp
        head = _head("x y z intensity timestamp ring", "4 4 4 4 8 2", "F F F F F U",
                     "1 1 1 1 1 1", 40, kind)
    raw = head + body
    p = tmp_path / "m.pcd"
    for _ in range(150):
        b = bytearray(raw)
        for pos in rng.integers(0, len(b), rng.integers(1, 6)):
            b[pos] = int(rng.integers(0, 256))
        if rng.random() < 0.3:
            b = b[: int(rng.integers(0, len(b)))]
        p.write_bytes(bytes(b))
        tracemalloc.start()
        try:
            out = read_pcd(p)
        except PcdError:
            continue
        finally:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            assert peak < 64 * 2**20
        assert out.ndim == 2 and out.shape[1] == 4 and np.isfinite(out[:, :3]).all()
        assert ((out[:, 3] >= 0) & (out[:, 3] <= 1)).all()
