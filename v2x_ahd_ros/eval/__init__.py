"""Evaluation with the field's protocol (OpenCOOD); imports without torch.

Rotated IoU, NMS and detection post-processing are model steps and live in ``model/`` (``iou``,
``nms``, ``postprocess``); eval imports them from there, model never imports eval. The module
name ``v2x_ahd_ros.eval.iou`` stays valid: it *is* ``v2x_ahd_ros.model.iou`` (registered below
before anything here imports ``.iou``), so older imports and branches keep working.
"""

import sys as _sys

from ..model import iou as _iou

_sys.modules.setdefault(__name__ + ".iou", _iou)
iou = _iou

from ..model.iou import box_corners_3d, box_corners_bev, paired_iou, pairwise_iou  # noqa: E402
from ..model.nms import nms_rotated, nms_rotated_torch  # noqa: E402
from ..model.postprocess import postprocess, postprocess_indices  # noqa: E402
from .evaluator import (  # noqa: E402
    DEFAULT_THRESHOLDS,
    PEERS_GT_RANGE,
    EvalReport,
    FrameResult,
    ThresholdResult,
    boxes_in_range_mask,
    evaluate,
    select_gt,
)

__all__ = [
    "DEFAULT_THRESHOLDS", "PEERS_GT_RANGE", "EvalReport", "FrameResult", "ThresholdResult",
    "boxes_in_range_mask", "evaluate", "select_gt", "box_corners_3d", "box_corners_bev",
    "paired_iou", "pairwise_iou", "nms_rotated", "nms_rotated_torch", "postprocess",
    "postprocess_indices",
]
