"""Checkpoints: weights as safetensors, everything else as JSON, written atomically.

A checkpoint is a folder::

    meta.json            kind, schema version, config, normalisers, step, ... (validated on load)
    model.safetensors    network weights
    ema.safetensors      EMA weights (training checkpoints, when EMA is on)
    optim.safetensors    optimiser tensors (training checkpoints), param groups in meta.json

How a checkpoint is committed. Every file is written into a temporary sibling folder
(``<name>.tmp``), ``meta.json`` last, each ``fsync``-ed, then the folder itself. A new checkpoint
is committed by one ``rename`` of that folder to ``<name>``. One that replaces an existing
checkpoint (``qdp train``'s exported ``model/``, a re-run step) is committed by one atomic
exchange of the two folders (Linux ``renameat2(RENAME_EXCHANGE)``), after which the old one, now
at ``<name>.tmp``, is removed. So a kill at any instant leaves ``<name>`` holding the previous
checkpoint or the new one, whole. Where the exchange is not available the old folder is first
moved to ``<name>.old``; a kill between the two renames leaves no ``<name>``, and the next load or
save moves ``<name>.old`` back. A stale ``<name>.tmp`` is removed by the next save. (Training
runs then point ``checkpoints/latest.txt`` at the new folder by an atomic replace, so a kill
before that resumes from the previous checkpoint.) Loading checks the kind and schema version
and wraps unreadable or truncated files in :class:`CheckpointError` with the path.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Callable

import torch

from qdp.common.files import fsync_dir, fsync_file

CHECKPOINT_SCHEMA = 1

# Test instrumentation: when set, called as ``hook(kind, path)`` just before every change
# :func:`save_checkpoint` makes on disk (kind: "write", "rename", "exchange", "move-old",
# "remove-old"); a test makes the process exit there.
write_hook: Callable[[str, Path], None] | None = None


def _fire(kind: str, path: Path) -> None:
    h = write_hook
    if h is not None:
        h(kind, path)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False where the OS or
    the file system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    import errno

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(AT_FDCWD, os.fsencode(str(a)), AT_FDCWD, os.fsencode(str(b)), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, f"cannot exchange {a} and {b}: {os.strerror(err)}")


def recover(path: str | Path) -> None:
    """Finish a replacement a kill interrupted where the atomic exchange was unavailable:
    ``<name>`` missing and ``<name>.old`` whole means the old checkpoint goes back."""
    path = Path(path)
    old = path.with_name(path.name + ".old")
    if not path.exists() and (old / "meta.json").is_file():
        os.rename(old, path)
        fsync_dir(path.parent)


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used: missing, corrupt, truncated, or of another kind/config/schema."""


def _flatten_optim(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, scalars = {}, {}
    for idx, st in state["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{idx}.{name}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{idx}.{name}"] = v
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _unflatten_optim(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {}
    for key, v in list(tensors.items()) + list(meta.get("scalars", {}).items()):
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = v
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(path: str | Path, meta: dict[str, Any], model: dict[str, torch.Tensor],
                    ema: dict[str, torch.Tensor] | None = None, optim: dict | None = None) -> Path:
    """Write a checkpoint folder atomically (replacing an existing one at ``path``); see the
    module's docstring for how it is committed."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover(path)
    tmp = path.with_name(path.name + ".tmp")
    old = path.with_name(path.name + ".old")
    for stale in (tmp, old) if path.exists() else (tmp,):  # left by a kill
        if stale.exists():
            shutil.rmtree(stale)
    tmp.mkdir()
    meta = {"schema_version": CHECKPOINT_SCHEMA, **meta}
    files = [("model.safetensors", {k: v.detach().cpu().contiguous() for k, v in model.items()})]
    if ema is not None:
        files.append(("ema.safetensors", {k: v.detach().cpu().contiguous() for k, v in ema.items()}))
    if optim is not None:
        t, m = _flatten_optim(optim)
        files.append(("optim.safetensors", t))
        meta["optimizer"] = m
    for name, tensors in files:
        _fire("write", tmp / name)
        save_file(tensors, str(tmp / name))
        fsync_file(tmp / name)
    _fire("write", tmp / "meta.json")
    with open(tmp / "meta.json", "w") as f:  # last: a folder with meta.json is whole
        json.dump(meta, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(tmp)
    if not path.exists():
        _fire("rename", path)
        os.rename(tmp, path)
    else:
        _fire("exchange", path)
        if _exchange(tmp, path):  # path: the new checkpoint; tmp: the old one
            fsync_dir(path.parent)
            _fire("remove-old", tmp)
            shutil.rmtree(tmp)
        else:
            if old.exists():
                shutil.rmtree(old)
            _fire("move-old", old)
            os.replace(path, old)
            _fire("rename", path)
            os.replace(tmp, path)
            fsync_dir(path.parent)
            _fire("remove-old", old)
            shutil.rmtree(old)
    fsync_dir(path.parent)
    return path


def read_meta(path: str | Path, kind: str | None = None) -> dict:
    path = Path(path)
    recover(path)
    f = path / "meta.json"
    if not f.is_file():
        raise CheckpointError(f"{path} is not a qdp checkpoint (no meta.json); check the path")
    try:
        meta = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{f} is corrupt ({e}); re-export or retrain the model") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{f} is not a checkpoint description")
    if meta.get("schema_version") != CHECKPOINT_SCHEMA:
        raise CheckpointError(
            f"{path} has checkpoint schema {meta.get('schema_version')!r}, this qdp reads schema "
            f"{CHECKPOINT_SCHEMA}; retrain, or use the qdp version that wrote it")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {meta.get('kind')!r}, expected a {kind!r}")
    return meta


def load_tensors(path: str | Path, name: str = "model") -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    recover(path)
    f = Path(path) / f"{name}.safetensors"
    if not f.is_file():
        raise CheckpointError(f"{f} is missing; the checkpoint is incomplete")
    try:
        return load_file(str(f))
    except Exception as e:  # safetensors raises its own error types for truncated/corrupt headers
        raise CheckpointError(f"{f} is corrupt or truncated ({e}); retrain or restore it") from None


def load_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], where: str) -> None:
    """``load_state_dict`` strictly, turning shape/key mismatches into a :class:`CheckpointError`."""
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise CheckpointError(f"{where} does not match this model's configuration ({first}...)") from None


def load_optim(path: str | Path, meta: dict) -> dict:
    return _unflatten_optim(load_tensors(path, "optim"), meta["optimizer"])
