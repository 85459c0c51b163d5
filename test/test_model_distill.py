"""Distillation loss: channel-wise KL per location with T^2, and frozen-teacher gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from v2x_ahd_ros.model.distill import kd_loss, region_mask


def test_zero_for_equal_positive_otherwise():
    torch.manual_seed(0)
    f = torch.randn(2, 16, 5, 7)
    assert kd_loss(f, f.clone(), 10.0).item() == pytest.approx(0.0, abs=1e-7)
    assert kd_loss(f, torch.randn(2, 16, 5, 7), 10.0).item() > 0
    # Shift-invariance per location (softmax over channels): adding a constant changes nothing.
    assert kd_loss(f, f + 3.0, 10.0).item() == pytest.approx(0.0, abs=1e-6)


def test_matches_the_formula():
    torch.manual_seed(1)
    s, t, T = torch.randn(1, 4, 3, 2), torch.randn(1, 4, 3, 2), 4.0
    p = F.softmax(t / T, dim=1)
    q = F.softmax(s / T, dim=1)
    per_loc = (p * (p.log() - q.log())).sum(dim=1)                    # KL(p_teacher || q_student)
    assert kd_loss(s, t, T).item() == pytest.approx((per_loc.mean() * T * T).item(), rel=1e-5)
    mask = torch.zeros(1, 3, 2, dtype=torch.bool)
    mask[0, 1, 1] = True
    ref = (per_loc[0, 1, 1] * T * T).item()
    assert kd_loss(s, t, T, mask).item() == pytest.approx(ref, rel=1e-5)


def test_direction_is_teacher_to_student_and_detached():
    s = torch.randn(1, 8, 2, 2, requires_grad=True)
    t = torch.randn(1, 8, 2, 2, requires_grad=True)
    kd_loss(s, t, 10.0).backward()
    assert s.grad is not None and float(s.grad.abs().sum()) > 0
    assert t.grad is None                                             # teacher is the target
    t2 = t.detach().clone().requires_grad_(True)
    kd_loss(s.detach(), t2, 10.0, detach_teacher=False).backward()
    assert t2.grad is not None
    # KL is asymmetric: swapping the roles gives a different number.
    a, b = torch.randn(1, 8, 2, 2), torch.randn(1, 8, 2, 2) * 3
    assert kd_loss(a, b, 2.0).item() != pytest.approx(kd_loss(b, a, 2.0).item(), rel=1e-3)


def test_region_masks():
    occ = torch.zeros(2, 1, 3, 3)
    occ[0, 0, 1, 1] = 1
    assert region_mask("all", occ, None) is None
    assert region_mask("occupied", occ, None).sum().item() == 1
    with pytest.raises(ValueError):
        region_mask("foreground", occ, None)
