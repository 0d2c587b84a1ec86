"""The one training loop of qdp: every model (QDP's encoder and decoders, the baselines) trains here.

AdamW, a cosine learning-rate schedule with linear warm-up (``diffusers.optimization``), EMA of the
weights, periodic validation and atomic checkpoints, metrics to JSONL (and TensorBoard / wandb),
resumption from the latest checkpoint, a seed that makes an uninterrupted run repeatable, and the
GPU when there is one.

Several processes (GPUs, nodes) — the same loop through Hugging Face ``accelerate`` (the optional
extra ``accelerate``). Launch the unchanged command once per device::

    accelerate launch --multi_gpu --num_processes 4 -m qdp.cli.main train decoder --store S --preset paper
    torchrun --nproc_per_node 4 -m qdp.cli.main train decoder --store S --preset paper    # the same
    accelerate launch --num_machines 2 --machine_rank R --main_process_ip H --main_process_port P \
        --multi_gpu --num_processes 16 -m qdp.cli.main train ...                            # two nodes

``TrainConfig.distributed`` ``auto`` (default) takes the accelerate path when the launcher's
``WORLD_SIZE`` is above 1 or ``mixed_precision`` is not ``no``; ``accelerate`` takes it always (one
process too); ``none`` never (and refuses to run under a multi-process launcher, where every
process would train the same model into the same folder). Without accelerate the loop is the
single-device loop it always was. On the accelerate path the model (behind a small adapter whose
``forward`` is ``compute_loss``), the optimiser, each epoch's data loader and the scheduler go
through ``Accelerator.prepare`` (DistributedDataParallel; gloo on CPUs, NCCL on GPUs), gradients
through ``accelerator.backward``; the training metrics are averaged over the processes before they
are logged; the main process alone writes ``config.json``, metrics, checkpoints, the exported
model and ``train_result.json`` (on several nodes the run folder must be on a file system they
all share: the processes check that they resumed from the same step). Checkpoints hold the
unwrapped model's weights, its EMA (kept on the unwrapped model, identical in every process) and
the plain optimiser / scheduler states: the same files as a single-process run, loaded by the same
loaders, and a run resumes from them on any number of processes (or with the plain loop). Each process starts from the same weights
(the caller seeds before building the model; DDP also broadcasts rank 0's); the data order is one
permutation per epoch (seeded by ``(seed, epoch)`` as on one process) cut into per-process batches
by accelerate, so the processes see disjoint samples; the other random streams (diffusion noise,
augmentation) are seeded ``seed + rank``. Rank 0 draws what a single process draws, so with a model
without randomness two processes of batch B give the result of one of batch 2B (to rounding).

Effective batch = ``batch_size`` (per process) x processes x ``grad_accum`` (micro-batches per
optimiser step; every process, one or many). The learning rate is NOT scaled with it: ``lr`` is
used as given. When the effective batch grows k-fold, either keep ``lr`` (AdamW with the presets'
warm-up is fairly insensitive; the safe default) or scale it linearly (``--lr k*lr``, with a longer
warm-up) if the loss curve lags; to keep a preset's behaviour on k GPUs, divide ``--batch-size`` by
k. ``steps`` counts optimiser steps whatever the number of processes (so the schedule is too), and
``samples_per_s`` counts the samples of all processes.

Mixed precision (``mixed_precision``, accelerate path only): ``bf16`` autocast is safe on GPUs
that support it (Ampere and later: ``torch.cuda.is_bf16_supported()``): the weights, the optimiser
and the EMA stay fp32, only the forward pass runs in bf16, and it needs no loss scaling. ``fp16``
needs a gradient scaler, which accelerate provides (a step whose gradients overflow is skipped,
the schedule with it; the scaler's state is not checkpointed and restarts on resume); prefer bf16
where available. On CPUs use ``no`` (bf16 autocast runs there but is slow on most CPUs; fp16 is
refused). Validation always runs in fp32.
"""

from __future__ import annotations

import json
import os
import random
import time
from contextlib import nullcontext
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


def _batches(ds: Dataset, batch_size: int, seed: int, num_workers: int, epoch0: int = 0, wrap=None):
    """Endless batches, reshuffled every epoch with a generator seeded by ``(seed, epoch)``;
    ``wrap`` (accelerate's ``prepare_data_loader``) gives each process its share of an epoch."""
    epoch = epoch0
    while True:
        g = torch.Generator().manual_seed(seed * 100_003 + epoch)
        dl = DataLoader(ds, batch_size=min(batch_size, len(ds)), shuffle=True, generator=g, drop_last=len(ds) > batch_size,
                        num_workers=num_workers, persistent_workers=False)
        for b in (wrap(dl) if wrap is not None else dl):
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


_RUN_ONLY = ("steps", "val_every", "val_batches", "checkpoint_every", "log_every", "num_workers", "threads", "device",
             "grad_accum", "distributed", "mixed_precision")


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


_LAUNCHER_VARS = ("WORLD_SIZE", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE")


def launched_processes() -> int:
    """How many processes the launcher (``accelerate launch``, ``torchrun``, MPI) started; 1 without one."""
    for k in _LAUNCHER_VARS:
        v = os.environ.get(k, "")
        if v.isdigit() and int(v) > 0:
            return int(v)
    return 1


def process_rank() -> int:
    """This process's global rank under a launcher (``RANK``; MPI's variables); 0 without one."""
    for k in ("RANK", "PMI_RANK", "OMPI_COMM_WORLD_RANK", "MV2_COMM_WORLD_RANK"):
        v = os.environ.get(k, "")
        if v.isdigit():
            return int(v)
    return 0


def use_accelerate(cfg: TrainConfig) -> bool:
    """Whether :func:`train` takes the accelerate path (see the module's docstring)."""
    if cfg.distributed == "accelerate":
        return True
    n = launched_processes()
    if cfg.distributed == "none":
        if n > 1:
            raise ValueError(f"distributed 'none' under a launcher of {n} processes would train {n} copies of the "
                             f"same run into one folder; use distributed 'auto' or 'accelerate', or one process")
        return False
    return n > 1 or cfg.mixed_precision != "no"


class _Plain:
    """The single-device loop's back end: no wrapping, every process is the main one."""

    num_processes, process_index, is_main = 1, 0, True

    def __init__(self, cfg: TrainConfig):
        self.device = pick_device(cfg.device)

    def prepare(self, module, opt, sched):
        return None, opt, sched  # the loop calls the model's compute_loss itself

    def loader(self, dl: DataLoader):
        return dl

    def backward(self, loss: torch.Tensor) -> None:
        loss.backward()

    def no_sync(self, module):
        return nullcontext()

    def step_was_skipped(self) -> bool:
        return False

    def mean(self, values: list[float]) -> list[float]:
        return values

    def wait(self) -> None:
        pass

    def check_same(self, step: int, run_dir: Path) -> None:
        pass

    def main_first(self):
        return nullcontext()


class _Accelerate:
    """The accelerate back end (DDP over the launcher's processes, optional autocast)."""

    def __init__(self, cfg: TrainConfig):
        try:
            from accelerate import Accelerator
        except ImportError as e:
            raise RuntimeError("multi-process / mixed-precision training needs Hugging Face accelerate: "
                               "pip install 'qdp[accelerate]' (or distributed 'none' on one device)") from e
        if cfg.device.startswith("cuda:"):
            raise ValueError(f"device {cfg.device!r}: under accelerate each process takes its launcher's GPU; pick "
                             f"GPUs with CUDA_VISIBLE_DEVICES or accelerate launch --gpu_ids, and device 'auto'")
        gpu = torch.cuda.is_available() or (hasattr(torch.backends, "mps") and torch.backends.mps.is_available())
        cpu = cfg.device == "cpu" or not gpu  # without cpu=True a CPU-only torchrun would not form a process group
        if cpu and cfg.mixed_precision == "fp16":
            raise ValueError("fp16 mixed precision needs a GPU; use mixed_precision 'no' on CPUs")
        self.acc = Accelerator(cpu=cpu, mixed_precision=cfg.mixed_precision, step_scheduler_with_optimizer=False)
        a = self.acc
        self.device, self.num_processes, self.process_index = a.device, a.num_processes, a.process_index
        self.is_main = a.is_main_process

    def prepare(self, module, opt, sched):
        return self.acc.prepare(module, opt, sched)

    def loader(self, dl: DataLoader):
        return self.acc.prepare_data_loader(dl)

    def backward(self, loss: torch.Tensor) -> None:
        self.acc.backward(loss)

    def no_sync(self, module):
        return self.acc.no_sync(module)

    def step_was_skipped(self) -> bool:
        return bool(self.acc.optimizer_step_was_skipped)

    def mean(self, values: list[float]) -> list[float]:
        if self.num_processes == 1 or not values:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        return [float(v) for v in self.acc.reduce(t, reduction="mean").cpu()]

    def wait(self) -> None:
        self.acc.wait_for_everyone()

    def check_same(self, step: int, run_dir: Path) -> None:
        """Every process resumed from the same step (a run folder not shared by all nodes would not)."""
        if self.num_processes == 1:
            return
        steps = self.acc.gather(torch.tensor([step], device=self.device)).tolist()
        if len(set(steps)) > 1:
            raise CheckpointError(f"the processes found different checkpoints in {run_dir} (steps {steps}); on several "
                                  f"nodes the run folder must be on a file system they all share")

    def main_first(self):
        return self.acc.main_process_first()


class _LossModule(torch.nn.Module):
    """``forward(batch) = model.compute_loss(batch)``, so DDP and autocast see the loss's forward pass."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch):
        return self.model.compute_loss(batch)


def train(model: TrainableModel, train_ds: Dataset, val_ds: Dataset | None, cfg: TrainConfig, run_dir: str | Path,
          *, resume: bool = True, progress: bool = True, extra_meta: dict[str, Any] | None = None,
          tensorboard: bool = True, wandb: bool = False) -> TrainResult:
    """Train ``model`` for ``cfg.steps`` optimiser steps; export the final (EMA) model to
    ``run_dir/model``. Checkpoints go to ``run_dir/checkpoints/step_XXXXXXX`` with
    ``run_dir/checkpoints/latest.txt`` naming the newest; metrics to ``run_dir/metrics.jsonl``.

    With ``resume`` (default) a run directory holding checkpoints of the same configuration
    continues from the latest; one of another configuration is refused. Under a multi-process
    launcher every process calls this (see the module's docstring); the files are written once.
    """
    from diffusers.optimization import get_scheduler

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if len(train_ds) == 0:
        raise ValueError("the training set is empty")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    dist = _Accelerate(cfg) if use_accelerate(cfg) else _Plain(cfg)
    device = dist.device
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
    with dist.main_first():  # the main process alone finishes a replacement a kill interrupted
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
    net, opt_p, sched_p = dist.prepare(_LossModule(model), opt, sched)  # net: None on the plain path
    rank, world = dist.process_index, dist.num_processes
    dist.check_same(step, run_dir)
    if rank:  # the other processes' noise and augmentation: their own streams (rank 0's is a single run's)
        seed_everything(cfg.seed + rank + (step * 1_000_003 if step else 0))

    sinks = default_sinks(run_dir, run_config, model.kind, tensorboard=tensorboard, wandb=wandb) if dist.is_main else []
    if dist.is_main:
        (run_dir / "config.json").write_text(
            json.dumps({"kind": model.kind, **run_config, **(extra_meta or {})}, indent=1))
    about_run = {"processes": world, "mixed_precision": cfg.mixed_precision} if net is not None else {}

    def checkpoint(epoch: int) -> None:
        if not dist.is_main:
            return
        name = f"step_{step:07d}"
        meta = {"kind": model.kind, "step": step, "epoch": epoch, "run_config": run_config,
                "scheduler": sched.state_dict(), "ema_step": ema.step if ema else 0,
                "torch_rng": torch.get_rng_state().tolist(), **about_run, **meta_model, **(extra_meta or {})}
        save_checkpoint(ck_dir / name, meta, model.state_dict(), ema.model.state_dict() if ema else None,
                        opt.state_dict())
        write_text_atomic(latest, name)

    bar = None
    if progress and dist.is_main:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=f"train {model.kind}", dynamic_ncols=True)
    t0, samples = time.perf_counter(), 0
    last_train: dict = {}
    last_val: dict = {}
    model.train()
    epoch = epoch0
    it = _batches(train_ds, cfg.batch_size, cfg.seed, cfg.num_workers, epoch0, dist.loader)
    acc: dict[str, float] = {}
    n_acc = 0
    accum = cfg.grad_accum
    while step < cfg.steps:
        for micro in range(accum):
            epoch, batch = next(it)
            batch = _to(batch, device)
            with dist.no_sync(net) if micro < accum - 1 else nullcontext():
                loss, m = model.compute_loss(batch) if net is None else net(batch)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"loss became {float(loss)} at step {step}; lower the learning rate")
                if micro == 0:
                    opt_p.zero_grad(set_to_none=True)
                dist.backward(loss / accum if accum > 1 else loss)
            samples += len(next(iter(batch.values())))
            for k, v in m.items():
                acc[k] = acc.get(k, 0.0) + v
            n_acc += 1
        opt_p.step()
        if not dist.step_was_skipped():
            sched_p.step()
        if ema is not None:
            ema.update(model)
        step += 1
        if bar is not None:
            bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            keys = list(acc)  # the same order in every process: compute_loss names its metrics in one order
            last_train = dict(zip(keys, dist.mean([acc[k] / n_acc for k in keys])))
            rate = samples * world / max(time.perf_counter() - t0, 1e-9)
            for s in sinks:
                s.log(step, {**last_train, "lr": sched.get_last_lr()[0], "samples_per_s": rate})
            if bar is not None:
                bar.set_postfix(loss=f"{last_train.get('loss', float('nan')):.4f}", sps=f"{rate:.0f}")
            acc, n_acc = {}, 0
        if val_ds is not None and len(val_ds) and (step % cfg.val_every == 0 or step == cfg.steps):
            # every process evaluates the same (identical) EMA model on the same batches: no gather needed
            last_val = evaluate(ema.model if ema else model, val_ds, cfg.batch_size, cfg.val_batches, device, cfg.seed)
            for s in sinks:
                s.log(step, last_val, split="val")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            checkpoint(epoch)
    if bar is not None:
        bar.close()
    final = ema.model if ema else model
    if dist.is_main:
        export_model(final, run_dir / "model", {"step": step, **(extra_meta or {})})
    wall = time.perf_counter() - t0
    for s in sinks:
        s.close()
    res = TrainResult(str(run_dir), step, wall, samples * world / max(wall, 1e-9), last_train, last_val, resumed_from)
    if dist.is_main:
        (run_dir / "train_result.json").write_text(json.dumps(asdict(res), indent=1))
    dist.wait()  # every process returns once the files are there
    return res


def export_model(model, path: str | Path, extra: dict | None = None) -> Path:
    """Save an inference model (weights + ``export_meta()``) for :func:`load_model`-style loaders."""
    meta = {"kind": model.kind, **model.export_meta(), **(extra or {})}
    return save_checkpoint(path, meta, model.state_dict())
