"""Plausibility of what an agent shares, beyond decoding (no ROS, no torch).

* Poses: a quaternion whose norm is more than ``quat_tol`` (1e-3) away from 1 is refused, not
  normalized (tf2 refuses such quaternions too; normalizing (1e-9, 0, 0, 1e-9) gives a 90-degree
  roll); a position farther than ``max_position_m`` from the map origin is refused.
* Feature values: per-channel value envelopes recorded at training time
  (:func:`v2x_ahd_ros.model.checkpoint.feature_envelopes`, stored in the checkpoint). A map is
  refused when any value is beyond ``hard_factor`` times the channel's largest magnitude, or when
  more than ``max_outside_frac`` of its values leave the envelope widened by ``margin`` of its
  span; a NaN or Inf value is refused like one beyond ``hard_factor``. A checkpoint without
  envelopes gives no envelope check (the caller logs that once).
* Intensities: NaN/Inf intensities of a cloud are counted by :func:`nonfinite_intensities`.

Every refusal raises :class:`PlausibilityError` with a ``reason`` drop-counter key.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["FeatureEnvelope", "PlausibilityError", "check_pose", "nonfinite_intensities"]

QUAT_TOL = 1e-3
MAX_POSITION_M = 1e7       # covers UTM eastings/northings; anything farther is not on Earth


class PlausibilityError(ValueError):
    """An input that decodes but cannot be true; ``reason`` is a short drop-counter key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _xyz(v: Any, keys: str) -> np.ndarray:
    if isinstance(v, dict):
        return np.array([float(v[k]) for k in keys])
    if isinstance(v, (list, tuple, np.ndarray)):
        return np.asarray(v, dtype=np.float64).reshape(-1)[: len(keys)]
    return np.array([float(getattr(v, k)) for k in keys])


def check_pose(pose: Any, *, quat_tol: float = QUAT_TOL, max_position_m: float = MAX_POSITION_M,
               what: str = "pose") -> None:
    """A geometry_msgs Pose-like (object or dict; PoseStamped unwrapped; Transform) as carried.

    Raises PlausibilityError ``bad_quaternion`` or ``position_bound``.
    """
    if hasattr(pose, "translation") and not hasattr(pose, "position"):     # Transform
        pose = {"position": pose.translation, "orientation": pose.rotation}
    elif hasattr(pose, "pose") and not hasattr(pose, "position"):
        pose = pose.pose
    elif isinstance(pose, dict) and "pose" in pose and "position" not in pose:
        pose = pose["pose"]
    p = _xyz(pose["position"] if isinstance(pose, dict) else pose.position, "xyz")
    q = _xyz(pose["orientation"] if isinstance(pose, dict) else pose.orientation, "xyzw")
    n = float(np.linalg.norm(q))
    # "not <=" also refuses NaN
    if not abs(n - 1.0) <= quat_tol:
        qs = ", ".join(f"{v:.3g}" for v in q)
        raise PlausibilityError("bad_quaternion", f"{what}: quaternion ({qs}) has norm {n:.6g}, "
                                                  f"not 1 within {quat_tol:g}")
    d = float(np.linalg.norm(p))
    if not d <= max_position_m:
        raise PlausibilityError("position_bound", f"{what}: position {d:.4g} m from the map "
                                                  f"origin is beyond {max_position_m:g} m")


def nonfinite_intensities(points: np.ndarray) -> int:
    """Number of points of an (N, >=4) array whose intensity (column 3) is NaN or Inf."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 4 or len(pts) == 0:
        return 0
    return int((~np.isfinite(pts[:, 3])).sum())


@dataclass(frozen=True)
class FeatureEnvelope:
    """Per-channel [lo, hi] of the compressed map seen in training, and how strictly to apply it."""

    lo: np.ndarray                  # (C,)
    hi: np.ndarray                  # (C,)
    margin: float = 0.5             # widen by this fraction of (hi - lo) on both sides
    max_outside_frac: float = 1e-3  # tolerated fraction of values outside the widened envelope
    hard_factor: float = 4.0        # any |value| beyond this x max(|lo|, |hi|): refused

    @classmethod
    def from_dict(cls, d: dict[str, Any], **kw: Any) -> FeatureEnvelope:
        """The checkpoint's ``envelopes`` entry (format v2x_ahd_envelope/1)."""
        if not isinstance(d, dict) or d.get("format") != "v2x_ahd_envelope/1":
            raise ValueError(f"not a v2x_ahd_envelope/1 entry: {str(d)[:80]}")
        lo = np.asarray(d["min"], np.float32)
        hi = np.asarray(d["max"], np.float32)
        if lo.shape != hi.shape or lo.ndim != 1 or not (np.isfinite(lo).all()
                                                          and np.isfinite(hi).all()):
            raise ValueError("envelope min/max must be finite (C,) lists of one length")
        return cls(lo, hi, **kw)

    def check(self, tensor: np.ndarray, what: str = "feature") -> None:
        """Raise PlausibilityError ``envelope`` when ``tensor`` (C, H, W) leaves the envelope."""
        x = np.asarray(tensor, np.float32)
        c = x.shape[0] if x.ndim == 3 else -1
        if c != len(self.lo):
            raise PlausibilityError("envelope", f"{what}: {c} channels, the envelope has "
                                                f"{len(self.lo)}")
        x = x.reshape(c, -1)
        span = (self.hi - self.lo)[:, None]
        wlo, whi = self.lo[:, None] - self.margin * span, self.hi[:, None] + self.margin * span
        mag = np.maximum(np.abs(self.lo), np.abs(self.hi))[:, None]
        # tiny floor: a channel that was constant 0 in training must not refuse every float16 ulp
        # NaN compares False with every bound: count non-finite values as beyond the hard limit
        hard = ~np.isfinite(x) | (np.abs(x) > self.hard_factor * np.maximum(mag, 1e-3))
        outside = (x < wlo) | (x > whi)
        n_hard, n_out = int(hard.sum()), int(outside.sum())
        if n_hard or n_out > self.max_outside_frac * x.size:
            worst = int(np.argmax(np.abs(x).max(axis=1)))
            raise PlausibilityError(
                "envelope", f"{what}: {n_out} of {x.size} values outside the training envelope "
                            f"({n_hard} beyond {self.hard_factor:g}x its magnitude); channel "
                            f"{worst} reaches {float(np.abs(x[worst]).max()):.4g}, trained range "
                            f"[{self.lo[worst]:.4g}, {self.hi[worst]:.4g}]")
