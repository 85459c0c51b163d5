"""Checkpoints: ``{"format": "v2x_ahd/1", "config", "state_dict", "metrics", "train_state",
"model_id", "envelopes"}``. Weights are fp32 dense tensors (no sparse-backend-specific layout), so a
checkpoint loads with or without spconv and on CPU or CUDA. The config travels with the
weights: ``load_checkpoint`` rebuilds the model from it alone.

``envelopes`` (optional; ``None`` in older checkpoints) are the per-channel value ranges of the
compressed map (what the wire carries) on training data, format ``v2x_ahd_envelope/1``:
``{"format", "channels", "min", "max", "q_lo", "q_hi", "quantiles", "samples"}`` (lists of C
floats; quantiles over a strided subsample of at most 200k values per channel and batch, the
lowest/highest over batches). The fusion side refuses maps far outside them
(:class:`v2x_ahd_ros.security.plausibility.FeatureEnvelope`). They do not change ``model_id``.
``python -m v2x_ahd_ros.model.checkpoint envelopes CKPT BAG...`` adds them to an existing file."""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Iterable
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
                    train_state: dict[str, Any] | None = None,
                    envelopes: dict[str, Any] | None = None) -> None:
    """Write atomically (tmp file + rename) so an interrupted run never leaves a torn file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = _state_dict(model)
    sd = {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}
    blob = {"format": FORMAT, "config": cfg.to_dict(), "state_dict": sd,
            "metrics": dict(metrics or {}), "train_state": train_state,
            "model_id": model_fingerprint(model), "envelopes": envelopes}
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
    """Model in eval mode, its Config, and {'metrics', 'model_id', 'train_state', 'envelopes'}.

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
            model_fingerprint(model), "train_state": blob.get("train_state"),
            "envelopes": blob.get("envelopes")}
    return model, cfg, info


def warm_start(model: nn.Module, paths: Iterable[str | Path]) -> dict[str, Any]:
    """Copy into ``model`` every weight whose name and shape a source checkpoint has (the first
    source in ``paths`` that has it wins); the rest keeps its initialization.

    Returns ``{"loaded": {module: n tensors}, "kept": {module: n}, "sources": {path: n taken}}``
    with ``module`` the first two name parts (e.g. ``student.backbone``), so that a log says
    exactly what started trained. A source with no weight of this model's names and shapes at
    all is an error (a checkpoint of another architecture), as is one that is not a checkpoint;
    a source whose weights earlier sources already gave takes 0."""
    inner = model.module if hasattr(model, "module") else model
    own = inner.state_dict()
    todo = set(own)                 # names no source has given yet
    taken: dict[str, torch.Tensor] = {}
    sources: dict[str, int] = {}
    for path in paths:
        sd = read_checkpoint(path)["state_dict"]
        fits = {k for k, v in own.items() if k in sd and tuple(sd[k].shape) == tuple(v.shape)}
        if not fits:
            raise ValueError(f"train.init_from {path}: no weight of this model's names and "
                             f"shapes in it (another architecture?)")
        got = fits & todo
        sources[str(path)] = len(got)
        taken.update({k: sd[k].to(own[k].dtype) for k in got})
        todo -= got
    inner.load_state_dict({**own, **taken})

    def by_module(keys: Iterable[str]) -> dict[str, int]:
        return dict(Counter(".".join(k.split(".")[:2]) for k in keys))

    return {"loaded": by_module(taken), "kept": by_module(todo), "sources": sources}


def strip_checkpoint(src: str | Path, dst: str | Path, keep_teacher: bool = True) -> int:
    """Copy a training checkpoint without optimizer state (and optionally without the teacher);
    returns the size in bytes. Used to make the committed checkpoint."""
    model, cfg, info = load_checkpoint(src)
    if not keep_teacher and model.has_teacher:
        test_model = V2XAHD(cfg, with_teacher=False)
        test_model.load_state_dict({k: v for k, v in model.state_dict().items()
                                    if not k.startswith("teacher")})
        model = test_model
    save_checkpoint(dst, model, cfg, metrics=info["metrics"], train_state=None,
                    envelopes=info["envelopes"])
    return Path(dst).stat().st_size


ENVELOPE_FORMAT = "v2x_ahd_envelope/1"
_QUANTILE_VALUES = 200_000


def feature_envelopes(model: V2XAHD, batches: Iterable[Any],
                      quantiles: tuple[float, float] = (0.001, 0.999)) -> dict[str, Any] | None:
    """Per-channel ranges of ``model.encode`` (the compressed map) over ``batches`` (CoopBatch;
    ``None`` items skipped). Runs in eval mode without gradients and restores the mode.
    None when no batch had points."""
    was_training = model.training
    model.eval()
    lo = hi = qlo = qhi = None
    n = 0
    q = torch.tensor(quantiles, dtype=torch.float32)
    dev = model.anchors.device
    try:
        with torch.no_grad():
            for b in batches:
                if b is None or len(b.points) == 0:
                    continue
                x = model.encode(b.points.to(dev), int(b.record_len.sum())).float().cpu()
                x = x.transpose(0, 1).reshape(x.shape[1], -1)          # (C, agents*H*W)
                step = max(1, x.shape[1] // _QUANTILE_VALUES)
                bq = torch.quantile(x[:, ::step], q, dim=1)            # (2, C)
                bmin, bmax = x.min(dim=1).values, x.max(dim=1).values
                if lo is None:
                    lo, hi, qlo, qhi = bmin, bmax, bq[0], bq[1]
                else:
                    lo, hi = torch.minimum(lo, bmin), torch.maximum(hi, bmax)
                    qlo, qhi = torch.minimum(qlo, bq[0]), torch.maximum(qhi, bq[1])
                n += int(b.record_len.numel())
    finally:
        model.train(was_training)
    if lo is None:
        return None
    return {"format": ENVELOPE_FORMAT, "channels": int(lo.numel()), "min": lo.tolist(),
            "max": hi.tolist(), "q_lo": qlo.tolist(), "q_hi": qhi.tolist(),
            "quantiles": list(quantiles), "samples": n}


def add_envelopes(path: str | Path, bag_paths: Iterable[str | Path], max_samples: int = 32
                  ) -> dict[str, Any]:
    """Compute envelopes on up to ``max_samples`` samples of ``bag_paths`` (evenly spaced) and
    rewrite the checkpoint with them (atomically; weights and model_id unchanged)."""
    from v2x_ahd_ros.data.dataset import CoopDataset, collate

    path = Path(path)
    bags = [str(p) for p in bag_paths]      # a list: the error below names them
    blob = read_checkpoint(path)
    model, cfg, _ = load_checkpoint(path)
    ds = CoopDataset(bags, cfg.grid, comm_range=cfg.data.comm_range,
                     max_agents=cfg.data.max_agents, egos=cfg.data.ego_agents)
    idx = sorted({int(i) for i in torch.linspace(0, len(ds) - 1, min(max_samples, len(ds)))})
    env = feature_envelopes(model, (collate([ds[i]]) for i in idx))
    if env is None:
        raise ValueError(f"no usable sample in {bags}")
    blob["envelopes"] = env
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return env


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m v2x_ahd_ros.model.checkpoint")
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("envelopes", help="add feature value envelopes to a checkpoint")
    e.add_argument("checkpoint")
    e.add_argument("bags", nargs="+", help="training bags (rosbag2 directories)")
    e.add_argument("--max-samples", type=int, default=32)
    args = ap.parse_args(argv)
    env = add_envelopes(args.checkpoint, args.bags, args.max_samples)
    print(f"{args.checkpoint}: envelopes of {env['channels']} channels from {env['samples']} "
          f"samples, min {min(env['min']):.3f} max {max(env['max']):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
