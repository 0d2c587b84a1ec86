"""Checkpoints: weights as safetensors, everything else as JSON, written atomically.

A checkpoint is a folder::

    meta.json            kind, schema version, config, normalisers, step, ... (validated on load)
    model.safetensors    network weights
    ema.safetensors      EMA weights (training checkpoints, when EMA is on)
    optim.safetensors    optimiser tensors (training checkpoints), param groups in meta.json

It is written to a temporary sibling and renamed into place, so a crash or a kill leaves either
the previous checkpoint or the new one, never half of one. Loading checks the kind and schema
version and wraps unreadable or truncated files in :class:`CheckpointError` with the path.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_SCHEMA = 1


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
    """Write a checkpoint folder atomically (replacing an existing one at ``path``)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    meta = {"schema_version": CHECKPOINT_SCHEMA, **meta}
    save_file({k: v.detach().cpu().contiguous() for k, v in model.items()}, str(tmp / "model.safetensors"))
    if ema is not None:
        save_file({k: v.detach().cpu().contiguous() for k, v in ema.items()}, str(tmp / "ema.safetensors"))
    if optim is not None:
        t, m = _flatten_optim(optim)
        save_file(t, str(tmp / "optim.safetensors"))
        meta["optimizer"] = m
    with open(tmp / "meta.json", "w") as f:
        json.dump(meta, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    old = path.with_name(path.name + ".old")
    if path.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(path, old)
    os.replace(tmp, path)
    if old.exists():
        shutil.rmtree(old)
    return path


def read_meta(path: str | Path, kind: str | None = None) -> dict:
    path = Path(path)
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
