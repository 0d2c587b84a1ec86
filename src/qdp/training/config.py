"""The generic training loop's settings, shared by every policy (QDP's encoder and decoders, BC, DP3).

Each policy's presets pair its model configuration with one of these; the loop
(:func:`qdp.training.loop.train`) reads nothing policy-specific.
"""

from __future__ import annotations

from dataclasses import dataclass

from qdp.common.checks import Checker

DEVICES = ("auto", "cpu", "cuda", "mps")
"""Devices of the training loop, besides ``cuda:<N>`` (the N-th GPU)."""


@dataclass
class TrainConfig:
    """The one training loop's settings (AdamW + cosine schedule with warm-up + EMA)."""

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
