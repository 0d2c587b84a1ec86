"""A kill at every write of a checkpoint save leaves the previous checkpoint or the new one,
whole (issue 17 §2). Each kill point runs in a forked child that ``os._exit``-s just before
write number k; the parent then loads what is there and saves again."""

import os
import shutil

import pytest
import torch

from qdp.training import checkpoint as C
from qdp.training.checkpoint import load_optim, load_tensors, read_meta, save_checkpoint

KILLED = 77


def _version(v):
    g = torch.Generator().manual_seed(v)
    model = {"w": torch.randn(64, 32, generator=g), "b": torch.randn(32, generator=g)}
    ema = {k: t * 0.5 for k, t in model.items()}
    optim = {"state": {0: {"step": torch.tensor(float(v)), "exp_avg": torch.randn(64, 32, generator=g)}},
             "param_groups": [{"lr": 1e-4 * v, "params": [0]}]}
    return {"kind": "test", "step": v}, model, ema, optim


def _save(path, v):
    meta, model, ema, optim = _version(v)
    save_checkpoint(path, meta, model, ema, optim)


def _point_latest(ck_dir, name):
    """What qdp.training.loop does after a save: point latest.txt at it by an atomic replace."""
    latest = ck_dir / "latest.txt"
    tmp = latest.with_suffix(".tmp")
    tmp.write_text(name)
    C._fire("write", latest)
    tmp.replace(latest)


def _loaded_version(path):
    meta = read_meta(path, "test")
    v = meta["step"]
    _, model, ema, optim = _version(v)
    for name, want in (("model", model), ("ema", ema)):
        got = load_tensors(path, name)
        assert set(got) == set(want) and all(torch.equal(got[k], want[k]) for k in want), f"{path}: {name} is not v{v}"
    o = load_optim(path, meta)
    assert torch.equal(o["state"][0]["exp_avg"], optim["state"][0]["exp_avg"])
    return v


def _count(fn):
    n = [0]
    C.write_hook = lambda kind, p: n.__setitem__(0, n[0] + 1)
    try:
        fn()
    finally:
        C.write_hook = None
    return n[0]


def _killed_at(k, fn):
    pid = os.fork()
    if pid == 0:
        code = 4
        try:
            n = [0]

            def hook(kind, p):
                n[0] += 1
                if n[0] == k:
                    os._exit(KILLED)

            C.write_hook = hook
            fn()
            code = 0
        finally:
            os._exit(code)
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


def test_a_kill_at_every_write_of_a_training_checkpoint_resumes_from_a_whole_one(tmp_path):
    ck = tmp_path / "checkpoints"
    _save(ck / "step_0000001", 1)
    _point_latest(ck, "step_0000001")
    base = tmp_path / "base"
    shutil.copytree(ck, base)

    def step():
        _save(ck / "step_0000002", 2)
        _point_latest(ck, "step_0000002")

    n = _count(step)
    assert n == 6  # model, ema, optim, meta.json, the folder's rename, latest.txt
    seen = set()
    for k in range(1, n + 1):
        shutil.rmtree(ck)
        shutil.copytree(base, ck)
        assert _killed_at(k, step) == KILLED
        v = _loaded_version(ck / (ck / "latest.txt").read_text().strip())
        seen.add(v)
        step()  # the resumed run saves again
        assert _loaded_version(ck / (ck / "latest.txt").read_text().strip()) == 2
        assert sorted(p.name for p in ck.iterdir()) == ["latest.txt", "step_0000001", "step_0000002"]
    assert seen == {1}  # latest.txt moves last: every kill before it resumes from step 1


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2-exchange", "two-renames"])
def test_a_kill_at_every_write_of_a_replacing_save_leaves_the_old_or_the_new(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(C, "_exchange", lambda a, b: False)
    path = tmp_path / "model"
    _save(path, 1)
    n = _count(lambda: _save(path, 2))
    _save(path, 1)
    # model, ema, optim, meta.json, then the exchange and the old one's removal, or (where the
    # exchange is refused) the move of the old one aside, the rename, the old one's removal
    assert n == (6 if exchange else 8)
    seen = set()
    for k in range(1, n + 1):
        assert _killed_at(k, lambda: _save(path, 2)) == KILLED
        seen.add(_loaded_version(path))  # never missing, never half
        _save(path, 2)
        assert _loaded_version(path) == 2
        assert [p.name for p in tmp_path.iterdir()] == ["model"]  # no stale .tmp/.old
        _save(path, 1)
    assert seen == {1, 2}
