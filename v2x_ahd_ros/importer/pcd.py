"""PCD files as real tools write them: ``ascii``, ``binary`` and ``binary_compressed`` (LZF).

``read_pcd_fields`` returns every named field; ``read_pcd`` the (N, 4) x, y, z, intensity array
the importers use. Padding fields are named ``_`` (PCL's writer emits them for struct gaps).

A header whose padding does not describe the record (seen in real files: a ``COUNT 0`` pad, and
a float64 field that the header would place at a byte offset that is not a multiple of 8) is
not trusted. Such headers come from a writer that sizes each pad as ``offset[k] - offset[k-1]
- size[k]`` (the *next* field's size where the previous one's belongs); the record size stays
right. The reader then tries, in order, (1) that writer's layout inverted, (2) the named fields
at natural C alignment with the pads kept up to the first inconsistency, and keeps the first
layout in which every field is aligned, the record fits, and every float field holds sane
numbers (finite, no denormal/huge garbage). If none passes, it raises ``PcdError`` naming the
inconsistency: it never returns a misread cloud.

Bytes after the last point are allowed only when they are all zero (some writers pad the file);
anything else means POINTS or the record size is wrong, and is an error.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["PcdCloud", "PcdError", "lzf_decompress", "read_pcd", "read_pcd_fields"]

PAD = "_"

_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "<u1", ("U", 2): "<u2",
              ("U", 4): "<u4", ("U", 8): "<u8", ("I", 1): "<i1", ("I", 2): "<i2",
              ("I", 4): "<i4", ("I", 8): "<i8"}


class PcdError(ValueError):
    """A .pcd file cannot be read; the message names the file and the problem."""


@dataclass(frozen=True)
class _Field:
    name: str
    size: int       # bytes per element
    kind: str       # F, U, I
    count: int      # elements

    @property
    def nbytes(self) -> int:
        return self.size * self.count


@dataclass
class PcdCloud:
    """Every named field of a PCD (pads dropped), point-major, plus how the record was laid out.

    ``fields[name]`` is (N,) or (N, count). ``layout`` is ``header``, ``inverted-pad-writer`` or
    ``aligned`` (see the module docstring); ``note`` says why a header was not trusted.
    """

    fields: dict[str, np.ndarray]
    data: str
    layout: str
    note: str = ""

    def __len__(self) -> int:
        return len(next(iter(self.fields.values()))) if self.fields else 0


# -- header ----------------------------------------------------------------------------------
def _parse_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise PcdError(f"{path}: header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            return header, pos


def _fields_of(path: Path, header: dict[str, list[str]]) -> tuple[list[_Field], int, str]:
    names = header.get("FIELDS", [])
    try:
        sizes = [int(v) for v in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(names))]
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(
            header.get("HEIGHT", ["1"])[0])
        kind = header["DATA"][0].lower()
    except KeyError as e:
        raise PcdError(f"{path}: malformed header (no {e.args[0]} line)") from e
    except (ValueError, IndexError) as e:
        raise PcdError(f"{path}: malformed header ({e})") from e
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise PcdError(f"{path}: FIELDS/SIZE/TYPE/COUNT lengths differ "
                       f"({len(names)}/{len(sizes)}/{len(types)}/{len(counts)})")
    if n < 0 or min(counts, default=1) < 0:
        raise PcdError(f"{path}: malformed header (POINTS {n}, COUNT {counts})")
    fields = []
    for nm, s, t, c in zip(names, sizes, types, counts, strict=True):
        if (t, s) not in _PCD_TYPES:
            raise PcdError(f"{path}: field {nm!r}: unsupported TYPE {t} SIZE {s}")
        if c == 0 and nm != PAD:
            raise PcdError(f"{path}: malformed header (field {nm!r} has COUNT 0)")
        fields.append(_Field(nm, s, t, c))
    named = [f.name for f in fields if f.name != PAD]
    dup = sorted({x for x in named if named.count(x) > 1})
    if dup:
        raise PcdError(f"{path}: field name(s) {dup} repeated")
    return fields, n, kind


# -- record layouts --------------------------------------------------------------------------
def _header_offsets(fields: list[_Field]) -> list[int]:
    offs, o = [], 0
    for f in fields:
        offs.append(o)
        o += f.nbytes
    return offs


def _inconsistency(fields: list[_Field], offs: list[int]) -> str:
    """Why the header's packed layout cannot be the record (empty when it can)."""
    why = []
    for i, f in enumerate(fields):
        if f.name == PAD and f.count == 0:
            why.append(f"pad field #{i + 1} has COUNT 0")
    for f, o in zip(fields, offs, strict=True):
        if f.name != PAD and o % f.size:
            why.append(f"field {f.name!r} ({f.kind}{f.size}) would start at byte {o}, "
                       f"not a multiple of {f.size}")
    # A header with a misaligned field is the signal; a COUNT 0 pad alone, with every named field
    # aligned, reads the same either way, so it is not treated as inconsistent.
    return "; ".join(why) if any("would start" in w for w in why) else ""


def _inverted_pad_writer(fields: list[_Field]) -> list[int] | None:
    """Offsets of the named fields if each pad was written as off[k] - off[k-1] - size[k]."""
    offs: list[int] = []
    prev_off, prev_named, gap = 0, None, 0
    for f in fields:
        if f.name == PAD:
            gap += f.nbytes
            continue
        if prev_named is None:
            if gap:
                return None   # a leading pad has no previous field to shift from
            off = 0
        else:
            off = prev_off + f.nbytes + gap
        offs.append(off)
        prev_off, prev_named, gap = off, f, 0
    return offs


def _aligned(fields: list[_Field]) -> list[int]:
    """Named fields at natural alignment; pads kept only before the first inconsistent one."""
    offs, o, trust = [], 0, True
    for f in fields:
        if f.name == PAD:
            if f.count == 0:
                trust = False
            if trust:
                o += f.nbytes
            continue
        if o % f.size:
            trust = False
            o += f.size - o % f.size
        offs.append(o)
        o += f.nbytes
    return offs


def _dtype(fields: list[_Field], offsets: list[int], itemsize: int) -> np.dtype:
    named = [f for f in fields if f.name != PAD]
    return np.dtype({"names": [f.name for f in named],
                     "formats": [(_PCD_TYPES[(f.kind, f.size)], (f.count,)) if f.count > 1
                                 else _PCD_TYPES[(f.kind, f.size)] for f in named],
                     "offsets": offsets, "itemsize": itemsize})


def _sane_floats(arr: np.ndarray) -> str:
    """Empty when every float field looks like data; else which field looks like garbage."""
    for nm in arr.dtype.names or ():
        col = arr[nm]
        if col.dtype.kind != "f" or col.size == 0:
            continue
        with np.errstate(invalid="ignore", over="ignore"):   # garbage bits may be sNaN
            a = np.abs(col.astype(np.float64).reshape(-1))
        a = a[~np.isnan(a)]           # NaN marks "no return" in organised clouds: legitimate
        bad = np.isinf(a) | (a > 1e15) | ((a > 0) & (a < 1e-20))
        if a.size and bad.mean() > 0.01:
            return f"field {nm!r}: {100 * bad.mean():.0f} % of values infinite/denormal/huge"
    return ""


# -- LZF (binary_compressed) -------------------------------------------------------------------
def lzf_decompress(src: bytes, out_len: int) -> bytes:
    """Decompress an LZF stream (liblzf's format, as PCL writes it) of known output length."""
    out = bytearray(out_len)
    i = o = 0
    n = len(src)
    try:
        while i < n:
            ctrl = src[i]
            i += 1
            if ctrl < 32:                       # literal run of ctrl + 1 bytes
                ln = ctrl + 1
                if i + ln > n or o + ln > out_len:
                    raise ValueError("literal run past the end")
                out[o:o + ln] = src[i:i + ln]
                i += ln
                o += ln
            else:                               # back reference
                ln = ctrl >> 5
                if ln == 7:
                    ln += src[i]
                    i += 1
                ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
                i += 1
                ln += 2
                if ref < 0 or o + ln > out_len:
                    raise ValueError("back reference outside the output")
                d = o - ref
                if d >= ln:                     # source wholly before the output: one slice
                    out[o:o + ln] = out[ref:ref + ln]
                else:                           # overlapping: out[ref:o] repeats with period d
                    out[o:o + ln] = (out[ref:o] * (ln // d + 1))[:ln]
                o += ln
    except IndexError as e:
        raise ValueError("stream ends inside a token") from e
    if o != out_len:
        raise ValueError(f"decompressed {o} bytes, header says {out_len}")
    return bytes(out)


# -- reading ---------------------------------------------------------------------------------
def _read_ascii(path: Path, raw: bytes, pos: int, fields: list[_Field], n: int
                ) -> dict[str, np.ndarray]:
    try:
        vals = np.array(raw[pos:].split(), dtype=np.float64)
    except ValueError as e:
        raise PcdError(f"{path}: non-numeric ASCII data ({e})") from e
    width = sum(f.count for f in fields)
    if vals.size < n * width:
        raise PcdError(f"{path}: {vals.size // max(width, 1)} points of data, header says {n}")
    vals = vals[: n * width].reshape(n, width)
    out, col = {}, 0
    for f in fields:
        if f.name != PAD:
            v = vals[:, col] if f.count == 1 else vals[:, col:col + f.count]
            out[f.name] = v.astype(_PCD_TYPES[(f.kind, f.size)])
        col += f.count
    return out


def _read_compressed(path: Path, raw: bytes, pos: int, fields: list[_Field], n: int
                     ) -> dict[str, np.ndarray]:
    if len(raw) - pos < 8:
        raise PcdError(f"{path}: binary_compressed data has no size header")
    csize, usize = np.frombuffer(raw, "<u4", 2, pos)
    need = n * sum(f.nbytes for f in fields)
    # LZF expands at most ~88x (a 3-byte token copies 264 bytes): a larger claim is corrupt, and
    # is refused before the output buffer is allocated.
    if int(usize) > 100 * int(csize) + 1024:
        raise PcdError(f"{path}: binary_compressed claims {usize} bytes from {csize} compressed")
    if int(usize) != need:
        raise PcdError(f"{path}: binary_compressed holds {usize} bytes, the fields need {need}")
    if len(raw) - pos - 8 < csize:
        raise PcdError(f"{path}: truncated binary_compressed data "
                       f"({len(raw) - pos - 8} of {csize} bytes)")
    try:
        data = lzf_decompress(raw[pos + 8:pos + 8 + int(csize)], int(usize))
    except ValueError as e:
        raise PcdError(f"{path}: corrupt LZF data: {e}") from e
    out, o = {}, 0
    for f in fields:      # column-major: each field's values for all points, in field order
        if f.name != PAD:
            a = np.frombuffer(data, _PCD_TYPES[(f.kind, f.size)], n * f.count, o)
            out[f.name] = a.reshape(n, f.count) if f.count > 1 else a
        o += n * f.nbytes
    return out


def read_pcd_fields(path: Path, require: tuple[str, ...] = ()) -> PcdCloud:
    """Read every named field of an ascii, binary or binary_compressed .pcd (see module doc).

    ``require``: field names that must be present (checked before the rest of the header).
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise PcdError(f"{path}: cannot read: {e}") from e
    header, pos = _parse_header(path, raw)
    names = header.get("FIELDS", [])
    missing = [k for k in require if k not in names]
    if missing:
        raise PcdError(f"{path}: no field(s) {missing} (fields: {names})")
    fields, n, kind = _fields_of(path, header)
    if kind == "ascii":
        return PcdCloud(_read_ascii(path, raw, pos, fields, n), kind, "header")
    if kind == "binary_compressed":
        return PcdCloud(_read_compressed(path, raw, pos, fields, n), kind, "header")
    if kind != "binary":
        raise PcdError(f"{path}: DATA {kind} not supported (ascii, binary, binary_compressed)")
    rec = sum(f.nbytes for f in fields)
    have = len(raw) - pos
    if have < n * rec:
        raise PcdError(f"{path}: truncated binary data ({have} of {n * rec} bytes)")
    tail = np.frombuffer(raw, np.uint8, have - n * rec, pos + n * rec)
    if tail.any():
        raise PcdError(f"{path}: {tail.size} bytes after {n} points of {rec} bytes are not zero "
                       "(POINTS or the record size is wrong)")
    offs = _header_offsets(fields)
    why = _inconsistency(fields, offs)
    named_offs = [o for f, o in zip(fields, offs, strict=True) if f.name != PAD]
    if not why:
        arr = np.frombuffer(raw, _dtype(fields, named_offs, rec), n, pos)
        return PcdCloud({k: arr[k] for k in arr.dtype.names}, kind, "header")
    tried = []
    for name, cand in (("inverted-pad-writer", _inverted_pad_writer(fields)),
                       ("aligned", _aligned(fields))):
        if cand is None:
            tried.append(f"{name}: not applicable")
            continue
        named = [f for f in fields if f.name != PAD]
        if any(o % f.size for f, o in zip(named, cand, strict=True)) or any(
                o + f.nbytes > rec for f, o in zip(named, cand, strict=True)):
            tried.append(f"{name}: misaligned or past the {rec}-byte record")
            continue
        if len(set(cand)) != len(cand):
            tried.append(f"{name}: fields overlap")
            continue
        arr = np.frombuffer(raw, _dtype(fields, cand, rec), n, pos)
        bad = _sane_floats(arr)
        if bad:
            tried.append(f"{name}: {bad}")
            continue
        return PcdCloud({k: arr[k] for k in arr.dtype.names}, kind, name,
                        note=f"header not trusted ({why}); read as {name} layout "
                        f"{dict(zip([f.name for f in named], cand, strict=True))}")
    raise PcdError(f"{path}: inconsistent header: {why}; no consistent {rec}-byte record layout "
                   f"found ({'; '.join(tried)})")


def _first(col: np.ndarray) -> np.ndarray:
    """A field's values; for COUNT > 1 its first element (as for PointCloud2 fields)."""
    return col[:, 0] if col.ndim > 1 else col


def read_pcd(path: Path) -> np.ndarray:
    """Read a .pcd with x y z and intensity (a field, or packed in ``rgb`` as OPV2V does).

    Returns (N, 4) float32 x, y, z, intensity in [0, 1] (0-255 intensities are scaled, then
    clipped; non-finite ones are 0), in the file's own frame; points with non-finite coordinates
    are dropped.
    """
    cloud = read_pcd_fields(path, require=("x", "y", "z"))
    f = cloud.fields
    n = len(cloud)
    out = np.empty((n, 4), dtype=np.float32)
    out[:, 0], out[:, 1], out[:, 2] = (_first(f[c]) for c in "xyz")
    if "intensity" in f:
        i = _first(f["intensity"]).astype(np.float32)
        finite = i[np.isfinite(i)]
        out[:, 3] = i / 255.0 if finite.size and finite.max() > 1.0 else i
    elif "rgb" in f:
        rgb = _first(f["rgb"])
        bits = np.ascontiguousarray(rgb).view(np.uint32) if rgb.dtype.kind == "f" \
            else rgb.astype(np.uint32)
        out[:, 3] = ((bits >> 16) & 0xFF).astype(np.float32) / 255.0
    else:
        out[:, 3] = 0.0
    # As cloud_to_xyzi: non-finite intensities become 0, the rest is clipped to [0, 1].
    out[:, 3] = np.clip(np.nan_to_num(out[:, 3], nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
    ok = np.isfinite(out[:, :3]).all(axis=1)
    return out[ok]
