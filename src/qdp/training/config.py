"""The generic training loop's settings, shared by every policy (QDP's encoder and decoders, BC, DP3).

Each policy's presets pair its model configuration with one of these; the loop
(:func:`qdp.training.loop.train`) reads nothing policy-specific.
"""

from __future__ import annotations

from dataclasses import dataclass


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
