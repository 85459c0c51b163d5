"""Detections for training-view samples under a cooperation strategy (offline path).

The strategy objects (``v2x_ahd_ros.strategy``: intermediate, early, late, none) own what each
strategy computes; this module only runs them without gradients, batch by batch or sample by
sample. Boxes are in the height-normalized ego frame, like the samples' GT.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import torch

from ..strategy import available_strategies, get_strategy
from .detector import V2XAHD
from .head import Detections

MODES = tuple(available_strategies())


@torch.inference_mode()
def detect_batch(model: V2XAHD, batch: Any, mode: str = "intermediate") -> list[Detections]:
    """Detections per sample of a collated CoopBatch (unknown ``mode``: ValueError)."""
    return get_strategy(mode).detect_batch(model, batch)


def predict_samples(model: V2XAHD, samples: Iterable[Any], mode: str = "intermediate",
                    device: str | torch.device = "cpu") -> Iterator[tuple[Any, Detections]]:
    """(sample, Detections) for each CoopSample, one sample at a time (streaming)."""
    from ..data.dataset import collate

    strategy = get_strategy(mode)
    model.to(device).eval()
    for sample in samples:
        yield sample, detect_batch(model, collate([sample]), strategy)[0]
