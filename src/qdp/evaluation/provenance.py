"""Provenance: what made a result, so results made by different simulators or models cannot mix silently.

Every results JSON and every episode log header carries :func:`provenance`::

    {"sim_version": "qdp-mujoco-1", "qdp_version": "0.1.0", "git_commit": "4a6bf9d…" | null,
     "models": {"decoder_grasp": {"path": "checkpoints/…/decoder_grasp", "sha256": "…"}, …}}

``sim_version`` is :data:`qdp.SIM_VERSION`; ``git_commit`` the source checkout's commit (None
outside a git checkout, ``+dirty`` appended when tracked files are modified); each model's
``sha256`` covers the files its loader reads (``meta.json`` and the weights it picks).
:func:`differences` says, in words, how two provenances differ in what decides behaviour — the
simulator and the models' bytes (not their paths, not the commit).
"""

from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path
import qdp


def git_commit(root: str | Path | None = None) -> str | None:
    """The commit of the source checkout qdp runs from, or None when there is no git or no checkout."""
    root = Path(root) if root is not None else Path(qdp.__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def weights_files(folder: str | Path) -> list[Path]:
    """The files :func:`qdp.policies.registry.load_model` reads from ``folder``: its ``meta.json``
    and its weights (``ema.safetensors`` when present, else ``model.safetensors``)."""
    p = Path(folder)
    if (p / "model" / "meta.json").is_file():
        p = p / "model"
    w = p / "ema.safetensors" if (p / "ema.safetensors").is_file() else p / "model.safetensors"
    return [f for f in (p / "meta.json", w) if f.is_file()]


def model_checksum(folder: str | Path) -> str:
    """sha256 over a model folder's ``meta.json`` and weights (names and bytes)."""
    h = hashlib.sha256()
    for f in weights_files(folder):
        h.update(f.name.encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def provenance(models: dict[str, str | Path] | None = None) -> dict:
    """The provenance of a run over the model folders ``models`` (``{name: folder}``)."""
    return {"sim_version": qdp.SIM_VERSION, "qdp_version": qdp.__version__, "git_commit": git_commit(),
            "models": {n: {"path": str(p), "sha256": model_checksum(p)} for n, p in sorted((models or {}).items())}}


def differences(old: dict | None, new: dict) -> list[str]:
    """What differs between the provenance ``old`` (a log's, a result's) and ``new`` that changes
    behaviour: the simulator version and each model's checksum. Empty when they agree."""
    old = old or {}
    out = []
    if old.get("sim_version") != new.get("sim_version"):
        out.append(f"simulator version {old.get('sim_version')!r} there, {new.get('sim_version')!r} now")
    om, nm = old.get("models") or {}, new.get("models") or {}
    for name in sorted(set(om) | set(nm)):
        a, b = om.get(name), nm.get(name)
        if a is None:
            out.append(f"model {name} ({b['path']}) not used there")
        elif b is None:
            out.append(f"model {name} ({a['path']}) not used now")
        elif a.get("sha256") != b.get("sha256"):
            out.append(f"model {name}: sha256 {a.get('sha256', '?')[:12]}… there, {b['sha256'][:12]}… now ({b['path']})")
    return out


__all__ = ["differences", "git_commit", "model_checksum", "provenance", "weights_files"]
