"""Feature distillation (paper eq. 16-17), done per BEV location over channels.

    L_KD = T^2 * mean_{locations} KL( softmax_c(F_t / T) || softmax_c(F_s / T) )

with true log-probabilities on both sides (``log_target=True``), the KL summed over channels at
each location, the T^2 factor that keeps gradient magnitudes comparable across temperatures
(Hinton et al.), and the mean over locations, optionally restricted to a region mask. Unlike the
authors' code there is no softmax over the whole flattened map, no abs(), no swapped arguments.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def kd_loss(student: Tensor, teacher: Tensor, temperature: float,
            region: Tensor | None = None, detach_teacher: bool = True) -> Tensor:
    """student, teacher: (B, C, H, W); region: optional (B, H, W) or (B, 1, H, W) bool mask."""
    if student.shape != teacher.shape:
        raise ValueError(
            f"kd_loss: student {tuple(student.shape)} vs teacher {tuple(teacher.shape)}")
    if detach_teacher:
        teacher = teacher.detach()
    log_s = F.log_softmax(student.float() / temperature, dim=1)
    log_t = F.log_softmax(teacher.float() / temperature, dim=1)
    # F.kl_div(input=log q, target=log p) = p * (log p - log q): KL(p_teacher || q_student).
    per_loc = F.kl_div(log_s, log_t, reduction="none", log_target=True).sum(dim=1)   # (B, H, W)
    if region is not None:
        mask = region.reshape(per_loc.shape).to(per_loc.dtype)
        loss = (per_loc * mask).sum() / mask.sum().clamp(min=1.0)
    else:
        loss = per_loc.mean()
    return loss * temperature ** 2


def region_mask(kind: str, occupancy: Tensor | None,
                positive_cells: Tensor | None) -> Tensor | None:
    """The (B, H, W) mask of ``LossConfig.kd_region``: None for 'all'."""
    if kind == "all":
        return None
    src = occupancy if kind == "occupied" else positive_cells
    if src is None:
        raise ValueError(f"kd_region {kind!r} needs its mask")
    return src.reshape(src.shape[0], src.shape[-2], src.shape[-1]) > 0


