"""Training the point-cloud baselines with the one training loop (``qdp train bc|dp3``)."""

from __future__ import annotations

from pathlib import Path

from qdp.data.sources import check_demonstrations
from qdp.data.store import DemoStore
from qdp.perception.augment import CloudAugment
from qdp.perception.synthetic import SyntheticCloud
from qdp.policies.bc.modeling import BC_PRESETS, BcModel
from qdp.policies.cloud_data import CloudChunkDataset
from qdp.policies.dp3.modeling import DP3_PRESETS, Dp3Model
from qdp.policies.qdp.datasets import store_furniture
from qdp.policies.qdp.train import _split
from qdp.training.loop import TrainResult, seed_everything, train


def presets(kind: str) -> dict:
    if kind == "bc":
        return BC_PRESETS
    if kind == "dp3":
        return DP3_PRESETS
    raise ValueError(f"unknown baseline {kind!r}; choose bc or dp3")


def train_baseline(kind: str, store_path: str | Path, out: str | Path, cfg, tcfg, *, resume: bool = True,
                   progress: bool = True, skills: list[str] | None = None) -> TrainResult:
    """Train BC or DP3 on the windows of ``skills`` (default all four) of a demonstration store."""
    store = DemoStore(store_path)
    check_demonstrations(store)
    spec = store_furniture(store)
    comp = SyntheticCloud(spec, n_points=cfg.n_points, table=cfg.table, seed=tcfg.seed)
    tr, va = _split(store, tcfg)
    kw = dict(horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps, n_action_steps=cfg.n_action_steps,
              relative=cfg.relative, skills=skills)
    held = None
    if max(cfg.held_offset_std) > 0:
        held = (*cfg.held_offset_std, cfg.held_offset_max, cfg.held_offset_prob)
    train_ds = CloudChunkDataset(store, comp, episodes=tr, augment=CloudAugment(), seed=tcfg.seed, held_offset=held, **kw)
    val_ds = CloudChunkDataset(store, comp, episodes=va, seed=tcfg.seed + 1, **kw) if va.any() else None
    cls = {"bc": BcModel, "dp3": Dp3Model}[kind]
    normalizers = train_ds.fit_normalizers(seed=tcfg.seed)
    seed_everything(tcfg.seed)  # the initial weights: a function of the seed, not of what ran before
    model = cls(cfg, normalizers)
    meta = {"furniture": spec.name, "store": str(store_path), "store_episodes": store.n_episodes, "cloud": "synthetic",
            "skills": skills or "all"}
    return train(model, train_ds, val_ds, tcfg, out, resume=resume, progress=progress, extra_meta=meta)
