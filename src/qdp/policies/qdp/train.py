"""Training entry points of the QDP low level (used by ``qdp train``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from qdp.assembly.skills import Skill
from qdp.data.sampler import split_episodes
from qdp.data.sources import check_demonstrations
from qdp.data.store import DemoStore
from qdp.perception.augment import CloudAugment
from qdp.perception.synthetic import SyntheticCloud
from qdp.policies.qdp.config import DecoderConfig, EncoderConfig
from qdp.policies.qdp.datasets import DecoderDataset, EncoderDataset, store_furniture
from qdp.policies.qdp.decoder import SkillDecoder
from qdp.policies.qdp.encoder import QueryCentricEncoder
from qdp.policies.registry import load_model
from qdp.training.config import TrainConfig
from qdp.training.loop import TrainResult, seed_everything, train


def _split(store: DemoStore, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    val = split_episodes(store.n_episodes, cfg.val_ratio, cfg.seed)
    return ~val, val


class Repeated(Dataset):
    """``ds`` read ``n`` times over (item ``i`` is ``ds[i % len(ds)]``): weights a smaller set in a
    :class:`~torch.utils.data.ConcatDataset` shuffled uniformly."""

    def __init__(self, ds: Dataset, n: int):
        self.ds, self.n = ds, int(n)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        return self.ds[i % len(self.ds)]


def _same_parts(base: DemoStore, other: DemoStore) -> None:
    for k in ("parts", "contacts"):
        if base.attrs.get(k) != other.attrs.get(k):
            raise ValueError(f"{other.path} has {k} {other.attrs.get(k)}, {base.path} has {base.attrs.get(k)}: "
                             f"an extra store must hold the same furniture parts")


def train_encoder(store_path: str | Path, out: str | Path, cfg: EncoderConfig, tcfg: TrainConfig, *,
                  resume: bool = True, progress: bool = True, extra_stores: list[str | Path] = (),
                  extra_fraction: float = 0.5, init: str | Path | None = None,
                  extra_bound: float = 1.5) -> TrainResult:
    """Train the encoder on ``store_path``'s demonstrations (synthetic clouds of the stored poses).

    ``extra_stores``: stores of on-policy states (:mod:`qdp.evaluation.onpolicy`) mixed in so
    that a fraction ``extra_fraction`` of the training samples comes from them (their own
    episodes split for validation likewise; validation reports both sets together). Their steps
    whose normalised targets leave ``[-extra_bound, extra_bound]`` are dropped
    (:meth:`EncoderDataset.keep_within`; the count is recorded in the run's ``config.json``).
    ``init``: an exported encoder (``<run>/encoder`` or its ``model/``) to fine-tune; its
    configuration and normalisers are kept and ``cfg`` is ignored.
    """
    from torch.utils.data import ConcatDataset

    store = DemoStore(store_path)
    spec = store_furniture(store)
    init_model = None
    if init is not None:
        init_model = load_model(init, QueryCentricEncoder.kind)
        cfg = init_model.cfg
        n = init_model.net
        if (n.n_parts, n.n_contacts) != (spec.n_parts, spec.n_contacts):
            raise ValueError(f"{init} was trained for {n.n_parts} parts / {n.n_contacts} contacts, {store.path} "
                             f"holds {spec.n_parts} / {spec.n_contacts}")
    comp = SyntheticCloud(spec, n_points=cfg.n_points, table=cfg.table, seed=tcfg.seed)
    tr, va = _split(store, tcfg)
    aug = CloudAugment()
    train_ds = EncoderDataset(store, comp, cfg.rotation, tr, cfg.screw_cap, augment=aug, seed=tcfg.seed)
    val_ds = EncoderDataset(store, comp, cfg.rotation, va, cfg.screw_cap, seed=tcfg.seed + 1) if va.any() else None
    normalizers = init_model.normalizers if init_model is not None else \
        train_ds.fit_normalizers(seed=tcfg.seed, frame=cfg.frame)
    extras_meta = []
    if extra_stores:
        if not 0.0 < extra_fraction < 1.0:
            raise ValueError(f"extra_fraction must be between 0 and 1 (exclusive), got {extra_fraction}")
        ex_train, ex_val = [], []
        for k, p in enumerate(extra_stores):
            ex = DemoStore(p)
            _same_parts(store, ex)
            etr, eva = _split(ex, tcfg)
            parts = [EncoderDataset(ex, comp, cfg.rotation, etr, cfg.screw_cap, augment=aug, seed=tcfg.seed + 10 + k)]
            if eva.any():
                parts.append(EncoderDataset(ex, comp, cfg.rotation, eva, cfg.screw_cap, seed=tcfg.seed + 20 + k))
            kept = [len(d) for d in parts]
            dropped = [d.keep_within(normalizers["target"], extra_bound, cfg.frame) for d in parts]
            ex_train.append(parts[0])
            ex_val += parts[1:]
            extras_meta.append({"store": str(p), "episodes": ex.n_episodes, "source": ex.attrs.get("source"),
                                "collection": ex.attrs.get("collection"), "steps": sum(kept),
                                "steps_dropped_out_of_range": sum(dropped)})
        extra = ConcatDataset(ex_train)
        n_extra = max(len(extra), round(len(train_ds) * extra_fraction / (1.0 - extra_fraction)))
        train_ds = ConcatDataset([train_ds, Repeated(extra, n_extra)])
        if ex_val:
            val_ds = ConcatDataset(([val_ds] if val_ds is not None else []) + ex_val)
    seed_everything(tcfg.seed)  # the initial weights: a function of the seed, not of what ran before
    model = QueryCentricEncoder(cfg, len(Skill), spec.n_parts, spec.n_contacts, normalizers)
    if init_model is not None:
        model.load_state_dict(init_model.state_dict())
    meta = {"furniture": spec.name, "store": str(store_path), "store_episodes": store.n_episodes,
            "cloud": "synthetic", "extra_stores": extras_meta, "extra_fraction": extra_fraction if extras_meta else 0.0,
            "init": str(init) if init is not None else None}
    return train(model, train_ds, val_ds, tcfg, out, resume=resume, progress=progress, extra_meta=meta)


def train_decoder(store_path: str | Path, skill: str | int, out: str | Path, cfg: DecoderConfig, tcfg: TrainConfig, *,
                  resume: bool = True, progress: bool = True) -> TrainResult:
    store = DemoStore(store_path)
    check_demonstrations(store)
    spec = store_furniture(store)
    sk = Skill.parse(skill)
    tr, va = _split(store, tcfg)
    kw = dict(horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps, n_action_steps=cfg.n_action_steps,
              rotation=cfg.rotation, cap=cfg.screw_cap if sk == Skill.SCREW else None)
    train_ds = DecoderDataset(store, sk, episodes=tr, **kw)
    val_ds = DecoderDataset(store, sk, episodes=va, **kw) if va.any() else None
    normalizers = train_ds.fit_normalizers(cfg)
    seed_everything(tcfg.seed)  # the initial weights: a function of the seed, not of what ran before
    model = SkillDecoder(cfg, int(sk), normalizers)
    meta = {"furniture": spec.name, "store": str(store_path), "store_episodes": store.n_episodes,
            "skill_name": sk.name.lower(), "train_windows": len(train_ds)}
    return train(model, train_ds, val_ds, tcfg, out, resume=resume, progress=progress, extra_meta=meta)
