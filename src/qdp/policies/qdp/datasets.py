"""Training data of the QDP low level, read from a demonstration store.

* :class:`EncoderDataset` — one step per item: a synthetic scene cloud composed from the stored
  part poses and gripper state (so clouds cost no rendering), the end-effector state, the query
  and the queried ground-truth states. Trained on the steps of all skills, screw segments capped
  at ``screw_cap`` steps (the paper's 50).
* :class:`DecoderDataset` — windows of one skill: ``cond (n_obs_steps, cond_dim)`` of true
  queried states and ``action (horizon, 10)``, with Diffusion Policy's edge padding.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch.utils.data import Dataset

from qdp.assembly.furniture import FurnitureSpec, get_furniture
from qdp.assembly.skills import Skill
from qdp.data.sampler import segments, window_indices
from qdp.data.store import DemoStore
from qdp.models import Normalizer
from qdp.policies.qdp.decoder import features
from qdp.policies.qdp.states import condition_vector, ee_state, part_rotation, queried_targets


class Composer(Protocol):
    """What the encoder data needs of a cloud source (``qdp.perception.SyntheticCloud``)."""

    n_points: int

    def compose(self, part_poses: np.ndarray, ee_pos: np.ndarray, ee_quat: np.ndarray, gripper_width: float,
                rng: np.random.Generator | None = None): ...


def store_furniture(store: DemoStore) -> FurnitureSpec:
    name = store.attrs.get("furniture")
    if not name:
        raise ValueError(f"{store.path} does not record its furniture")
    return get_furniture(name)


def target_matrix(targets: dict[str, np.ndarray], ee_pos: np.ndarray, frame: str = "world") -> np.ndarray:
    """``[P_i, R_i, P_j]`` per step ``(N, 3 + rot_dim + 3)``, positions relative to ``ee_pos (N, 3)``
    in the ``ee`` frame (what the encoder's target normaliser sees)."""
    o = ee_pos if frame == "ee" else np.zeros_like(ee_pos)
    return np.concatenate([targets["part_pos"] - o, targets["part_rot"], targets["contact_pos"] - o], -1)


def within_range(targets: dict[str, np.ndarray], ee_pos: np.ndarray, target: Normalizer, bound: float,
                 frame: str = "world") -> np.ndarray:
    """``(N,)`` bool: the step's targets normalised by ``target`` lie in ``[-bound, bound]``
    (the contact only where the query has one)."""
    y = target.normalize(torch.as_tensor(target_matrix(targets, ee_pos, frame), dtype=torch.float32)).numpy()
    y[targets["contact_mask"] == 0, -3:] = 0.0
    return np.abs(y).max(-1) <= bound


class EncoderDataset(Dataset):
    """Items: ``points (N, 3)``, ``ee (10,)``, ``query (3,)`` int64, ``part_pos (3,)``,
    ``part_rot (rot_dim,)``, ``contact_pos (3,)``, ``contact_mask ()`` — float32, metres.

    Args:
        store: the demonstrations. composer: makes the cloud of a step. rotation: ``rotinv`` | ``quat``.
        episodes: ``(E,)`` bool mask (a split). screw_cap: max steps kept per screw segment.
        augment: callable ``(points (N, 3), rng) -> points`` applied to every cloud, or None.
        seed: base of the per-item random streams (item ``i`` of epoch-free sampling uses
            ``seed + i`` mixed with a call counter, so workers do not repeat each other).
    """

    def __init__(self, store: DemoStore | str | Path, composer: Composer, rotation: str = "rotinv",
                 episodes: np.ndarray | None = None, screw_cap: int | None = 50, augment=None, seed: int = 0):
        store = store if isinstance(store, DemoStore) else DemoStore(store)
        self.spec = store_furniture(store)
        self.composer, self.augment, self.seed = composer, augment, seed
        q = store.step_array("query").astype(np.int64)
        caps = {int(Skill.SCREW): screw_cap} if screw_cap else None
        segs = segments(store.episode_ends, q[:, 0], None, caps, episodes)
        self.index = np.concatenate([np.arange(a, b) for a, b in segs]) if len(segs) else np.zeros(0, np.int64)
        if len(self.index) == 0:
            raise ValueError(f"{store.path}: no steps selected for the encoder")
        t = self.index
        self.query = q[t]
        self.part_poses = store.step_array("part_poses")[t]
        ee_pos, ee_quat = store.step_array("ee_pos")[t], store.step_array("ee_quat")[t]
        width = store.step_array("gripper_width")[t]
        self.ee_raw = (ee_pos, ee_quat, width)
        self.ee = ee_state(ee_pos, ee_quat, width).astype(np.float32)
        contacts = store.step_array("contact_poses")[t]
        tg = queried_targets(self.spec, self.query, self.part_poses, contacts, rotation)
        self.targets = {k: v.astype(np.float32) for k, v in tg.items()}
        # every part's and contact's state, for the w/o query ablation's joint estimate
        P = self.spec.n_parts
        self.all_part_pos = self.part_poses[:, :, :3].astype(np.float32)
        self.all_part_rot = part_rotation(self.spec, np.broadcast_to(np.arange(P), (len(t), P)),
                                          self.part_poses[:, :, 3:], rotation).astype(np.float32)
        self.all_contact_pos = contacts[:, :, :3].astype(np.float32)
        self._calls = 0

    def __len__(self) -> int:
        return len(self.index)

    def keep_within(self, target: Normalizer, bound: float = 1.5, frame: str = "world") -> int:
        """Drop the steps whose queried targets, normalised by ``target`` (in ``frame``), leave
        ``[-bound, bound]`` anywhere (the contact only where the query has one). Used on on-policy
        states: a tabletop lifted off the table or a leg lying down lies far outside the range of
        the demonstrations — where the decoders have no data either — and a squared loss of such
        outliers would swamp everything else. Returns the number of steps dropped."""
        tg = self.targets
        keep = within_range(tg, self.ee[:, :3], target, bound, frame)
        n = int((~keep).sum())
        if keep.all():
            return 0
        if not keep.any():
            raise ValueError(f"no step of this store lies within {bound} of the normalised target range")
        self.index, self.query, self.part_poses = self.index[keep], self.query[keep], self.part_poses[keep]
        self.ee_raw = tuple(a[keep] for a in self.ee_raw)
        self.ee = self.ee[keep]
        self.targets = {k: v[keep] for k, v in tg.items()}
        self.all_part_pos, self.all_part_rot = self.all_part_pos[keep], self.all_part_rot[keep]
        self.all_contact_pos = self.all_contact_pos[keep]
        return n

    def cloud(self, i: int, rng: np.random.Generator) -> np.ndarray:
        ee_pos, ee_quat, width = self.ee_raw
        pc = self.composer.compose(self.part_poses[i], ee_pos[i], ee_quat[i], max(float(width[i, 0]), 0.0), rng=rng)
        pts = np.asarray(getattr(pc, "points", pc), dtype=np.float32)
        if self.augment is not None:
            pts = self.augment(pts, rng)
        return pts

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        self._calls += 1
        rng = np.random.default_rng([self.seed, int(i), self._calls])
        return {
            "points": self.cloud(i, rng),
            "ee": self.ee[i],
            "query": self.query[i],
            "part_pos": self.targets["part_pos"][i],
            "part_rot": self.targets["part_rot"][i],
            "contact_pos": self.targets["contact_pos"][i],
            "contact_mask": np.float32(self.targets["contact_mask"][i]),
            "all_part_pos": self.all_part_pos[i],
            "all_part_rot": self.all_part_rot[i],
            "all_contact_pos": self.all_contact_pos[i],
        }

    def fit_normalizers(self, n_clouds: int = 256, seed: int = 0, frame: str = "world") -> dict[str, Normalizer]:
        """Min-max statistics of the clouds, end-effector states and targets, in ``frame``
        (``ee``: points and positions relative to the end-effector position)."""
        if frame not in ("world", "ee"):
            raise ValueError(f"unknown encoder frame {frame!r}; choose 'world' or 'ee'")
        rng = np.random.default_rng(seed)
        idx = rng.choice(len(self), size=min(n_clouds, len(self)), replace=False)
        o = self.ee[:, :3] if frame == "ee" else np.zeros_like(self.ee[:, :3])
        pts = np.concatenate([self.cloud(int(i), rng) - o[int(i)] for i in idx])
        tgt = target_matrix(self.targets, self.ee[:, :3], frame)
        # contacts of queries without one are zeros: fit their range on queries that have one
        has = self.targets["contact_mask"] > 0
        if has.any():
            tgt[~has, -3:] = tgt[has, -3:][0]
        return {"points": Normalizer.fit(pts), "ee": Normalizer.fit(self.ee), "target": Normalizer.fit(tgt)}


class DecoderDataset(Dataset):
    """Items: ``cond (n_obs_steps, cond_dim)`` and ``action (horizon, 10)``, float32.

    Windows over the segments of one ``skill``, Diffusion Policy's padding (``n_obs_steps - 1``
    before, ``n_action_steps - 1`` after), the segment's query fixed within the window.
    """

    def __init__(self, store: DemoStore | str | Path, skill: str | int, horizon: int = 16, n_obs_steps: int = 2,
                 n_action_steps: int = 8, rotation: str = "rotinv", episodes: np.ndarray | None = None,
                 cap: int | None = None):
        store = store if isinstance(store, DemoStore) else DemoStore(store)
        self.spec = store_furniture(store)
        self.skill = Skill.parse(skill)
        self.n_obs_steps = n_obs_steps
        q = store.step_array("query").astype(np.int64)
        caps = {int(self.skill): cap} if cap else None
        segs = segments(store.episode_ends, q[:, 0], int(self.skill), caps, episodes)
        if len(segs) == 0:
            raise ValueError(f"{store.path}: no {self.skill.name.lower()} segments in the selected episodes")
        idx = window_indices(segs, horizon, n_obs_steps - 1, n_action_steps - 1)
        # per-step conditioning and actions, then gathered per window with edge padding
        tg = queried_targets(self.spec, q, store.step_array("part_poses"), store.step_array("contact_poses"), rotation)
        ee = ee_state(store.step_array("ee_pos"), store.step_array("ee_quat"), store.step_array("gripper_width"))
        cond = condition_vector(tg["part_pos"], tg["part_rot"], tg["contact_pos"], ee).astype(np.float32)
        act = store.step_array("action").astype(np.float32)
        rows = np.empty((len(idx), horizon), dtype=np.int64)
        for n, (b0, b1, s0, s1) in enumerate(idx):
            r = np.arange(b0, b1)
            rows[n] = np.concatenate([np.full(s0, b0), r, np.full(horizon - s1, b1 - 1)])
        self.cond = cond[rows[:, :n_obs_steps]]
        self.action = act[rows]
        self.n_segments = len(segs)

    def __len__(self) -> int:
        return len(self.action)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return {"cond": self.cond[i], "action": self.action[i]}

    def fit_normalizers(self, cfg=None) -> dict[str, Normalizer]:
        """Statistics of what the decoder's network sees (:func:`~qdp.policies.qdp.decoder.features`)."""
        if cfg is None:
            return {"cond": Normalizer.fit(self.cond), "action": Normalizer.fit(self.action)}

        c, a = features(cfg, torch.from_numpy(self.cond), torch.from_numpy(self.action))
        return {"cond": Normalizer.fit(c.numpy()), "action": Normalizer.fit(a.numpy())}
