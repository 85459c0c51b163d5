"""The training loop: joint teacher/student training with distillation, validation AP, checkpoints.

One code path for CPU, one GPU and several GPUs: under ``torchrun`` (WORLD_SIZE set) the process
group is initialized from the environment, the sampler becomes a DistributedSampler and the model
is wrapped in DDP; only rank 0 writes logs, checkpoints and validates. Mixed precision (fp16
autocast + GradScaler) is used on CUDA only. Nothing is dropped silently: unreadable samples,
empty batches and steps with a non-finite loss are counted, logged and stored in the metrics.

An epoch cut short (``max_iters``, time budget) is not counted as done: the checkpoint records
how far into the epoch's sample order the run got (``train_state["epoch_samples_done"]``) and a
resumed run trains on the rest of that epoch, so no sample of it is skipped and the learning-rate
schedule only advances on complete epochs.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import os
import random
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler, Sampler, Subset

from ..config import Config
from ..data.latency import LatencySim
from ..model.checkpoint import (
    feature_envelopes,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
    warm_start,
)
from ..model.detector import V2XAHD
from ..model.inference import detect_batch
from .augment import Augmenter

log = logging.getLogger("v2x_ahd_ros.train")


@dataclass
class SkipCounter:
    """What the loop did not train on, with reasons."""

    unreadable_samples: int = 0     # dataset items that came back None
    empty_batches: int = 0          # batches with no readable sample at all
    nonfinite_steps: int = 0        # steps whose loss was NaN/inf (no update made)
    samples_seen: int = 0

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


class CountingCollate:
    """Wrap ``collate`` so dropped (None) items are counted, and an all-None batch gives None."""

    def __init__(self, counter: SkipCounter) -> None:
        self.counter = counter

    def __call__(self, items: Sequence[Any]) -> Any:
        from ..data.dataset import collate

        good = [s for s in items if s is not None]
        missing = len(items) - len(good)
        if not good:
            return ("skip", missing)
        return ("ok", missing, collate(good))


class EpochSampler(Sampler[int]):
    """Random order that is a function of (seed, epoch) alone, started ``start`` positions in.

    The same permutation as ``RandomSampler`` with a generator seeded ``seed * 1000 + epoch``
    (the order used before resuming mid-epoch was supported). ``start`` > 0 continues an
    interrupted epoch without loading the samples it already trained on.
    """

    def __init__(self, n: int, seed: int) -> None:
        self.n, self.seed, self.epoch, self.start = n, seed, 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def __len__(self) -> int:
        return max(0, self.n - self.start)

    def __iter__(self) -> Iterator[int]:
        g = torch.Generator().manual_seed(self.seed * 1000 + self.epoch)
        return iter(torch.randperm(self.n, generator=g)[self.start:].tolist())


class ResumableDistributedSampler(DistributedSampler):
    """DistributedSampler whose epoch can start ``start`` positions into this rank's order."""

    start = 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        super().set_epoch(epoch)
        self.start = start

    def __len__(self) -> int:
        return max(0, self.num_samples - self.start)

    def __iter__(self) -> Iterator[Any]:
        return itertools.islice(super().__iter__(), self.start, None)


@dataclass
class TrainResult:
    out_dir: Path
    epochs_done: int
    iterations: int
    wall_time_s: float
    metrics: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------- helpers
def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda: CUDA is not available in this torch build/machine")
        return torch.device("cuda", local_rank)
    if name != "cpu":
        raise ValueError(f"device must be auto, cpu or cuda, got {name!r}")
    return torch.device("cpu")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def dist_info() -> tuple[int, int, int]:
    """(rank, world size, local rank) from the torchrun environment; (0, 1, 0) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    return int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0"))


def unwrap(model: torch.nn.Module) -> V2XAHD:
    return model.module if hasattr(model, "module") else model  # type: ignore[return-value]


def make_dataset(cfg: Config, paths: Sequence[str | Path], transform: Any = None,
                 latency: Any = None) -> Any:
    """Dataset of ``cfg.data``'s egos; with an augmenting ``transform``, GT labelled over the
    region the augmentation can rotate into the grid (``augment.label_radius``); with a
    ``latency`` (data/latency.py LatencySim) the other agents' data from earlier frames."""
    from ..data.dataset import CoopDataset
    from .augment import label_radius

    bags = expand_bags(paths)
    if not bags:
        raise FileNotFoundError(f"no rosbag2 directory (with metadata.yaml) under {list(paths)}")
    radius = label_radius(cfg.grid, cfg.train) if transform is not None else 0.0
    return CoopDataset(bags, cfg.grid, comm_range=cfg.data.comm_range,
                       max_agents=cfg.data.max_agents, egos=cfg.data.ego_agents,
                       transform=transform, label_radius=radius,
                       keep_ego_box=cfg.data.keep_ego_box, latency=latency)


def expand_bags(paths: Sequence[str | Path]) -> list[str]:
    """Bag directories: each path is a bag (has metadata.yaml) or a folder of bags (recursive)."""
    out: list[str] = []
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"data path does not exist: {p}")
        if (p / "metadata.yaml").is_file():
            out.append(str(p))
        else:
            out += sorted(str(m.parent) for m in p.rglob("metadata.yaml"))
    return out


def evenly_spaced(n: int, k: int) -> list[int]:
    if k <= 0 or k >= n:
        return list(range(n))
    return sorted({int(round(i * (n - 1) / (k - 1))) for i in range(k)}) if k > 1 else [0]


@torch.no_grad()
def validate(model: V2XAHD, dataset: Any, batch_size: int = 1, mode: str = "intermediate",
             progress: bool = False,
             eval_range: Sequence[float] | None = None,
             protocol: str = "opencood") -> dict[str, Any]:
    """AP of ``mode`` detections on ``dataset`` with the evaluator (both sort modes).

    Frames go through ``eval.evaluator.protocol_frame`` (GT de-duplicated by id and kept with
    all 8 corners inside the protocol's range, or ``eval_range``; predictions with a BEV corner
    outside it dropped), so the validation AP is the number ``v2x-ahd-eval`` reports with the
    same protocol ("opencood": the peers' range, the old validation; "v2": every vehicle class,
    pedestrians/cyclists don't care, per-class recall).
    """
    from ..eval.evaluator import evaluate, protocol_frame

    was_training = model.training
    model.eval()
    counter = SkipCounter()
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False,
                        collate_fn=CountingCollate(counter))
    frames = []
    it = loader
    if progress:
        from tqdm import tqdm

        it = tqdm(loader, desc=f"val ({mode})", leave=False, mininterval=5, file=sys.stderr)
    for item in it:
        if item[0] == "skip":
            counter.unreadable_samples += item[1]
            continue
        _, missing, batch = item
        counter.unreadable_samples += missing
        dets = detect_batch(model, batch, mode)
        for b, d in enumerate(dets):
            frames.append(protocol_frame(
                d.boxes.cpu().double().numpy(), d.scores.cpu().numpy(),
                batch.gt_boxes[b].cpu().numpy(), protocol=protocol,
                gt_classes=batch.gt_classes[b] if batch.gt_classes else None,
                gt_ids=batch.gt_ids[b].cpu().numpy(),
                dontcare_boxes=batch.dontcare_boxes[b].numpy() if batch.dontcare_boxes else None,
                ego_box=batch.ego_boxes[b].numpy() if batch.ego_boxes else None,
                eval_range=eval_range,
                name=f"{batch.scenario[b]}:{batch.ego[b]}@{batch.stamp_ns[b]}"))
    report = evaluate(frames, protocol=protocol)
    model.train(was_training)
    out = report.to_dict(curves=False)
    out["mode"] = mode
    out["skipped"] = counter.as_dict()
    return out


def _ignore_interrupts(_worker_id: int) -> None:
    """Loader workers ignore Ctrl-C and SIGTERM (sent to the whole process group or service):
    the main process stops the run cleanly and ends its workers itself."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


# ---------------------------------------------------------------------------- trainer
class Trainer:
    def __init__(self, cfg: Config, train_paths: Sequence[str | Path],
                 val_paths: Sequence[str | Path] | None, out_dir: str | Path, *,
                 epochs: int | None = None, max_iters: int | None = None,
                 device: str = "auto", resume: str | Path | None = None,
                 progress: bool = True, val_mode: str = "intermediate",
                 time_budget_s: float | None = None) -> None:
        self.rank, self.world, self.local_rank = dist_info()
        if self.world > 1 and not dist.is_initialized():
            backend = "nccl" if device != "cpu" and torch.cuda.is_available() else "gloo"
            dist.init_process_group(backend)
        self.cfg = cfg if epochs is None else dataclasses.replace(
            cfg, train=dataclasses.replace(cfg.train, epochs=epochs))
        self.epochs = self.cfg.train.epochs
        self.max_iters = max_iters
        self.time_budget_s = time_budget_s
        self.stop_requested = False        # request_stop(): SIGINT / SIGTERM of the CLI
        self._t0 = time.perf_counter()
        self.device = resolve_device(device, self.local_rank)
        self.out = Path(out_dir)
        self.is_main = self.rank == 0
        self.progress = progress and self.is_main
        self.val_mode = val_mode
        tc = self.cfg.train
        seed_everything(tc.seed + self.rank)

        self.augmenter = Augmenter(tc, self.cfg.grid, seed=tc.seed)
        self.latency = LatencySim(tc.latency_ms, seed=tc.seed)     # validation: none
        self.train_set = make_dataset(self.cfg, train_paths, transform=self.augmenter,
                                      latency=self.latency)
        self.val_set = None
        if val_paths:
            self.val_set = make_dataset(self.cfg, val_paths)   # GT as evaluated: no label disk
            if tc.val_max_samples:
                self.val_set = Subset(self.val_set, evenly_spaced(len(self.val_set),
                                                                  tc.val_max_samples))
        self.skips = SkipCounter()
        if self.world > 1:
            self.sampler: EpochSampler | ResumableDistributedSampler = ResumableDistributedSampler(
                self.train_set, num_replicas=self.world, rank=self.rank, shuffle=True,
                seed=tc.seed)
            self.epoch_len = self.sampler.num_samples      # positions per epoch on this rank
        else:
            self.sampler = EpochSampler(len(self.train_set), tc.seed)
            self.epoch_len = len(self.train_set)
        # Not persistent: a worker holds a copy of the dataset and its Augmenter, made when the
        # worker starts, so persistent workers would keep drawing epoch 0's augmentation forever.
        self.loader = DataLoader(self.train_set, batch_size=tc.batch_size, sampler=self.sampler,
                                 num_workers=tc.num_workers, collate_fn=CountingCollate(self.skips),
                                 worker_init_fn=_ignore_interrupts,
                                 drop_last=False)

        model = V2XAHD(self.cfg).to(self.device)
        self.warm_start: dict[str, Any] | None = None
        if tc.init_from and not resume:       # a resumed run has its own weights
            self.warm_start = warm_start(model, tc.init_from)
            log.info("warm start from %s: loaded %s; initialized %s", list(tc.init_from),
                     self.warm_start["loaded"], self.warm_start["kept"] or "nothing")
        if tc.teacher_mode == "frozen":
            self._load_teacher(model, tc.teacher_checkpoint)
        self.model: torch.nn.Module = model
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DDP(model, device_ids=ids)
        params = [p for p in model.parameters() if p.requires_grad]
        self.optim = torch.optim.Adam(params, lr=tc.lr, weight_decay=tc.weight_decay)
        self.sched = torch.optim.lr_scheduler.StepLR(self.optim, step_size=tc.lr_step_epochs,
                                                     gamma=tc.lr_gamma)
        self.use_amp = tc.amp and self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.epoch = 0                 # complete epochs
        self.epoch_samples_done = 0    # positions of the current epoch's order already trained
        self.iteration = 0
        self.best_ap = -1.0
        self.history: list[dict[str, Any]] = []
        self.wall_before = 0.0
        if resume:
            self._resume(resume)
        self.writer = None
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.out / "tb"))
            if self.warm_start is not None:    # what started trained, kept across resumes
                (self.out / "warm_start.json").write_text(json.dumps(
                    {"init_from": list(tc.init_from), **self.warm_start}, indent=1))

    # -- teacher / resume ---------------------------------------------------------------
    def _load_teacher(self, model: V2XAHD, path: str) -> None:
        src, _, _ = load_checkpoint(path)
        if not src.has_teacher:
            raise ValueError(f"train.teacher_checkpoint {path}: checkpoint has no teacher weights")
        model.teacher.load_state_dict(src.teacher.state_dict())
        model.teacher_head.load_state_dict(src.teacher_head.state_dict())
        model.freeze_teacher()
        log.info("teacher loaded from %s and frozen", path)

    def _resume(self, path: str | Path) -> None:
        blob = read_checkpoint(path, map_location=self.device)
        state = blob.get("train_state")
        if not state:
            raise ValueError(
                f"--resume {path}: checkpoint has no train_state (a stripped checkpoint?)")
        stored = any(k.startswith("teacher.") for k in blob["state_dict"])
        if stored != unwrap(self.model).has_teacher:
            raise ValueError(
                f"--resume {path}: the checkpoint {'has' if stored else 'has no'} teacher "
                f"weights but train.teacher_mode is {self.cfg.train.teacher_mode!r}; resume "
                f"with the teacher_mode it was trained with")
        unwrap(self.model).load_state_dict(blob["state_dict"])
        self.optim.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        # The schedule follows the *current* config (a resumed run may change lr_step_epochs
        # or lr_gamma); the learning rate is recomputed for the epoch reached.
        tc = self.cfg.train
        self.sched.step_size, self.sched.gamma = tc.lr_step_epochs, tc.lr_gamma
        self.sched.base_lrs = [tc.lr for _ in self.optim.param_groups]
        for g in self.optim.param_groups:
            g["lr"] = tc.lr * tc.lr_gamma ** (int(state["epoch"]) // tc.lr_step_epochs)
        self.sched._last_lr = [g["lr"] for g in self.optim.param_groups]
        if state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self.epoch = int(state["epoch"])
        # Absent in checkpoints written before partial epochs were tracked: start a new epoch.
        self.epoch_samples_done = int(state.get("epoch_samples_done", 0))
        if not 0 <= self.epoch_samples_done < self.epoch_len:
            raise ValueError(
                f"--resume {path}: train_state epoch_samples_done={self.epoch_samples_done} "
                f"does not fit an epoch of {self.epoch_len} samples (different data?)")
        self.iteration = int(state["iteration"])
        self.best_ap = float(state.get("best_ap", -1.0))
        self.wall_before = float(state.get("wall_time_s", 0.0))
        self.history = list(blob.get("metrics", {}).get("history", []))
        for k, v in state.get("skips", {}).items():
            setattr(self.skips, k, int(v))
        torch.set_rng_state(state["torch_rng"].cpu())
        log.info("resumed from %s at epoch %d, iteration %d", path, self.epoch, self.iteration)

    def _train_state(self, wall: float) -> dict[str, Any]:
        return {"optimizer": self.optim.state_dict(), "scheduler": self.sched.state_dict(),
                "scaler": self.scaler.state_dict() if self.use_amp else None,
                "epoch": self.epoch, "epoch_samples_done": self.epoch_samples_done,
                "iteration": self.iteration, "best_ap": self.best_ap,
                "wall_time_s": wall, "skips": self.skips.as_dict(),
                "torch_rng": torch.get_rng_state()}

    # -- loop ---------------------------------------------------------------------------
    def _step(self, batch: Any) -> dict[str, float] | None:
        tc = self.cfg.train
        ctx = (torch.autocast("cuda", dtype=torch.float16) if self.use_amp else nullcontext())
        with ctx:
            out = self.model(batch.to(self.device))
        total = out.total
        if not torch.isfinite(total.detach()):
            self.skips.nonfinite_steps += 1
            where = ", ".join(f"{s}@{t}" for s, t in zip(batch.scenario, batch.stamp_ns,
                                                        strict=True))
            log.warning("iteration %d: non-finite loss %s (%s) - step skipped", self.iteration,
                        float(total), where)
            self.optim.zero_grad(set_to_none=True)
            return None
        self.optim.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        if tc.grad_clip > 0:
            self.scaler.unscale_(self.optim)
            torch.nn.utils.clip_grad_norm_(
                [p for p in self.model.parameters() if p.requires_grad], tc.grad_clip)
        self.scaler.step(self.optim)
        self.scaler.update()
        vals = {k: float(v.detach()) for k, v in out.losses.items()}
        vals["total"] = float(total.detach())
        vals["num_pos"] = float(out.num_pos)
        return vals

    def _log_scalars(self, vals: dict[str, float], sec_per_iter: float) -> None:
        if self.writer is None:
            return
        for k, v in vals.items():
            self.writer.add_scalar(f"train/{k}", v, self.iteration)
        self.writer.add_scalar("train/lr", self.optim.param_groups[0]["lr"], self.iteration)
        self.writer.add_scalar("train/sec_per_iter", sec_per_iter, self.iteration)

    def _checkpoint(self, name: str, metrics: dict[str, Any], wall: float) -> Path:
        path = self.out / name
        save_checkpoint(path, unwrap(self.model), self.cfg, metrics=metrics,
                        train_state=self._train_state(wall), envelopes=self._envelopes())
        return path

    def _envelopes(self, n_samples: int = 16) -> dict[str, Any] | None:
        """Value ranges of the wire map on evenly spaced training samples (receivers refuse maps
        far outside them); once per iteration, so best.pt and last.pt share them."""
        if getattr(self, "_env", (None, None))[0] != self.iteration:
            from ..data.dataset import collate

            idx = evenly_spaced(len(self.train_set), n_samples)
            samples = (self.train_set[i] for i in idx)
            env = feature_envelopes(unwrap(self.model),
                                    (collate([s]) for s in samples if s is not None))
            self._env = (self.iteration, env)
        return self._env[1]

    def request_stop(self) -> None:
        """End the run after the current iteration: last.pt is written (no validation), so
        ``--resume`` continues where it stopped. Safe to call from a signal handler."""
        self.stop_requested = True

    def _done(self) -> bool:
        if self.stop_requested:
            return True
        if self.max_iters is not None and self.iteration >= self.max_iters:
            return True
        # A time budget ends the run early (then the last validation + checkpoint still happen).
        return (self.time_budget_s is not None
                and time.perf_counter() - self._t0 >= self.time_budget_s)

    def begin_epoch(self) -> None:
        """Set the sample order and augmentation of ``self.epoch``, resuming part-way if needed.

        The order is a function of (seed, epoch), so a resumed run continues with the order the
        uninterrupted run would have had.
        """
        self.sampler.set_epoch(self.epoch, self.epoch_samples_done)
        self.augmenter.set_epoch(self.epoch)
        self.latency.set_epoch(self.epoch)

    def run(self) -> TrainResult:
        from tqdm import tqdm

        start = self._t0 = time.perf_counter()
        bs = self.cfg.train.batch_size
        n_batches = math.ceil(self.epoch_len / bs)
        planned = ((self.epochs - self.epoch) * n_batches
                   - math.ceil(self.epoch_samples_done / bs))
        if self.max_iters is not None:
            planned = min(planned, max(0, self.max_iters - self.iteration))
        if self.is_main:
            log.info("training %s: %d samples, %d batches/epoch, epochs %d..%d, device %s, "
                     "world %d, amp %s -> %s", self.cfg.name, len(self.train_set), n_batches,
                     self.epoch + 1, self.epochs, self.device, self.world, self.use_amp, self.out)
        bar = tqdm(total=planned, disable=not self.progress, dynamic_ncols=True, file=sys.stderr,
                   mininterval=1.0 if sys.stderr.isatty() else 30.0, desc="train")
        metrics: dict[str, Any] = {}
        self.model.train()
        while self.epoch < self.epochs and not self._done():
            self.begin_epoch()
            sums: dict[str, float] = {}
            steps = 0
            t_last = time.perf_counter()
            for item in self.loader:
                if item[0] == "skip":
                    self.skips.unreadable_samples += item[1]
                    self.skips.empty_batches += 1
                    self.epoch_samples_done += item[1]
                    continue
                _, missing, batch = item
                self.skips.unreadable_samples += missing
                self.skips.samples_seen += batch.batch_size
                self.epoch_samples_done += missing + batch.batch_size
                vals = self._step(batch)
                self.iteration += 1
                now = time.perf_counter()
                spi, t_last = now - t_last, now
                if vals is not None:
                    steps += 1
                    for k, v in vals.items():
                        sums[k] = sums.get(k, 0.0) + v
                    if self.iteration % self.cfg.train.log_every == 0:
                        self._log_scalars(vals, spi)
                    bar.set_postfix(ep=self.epoch + 1, loss=f"{vals['total']:.3f}",
                                    det=f"{vals['det']:.3f}", kd=f"{vals['kd']:.4f}",
                                    lr=f"{self.optim.param_groups[0]['lr']:.0e}", refresh=False)
                bar.update(1)
                if self._done():
                    break
            complete = self.epoch_samples_done >= self.epoch_len
            if complete:
                self.epoch += 1
                self.epoch_samples_done = 0
                self.sched.step()
            wall = self.wall_before + time.perf_counter() - start
            # "epoch" is 1-based: the epoch these steps belong to, finished or not.
            epoch_stats = {"epoch": self.epoch if complete else self.epoch + 1,
                           "complete": complete, "iteration": self.iteration,
                           "wall_time_s": round(wall, 1),
                           "train": {k: v / max(steps, 1) for k, v in sums.items()}}
            last = self.epoch >= self.epochs or self._done()
            # A stop request saves at once: validating could outlast a shutdown's grace period.
            if self.is_main and self.val_set is not None and not self.stop_requested and (
                    last or (complete and self.epoch % self.cfg.train.val_every == 0)):
                val = validate(unwrap(self.model), self.val_set, mode=self.val_mode,
                               progress=self.progress, protocol=self.cfg.train.val_protocol)
                epoch_stats["val"] = val
                ap5 = val["ap"]["per_frame"]["0.5"]
                if self.writer is not None:
                    for mode in ("per_frame", "global_sort"):
                        for t, ap in val["ap"][mode].items():
                            self.writer.add_scalar(f"val_{mode}/ap@{t}", ap, self.iteration)
                if ap5 > self.best_ap:
                    self.best_ap = ap5
                    metrics = self._metrics(epoch_stats, wall)
                    self._checkpoint("best.pt", metrics, wall)
            self.history.append(epoch_stats)
            if self.is_main:
                metrics = self._metrics(epoch_stats, wall)
                self._checkpoint("last.pt", metrics, wall)
                log.info("epoch %d/%d %s: iteration %d, %.0f s, loss %.4f%s; skipped %s",
                         epoch_stats["epoch"], self.epochs,
                         "done" if complete else
                         f"stopped after {self.epoch_samples_done}/{self.epoch_len} samples",
                         self.iteration, wall,
                         epoch_stats["train"].get("total", math.nan),
                         self._val_text(epoch_stats), self.skips.as_dict())
            if self.world > 1:
                dist.barrier()
        bar.close()
        wall = self.wall_before + time.perf_counter() - start
        if self.writer is not None:
            self.writer.close()
        return TrainResult(self.out, self.epoch, self.iteration, wall, metrics)

    @staticmethod
    def _val_text(stats: dict[str, Any]) -> str:
        if "val" not in stats:
            return ""
        ap = stats["val"]["ap"]
        pf, gs = ap["per_frame"], ap["global_sort"]
        return (f", val AP@0.5/0.7 per_frame {pf['0.5']:.4f}/{pf['0.7']:.4f}, "
                f"global_sort {gs['0.5']:.4f}/{gs['0.7']:.4f}")

    def _metrics(self, epoch_stats: dict[str, Any], wall: float) -> dict[str, Any]:
        return {"epoch": self.epoch, "iteration": self.iteration, "wall_time_s": round(wall, 1),
                "world_size": self.world, "device": str(self.device),
                "last_epoch": epoch_stats, "best_val_ap50_per_frame": self.best_ap,
                "skipped": self.skips.as_dict(),
                "history": self.history + ([epoch_stats] if epoch_stats not in self.history
                                           else [])}
