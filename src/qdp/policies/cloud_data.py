"""Training data of the point-cloud baselines (BC, DP3): windows of a skill's demonstrations with
the scene cloud of the last observed step, the proprioception of the observed steps and the
action chunk.

Items: ``points (N, 3)`` (synthetic cloud composed from the stored poses, as for QDP's encoder),
``agent (n_obs_steps, 10 + n_skills)`` end-effector state ``s_e`` plus the skill's one-hot (the
baselines are told the skill by the hierarchy, not the part or contact), ``action (horizon, 10)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from qdp.assembly.skills import Skill
from qdp.data.sampler import segments, window_indices
from qdp.data.store import DemoStore
from qdp.models import Normalizer
from qdp.policies.qdp.config import from_dict
from qdp.policies.qdp.datasets import store_furniture
from qdp.policies.qdp.states import EE_DIM, ee_state

N_SKILLS = len(Skill)


def agent_state(ee: np.ndarray, skill: np.ndarray) -> np.ndarray:
    """``ee (..., 10)``, ``skill (...,)`` int -> ``(..., 10 + n_skills)``."""
    oh = np.eye(N_SKILLS, dtype=np.float32)[np.asarray(skill, dtype=np.int64)]
    return np.concatenate([np.asarray(ee, dtype=np.float32), oh], axis=-1)


class CloudChunkDataset(Dataset):
    """Windows over the segments of ``skills`` (all four by default) of a store."""

    def __init__(self, store: DemoStore | str | Path, composer, skills: list[str] | None = None, horizon: int = 16,
                 n_obs_steps: int = 2, n_action_steps: int = 8, episodes: np.ndarray | None = None,
                 augment=None, seed: int = 0):
        store = store if isinstance(store, DemoStore) else DemoStore(store)
        self.spec = store_furniture(store)
        self.composer, self.augment, self.seed = composer, augment, seed
        self.n_obs_steps, self.horizon = n_obs_steps, horizon
        q = store.step_array("query").astype(np.int64)
        wanted = [Skill.parse(s) for s in (skills or [s.name.lower() for s in Skill])]
        idx = []
        for sk in wanted:
            segs = segments(store.episode_ends, q[:, 0], int(sk), None, episodes)
            if len(segs):
                idx.append(window_indices(segs, horizon, n_obs_steps - 1, n_action_steps - 1))
        if not idx:
            raise ValueError(f"{store.path}: no segments of {[s.name.lower() for s in wanted]} in the selection")
        idx = np.concatenate(idx)
        rows = np.empty((len(idx), horizon), dtype=np.int64)
        for n, (b0, b1, s0, s1) in enumerate(idx):
            rows[n] = np.concatenate([np.full(s0, b0), np.arange(b0, b1), np.full(horizon - s1, b1 - 1)])
        ee = ee_state(store.step_array("ee_pos"), store.step_array("ee_quat"), store.step_array("gripper_width"))
        self.agent = agent_state(ee, q[:, 0])[rows[:, :n_obs_steps]]
        self.action = store.step_array("action").astype(np.float32)[rows]
        last = rows[:, n_obs_steps - 1]
        self.part_poses = store.step_array("part_poses")[last]
        self.ee_pos, self.ee_quat = store.step_array("ee_pos")[last], store.step_array("ee_quat")[last]
        self.width = np.maximum(store.step_array("gripper_width")[last, 0], 0.0)
        self._calls = 0

    def __len__(self) -> int:
        return len(self.action)

    def cloud(self, i: int, rng: np.random.Generator) -> np.ndarray:
        pc = self.composer.compose(self.part_poses[i], self.ee_pos[i], self.ee_quat[i], float(self.width[i]), rng=rng)
        pts = np.asarray(pc.points, dtype=np.float32)
        return self.augment(pts, rng) if self.augment is not None else pts

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        self._calls += 1
        rng = np.random.default_rng([self.seed, int(i), self._calls])
        return {"points": self.cloud(i, rng), "agent": self.agent[i], "action": self.action[i]}

    def fit_normalizers(self, n_clouds: int = 256, seed: int = 0) -> dict[str, Normalizer]:
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(self), size=min(n_clouds, len(self)), replace=False)
        pts = np.concatenate([self.cloud(int(i), rng) for i in pick])
        return {"points": Normalizer.fit(pts), "agent": Normalizer.fit(self.agent), "action": Normalizer.fit(self.action)}


class CloudChunkModel(torch.nn.Module):
    """What BC and DP3 share: the ``points`` / ``agent`` / ``action`` normalisers, saving and
    rebuilding from a checkpoint's meta, and the input checks. Subclasses set ``config_cls``."""

    config_cls: type

    def __init__(self, cfg, normalizers: dict[str, Normalizer]):
        super().__init__()
        missing = {"points", "agent", "action"} - set(normalizers)
        if missing:
            raise ValueError(f"{self.kind} normalisers missing {sorted(missing)}")
        self.cfg, self.normalizers = cfg, normalizers

    def export_meta(self) -> dict:
        from dataclasses import asdict

        return {"config": asdict(self.cfg), "normalizers": {k: v.state_dict() for k, v in self.normalizers.items()}}

    @classmethod
    def from_meta(cls, meta: dict):
        return cls(from_dict(cls.config_cls, meta["config"]),
                   {k: Normalizer.from_state_dict(v) for k, v in meta["normalizers"].items()})

    def normalized_inputs(self, points: torch.Tensor, agent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Check ``points (B, N, 3)`` and ``agent (B, n_obs, 10 + n_skills)``, return them normalised."""
        want = (self.cfg.n_obs_steps, EE_DIM + N_SKILLS)
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got shape {tuple(points.shape)}")
        if agent.dim() != 3 or tuple(agent.shape[1:]) != want:
            raise ValueError(f"agent state must be (B, {want[0]}, {want[1]}), got shape {tuple(agent.shape)}")
        return self.normalizers["points"].normalize(points), self.normalizers["agent"].normalize(agent)
