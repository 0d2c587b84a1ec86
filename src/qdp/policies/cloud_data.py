"""Training data of the point-cloud baselines (BC, DP3): windows of a skill's demonstrations with
the scene cloud of the last observed step, the proprioception of the observed steps and the
action chunk.

Items: ``points (N, 3)`` (synthetic cloud composed from the stored poses, as for QDP's encoder),
``agent (n_obs_steps, 10 + n_skills)`` end-effector state ``s_e`` plus the skill's one-hot (the
baselines are told the skill by the hierarchy, not the part or contact), ``action (horizon, 10)``,
(with ``relative``, the chunk's positions are offsets from the end-effector position of the last
observed step, as QDP's decoders predict them: :func:`relative_actions`), ``progress ()`` how far into its skill's demonstrated segment the last observed step is, in [0, 1]
(the target of the baselines' learned termination, :class:`qdp.policies.chunk_policy.ChunkPolicy`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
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


def check_baseline_options(c) -> None:
    """Check the options BC's and DP3's configurations share (``c``: their :class:`Checker`):

    progress_weight: weight of the progress head's loss (the learned termination; 0 builds no head
        and the policy needs ``termination="privileged"``).
    relative: predict the chunk's positions as offsets from the end-effector position of the last
        observed step (as QDP's decoders; False: absolute, as the baselines' papers).
    held_offset_std (m, xy and z) / held_offset_max (m) / held_offset_prob: in-hand offset
        augmentation of insert windows (:class:`CloudChunkDataset`; 0: off).
    """
    c.number("progress_weight", 0.0)
    c.flag("relative")
    c.numbers("held_offset_std", length=2, lo=0.0)
    c.number("held_offset_max", 0.0)
    c.number("held_offset_prob", 0.0, 1.0)


def relative_actions(action: np.ndarray | torch.Tensor, agent: np.ndarray | torch.Tensor, sign: float = -1.0):
    """``action (B, T, 10)`` with its positions moved by ``sign *`` the end-effector position of the
    last observed step of raw ``agent (B, n_obs, 10 + n_skills)`` (-1: absolute to relative, +1:
    back). A new array or tensor of the same kind."""
    origin = agent[:, -1, None, :3]
    if isinstance(action, torch.Tensor):
        return torch.cat([action[..., :3] + sign * origin, action[..., 3:]], dim=-1)
    return np.concatenate([action[..., :3] + sign * origin, action[..., 3:]], axis=-1).astype(action.dtype)


class CloudChunkDataset(Dataset):
    """Windows over the segments of ``skills`` (all four by default) of a store.

    ``held_offset`` = ``(std_xy, std_z, max_norm, prob)`` (metres; None: off) is QDP's in-hand
    offset augmentation (:func:`qdp.policies.qdp.decoder.shift_held_part`) for a cloud policy: an
    insert window whose gripper command stays closed over the whole chunk is, with probability
    ``prob``, composed with the held part moved by ``d ~ N(0, diag(sx, sx, sz))`` (clipped to
    ``max_norm``) and its chunk's positions moved by ``-d``, which is what brings a part held
    ``d`` off in the hand along the demonstrated path.
    """

    def __init__(self, store: DemoStore | str | Path, composer, skills: list[str] | None = None, horizon: int = 16,
                 n_obs_steps: int = 2, n_action_steps: int = 8, episodes: np.ndarray | None = None,
                 augment=None, seed: int = 0, relative: bool = False,
                 held_offset: tuple[float, float, float, float] | None = None):
        store = store if isinstance(store, DemoStore) else DemoStore(store)
        self.spec = store_furniture(store)
        self.composer, self.augment, self.seed = composer, augment, seed
        self.n_obs_steps, self.horizon = n_obs_steps, horizon
        q = store.step_array("query").astype(np.int64)
        wanted = [Skill.parse(s) for s in (skills or [s.name.lower() for s in Skill])]
        idx = []
        seg_start = np.zeros(len(q), dtype=np.int64)
        seg_len = np.ones(len(q), dtype=np.int64)
        for sk in wanted:
            segs = segments(store.episode_ends, q[:, 0], int(sk), None, episodes)
            for a, b in segs:
                seg_start[a:b], seg_len[a:b] = a, b - a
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
        if relative:
            self.action = relative_actions(self.action, self.agent)
        last = rows[:, n_obs_steps - 1]
        self.held_offset = held_offset
        self.held_part = q[last, 1]
        self.can_shift = (q[last, 0] == int(Skill.INSERT)) & (self.action[..., 9] > 0).all(-1)
        self.progress = ((last - seg_start[last]) / np.maximum(seg_len[last] - 1, 1)).astype(np.float32)
        self.part_poses = store.step_array("part_poses")[last]
        self.ee_pos, self.ee_quat = store.step_array("ee_pos")[last], store.step_array("ee_quat")[last]
        self.width = np.maximum(store.step_array("gripper_width")[last, 0], 0.0)
        self._calls = 0

    def __len__(self) -> int:
        return len(self.action)

    def cloud(self, i: int, rng: np.random.Generator, shift: np.ndarray | None = None) -> np.ndarray:
        poses = self.part_poses[i]
        if shift is not None:
            poses = poses.copy()
            poses[self.held_part[i], :3] += shift
        pc = self.composer.compose(poses, self.ee_pos[i], self.ee_quat[i], float(self.width[i]), rng=rng)
        pts = np.asarray(pc.points, dtype=np.float32)
        return self.augment(pts, rng) if self.augment is not None else pts

    def _held_shift(self, i: int, rng: np.random.Generator) -> np.ndarray | None:
        if self.held_offset is None or not self.can_shift[i]:
            return None
        sx, sz, max_norm, prob = self.held_offset
        if rng.random() >= prob:
            return None
        d = rng.normal(size=3) * np.array([sx, sx, sz])
        n = float(np.linalg.norm(d))
        return d * min(1.0, max_norm / n) if n > 0 else d

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        self._calls += 1
        rng = np.random.default_rng([self.seed, int(i), self._calls])
        shift = self._held_shift(i, rng)
        action = self.action[i]
        if shift is not None:
            action = action.copy()
            action[:, :3] -= shift.astype(np.float32)
        return {"points": self.cloud(i, rng, shift), "agent": self.agent[i], "action": action,
                "progress": self.progress[i]}

    def fit_normalizers(self, n_clouds: int = 256, seed: int = 0) -> dict[str, Normalizer]:
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(self), size=min(n_clouds, len(self)), replace=False)
        pts = np.concatenate([self.cloud(int(i), rng) for i in pick])
        return {"points": Normalizer.fit(pts), "agent": Normalizer.fit(self.agent), "action": Normalizer.fit(self.action)}


class CloudChunkModel(torch.nn.Module):
    """What BC and DP3 share: the ``points`` / ``agent`` / ``action`` normalisers, saving and
    rebuilding from a checkpoint's meta, the input checks, and the *progress head*: a small MLP on
    the policy's observation features that regresses how far into the skill the observation is
    (``progress`` in [0, 1], weighted by ``cfg.progress_weight`` in the loss). It is the baselines'
    learned termination: a real robot has no success predicate to end a skill on. Subclasses set
    ``config_cls`` and call :meth:`_build_progress_head` with their feature width.
    """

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
        config = dict(meta["config"])
        config.setdefault("progress_weight", 0.0)  # saved before the progress head existed: it has none
        return cls(from_dict(cls.config_cls, config),
                   {k: Normalizer.from_state_dict(v) for k, v in meta["normalizers"].items()})

    def normalized_inputs(self, points: torch.Tensor, agent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Check ``points (B, N, 3)`` and ``agent (B, n_obs, 10 + n_skills)``, return them normalised."""
        want = (self.cfg.n_obs_steps, EE_DIM + N_SKILLS)
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got shape {tuple(points.shape)}")
        if agent.dim() != 3 or tuple(agent.shape[1:]) != want:
            raise ValueError(f"agent state must be (B, {want[0]}, {want[1]}), got shape {tuple(agent.shape)}")
        return self.normalizers["points"].normalize(points), self.normalizers["agent"].normalize(agent)

    def _build_progress_head(self, feat_dim: int, hidden: int = 64) -> None:
        """The head, when ``cfg.progress_weight`` > 0 (a model without one has no learned termination)."""
        self.progress_head = None
        if self.cfg.progress_weight:
            self.progress_head = torch.nn.Sequential(torch.nn.Linear(feat_dim, hidden), torch.nn.ReLU(),
                                                     torch.nn.Linear(hidden, 1))

    def progress_from_features(self, z: torch.Tensor) -> torch.Tensor:
        """``z (B, feat_dim)`` observation features -> ``(B,)`` progress in [0, 1] (zeros without a head)."""
        if self.progress_head is None:
            return z.new_zeros(z.shape[0])
        return torch.sigmoid(self.progress_head(z)[:, 0])

    def progress_loss(self, z: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """MSE of the progress head against ``batch["progress"] (B,)``; zero without the target."""
        if "progress" not in batch or self.progress_head is None:
            return z.new_zeros(())
        return F.mse_loss(self.progress_from_features(z), batch["progress"].to(z.dtype))
