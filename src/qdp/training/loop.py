"""The one training loop of qdp: every model (QDP's encoder and decoders, the baselines) trains here.

AdamW, a cosine learning-rate schedule with linear warm-up (``diffusers.optimization``), EMA of the
weights, periodic validation and atomic checkpoints, metrics to JSONL (and TensorBoard / wandb),
resumption from the latest checkpoint, a seed that makes an uninterrupted run repeatable, and the
GPU when there is one. On several GPUs, launch the same command with ``accelerate launch`` /
``torchrun`` (one process per GPU) — not implemented here beyond single-device training.
"""

from __future__ import annotations

import json
import random
import time
from dataclasses import MISSING, asdict, dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from qdp.common.files import write_text_atomic
from qdp.models import EMA
from qdp.training.checkpoint import (CheckpointError, load_optim, load_state, load_tensors, read_meta,
                                     save_checkpoint)
from qdp.training.config import TrainConfig
from qdp.training.metrics import default_sinks


class TrainableModel(Protocol):
    """What the loop needs of a model: an ``nn.Module`` whose ``compute_loss(batch)`` returns
    ``(scalar loss, {metric: float})`` and whose ``export_meta()`` returns everything (config,
    normalisers, ...) needed to rebuild it; ``kind`` names it in checkpoints."""

    kind: str

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]: ...

    def export_meta(self) -> dict: ...


@dataclass
class TrainResult:
    run_dir: str
    steps: int
    wall_time_s: float
    samples_per_s: float
    final_train: dict
    final_val: dict
    resumed_from: int


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _batches(ds: Dataset, batch_size: int, seed: int, num_workers: int, epoch0: int = 0):
    """Endless batches, reshuffled every epoch with a generator seeded by ``(seed, epoch)``."""
    epoch = epoch0
    while True:
        g = torch.Generator().manual_seed(seed * 100_003 + epoch)
        dl = DataLoader(ds, batch_size=min(batch_size, len(ds)), shuffle=True, generator=g, drop_last=len(ds) > batch_size,
                        num_workers=num_workers, persistent_workers=False)
        for b in dl:
            yield epoch, b
        epoch += 1


def _to(batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def evaluate(model, ds: Dataset, batch_size: int, n_batches: int, device: torch.device, seed: int = 0) -> dict:
    """Mean metrics of ``compute_loss`` over the first ``n_batches`` of a fixed order (eval mode)."""
    was = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed)
    dl = DataLoader(ds, batch_size=min(batch_size, len(ds)), shuffle=True, generator=g)
    state = torch.get_rng_state()
    torch.manual_seed(seed)  # the diffusion loss draws noise: fix it so validation is comparable
    sums: dict[str, float] = {}
    n = 0
    for i, b in enumerate(dl):
        if i >= n_batches:
            break
        _, m = model.compute_loss(_to(b, device))
        for k, v in m.items():
            sums[k] = sums.get(k, 0.0) + v
        n += 1
    torch.set_rng_state(state)
    model.train(was)
    return {k: v / max(n, 1) for k, v in sums.items()}


_RUN_ONLY = ("steps", "val_every", "val_batches", "checkpoint_every", "log_every", "num_workers", "threads", "device")


def _comparable(run_config: dict | None) -> dict | None:
    """The part of a run's configuration that must match to resume it: everything but how long it
    runs and how it reports (so a finished run can be extended with more ``steps``)."""
    if not isinstance(run_config, dict):
        return None
    train = {k: v for k, v in run_config.get("train", {}).items() if k not in _RUN_ONLY}
    return {**run_config, "train": train}


def with_new_defaults(stored: dict | None, cfg) -> dict | None:
    """A stored model configuration completed with the defaults of fields added to ``cfg``'s
    dataclass since it was written, so a run folder of an older version resumes when the new
    fields are left at their defaults (and is refused when they are not)."""
    if not isinstance(stored, dict) or not is_dataclass(cfg):
        return stored
    out = dict(stored)
    for f in fields(cfg):
        if f.name not in out and f.default is not MISSING:
            out[f.name] = json.loads(json.dumps(f.default))
    return out


def train(model: TrainableModel, train_ds: Dataset, val_ds: Dataset | None, cfg: TrainConfig, run_dir: str | Path,
          *, resume: bool = True, progress: bool = True, extra_meta: dict[str, Any] | None = None,
          tensorboard: bool = True, wandb: bool = False) -> TrainResult:
    """Train ``model`` for ``cfg.steps`` optimiser steps; export the final (EMA) model to
    ``run_dir/model``. Checkpoints go to ``run_dir/checkpoints/step_XXXXXXX`` with
    ``run_dir/checkpoints/latest.txt`` naming the newest; metrics to ``run_dir/metrics.jsonl``.

    With ``resume`` (default) a run directory holding checkpoints of the same configuration
    continues from the latest; one of another configuration is refused.
    """
    from diffusers.optimization import get_scheduler

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if len(train_ds) == 0:
        raise ValueError("the training set is empty")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    device = pick_device(cfg.device)
    model = model.to(device)
    meta_model = model.export_meta()
    run_config = {"train": asdict(cfg), "model": meta_model.get("config")}
    ema = EMA(model, power=cfg.ema_power) if cfg.ema else None
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.95, 0.999))
    sched = get_scheduler("cosine", optimizer=opt, num_warmup_steps=cfg.warmup_steps, num_training_steps=cfg.steps)

    ck_dir = run_dir / "checkpoints"
    step, epoch0 = 0, 0
    latest = ck_dir / "latest.txt"
    if resume and latest.is_file():
        path = ck_dir / latest.read_text().strip()
        meta = read_meta(path, model.kind)
        stored = meta.get("run_config")
        if isinstance(stored, dict):
            stored = {**stored, "model": with_new_defaults(stored.get("model"), getattr(model, "cfg", None))}
        if _comparable(stored) != _comparable(json.loads(json.dumps(run_config))):
            raise CheckpointError(
                f"{run_dir} holds a run of another configuration; pass a new output folder or --no-resume")
        load_state(model, load_tensors(path, "model"), str(path))
        if ema is not None:
            load_state(ema.model, load_tensors(path, "ema"), str(path))
            ema.step = meta["ema_step"]
        opt.load_state_dict(load_optim(path, meta))
        sched.load_state_dict(meta["scheduler"])
        step, epoch0 = meta["step"], meta["epoch"] + 1
        torch.set_rng_state(torch.tensor(meta["torch_rng"], dtype=torch.uint8))
    resumed_from = step

    sinks = default_sinks(run_dir, run_config, model.kind, tensorboard=tensorboard, wandb=wandb)
    (run_dir / "config.json").write_text(json.dumps({"kind": model.kind, **run_config, **(extra_meta or {})}, indent=1))

    def checkpoint(epoch: int) -> None:
        name = f"step_{step:07d}"
        meta = {"kind": model.kind, "step": step, "epoch": epoch, "run_config": run_config,
                "scheduler": sched.state_dict(), "ema_step": ema.step if ema else 0,
                "torch_rng": torch.get_rng_state().tolist(), **meta_model, **(extra_meta or {})}
        save_checkpoint(ck_dir / name, meta, model.state_dict(), ema.model.state_dict() if ema else None,
                        opt.state_dict())
        write_text_atomic(latest, name)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=f"train {model.kind}", dynamic_ncols=True)
    t0, samples = time.perf_counter(), 0
    last_train: dict = {}
    last_val: dict = {}
    model.train()
    epoch = epoch0
    it = _batches(train_ds, cfg.batch_size, cfg.seed, cfg.num_workers, epoch0)
    acc: dict[str, float] = {}
    n_acc = 0
    while step < cfg.steps:
        epoch, batch = next(it)
        batch = _to(batch, device)
        loss, m = model.compute_loss(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss became {float(loss)} at step {step}; lower the learning rate")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if ema is not None:
            ema.update(model)
        step += 1
        samples += len(next(iter(batch.values())))
        for k, v in m.items():
            acc[k] = acc.get(k, 0.0) + v
        n_acc += 1
        if bar is not None:
            bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            last_train = {k: v / n_acc for k, v in acc.items()}
            rate = samples / max(time.perf_counter() - t0, 1e-9)
            for s in sinks:
                s.log(step, {**last_train, "lr": sched.get_last_lr()[0], "samples_per_s": rate})
            if bar is not None:
                bar.set_postfix(loss=f"{last_train.get('loss', float('nan')):.4f}", sps=f"{rate:.0f}")
            acc, n_acc = {}, 0
        if val_ds is not None and len(val_ds) and (step % cfg.val_every == 0 or step == cfg.steps):
            last_val = evaluate(ema.model if ema else model, val_ds, cfg.batch_size, cfg.val_batches, device, cfg.seed)
            for s in sinks:
                s.log(step, last_val, split="val")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            checkpoint(epoch)
    if bar is not None:
        bar.close()
    final = ema.model if ema else model
    export_model(final, run_dir / "model", {"step": step, **(extra_meta or {})})
    wall = time.perf_counter() - t0
    for s in sinks:
        s.close()
    res = TrainResult(str(run_dir), step, wall, samples / max(wall, 1e-9), last_train, last_val, resumed_from)
    (run_dir / "train_result.json").write_text(json.dumps(asdict(res), indent=1))
    return res


def export_model(model, path: str | Path, extra: dict | None = None) -> Path:
    """Save an inference model (weights + ``export_meta()``) for :func:`load_model`-style loaders."""
    meta = {"kind": model.kind, **model.export_meta(), **(extra or {})}
    return save_checkpoint(path, meta, model.state_dict())
