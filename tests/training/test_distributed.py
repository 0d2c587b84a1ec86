"""The one training loop on two processes through accelerate (CPU, gloo): one set of files, the
single-process checkpoint format, resumption, and the result of one process with the doubled batch.

The model is a small deterministic regression (no noise, no augmentation), so two processes of
batch 4 must give what one process of batch 8 gives, to float rounding: the data order is one
permutation per epoch cut into per-process batches, DDP averages the gradients, the schedule steps
once per optimiser step. The two processes are started by ``torchrun`` (part of torch; what
``accelerate launch --multi_gpu`` runs too) on this file, whose ``__main__`` trains.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from qdp.training.config import TrainConfig


class TinyRegressor(nn.Module):
    """A TrainableModel without randomness: MSE of a two-layer MLP on fixed data."""

    kind = "test-regressor"

    def __init__(self, hidden: int = 16):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.net = nn.Sequential(nn.Linear(4, hidden), nn.Tanh(), nn.Linear(hidden, 2))
        with torch.no_grad():
            for p in self.net.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)
        self.hidden = hidden

    def compute_loss(self, batch):
        loss = ((self.net(batch["x"]) - batch["y"]) ** 2).mean()
        return loss, {"loss": float(loss.detach())}

    def export_meta(self) -> dict:
        return {"config": {"hidden": self.hidden}}


class Pairs(Dataset):
    def __init__(self, n: int = 64, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 4, generator=g)
        self.y = torch.stack([self.x[:, 0] * self.x[:, 1], torch.sin(self.x[:, 2]) - self.x[:, 3]], 1)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i]}


def _cfg(steps: int, batch: int, distributed: str = "auto") -> TrainConfig:
    return TrainConfig(steps=steps, batch_size=batch, lr=3e-2, warmup_steps=1, val_every=2, val_batches=2,
                       checkpoint_every=2, log_every=1, threads=1, device="cpu", distributed=distributed)


def _train(run_dir, steps: int, batch: int, distributed: str = "auto"):
    from qdp.training.loop import train

    return train(TinyRegressor(), Pairs(64, 0), Pairs(16, 1), _cfg(steps, batch, distributed), run_dir,
                 progress=False, tensorboard=False)


def _launch(run_dir: Path, steps: int, batch: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", __file__,
           str(run_dir), str(steps), str(batch)]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, f"two-process training failed:\n{p.stdout[-3000:]}\n{p.stderr[-5000:]}"
    return p


def _load(ck: Path, name: str = "model") -> dict[str, torch.Tensor]:
    from qdp.training.checkpoint import load_state, load_tensors, read_meta

    read_meta(ck, TinyRegressor.kind)
    m = TinyRegressor()
    load_state(m, load_tensors(ck, name), str(ck))  # strict: the unwrapped model's keys, no "module." prefix
    return m.state_dict()


def _train_lines(run: Path) -> list[dict]:
    return [x for x in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if x["split"] == "train"]


needs_accelerate = pytest.mark.skipif(
    __import__("importlib.util").util.find_spec("accelerate") is None,
    reason="Hugging Face accelerate is not installed (pip install 'qdp[accelerate]')")


@needs_accelerate
@pytest.mark.slow
def test_two_processes_write_one_run_that_resumes_and_equals_one_process_of_the_doubled_batch(tmp_path):
    from qdp.training.checkpoint import load_optim, read_meta

    two, one = tmp_path / "two", tmp_path / "one"
    _launch(two, 3, 4)
    ck = two / "checkpoints"
    assert sorted(p.name for p in ck.iterdir()) == ["latest.txt", "step_0000002", "step_0000003"]
    assert (ck / "latest.txt").read_text() == "step_0000003"
    assert sorted(p.name for p in two.iterdir()) == ["checkpoints", "config.json", "metrics.jsonl", "model",
                                                    "train_result.json"]
    assert [x["step"] for x in _train_lines(two)] == [1, 2, 3]  # written once, not once per process
    meta = read_meta(ck / "step_0000003", TinyRegressor.kind)
    assert meta["processes"] == 2 and meta["step"] == 3
    _load(ck / "step_0000003"), _load(ck / "step_0000003", "ema"), load_optim(ck / "step_0000003", meta)
    _load(two / "model")

    _launch(two, 6, 4)  # resume on two processes
    res = json.loads((two / "train_result.json").read_text())
    assert res["resumed_from"] == 3 and res["steps"] == 6
    assert (ck / "latest.txt").read_text() == "step_0000006"
    assert [x["step"] for x in _train_lines(two)] == [1, 2, 3, 4, 5, 6]

    _train(one, 3, 8, "none")  # one process, the doubled batch, the same interruption
    r1 = _train(one, 6, 8, "none")
    assert r1.resumed_from == 3
    for name in ("model", "ema"):
        a, b = _load(ck / "step_0000006", name), _load(one / "checkpoints" / "step_0000006", name)
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=f"{name}.{k}")
    l2, l1 = [x["loss"] for x in _train_lines(two)], [x["loss"] for x in _train_lines(one)]
    assert l2 == pytest.approx(l1, rel=1e-5)  # the logged loss: the mean over both processes
    assert l2[-1] < l2[0]
    v2 = [x for x in map(json.loads, (two / "metrics.jsonl").read_text().splitlines()) if x["split"] == "val"]
    assert v2 and v2[-1]["step"] == 6

    r = _train(two, 8, 4, "none")  # the two-process run's checkpoints resume on one process, plain loop
    assert r.resumed_from == 6 and r.steps == 8


@needs_accelerate
def test_the_accelerate_path_on_one_process_is_the_plain_loop(tmp_path):
    a = _train(tmp_path / "plain", 3, 8, "none")
    b = _train(tmp_path / "acc", 3, 8, "accelerate")
    assert a.final_train == b.final_train and a.final_val == b.final_val
    for name in ("model", "ema"):
        x, y = (_load(tmp_path / r / "checkpoints" / "step_0000003", name) for r in ("plain", "acc"))
        assert all(torch.equal(x[k], y[k]) for k in x)


def test_gradient_accumulation_gives_the_larger_batch(tmp_path):
    from qdp.training.loop import train

    a = _train(tmp_path / "b8", 3, 8, "none")
    b = train(TinyRegressor(), Pairs(64, 0), Pairs(16, 1), TrainConfig(**{**_cfg(3, 4, "none").__dict__, "grad_accum": 2}),
              tmp_path / "b4x2", progress=False, tensorboard=False)
    assert b.final_train["loss"] == pytest.approx(a.final_train["loss"], rel=1e-6)
    x, y = (_load(tmp_path / r / "checkpoints" / "step_0000003") for r in ("b8", "b4x2"))
    for k in x:
        torch.testing.assert_close(x[k], y[k], rtol=1e-5, atol=1e-6)


def test_distributed_settings_are_checked(monkeypatch):
    from qdp.training.loop import use_accelerate

    with pytest.raises(ValueError, match="distributed"):
        TrainConfig(distributed="ddp")
    with pytest.raises(ValueError, match="mixed_precision"):
        TrainConfig(mixed_precision="fp8")
    with pytest.raises(ValueError, match="runs through accelerate"):
        TrainConfig(mixed_precision="bf16", distributed="none")
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert not use_accelerate(TrainConfig()) and use_accelerate(TrainConfig(mixed_precision="bf16"))
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert use_accelerate(TrainConfig())
    with pytest.raises(ValueError, match="2 copies"):
        use_accelerate(TrainConfig(distributed="none"))


if __name__ == "__main__":  # one of the processes torchrun starts
    run_dir, steps, batch = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    _train(run_dir, steps, batch, "auto")
