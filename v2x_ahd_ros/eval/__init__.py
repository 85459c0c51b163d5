"""Post-processing and evaluation with the field's protocol (OpenCOOD); imports without torch."""

from .evaluator import (
    DEFAULT_THRESHOLDS,
    PEERS_GT_RANGE,
    PROTOCOLS,
    V2_GT_RANGE,
    EvalProtocol,
    EvalReport,
    FrameResult,
    ThresholdResult,
    boxes_in_range_mask,
    evaluate,
    protocol_frame,
    select_gt,
)
from .iou import box_corners_3d, box_corners_bev, paired_iou, pairwise_iou
from .nms import nms_rotated, nms_rotated_torch
from .postprocess import postprocess, postprocess_indices

__all__ = [
    "DEFAULT_THRESHOLDS", "PEERS_GT_RANGE", "PROTOCOLS", "V2_GT_RANGE", "EvalProtocol",
    "EvalReport", "FrameResult", "ThresholdResult", "boxes_in_range_mask", "evaluate",
    "protocol_frame", "select_gt", "box_corners_3d", "box_corners_bev",
    "paired_iou", "pairwise_iou", "nms_rotated", "nms_rotated_torch", "postprocess",
    "postprocess_indices",
]
