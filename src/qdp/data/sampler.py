"""Training access to a demonstration store: windows, skill filters, splits, normalisation.

Windows follow Diffusion Policy's sequence sampler: every start index of a ``horizon``-long
window inside a segment, allowing ``pad_before = n_obs_steps - 1`` steps before the segment
and ``pad_after = n_action_steps - 1`` after it; out-of-segment steps repeat the segment's
first / last step. A *segment* is a whole episode, or -- with a skill filter -- each
contiguous run of steps whose query has that skill (each skill's decoder trains on its own
segments). ``cap`` keeps only the first ``cap`` steps of every segment of a skill (the paper
cuts screw segments to 50 steps for encoder training).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from qdp.assembly.skills import Skill
from qdp.common.files import write_json_atomic
from qdp.data.store import DemoStore


def segments(episode_ends: np.ndarray, skills: np.ndarray | None = None, skill: int | None = None,
             caps: dict[int, int] | None = None, episodes: np.ndarray | None = None) -> np.ndarray:
    """``(S, 2)`` [start, end) of the segments to sample from.

    Args:
        episode_ends: ``(E,)`` store episode ends.
        skills: ``(T,)`` skill id of every step (the query's first entry); needed for
            ``skill`` and ``caps``.
        skill: keep only runs of this skill (None: whole episodes, all skills).
        caps: ``{skill id: max steps}`` applied to every run of that skill.
        episodes: optional ``(E,)`` bool mask of episodes to use (a split).
    """
    out = []
    starts = np.concatenate([[0], episode_ends[:-1]])
    for e, (a, b) in enumerate(zip(starts, episode_ends)):
        if episodes is not None and not episodes[e]:
            continue
        if skills is None or (skill is None and not caps):
            out.append((a, b))
            continue
        s = skills[a:b]
        change = np.flatnonzero(np.diff(s)) + 1
        bounds = np.concatenate([[0], change, [len(s)]])
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            sk = int(s[lo])
            if skill is not None and sk != skill:
                continue
            if caps and sk in caps:
                hi = min(hi, lo + caps[sk])
            out.append((a + lo, a + hi))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def window_indices(segs: np.ndarray, horizon: int, pad_before: int = 0, pad_after: int = 0) -> np.ndarray:
    """``(N, 4)`` [buffer_start, buffer_end, sample_start, sample_end] per window, as in
    Diffusion Policy's ``create_indices``."""
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    rows = []
    for start, end in segs:
        L = int(end - start)
        if L <= 0:
            continue
        for idx in range(-pad_before, L - horizon + pad_after + 1):
            b0, b1 = max(idx, 0), min(idx + horizon, L)
            s0 = b0 - idx
            rows.append((start + b0, start + b1, s0, s0 + (b1 - b0)))
    return np.array(rows, dtype=np.int64).reshape(-1, 4)


def split_episodes(n_episodes: int, val_ratio: float = 0.05, seed: int = 0) -> np.ndarray:
    """``(E,)`` bool mask of validation episodes (a seeded choice; at least one when asked
    for and more than one episode exists)."""
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must be in [0, 1), got {val_ratio}")
    mask = np.zeros(n_episodes, dtype=bool)
    n_val = int(round(n_episodes * val_ratio))
    if val_ratio > 0 and n_episodes > 1:
        n_val = max(1, min(n_val, n_episodes - 1))
    if n_val:
        mask[np.random.default_rng(seed).choice(n_episodes, size=n_val, replace=False)] = True
    return mask


class SequenceSampler:
    """Fixed-length windows of per-step arrays of a store, loaded into memory.

    Args:
        store: the store (or its path).
        keys: per-step keys to return.
        horizon: window length (Diffusion Policy: 16).
        n_obs_steps, n_action_steps: set the padding at segment edges (2 and 8).
        skill: restrict to the segments of one skill (name or id).
        caps: ``{skill: max steps}`` per segment, e.g. ``{"screw": 50}``.
        episodes: ``(E,)`` bool mask (e.g. ``~split_episodes(...)`` for training).
    """

    def __init__(self, store: DemoStore | str | Path, keys: list[str], horizon: int = 16, n_obs_steps: int = 2,
                 n_action_steps: int = 8, skill: str | int | None = None, caps: dict | None = None,
                 episodes: np.ndarray | None = None):
        store = store if isinstance(store, DemoStore) else DemoStore(store)
        if store.n_episodes == 0:
            raise ValueError(f"{store.path} holds no episodes")
        self.keys = list(keys)
        self.horizon = horizon
        sk = None if skill is None else int(Skill.parse(skill))
        caps_ids = {int(Skill.parse(k)): int(v) for k, v in (caps or {}).items()}
        skills = store.step_array("query")[:, 0] if (sk is not None or caps_ids) else None
        self.segments = segments(store.episode_ends, skills, sk, caps_ids, episodes)
        self.indices = window_indices(self.segments, horizon, n_obs_steps - 1, n_action_steps - 1)
        self.data = {k: store.step_array(k) for k in self.keys}

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        b0, b1, s0, s1 = self.indices[i]
        out = {}
        for k, arr in self.data.items():
            x = arr[b0:b1]
            if s0 > 0 or s1 < self.horizon:
                pad_front = np.repeat(x[:1], s0, axis=0)
                pad_back = np.repeat(x[-1:], self.horizon - s1, axis=0)
                x = np.concatenate([pad_front, x, pad_back], axis=0)
            out[k] = x
        return out


# ------------------------------------------------------------------------ normalisation
def stats_path(store_path: str | Path) -> Path:
    """Where a store's normalisation statistics live: ``<store>.norm.json`` beside it."""
    return Path(str(Path(store_path)).rstrip("/") + ".norm.json")


def compute_stats(store: DemoStore, keys: list[str]) -> dict:
    """Per-key min, max, mean and std over every committed step (feature-wise)."""
    out = {"store_steps": store.n_steps, "store_episodes": store.n_episodes, "keys": {}}
    for k in keys:
        x = store.step_array(k).astype(np.float64).reshape(store.n_steps, -1)
        out["keys"][k] = {
            "shape": list(store.step_specs[k].shape),
            "min": x.min(0).tolist(), "max": x.max(0).tolist(),
            "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
        }
    return out


def load_or_compute_stats(store_path: str | Path, keys: list[str]) -> dict:
    """Statistics saved beside the store, recomputed (and saved) when missing, stale (the
    store grew) or lacking a key. Written atomically."""
    store = DemoStore(store_path)
    p = stats_path(store_path)
    if p.is_file():
        try:
            st = json.loads(p.read_text())
            if (st.get("store_steps") == store.n_steps and st.get("store_episodes") == store.n_episodes
                    and all(k in st["keys"] for k in keys)):
                return st
        except (json.JSONDecodeError, KeyError):
            pass  # unreadable: recompute below
    st = compute_stats(store, sorted(set(keys) | set(_keys_in(p))))
    write_json_atomic(p, st, indent=None)
    return st


def _keys_in(p: Path) -> list[str]:
    try:
        return list(json.loads(p.read_text())["keys"])
    except Exception:
        return []
