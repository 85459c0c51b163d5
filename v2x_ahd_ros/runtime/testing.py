"""Random-init checkpoints for node tests and latency benchmarks (real models, untrained).

``tiny_config()`` is a reduced grid and narrow encoder so a node test runs in seconds on two CPU
cores. ``make_random_checkpoint`` saves a freshly initialised V2XAHD; with ``lively=True`` the
heads' classification layers are re-drawn with a wider spread (the focal-loss prior would keep
every untrained score at 0.01, below any threshold), so an untrained model still produces a
varied set of boxes for the live-versus-offline comparison to bite on.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch

__all__ = ["make_random_checkpoint", "tiny_config"]


def tiny_config(**overrides: Any) -> Any:
    from v2x_ahd_ros.config import config_from_dict

    enc = {"stage_channels": [16, 16, 32, 32], "stage_layers": [1, 1, 1, 1],
           "dense_channels": 32, "dense_layers": 1, "neck_channels": 64, "neck_stride": 4}
    values = {
        "name": "tiny",
        "grid": {"x_range": [-25.6, 25.6], "y_range": [-12.8, 12.8], "voxel": [0.4, 0.4]},
        "pillars": {"max_pillars": 4000, "pfn_channels": 16},
        "student": dict(enc), "teacher": dict(enc),
        "compression": {"ratio": 16},
        "fusion": {"dim": 32, "heads": 2},
    }
    values.update(overrides)
    return config_from_dict(values)


def make_random_checkpoint(path: str | Path, cfg: Any = None, *, seed: int = 0,
                           lively: bool = True, with_teacher: bool = True) -> Path:
    """Save a random-init V2XAHD of ``cfg`` (default :func:`tiny_config`) at ``path``."""
    from v2x_ahd_ros.model import checkpoint as ck
    from v2x_ahd_ros.model.detector import V2XAHD

    cfg = cfg if cfg is not None else tiny_config()
    torch.manual_seed(seed)
    model = V2XAHD(cfg, with_teacher=with_teacher).eval()
    if lively:
        gen = torch.Generator().manual_seed(seed + 1)
        heads = [model.head] + ([model.teacher_head] if with_teacher else [])
        with torch.no_grad():
            for h in heads:
                h.cls.weight.copy_(torch.randn(h.cls.weight.shape, generator=gen) * 0.3)
                h.cls.bias.fill_(-0.5)
                h.reg.weight.copy_(torch.randn(h.reg.weight.shape, generator=gen) * 0.02)
    path = Path(path)
    try:
        ck.save_checkpoint(path, model, cfg)
    except RuntimeError:
        # model_fingerprint cannot view 0-d integer buffers (BatchNorm's num_batches_tracked) as
        # bytes in the current checkpoint.py; write the same v2x_ahd/1 blob with a fingerprint
        # of our own until that is fixed there.
        sd = {k: (v.detach().float() if v.is_floating_point() else v.detach()).clone()
              for k, v in model.state_dict().items()}
        h = hashlib.sha256()
        for k, v in sorted(sd.items()):
            h.update(k.encode())
            h.update(v.contiguous().reshape(-1).numpy().tobytes())
        torch.save({"format": ck.FORMAT, "config": cfg.to_dict(), "state_dict": sd,
                    "metrics": {}, "train_state": None, "model_id": h.hexdigest()[:12]}, path)
    return path


def toy_frame(stamp_ns: int = 1_000_000_000, *, seed: int = 0, n_ground: int = 1500,
              n_per_box: int = 150, view_radius: float = 30.0,
              agents: tuple[tuple[str, int, float, tuple[float, float, float]], ...] = (
                  ("cav_0", 0, 1.8, (0.0, 0.0, 0.0)),
                  ("cav_1", 0, 1.8, (11.0, 3.0, 0.3)),
                  ("rsu_0", 1, 4.0, (-9.0, -6.0, -0.6)),
              )) -> tuple[Any, list[Any]]:
    """A hand-built cooperative frame (flat ground + a few parked cars, no occlusion).

    ``agents``: (name, type, sensor height, (x, y, yaw) in map). Returns a bag ``SceneFrame`` and
    the ``AgentInfo`` list, so the offline path (``data.view.build_sample``) and the nodes see the
    very same clouds and poses. Deterministic for a given ``seed``.
    """
    import numpy as np

    from v2x_ahd_ros.bag.layout import AgentInfo
    from v2x_ahd_ros.bag.reader import SceneFrame
    from v2x_ahd_ros.geometry import inv_se3, se2_to_matrix

    rng = np.random.default_rng(seed)
    boxes = np.array([[6.0, -3.0, 0.78, 4.2, 1.8, 1.56, 0.1],
                      [15.0, 7.0, 0.78, 4.5, 1.9, 1.6, 1.4],
                      [-4.0, 4.0, 0.78, 3.9, 1.7, 1.5, -0.4],
                      [-14.0, -9.0, 0.8, 4.8, 2.0, 1.7, 0.9],
                      [22.0, -2.0, 0.78, 4.0, 1.8, 1.5, 3.0]])
    # Points on each box's faces: uniform in the box, then pushed to the nearest face.
    u = rng.uniform(-0.5, 0.5, size=(len(boxes), n_per_box, 3))
    face = rng.integers(0, 3, size=(len(boxes), n_per_box))
    np.put_along_axis(u, face[..., None], np.sign(np.take_along_axis(u, face[..., None], 2)) * 0.5,
                      axis=2)
    local = u * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    obj = np.stack([c * local[..., 0] - s * local[..., 1] + boxes[:, None, 0],
                    s * local[..., 0] + c * local[..., 1] + boxes[:, None, 1],
                    local[..., 2] + boxes[:, None, 2]], -1).reshape(-1, 3)
    infos, clouds, poses = [], {}, {}
    for name, atype, h, (x, y, yaw) in agents:
        info = AgentInfo(name=name, agent_type=atype, sensor_height=h)
        T = se2_to_matrix(x, y, yaw, h)
        r = view_radius * np.sqrt(rng.uniform(0, 1, n_ground))
        a = rng.uniform(-np.pi, np.pi, n_ground)
        ground = np.column_stack([x + r * np.cos(a), y + r * np.sin(a), np.zeros(n_ground)])
        pts_map = np.concatenate([ground, obj[np.linalg.norm(obj[:, :2] - [x, y], axis=1)
                                              < view_radius]])
        Ti = inv_se3(T)
        xyz = pts_map @ Ti[:3, :3].T + Ti[:3, 3]
        inten = rng.uniform(0, 1, (len(xyz), 1))
        clouds[name] = np.concatenate([xyz, inten], 1).astype(np.float32)
        poses[name] = T
        infos.append(info)
    frame = SceneFrame(stamp_ns=int(stamp_ns), clouds=clouds, poses=poses, gt_boxes=boxes,
                       gt_ids=np.arange(len(boxes), dtype=np.int64),
                       gt_classes=["car"] * len(boxes))
    return frame, infos
