"""Every trainable model kind of qdp and how to load an exported one."""

from __future__ import annotations

from pathlib import Path

from qdp.policies.bc.modeling import BcModel
from qdp.policies.dp3.modeling import Dp3Model
from qdp.policies.qdp.decoder import SkillDecoder
from qdp.policies.qdp.encoder import QueryCentricEncoder
from qdp.training.checkpoint import CheckpointError, load_state, load_tensors, read_meta


def model_kinds() -> dict:
    return {c.kind: c for c in (QueryCentricEncoder, SkillDecoder, BcModel, Dp3Model)}


def load_model(path: str | Path, kind: str | None = None, device: str = "cpu"):
    """Load an exported model in eval mode.

    ``path`` may be a run folder (its ``model/`` is used), a model folder, or a training
    checkpoint folder (``checkpoints/step_N``: its EMA weights when present). Raises
    :class:`CheckpointError` for a missing, corrupt or truncated file, a checkpoint of another
    kind or schema, or weights that do not fit the stored configuration.
    """
    path = Path(path)
    if (path / "model" / "meta.json").is_file():
        path = path / "model"
    meta = read_meta(path, kind)
    kinds = model_kinds()
    cls = kinds.get(meta.get("kind"))
    if cls is None:
        raise CheckpointError(f"{path} holds a {meta.get('kind')!r}, not a qdp model ({sorted(kinds)})")
    try:
        model = cls.from_meta(meta)
    except (KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: its configuration cannot be read by this qdp ({e})") from None
    weights = "ema" if (path / "ema.safetensors").is_file() else "model"
    load_state(model, load_tensors(path, weights), str(path))
    model.meta = meta
    return model.to(device).eval()
