"""Optional robustness effects: localization noise on recorded poses, communication latency.

Both are off by default. Localization noise perturbs only the *recorded* pose (x, y, yaw), never
the points, as a real GNSS/odometry error would. Latency makes the non-ego agents' sweeps stale:
the sweep recorded at frame f was captured ``latency_frames`` frames earlier (its points and pose
belong to the capture time) while it is stamped with frame f, the time the ego receives it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NoiseConfig", "perturb_pose"]


@dataclass(frozen=True)
class NoiseConfig:
    loc_xy_std: float = 0.0          # m, per axis
    loc_yaw_std_deg: float = 0.0
    latency_frames: int = 0          # whole 100 ms frames, applied to every agent but the first

    def __post_init__(self) -> None:
        if self.loc_xy_std < 0 or self.loc_yaw_std_deg < 0 or self.latency_frames < 0:
            raise ValueError("noise: standard deviations and latency must be >= 0")

    @property
    def enabled(self) -> bool:
        return self.loc_xy_std > 0 or self.loc_yaw_std_deg > 0 or self.latency_frames > 0


def perturb_pose(T: np.ndarray, cfg: NoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """A copy of ``T`` (4x4) with Gaussian x/y offsets and a yaw error about the sensor's z axis."""
    out = np.array(T, dtype=np.float64, copy=True)
    if cfg.loc_xy_std == 0 and cfg.loc_yaw_std_deg == 0:
        return out
    dx, dy = rng.normal(0.0, cfg.loc_xy_std, 2) if cfg.loc_xy_std > 0 else (0.0, 0.0)
    dyaw = np.deg2rad(rng.normal(0.0, cfg.loc_yaw_std_deg)) if cfg.loc_yaw_std_deg > 0 else 0.0
    c, s = np.cos(dyaw), np.sin(dyaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out[:3, :3] = rz @ out[:3, :3]
    out[0, 3] += dx
    out[1, 3] += dy
    return out
