"""The demonstration store: a Zarr (v3) group in Diffusion Policy's replay-buffer layout.

Layout::

    <store>/
      zarr.json            attrs: schema, schema_version, sim_version, furniture, robot,
                           randomness, jitter, collection settings
      data/<key>           per-step arrays, concatenated over episodes, (T, ...)
      meta/episode_ends    (E,) int64: end index (exclusive) of each episode in data/
      meta/episode_<key>   (E, ...) per-episode values (seed, order, success, randomness)
      meta/attempt_seed    (A,) every seed a collection attempted (kept or not), for resume
      meta/attempt_success (A,) bool

Per-step keys (:data:`STEP_KEYS`): robot proprioception, the absolute action and
FurnitureBench's delta action, the full simulator state (from which any observation can be
regenerated), all part and contact poses, finger contacts, thread engagement, the query
(skill, part, contact) and the sub-task-transition flag.

Crash safety. Zarr's local store writes every chunk and metadata file atomically (temporary
file and rename). An episode is appended data first, per-episode metadata next and
``meta/episode_ends`` last: that write is the commit. Rows past the last commit belong to an
episode in flight when the writer died; :class:`DemoWriter` drops them when it reopens the
store. Nothing committed is ever rewritten except the chunk shared with the next episode,
whose atomic rewrite keeps the old values. A store of another schema or simulator version, or
a malformed one (missing arrays, inconsistent lengths, unreadable chunks), raises
:class:`StoreError` and is left untouched.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qdp import SIM_VERSION, __version__

SCHEMA = "qdp.demonstrations"
SCHEMA_VERSION = 1
CHUNK_STEPS = 2048
RANDOMNESS_CODES = {"low": 0, "med": 1, "high": 2}


class StoreError(RuntimeError):
    """The store cannot be used as asked (wrong schema/version, malformed, mismatched)."""


@dataclass(frozen=True)
class KeySpec:
    shape: tuple[int, ...]
    dtype: str


def step_keys(n_parts: int, n_contacts: int, state_size: int) -> dict[str, KeySpec]:
    """Shapes (after the time axis) and dtypes of the per-step arrays."""
    return {
        "ee_pos": KeySpec((3,), "float32"),
        "ee_quat": KeySpec((4,), "float32"),
        "ee_vel": KeySpec((6,), "float32"),
        "gripper_width": KeySpec((1,), "float32"),
        "joint_pos": KeySpec((7,), "float32"),
        "joint_vel": KeySpec((7,), "float32"),
        "action": KeySpec((10,), "float32"),
        "action_delta": KeySpec((8,), "float32"),
        "sim_state": KeySpec((state_size,), "float64"),
        "part_poses": KeySpec((n_parts, 7), "float64"),
        "contact_poses": KeySpec((n_contacts, 7), "float64"),
        "finger_contact": KeySpec((n_parts, 2), "bool"),
        "engaged": KeySpec((n_contacts,), "int8"),
        "query": KeySpec((3,), "int16"),
        "transition": KeySpec((), "bool"),
    }


def episode_keys(max_legs: int) -> dict[str, KeySpec]:
    return {
        "seed": KeySpec((), "int64"),
        "order": KeySpec((max_legs, 2), "int16"),
        "success": KeySpec((), "bool"),
        "randomness": KeySpec((), "int8"),
        "length": KeySpec((), "int64"),
    }


def _import_zarr():
    import zarr

    return zarr


def _check_header(attrs: dict, path: Path, expect: dict | None) -> None:
    if attrs.get("schema") != SCHEMA:
        raise StoreError(f"{path} is not a qdp demonstration store (schema {attrs.get('schema')!r})")
    if attrs.get("schema_version") != SCHEMA_VERSION:
        raise StoreError(
            f"{path} was written with store schema version {attrs.get('schema_version')}, this qdp reads "
            f"version {SCHEMA_VERSION}; re-collect it with this version or use the qdp release that wrote it"
        )

    if attrs.get("sim_version") != SIM_VERSION:
        raise StoreError(
            f"{path} was recorded with simulator {attrs.get('sim_version')!r}, this qdp simulates "
            f"{SIM_VERSION!r}: its saved states would not replay; re-collect it"
        )
    for k, v in (expect or {}).items():
        if attrs.get(k) != v:
            raise StoreError(f"{path} holds {k}={attrs.get(k)!r}, but {v!r} was asked for; use another output path")


class DemoStore:
    """Validating read access to a demonstration store (never writes).

    Args:
        path: the store folder.
        check_chunks: read every chunk once to detect corrupt or truncated files.
    """

    def __init__(self, path: str | Path, check_chunks: bool = False):
        self.path = Path(path)
        zarr = _import_zarr()
        if not (self.path / "zarr.json").is_file():
            raise StoreError(f"{self.path} is not a Zarr store (no zarr.json); check the path")
        try:
            self.root = zarr.open_group(str(self.path), mode="r")
        except Exception as e:  # unreadable metadata
            raise StoreError(f"{self.path}: cannot open the store ({e})") from e
        self.attrs = dict(self.root.attrs.asdict())
        _check_header(self.attrs, self.path, None)
        self.step_specs = {k: KeySpec(tuple(v[0]), v[1]) for k, v in self.attrs["step_keys"].items()}
        self.episode_specs = {k: KeySpec(tuple(v[0]), v[1]) for k, v in self.attrs["episode_keys"].items()}
        self._validate(check_chunks)

    def _array(self, name: str):
        try:
            return self.root[name]
        except KeyError:
            raise StoreError(f"{self.path} is malformed: the array {name!r} is missing") from None

    def _validate(self, check_chunks: bool) -> None:
        ends = self._read(self._array("meta/episode_ends"), "meta/episode_ends")
        if ends.ndim != 1 or (len(ends) and (np.any(np.diff(ends) <= 0) or ends[0] <= 0)):
            raise StoreError(f"{self.path} is malformed: meta/episode_ends is not strictly increasing")
        self.episode_ends = ends.astype(np.int64)
        n_steps = int(ends[-1]) if len(ends) else 0
        for k, spec in self.step_specs.items():
            a = self._array(f"data/{k}")
            if tuple(a.shape[1:]) != spec.shape or str(a.dtype) != spec.dtype:
                raise StoreError(f"{self.path} is malformed: data/{k} has shape {a.shape} {a.dtype}, expected (T, {spec.shape}) {spec.dtype}")
            if a.shape[0] < n_steps:
                raise StoreError(f"{self.path} is malformed: data/{k} has {a.shape[0]} steps, episode_ends says {n_steps}")
            if check_chunks:
                self._read(a, f"data/{k}")
        for k in self.episode_specs:
            a = self._array(f"meta/episode_{k}")
            if a.shape[0] < len(ends):
                raise StoreError(f"{self.path} is malformed: meta/episode_{k} has {a.shape[0]} rows for {len(ends)} episodes")
            if check_chunks:
                self._read(a, f"meta/episode_{k}")

    def _read(self, arr, name: str, sl=slice(None)) -> np.ndarray:
        try:
            return np.asarray(arr[sl])
        except Exception as e:
            raise StoreError(f"{self.path}: cannot read {name} ({type(e).__name__}: {e}); the store is corrupt") from e

    # ------------------------------------------------------------------ reading
    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if self.n_episodes else 0

    def episode_slice(self, k: int) -> slice:
        if not 0 <= k < self.n_episodes:
            raise IndexError(f"episode {k} out of range: the store has {self.n_episodes} episodes")
        start = int(self.episode_ends[k - 1]) if k > 0 else 0
        return slice(start, int(self.episode_ends[k]))

    def step_array(self, key: str, sl: slice | None = None) -> np.ndarray:
        """``data/<key>`` over the committed steps (or a slice of them)."""
        if key not in self.step_specs:
            raise KeyError(f"unknown per-step key {key!r}; the store has {sorted(self.step_specs)}")
        sl = sl or slice(0, self.n_steps)
        return self._read(self.root[f"data/{key}"], f"data/{key}", sl)

    def episode_array(self, key: str) -> np.ndarray:
        if key not in self.episode_specs:
            raise KeyError(f"unknown per-episode key {key!r}; the store has {sorted(self.episode_specs)}")
        return self._read(self.root[f"meta/episode_{key}"], f"meta/episode_{key}", slice(0, self.n_episodes))

    def episode(self, k: int) -> dict[str, np.ndarray]:
        sl = self.episode_slice(k)
        return {key: self.step_array(key, sl) for key in self.step_specs}


class DemoWriter:
    """Appends whole episodes to a store, creating it if needed (the only writer).

    Args:
        path: the store folder.
        header: attributes of a new store (furniture, robot, randomness, jitter, collection
            settings); when the store exists they must match its own, or :class:`StoreError`.
        n_parts, n_contacts, state_size, max_legs: array shapes.
    """

    def __init__(self, path: str | Path, header: dict[str, Any], n_parts: int, n_contacts: int,
                 state_size: int, max_legs: int = 4):
        zarr = _import_zarr()

        self.path = Path(path)
        self.steps = step_keys(n_parts, n_contacts, state_size)
        self.eps = episode_keys(max_legs)
        self.max_legs = max_legs
        if (self.path / "zarr.json").is_file():
            existing = DemoStore(self.path)  # validates (raises before anything is written)
            match = {k: header[k] for k in ("furniture", "robot", "randomness") if k in header}
            _check_header(existing.attrs, self.path, match)
            if existing.attrs.get("jitter") != header.get("jitter"):
                raise StoreError(f"{self.path} was collected with jitter {existing.attrs.get('jitter')}, "
                                 f"not {header.get('jitter')}; use another output path")
            if "expert_version" in header and existing.attrs.get("expert_version") != header["expert_version"]:
                raise StoreError(f"{self.path} was collected by expert version {existing.attrs.get('expert_version')} "
                                 f"(None: before versions were recorded), the current expert is version "
                                 f"{header['expert_version']}; adding its episodes would mix two experts: use another "
                                 f"output path")
            for k, spec in self.steps.items():
                if existing.step_specs.get(k) != spec:
                    raise StoreError(f"{self.path}: data/{k} is {existing.step_specs.get(k)}, expected {spec}")
            self.root = zarr.open_group(str(self.path), mode="r+")
            self._truncate_uncommitted(existing)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.root = zarr.open_group(str(self.path), mode="w-")
            for k, s in self.steps.items():
                self.root.create_array(f"data/{k}", shape=(0,) + s.shape, chunks=(CHUNK_STEPS,) + s.shape, dtype=s.dtype)
            for k, s in self.eps.items():
                self.root.create_array(f"meta/episode_{k}", shape=(0,) + s.shape, chunks=(1024,) + s.shape, dtype=s.dtype)
            self.root.create_array("meta/episode_ends", shape=(0,), chunks=(1024,), dtype="int64")
            self.root.create_array("meta/attempt_seed", shape=(0,), chunks=(1024,), dtype="int64")
            self.root.create_array("meta/attempt_success", shape=(0,), chunks=(1024,), dtype="bool")
            attrs = {
                **header,
                "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "sim_version": SIM_VERSION,
                "qdp_version": __version__, "randomness_codes": RANDOMNESS_CODES,
                "step_keys": {k: [list(v.shape), v.dtype] for k, v in self.steps.items()},
                "episode_keys": {k: [list(v.shape), v.dtype] for k, v in self.eps.items()},
                "attempts_committed": 0,
            }
            self.root.attrs.update(attrs)
        self._n_eps = int(self.root["meta/episode_ends"].shape[0])
        self._n_steps = int(self.root["meta/episode_ends"][-1]) if self._n_eps else 0
        self._n_attempts = int(self.root.attrs["attempts_committed"])

    def _truncate_uncommitted(self, store: DemoStore) -> None:
        """Drop rows written by an append that never committed."""
        n_eps, n_steps = store.n_episodes, store.n_steps
        for k in self.steps:
            a = self.root[f"data/{k}"]
            if a.shape[0] != n_steps:
                a.resize((n_steps,) + a.shape[1:])
        for k in self.eps:
            a = self.root[f"meta/episode_{k}"]
            if a.shape[0] != n_eps:
                a.resize((n_eps,) + a.shape[1:])
        n_att = int(self.root.attrs["attempts_committed"])
        for k in ("attempt_seed", "attempt_success"):
            a = self.root[f"meta/{k}"]
            if a.shape[0] != n_att:
                a.resize((n_att,))

    @property
    def n_episodes(self) -> int:
        return self._n_eps

    def attempted_seeds(self) -> set[int]:
        return set(int(s) for s in self.root["meta/attempt_seed"][: self._n_attempts])

    def append(self, steps: dict[str, np.ndarray], episode: dict[str, Any], keep: bool = True) -> None:
        """Record one attempted episode; its steps are stored (and committed) when ``keep``."""
        if keep:
            T = None
            for k, spec in self.steps.items():
                if k not in steps:
                    raise ValueError(f"episode is missing per-step key {k!r}")
                x = np.asarray(steps[k])
                if x.shape[1:] != spec.shape:
                    raise ValueError(f"data/{k}: got shape {x.shape}, expected (T, {spec.shape})")
                T = x.shape[0] if T is None else T
                if x.shape[0] != T:
                    raise ValueError(f"data/{k} has {x.shape[0]} steps, other keys {T}")
            if not T:
                raise ValueError("cannot store an empty episode")
            a0, a1 = self._n_steps, self._n_steps + T
            for k, spec in self.steps.items():
                arr = self.root[f"data/{k}"]
                arr.resize((a1,) + spec.shape)
                arr[a0:a1] = np.asarray(steps[k]).astype(spec.dtype, copy=False)
            e = self._n_eps
            order = -np.ones((self.max_legs, 2), dtype=np.int16)
            for r, (i, j) in enumerate(episode["order"][: self.max_legs]):
                order[r] = (i, j)
            values = {
                "seed": episode["seed"], "order": order, "success": bool(episode["success"]),
                "randomness": RANDOMNESS_CODES[episode["randomness"]], "length": T,
            }
            for k, spec in self.eps.items():
                arr = self.root[f"meta/episode_{k}"]
                arr.resize((e + 1,) + spec.shape)
                arr[e] = np.asarray(values[k], dtype=spec.dtype)
            ends = self.root["meta/episode_ends"]
            ends.resize((e + 1,))
            ends[e] = a1  # the commit
            self._n_eps, self._n_steps = e + 1, a1
        n = self._n_attempts
        for k, v in (("attempt_seed", episode["seed"]), ("attempt_success", bool(episode["success"]))):
            arr = self.root[f"meta/{k}"]
            arr.resize((n + 1,))
            arr[n] = v
        self.root.attrs["attempts_committed"] = n + 1
        self._n_attempts = n + 1
