"""Metric sinks of the training loop: JSONL always; TensorBoard and offline wandb when installed."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Protocol


class MetricsSink(Protocol):
    def log(self, step: int, metrics: dict[str, float], split: str = "train") -> None: ...

    def close(self) -> None: ...


class JsonlSink:
    """One JSON object per line: ``{"step", "split", ...metrics}``, flushed every line."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a")

    def log(self, step: int, metrics: dict[str, float], split: str = "train") -> None:
        self._f.write(json.dumps({"step": step, "split": split, **metrics}) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class TensorBoardSink:
    def __init__(self, logdir: str | Path):
        from torch.utils.tensorboard import SummaryWriter  # needs the `tensorboard` package

        self.w = SummaryWriter(str(logdir))

    def log(self, step: int, metrics: dict[str, float], split: str = "train") -> None:
        for k, v in metrics.items():
            self.w.add_scalar(f"{split}/{k}", v, step)

    def close(self) -> None:
        self.w.close()


class WandbSink:
    """Offline wandb run (``WANDB_MODE=offline`` unless the user set another mode)."""

    def __init__(self, logdir: str | Path, config: dict, name: str):
        import wandb

        os.environ.setdefault("WANDB_MODE", "offline")
        self.run = wandb.init(dir=str(logdir), config=config, name=name, reinit=True)

    def log(self, step: int, metrics: dict[str, float], split: str = "train") -> None:
        self.run.log({f"{split}/{k}": v for k, v in metrics.items()}, step=step)

    def close(self) -> None:
        self.run.finish()


def default_sinks(run_dir: Path, config: dict, name: str, tensorboard: bool = True, wandb: bool = False) -> list:
    """JSONL in ``run_dir/metrics.jsonl``; TensorBoard if importable; wandb if asked and importable."""
    sinks: list = [JsonlSink(run_dir / "metrics.jsonl")]
    if tensorboard:
        try:
            sinks.append(TensorBoardSink(run_dir / "tb"))
        except ImportError:
            pass
    if wandb:
        try:
            sinks.append(WandbSink(run_dir, config, name))
        except ImportError as e:
            raise RuntimeError("wandb logging was asked for but wandb is not installed: pip install wandb") from e
    return sinks
