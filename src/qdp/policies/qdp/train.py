"""Training entry points of the QDP low level (used by ``qdp train``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qdp.assembly.skills import Skill
from qdp.data.sampler import split_episodes
from qdp.data.store import DemoStore
from qdp.policies.qdp.config import DecoderConfig, EncoderConfig, TrainConfig
from qdp.policies.qdp.datasets import DecoderDataset, EncoderDataset, store_furniture
from qdp.policies.qdp.decoder import SkillDecoder
from qdp.policies.qdp.encoder import QueryCentricEncoder
from qdp.training.loop import TrainResult, train


def cloud_augment(noise: float = 0.001, dropout: float = 0.1):
    """Per-point Gaussian noise (m) and random point dropout (dropped points replaced by copies
    of kept ones, so the count stays fixed) — the training-time augmentation of the encoder."""

    def aug(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        out = points + rng.normal(0.0, noise, points.shape).astype(np.float32)
        if dropout > 0:
            drop = rng.random(len(out)) < dropout
            if drop.any() and not drop.all():
                keep = np.flatnonzero(~drop)
                out[drop] = out[rng.choice(keep, size=int(drop.sum()))]
        return out

    return aug


def _split(store: DemoStore, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    val = split_episodes(store.n_episodes, cfg.val_ratio, cfg.seed)
    return ~val, val


def train_encoder(store_path: str | Path, out: str | Path, cfg: EncoderConfig, tcfg: TrainConfig, *,
                  resume: bool = True, progress: bool = True) -> TrainResult:
    from qdp.perception import SyntheticCloud

    store = DemoStore(store_path)
    spec = store_furniture(store)
    comp = SyntheticCloud(spec, n_points=cfg.n_points, table=cfg.table, seed=tcfg.seed)
    tr, va = _split(store, tcfg)
    aug = cloud_augment()
    train_ds = EncoderDataset(store, comp, cfg.rotation, tr, cfg.screw_cap, augment=aug, seed=tcfg.seed)
    val_ds = EncoderDataset(store, comp, cfg.rotation, va, cfg.screw_cap, seed=tcfg.seed + 1) if va.any() else None
    model = QueryCentricEncoder(cfg, len(Skill), spec.n_parts, spec.n_contacts, train_ds.fit_normalizers(seed=tcfg.seed, frame=cfg.frame))
    meta = {"furniture": spec.name, "store": str(store_path), "store_episodes": store.n_episodes,
            "cloud": "synthetic"}
    return train(model, train_ds, val_ds, tcfg, out, resume=resume, progress=progress, extra_meta=meta)


def train_decoder(store_path: str | Path, skill: str | int, out: str | Path, cfg: DecoderConfig, tcfg: TrainConfig, *,
                  resume: bool = True, progress: bool = True) -> TrainResult:
    store = DemoStore(store_path)
    spec = store_furniture(store)
    sk = Skill.parse(skill)
    tr, va = _split(store, tcfg)
    kw = dict(horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps, n_action_steps=cfg.n_action_steps,
              rotation=cfg.rotation, cap=cfg.screw_cap if sk == Skill.SCREW else None)
    train_ds = DecoderDataset(store, sk, episodes=tr, **kw)
    val_ds = DecoderDataset(store, sk, episodes=va, **kw) if va.any() else None
    model = SkillDecoder(cfg, int(sk), train_ds.fit_normalizers(cfg))
    meta = {"furniture": spec.name, "store": str(store_path), "store_episodes": store.n_episodes,
            "skill_name": sk.name.lower(), "train_windows": len(train_ds)}
    return train(model, train_ds, val_ds, tcfg, out, resume=resume, progress=progress, extra_meta=meta)
