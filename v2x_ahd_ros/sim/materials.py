"""Surface materials as a 905 nm spinning LiDAR sees them.

Every surface the cast can hit carries a :class:`Material`. The table gives, per material:

- ``refl_mean`` / ``refl_spread``: the reflectance at normal incidence as a Lambertian-equivalent
  value (0-1 for diffuse surfaces: what a calibrated sensor reports for a perpendicular target;
  retro-reflectors return far more towards the source than any diffuse surface: above 1) and
  the spread between *objects* of that material (one draw per primitive, e.g. one paint per
  car: dark and varied);
- ``texture_std``: relative per-return variation on one surface (grain, dirt, wear);
- ``incidence_exp``: the *reported intensity* goes as ``cos(incidence) ** incidence_exp``.
  Rough surfaces (asphalt, grass, concrete) backscatter: a small exponent (real sweeps show
  road at grazing angles about as bright as facades); glossy ones (car paint, metal) have a
  narrow mirror lobe (large exponent): head-on bright, off-normal dark (KITTI's cars are mostly
  zero intensity); retro-reflectors (plates, lamp reflectors, lane-marking beads) return almost
  regardless of angle;
- ``detect_exp``: the *detection* signal goes as ``cos(incidence) ** detect_exp`` (1 =
  Lambertian): a dark, glossy car side is still detected (its diffuse floor) while its reported
  intensity is zero, and grazing far road drops out;
- ``pass_prob``: probability that a ray goes through the surface and continues (glass, foliage);
- ``drop_prob``: extra probability that a hit returns nothing (specular loss on glass/chrome,
  absorbing black rubber), on top of the sensor's range/intensity-dependent drop.

Values are physical estimates at 905 nm (NIR): vegetation is bright in NIR (chlorophyll's red edge),
asphalt dark (~0.1), black rubber ~0.03, retro-reflective sheeting saturates the receiver. They are
the knobs the realism report (sim/realism.py) checks against real sweeps; tune them, never
per-frame constants.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

__all__ = ["MATERIALS", "MAX_REFL", "Material", "MaterialProps", "draw_object_reflectance",
           "props_array"]


MAX_REFL = 10.0   # Lambertian-equivalent reflectance of the brightest retro-reflector


class Material(IntEnum):
    ASPHALT = 0
    LANE_MARKING = 1
    CONCRETE = 2
    SIDEWALK = 3
    VEGETATION = 4
    FOLIAGE = 5
    BARK = 6
    CAR_PAINT = 7
    GLASS = 8
    TYRE = 9
    PLATE = 10
    LIGHT = 11
    METAL = 12
    BUILDING = 13
    CLOTHING = 14
    SKIN = 15
    POLE = 16


@dataclass(frozen=True)
class MaterialProps:
    refl_mean: float
    refl_spread: float = 0.0
    texture_std: float = 0.1
    incidence_exp: float = 1.0
    pass_prob: float = 0.0
    drop_prob: float = 0.0
    detect_exp: float = 1.0

    def __post_init__(self) -> None:
        if not (0 <= self.refl_mean <= MAX_REFL and self.refl_spread >= 0
                and self.texture_std >= 0):
            raise ValueError(f"material: reflectance must be in [0, {MAX_REFL}], spreads >= 0")
        if not (0 <= self.pass_prob < 1 and 0 <= self.drop_prob < 1 and self.incidence_exp >= 0
                and self.detect_exp >= 0):
            raise ValueError("material: probabilities in [0, 1), exponents >= 0")


MATERIALS: dict[Material, MaterialProps] = {
    # (refl_mean, refl_spread, texture_std, incidence_exp, pass_prob, drop_prob, detect_exp)
    Material.ASPHALT: MaterialProps(0.22, 0.04, 0.30, 0.3),
    # Road paint (beads worn): about 1.5x asphalt, weak angle dependence (KITTI: < 0.3 % of
    # ground returns above 0.6).
    Material.LANE_MARKING: MaterialProps(0.30, 0.08, 0.25, 0.1, 0.0, 0.0, 0.3),
    Material.CONCRETE: MaterialProps(0.20, 0.05, 0.25, 0.3),
    Material.SIDEWALK: MaterialProps(0.20, 0.05, 0.30, 0.3),
    # Grass / low vegetation: NIR-bright, rough (diffuse), some rays fall through gaps.
    Material.VEGETATION: MaterialProps(0.22, 0.06, 0.40, 0.3, 0.0, 0.03),
    Material.FOLIAGE: MaterialProps(0.22, 0.06, 0.45, 0.3, 0.35, 0.05),
    Material.BARK: MaterialProps(0.15, 0.04, 0.25, 0.5),
    # Clear coat: a narrow mirror lobe; most cars are dark, a few white (large spread).
    Material.CAR_PAINT: MaterialProps(0.09, 0.09, 0.30, 6.0, 0.0, 0.02, 1.0),
    # Windows: most rays go through (to the seats or the far side) or mirror away (3 in 4);
    # the rest return, dark (KITTI's cars are dense at window height too, ~85 % zero there).
    Material.GLASS: MaterialProps(0.03, 0.01, 0.30, 8.0, 0.60, 0.35, 1.0),
    Material.TYRE: MaterialProps(0.03, 0.01, 0.30, 1.0, 0.0, 0.15),
    # Retro-reflective sheeting / lamp reflex reflectors (saturate most receivers).
    Material.PLATE: MaterialProps(5.0, 1.0, 0.10, 0.2, 0.0, 0.0, 0.2),
    Material.LIGHT: MaterialProps(2.5, 1.0, 0.15, 0.3, 0.0, 0.0, 0.3),
    Material.METAL: MaterialProps(0.35, 0.10, 0.20, 6.0, 0.0, 0.08, 2.0),
    # Facades mix plaster/brick (0.3-0.5) with dark windows (~0): effective ~0.16.
    Material.BUILDING: MaterialProps(0.16, 0.06, 0.35, 0.3),
    Material.CLOTHING: MaterialProps(0.25, 0.12, 0.20, 0.5),
    Material.SKIN: MaterialProps(0.45, 0.08, 0.10, 1.0),
    Material.POLE: MaterialProps(0.20, 0.06, 0.15, 2.0),
}


def props_array(field_name: str) -> np.ndarray:
    """One property for every material id as an array, so the cast looks it up vectorized."""
    out = np.empty(len(Material))
    for m in Material:
        out[int(m)] = getattr(MATERIALS[m], field_name)
    return out


def draw_object_reflectance(mat: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One normal-incidence reflectance per primitive/object of material ``mat`` (ints).

    Log-normal around the material's mean (reflectances are positive and right-skewed: most cars
    are dark, a few are white), clipped to [0.01, MAX_REFL]."""
    mat = np.asarray(mat, dtype=np.int64)
    if mat.size and (mat.min() < 0 or mat.max() >= len(Material)):
        raise ValueError(f"unknown material id in {np.unique(mat).tolist()}")
    mean = props_array("refl_mean")[mat]
    spread = props_array("refl_spread")[mat]
    sigma = np.sqrt(np.log1p((spread / np.maximum(mean, 1e-6)) ** 2))
    mu = np.log(np.maximum(mean, 1e-6)) - 0.5 * sigma ** 2
    return np.clip(np.exp(mu + sigma * rng.standard_normal(mat.shape)), 0.01, MAX_REFL)
