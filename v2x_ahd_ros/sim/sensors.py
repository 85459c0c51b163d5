"""Spinning LiDAR models: the legacy uniform presets and datasheet presets with beam tables.

A :class:`SensorModel` is either *legacy* (``elevation_table is None``, ``physics=False``: beams
uniform between ``fov_down_deg`` and ``fov_up_deg``, constant Gaussian range noise, uniform
dropout, a linear intensity fall-off; this is what the committed sample bags were made with and
it stays bit-identical) or a *datasheet* model (``physics=True``) with:

- a per-beam elevation table (and azimuth offsets where the datasheet gives them), sorted from
  the lowest beam up (index = ring);
- 10 Hz rotation, clockwise seen from above, the sweep starting at the rear (azimuth +-180 deg);
  every return carries its firing time within the sweep;
- range noise ``sigma = range_noise_std + range_noise_per_m * r`` (grows with distance), larger
  for weak returns;
- ray drop from the received signal ``S = reflectance * cos(incidence)**k / r**2``: a return is
  detected with probability ``sigmoid(ln(S / S50) / detect_width)``, where S50 is the signal of a
  10 % Lambertian target at normal incidence at ``range_10pct`` (the datasheet's "range at 10 %
  reflectivity"); so drop depends on range, incidence and reflectance, never uniform;
- reported intensity ``gain * refl * cos**k * min(1, (r_comp / r)**2) - offset`` + noise, clipped
  to [0, 1], values under ``intensity_floor`` reported as 0 (KITTI has 10 % zeros and almost
  nothing at 0.01-0.02), and quantized to ``intensity_levels`` (KITTI's export: 100 levels,
  0.00-0.99; Velodyne / Hesai / Ouster 8-bit: 255). Weak returns fall below the offset: real
  sweeps' zero-intensity returns (KITTI ~10 %);
- ranges quantized to ``range_res`` (the sensor's distance granularity).

Sources (numbers typed from the manufacturers' published tables): HDL-64E S2 (+2 .. -24.8 deg,
upper block 32 lasers at 1/3 deg, lower block 32 at about 1/2 deg; 0.17 deg azimuth at 10 Hz;
"50 m pavement, 120 m cars"), VLP-32C user manual table 9-2 / 9-6 (elevations; azimuth offsets
+-1.4 / +-4.2 deg, column assignment approximate), VLP-16 (+-15 deg, 2 deg), Ouster OS1 gen2
(45 deg uniform, 120 m at 80 %, 45 m at 10 %), Hesai Pandar40 manual appendix I (elevations,
azimuth offsets -1.042 / 3.125 / -5.208 deg), a Pandar128-like 128-beam roadside layout
(-25 .. +15 deg, 0.125 deg band around the horizon). ``hesai40`` is the 40-beam layout measured on
the SUSTech sample (+7 .. -16 deg: 1 deg steps, a 1/3 deg band from +2 to -6 deg); that sensor's
model is not named by its source.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["DEFAULT_RSU_SENSOR", "DEFAULT_VEHICLE_SENSOR", "PRESETS", "SensorModel"]


@dataclass(frozen=True)
class SensorModel:
    """A spinning LiDAR (see the module docstring for legacy vs. datasheet models)."""

    name: str = "vehicle32"
    n_beams: int = 32
    fov_down_deg: float = -25.0
    fov_up_deg: float = 15.0
    azimuth_res_deg: float = 0.2
    max_range: float = 120.0
    min_range: float = 1.0
    range_noise_std: float = 0.02      # m, Gaussian along the ray (datasheet: at short range)
    dropout: float = 0.05              # legacy: uniform loss; physics: extra uniform loss
    intensity_noise_std: float = 0.03
    # Real sensors report quantized ranges (2-4 mm) and 8-bit intensity; quantizing also lets
    # the bag's zstd chunks compress about 2x. 0 disables.
    xyz_step: float = 1.0 / 256.0
    intensity_levels: int = 255
    # --- datasheet models -------------------------------------------------------------------
    elevation_table: tuple[float, ...] | None = None   # deg, one per beam (any order)
    azimuth_offsets: tuple[float, ...] | None = None   # deg, same order as elevation_table
    physics: bool = False
    rotation_hz: float = 10.0
    range_noise_per_m: float = 0.0     # sigma grows with range
    range_res: float = 0.0             # m, reported distance granularity
    range_10pct: float = 50.0          # m: 50 % detection of a 10 % target at normal incidence
    detect_width: float = 0.5          # width of the detection sigmoid in ln(signal)
    intensity_gain: float = 1.0
    intensity_offset: float = 0.0
    intensity_floor: float = 0.0       # reported intensities below this read exactly 0
    intensity_range_comp: float = 30.0  # m: the sensor compensates 1/r^2 up to this range
    mount_height: float = 1.8          # m above ground, typical for this sensor
    beam_gain_spread: float = 0.0      # per-laser intensity gain spread (uncalibrated units)
    # m, each laser's height above the frame origin (same order as elevation_table): a unit's
    # lasers sit in blocks above / below its reference point (None: all at the origin)
    beam_origin_z: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.elevation_table is not None:
            if len(self.elevation_table) != self.n_beams:
                raise ValueError(f"sensor {self.name}: {len(self.elevation_table)} elevations "
                                 f"for {self.n_beams} beams")
            if self.azimuth_offsets is not None and len(self.azimuth_offsets) != self.n_beams:
                raise ValueError(f"sensor {self.name}: azimuth offsets must match the beams")
            if self.beam_origin_z is not None and len(self.beam_origin_z) != self.n_beams:
                raise ValueError(f"sensor {self.name}: beam origins must match the beams")
            if len(set(self.elevation_table)) != self.n_beams:
                raise ValueError(f"sensor {self.name}: duplicate beam elevations")
        if self.n_beams < 1 or not self.fov_up_deg > self.fov_down_deg:
            raise ValueError(f"sensor {self.name}: need n_beams >= 1 and fov_up > fov_down")
        if not 0 < self.azimuth_res_deg <= 10 or not self.max_range > self.min_range >= 0:
            raise ValueError(f"sensor {self.name}: bad azimuth resolution or range limits")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"sensor {self.name}: dropout must be in [0, 1)")
        if self.rotation_hz <= 0 or self.range_10pct <= 0 or self.detect_width <= 0:
            raise ValueError(f"sensor {self.name}: rotation, range_10pct, detect_width must be > 0")

    @property
    def n_azimuth(self) -> int:
        return int(round(360.0 / self.azimuth_res_deg))

    @property
    def n_rays(self) -> int:
        return self.n_beams * self.n_azimuth

    def _order(self) -> np.ndarray:
        return np.argsort(np.asarray(self.elevation_table, dtype=np.float64), kind="stable")

    def elevations(self) -> np.ndarray:
        """(n_beams,) radians, ascending (index = ring, lowest beam first)."""
        if self.elevation_table is None:
            return np.deg2rad(np.linspace(self.fov_down_deg, self.fov_up_deg, self.n_beams))
        return np.deg2rad(np.asarray(self.elevation_table, dtype=np.float64)[self._order()])

    def beam_azimuth_offsets(self) -> np.ndarray:
        """(n_beams,) radians in ring order (0 where the datasheet gives none)."""
        if self.elevation_table is None or self.azimuth_offsets is None:
            return np.zeros(self.n_beams)
        return np.deg2rad(np.asarray(self.azimuth_offsets, dtype=np.float64)[self._order()])

    def beam_z(self) -> np.ndarray:
        """(n_beams,) m, each laser's origin height above the frame origin, ring order."""
        if self.elevation_table is None or self.beam_origin_z is None:
            return np.zeros(self.n_beams)
        return np.asarray(self.beam_origin_z, dtype=np.float64)[self._order()]

    def beam_gains(self) -> np.ndarray:
        """(n_beams,) multiplicative intensity gain per laser, fixed per sensor model (a unit's
        lasers differ: the rings of equal-reflectance ground show it)."""
        if self.beam_gain_spread <= 0:
            return np.ones(self.n_beams)
        rng = np.random.default_rng(list(self.name.encode()))
        sig = self.beam_gain_spread
        return np.exp(sig * rng.standard_normal(self.n_beams) - 0.5 * sig ** 2)

    def azimuths(self) -> np.ndarray:
        res = np.deg2rad(self.azimuth_res_deg)
        return -np.pi + (np.arange(self.n_azimuth) + 0.5) * res


def _hdl64e() -> tuple[float, ...]:
    upper = 2.0 - np.arange(32) / 3.0                     # +2.0 .. -8.33 (1/3 deg)
    lower = np.linspace(-8.83, -24.8, 32)                  # about 1/2 deg
    return tuple(np.round(np.concatenate([upper, lower]), 3))


# VLP-32C, laser ids 0..31 (user manual, table 9-2).
_VLP32C_EL = (-25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333,
              -6.148, -5.333, 1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333,
              2.333, -2.667, -3.0, 7.0, 4.667, -2.333, -2.0, 15.0, 10.333, -1.333)
# Lasers fire in pairs across the four columns (+4.2, +1.4, -1.4, -4.2 deg).
_VLP32C_AZ = tuple((1.4, -4.2, -1.4, 4.2)[i % 4] for i in range(32))
# VLP-16 laser ids 0..15 fire -15, 1, -13, 3, ... (interleaved).
_VLP16_EL = tuple(float(v) for v in (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15))
# Hesai Pandar40, channels 1..40 (top line first): +15 .. -25.
_P40_EL = (15.0, 11.0, 8.0, 5.0, 3.0, *np.round(2.0 - np.arange(25) / 3.0, 3).tolist(),
           -7.0, -8.0, -9.0, -10.0, -11.0, -12.0, -13.0, -14.0, -19.0, -25.0)
_P40_AZ = (-1.042,) * 6 + tuple((3.125, -5.208, -1.042)[i % 3] for i in range(34))
# The SUSTech sample's 40 rings: +7 .. +3 at 1 deg, +2 .. -6 at 1/3 deg, -7 .. -16 at 1 deg.
_H40_EL = (7.0, 6.0, 5.0, 4.0, 3.0, *np.round(2.0 - np.arange(25) / 3.0, 3).tolist(),
           *[float(-v) for v in range(7, 17)])


def _pandar128() -> tuple[float, ...]:
    band = 2.0 - 0.125 * np.arange(64)                     # +2.0 .. -5.875
    up = np.array([15.0, 11.0, 8.0, 6.0, 5.0, 4.0, 3.0, 2.5])
    down = np.linspace(-6.25, -25.0, 56)
    return tuple(np.round(np.concatenate([up, band, down]), 4))


def _uniform(n: int, lo: float, hi: float) -> tuple[float, ...]:
    return tuple(np.round(np.linspace(lo, hi, n), 4))


def _table(name: str, el: tuple[float, ...], az: tuple[float, ...] | None, az_res: float,
           max_range: float, **kw: float) -> SensorModel:
    return SensorModel(name, len(el), float(min(el)), float(max(el)), az_res, max_range,
                       elevation_table=el, azimuth_offsets=az, physics=True, **kw)  # type: ignore


# Shared physics defaults, tuned against real KITTI (HDL-64E) sweeps with sim/realism.py.
_VELODYNE = dict(min_range=0.9, dropout=0.005, xyz_step=0.0, intensity_noise_std=0.025,
                 detect_width=0.55)

# Hesai reports calibrated reflectivity (range-compensated, 0-255 with 255 for retro-reflectors)
# with little additive noise and a small baseline (a negative offset): a detected return reads
# 1-4 rather than 0, exact zeros are rare (the SUSTech sample: 1-2 %).
_HESAI = dict(min_range=0.3, dropout=0.005, xyz_step=0.0, intensity_noise_std=0.004,
              detect_width=0.55)

PRESETS: dict[str, SensorModel] = {
    # Legacy presets: uniform beams, today's behaviour (the committed sample bags use *_lite).
    "vehicle32": SensorModel("vehicle32", 32, -25.0, 15.0, 0.2, 120.0),
    "vehicle64": SensorModel("vehicle64", 64, -25.0, 15.0, 0.2, 120.0),
    "rsu64": SensorModel("rsu64", 64, -35.0, 10.0, 0.2, 120.0),
    "rsu128": SensorModel("rsu128", 128, -35.0, 10.0, 0.2, 120.0),
    "vehicle32_lite": SensorModel("vehicle32_lite", 32, -25.0, 15.0, 0.4, 100.0),
    "rsu64_lite": SensorModel("rsu64_lite", 64, -35.0, 10.0, 0.5, 100.0),
    "tiny": SensorModel("tiny", 16, -20.0, 10.0, 1.0, 80.0),
    # Datasheet presets.
    "hdl64e": _table("hdl64e", _hdl64e(), None, 0.1728, 120.0, range_noise_std=0.008,
                     range_noise_per_m=0.0004, range_res=0.002, range_10pct=80.0,
                     intensity_levels=100, intensity_gain=2.2, intensity_offset=0.04,
                     intensity_floor=0.03,
                     intensity_range_comp=30.0, mount_height=1.73, beam_gain_spread=0.2,
                     **_VELODYNE),
    "vlp32c": _table("vlp32c", _VLP32C_EL, _VLP32C_AZ, 0.2, 200.0, range_noise_std=0.01,
                     range_noise_per_m=0.0005, range_res=0.004, range_10pct=80.0,
                     intensity_levels=255, intensity_gain=1.4, intensity_offset=0.03,
                     intensity_range_comp=30.0, **_VELODYNE),
    "vlp16": _table("vlp16", _VLP16_EL, None, 0.2, 100.0, range_noise_std=0.01,
                    range_noise_per_m=0.0006, range_res=0.002, range_10pct=50.0,
                    intensity_levels=255, intensity_gain=1.4, intensity_offset=0.03,
                    intensity_range_comp=25.0, **_VELODYNE),
    "os1_64": _table("os1_64", _uniform(64, -22.5, 22.5), None, 360.0 / 1024, 120.0,
                     min_range=0.3, range_noise_std=0.007, range_noise_per_m=0.0007,
                     range_res=0.001, range_10pct=45.0, intensity_levels=255,
                     intensity_gain=1.0, intensity_offset=0.01, intensity_range_comp=30.0,
                     dropout=0.005, xyz_step=0.0, intensity_noise_std=0.02),
    "os1_128": _table("os1_128", _uniform(128, -22.5, 22.5), None, 360.0 / 1024, 120.0,
                      min_range=0.3, range_noise_std=0.007, range_noise_per_m=0.0007,
                      range_res=0.001, range_10pct=45.0, intensity_levels=255,
                      intensity_gain=1.0, intensity_offset=0.01, intensity_range_comp=30.0,
                      dropout=0.005, xyz_step=0.0, intensity_noise_std=0.02),
    "pandar40": _table("pandar40", _P40_EL, _P40_AZ, 0.2, 200.0, range_noise_std=0.01,
                       range_noise_per_m=0.0004, range_res=0.004, range_10pct=140.0,
                       intensity_levels=255, intensity_gain=0.35, intensity_offset=-0.008,
                       intensity_range_comp=200.0, **_HESAI),
    "pandar128": _table("pandar128", _pandar128(), None, 0.2, 200.0, range_noise_std=0.01,
                        range_noise_per_m=0.0004, range_res=0.004, range_10pct=200.0,
                        intensity_levels=255, intensity_gain=0.35, intensity_offset=-0.008,
                        intensity_range_comp=200.0, mount_height=5.0, **_HESAI),
}
PRESETS["hesai40"] = replace(PRESETS["pandar40"], name="hesai40", elevation_table=_H40_EL,
                             fov_down_deg=-16.0, fov_up_deg=7.0)

# What a team would carry on a car today, and a roadside 128-beam unit.
DEFAULT_VEHICLE_SENSOR = "vlp32c"
DEFAULT_RSU_SENSOR = "pandar128"
