"""Loading exported QDP models (``<run>/model`` folders written by the training loop)."""

from __future__ import annotations

from pathlib import Path

from qdp.policies.qdp.decoder import SkillDecoder
from qdp.policies.qdp.encoder import QueryCentricEncoder
from qdp.training.checkpoint import CheckpointError, load_state, load_tensors, read_meta

_KINDS = {QueryCentricEncoder.kind: QueryCentricEncoder, SkillDecoder.kind: SkillDecoder}


def load_model(path: str | Path, kind: str | None = None, device: str = "cpu"):
    """Load an exported encoder or decoder in eval mode.

    ``path`` may be a run folder (its ``model/`` is used) or the model folder itself. Raises
    :class:`CheckpointError` for a missing, corrupt or truncated file, a checkpoint of another
    kind or schema, or weights that do not fit the stored configuration.
    """
    path = Path(path)
    if (path / "model" / "meta.json").is_file():
        path = path / "model"
    meta = read_meta(path, kind)
    cls = _KINDS.get(meta.get("kind"))
    if cls is None:
        raise CheckpointError(f"{path} holds a {meta.get('kind')!r}, not a QDP model ({sorted(_KINDS)})")
    try:
        model = cls.from_meta(meta)
    except (KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: its configuration cannot be read by this qdp ({e})") from None
    load_state(model, load_tensors(path, "model"), str(path))
    model.meta = meta
    return model.to(device).eval()
