"""The generic training loop's settings, shared by every policy (QDP's encoder and decoders, BC, DP3).

Each policy's presets pair its model configuration with one of these; the loop
(:func:`qdp.training.loop.train`) reads nothing policy-specific.
"""

from __future__ import annotations

from dataclasses import dataclass

from qdp.common.checks import Checker

DEVICES = ("auto", "cpu", "cuda", "mps")
"""Devices of the training loop, besides ``cuda:<N>`` (the N-th GPU)."""
DISTRIBUTED = ("auto", "none", "accelerate")
"""How the loop runs: ``auto`` (accelerate under a multi-process launcher or with mixed precision,
else the plain single-device loop), ``none`` (always the plain loop), ``accelerate`` (always
through ``accelerate.Accelerator``, one process or many); see :mod:`qdp.training.loop`."""
MIXED_PRECISION = ("no", "bf16", "fp16")
"""Autocast precision of the forward pass (accelerate path; ``no``: fp32)."""


@dataclass
class TrainConfig:
    """The one training loop's settings (AdamW + cosine schedule with warm-up + EMA).

    ``batch_size`` is per process; ``grad_accum`` micro-batches of it make one optimiser step, so
    the effective batch is ``batch_size x processes x grad_accum`` (``lr`` is not scaled with it).
    ``distributed`` and ``mixed_precision``: see :mod:`qdp.training.loop`. ``steps`` counts
    optimiser steps."""

    steps: int = 3000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 200
    ema: bool = True
    ema_power: float = 0.75
    val_every: int = 500
    val_batches: int = 8
    checkpoint_every: int = 1000
    log_every: int = 50
    seed: int = 0
    device: str = "auto"
    num_workers: int = 0
    val_ratio: float = 0.05
    threads: int | None = None
    grad_accum: int = 1
    distributed: str = "auto"
    mixed_precision: str = "no"

    def __post_init__(self):
        with Checker(self) as c:
            for name in ("steps", "batch_size", "val_every", "val_batches", "checkpoint_every", "log_every"):
                c.integer(name, 1)
            c.number("lr", 0.0, lo_open=True)
            c.number("weight_decay", 0.0)
            c.integer("warmup_steps", 0)
            c.flag("ema")
            c.number("ema_power", 0.0, lo_open=True)
            c.integer("seed", 0)
            d = self.device
            c.require("device", isinstance(d, str) and (d in DEVICES or (d.startswith("cuda:") and d[5:].isdigit())),
                      f"{d!r} is not one of {list(DEVICES)} or cuda:<N>")
            c.integer("num_workers", 0)
            c.number("val_ratio", 0.0, 1.0, hi_open=True)
            c.integer("threads", 1, optional=True)
            c.integer("grad_accum", 1)
            c.require("distributed", self.distributed in DISTRIBUTED,
                      f"{self.distributed!r} is not one of {list(DISTRIBUTED)}")
            c.require("mixed_precision", self.mixed_precision in MIXED_PRECISION,
                      f"{self.mixed_precision!r} is not one of {list(MIXED_PRECISION)}")
            c.require("mixed_precision", self.mixed_precision == "no" or self.distributed != "none",
                      f"{self.mixed_precision!r} runs through accelerate; use distributed 'auto' or 'accelerate'")
