"""Checkpoints: ``{"format": "v2x_ahd/1", "config", "state_dict", "metrics", "train_state",
"model_id"}``. Weights are fp32 dense tensors (no sparse-backend-specific layout), so a
checkpoint loads with or without spconv and on CPU or CUDA. The config travels with the
weights: ``load_checkpoint`` rebuilds the model from it alone."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..config import Config, ConfigError, config_from_dict
from .detector import V2XAHD

FORMAT = "v2x_ahd/1"


def _state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    inner = model.module if hasattr(model, "module") else model    # unwrap DDP
    return {k: v.detach().to("cpu").clone() if v.is_floating_point() else v.detach().to("cpu")
            for k, v in inner.state_dict().items()}


def model_fingerprint(model: nn.Module) -> str:
    """12-hex-digit SHA-256 of the weights (names, shapes, dtypes, bytes), sorted by name."""
    h = hashlib.sha256()
    for name, t in sorted(_state_dict(model).items()):
        t = t.contiguous().reshape(-1)
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:12]


def save_checkpoint(path: str | Path, model: nn.Module, cfg: Config,
                    metrics: dict[str, Any] | None = None,
                    train_state: dict[str, Any] | None = None) -> None:
    """Write atomically (tmp file + rename) so an interrupted run never leaves a torn file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = _state_dict(model)
    sd = {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}
    blob = {"format": FORMAT, "config": cfg.to_dict(), "state_dict": sd,
            "metrics": dict(metrics or {}), "train_state": train_state,
            "model_id": model_fingerprint(model)}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    blob = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        fmt = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (format={fmt!r})")
    return blob


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu"
                    ) -> tuple[V2XAHD, Config, dict[str, Any]]:
    """Model in eval mode, its Config, and {'metrics', 'model_id', 'train_state'}.

    A checkpoint without teacher weights gives a test-time model (``detect_early`` refuses).
    """
    blob = read_checkpoint(path, map_location)
    try:
        cfg = config_from_dict(blob["config"])
    except ConfigError as exc:
        raise ConfigError(f"{path}: stored config is invalid: {exc}") from None
    sd = blob["state_dict"]
    with_teacher = any(k.startswith("teacher.") for k in sd)
    model = V2XAHD(cfg, with_teacher=with_teacher)
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise ValueError(f"{path}: weights do not fit the stored config: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}")
    model.to(map_location).eval()
    info = {"metrics": blob.get("metrics", {}), "model_id": blob.get("model_id") or
            model_fingerprint(model), "train_state": blob.get("train_state")}
    return model, cfg, info


def strip_checkpoint(src: str | Path, dst: str | Path, keep_teacher: bool = True) -> int:
    """Copy a training checkpoint without optimizer state (and optionally without the teacher);
    returns the size in bytes. Used to make the committed checkpoint."""
    model, cfg, info = load_checkpoint(src)
    if not keep_teacher and model.has_teacher:
        test_model = V2XAHD(cfg, with_teacher=False)
        test_model.load_state_dict({k: v for k, v in model.state_dict().items()
                                    if not k.startswith("teacher")})
        model = test_model
    save_checkpoint(dst, model, cfg, metrics=info["metrics"], train_state=None)
    return Path(dst).stat().st_size
