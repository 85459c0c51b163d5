"""Named scenario sets: the committed sample bags and the train/val/test benchmark recipe.

Splits never share a seed: train uses seeds 1000-1999, val 2000-2999, test 3000-3999. The road
layout geometry (arm angles, lane count and width, buildings, trees) is drawn from the seed, so
no layout instance is shared across splits either; every split cycles through all three layout
types (cross, tjunction, straight) so that each is represented in each split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v2x_ahd_ros.sim.lidar import PRESETS
from v2x_ahd_ros.sim.scenario import ScenarioConfig

__all__ = ["SAMPLES", "SPLITS", "SplitRecipe", "split_configs"]

LAYOUT_CYCLE = ("cross", "tjunction", "straight")


@dataclass(frozen=True)
class SplitRecipe:
    seed0: int
    n_scenarios: int
    n_frames: int


SPLITS: dict[str, SplitRecipe] = {
    "train": SplitRecipe(seed0=1000, n_scenarios=10, n_frames=80),
    "val": SplitRecipe(seed0=2000, n_scenarios=3, n_frames=80),
    "test": SplitRecipe(seed0=3000, n_scenarios=3, n_frames=80),
}


def _config(split: str, i: int, n_frames: int, **over: object) -> tuple[str, ScenarioConfig]:
    rec = SPLITS[split]
    seed = rec.seed0 + i
    layout = LAYOUT_CYCLE[i % len(LAYOUT_CYCLE)]
    r = np.random.default_rng([seed, 7])          # agent counts: a stream apart from the world's
    n_cavs = int(r.integers(2, 5))
    n_rsus = int(r.integers(0, 3)) if layout != "straight" else int(r.integers(0, 2))
    kw: dict[str, object] = dict(seed=seed, layout=layout, n_frames=n_frames, n_cavs=n_cavs,
                                 n_rsus=n_rsus)
    kw.update(over)
    return f"{split}_{i:03d}_{layout}", ScenarioConfig(**kw)  # type: ignore[arg-type]


def split_configs(split: str, *, n_scenarios: int | None = None,
                  n_frames: int | None = None) -> list[tuple[str, ScenarioConfig]]:
    """(name, config) of every scenario of a benchmark split."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}, all")
    rec = SPLITS[split]
    n = rec.n_scenarios if n_scenarios is None else n_scenarios
    if n > 1000:
        raise ValueError(f"split {split}: at most 1000 scenarios (its seed range), got {n}")
    return [_config(split, i, rec.n_frames if n_frames is None else n_frames) for i in range(n)]


def _sample(name: str, split: str, i: int, n_frames: int, n_cavs: int, n_rsus: int,
            ) -> tuple[str, ScenarioConfig]:
    _, cfg = _config(split, i, n_frames, n_cavs=n_cavs, n_rsus=n_rsus,
                     vehicle_sensor=PRESETS["vehicle32_lite"], rsu_sensor=PRESETS["rsu64_lite"])
    return name, cfg


# The committed sample set (bags/, <= 30 MB): lighter sensors and fewer frames than the
# benchmark. sample_test_000 is the demo scenario: a test-split seed and layout, never trained on.
SAMPLES: list[tuple[str, ScenarioConfig]] = [
    _sample("sample_test_000", "test", 0, 25, 2, 1),
    _sample("sample_train_000", "train", 1, 15, 3, 0),
]
