"""The demonstration store: a Zarr (v3) group in Diffusion Policy's replay-buffer layout.

Layout::

    <store>/
      zarr.json            attrs: schema, schema_version, sim_version, furniture, robot,
                           randomness, jitter, collection settings, and the commit record
      data/<key>           per-step arrays, concatenated over episodes, (T, ...)
      meta/episode_ends    (E,) int64: end index (exclusive) of each episode in data/
      meta/episode_<key>   (E, ...) per-episode values (seed, order, success, randomness)
      meta/attempt_seed    (A,) every seed a collection attempted (kept or not), for resume
      meta/attempt_success (A,) bool

Per-step keys (:data:`STEP_KEYS`): robot proprioception, the absolute action and
FurnitureBench's delta action, the full simulator state (from which any observation can be
regenerated), all part and contact poses, finger contacts, thread engagement, the query
(skill, part, contact) and the sub-task-transition flag.

Crash safety (schema version 2). What the store holds is what the **commit record** says: the
``commit`` attribute of the top-level ``zarr.json`` gives the committed numbers of episodes,
steps and attempts, and a CRC-32 of the committed values of every chunk of every array. An
append writes its rows into the arrays first (each chunk and each array's metadata is its own
atomic file write: Zarr writes a temporary file and renames it), makes them durable (``fsync``),
and then commits by one atomic replace of ``zarr.json`` (:func:`qdp.common.files.atomic_path`).
So a kill at any instant leaves the previous commit or the new one; rows past the commit are
ignored by readers and removed by :class:`DemoWriter` when it next opens the store, which also
clears the chunk shared with the dead append back to what an uninterrupted run would hold. A new
store is built in a hidden sibling folder and renamed into place, so a kill while creating it
leaves nothing (or the empty folder that was there). The writer checks every committed chunk
against its CRC before it writes anything: a store of another schema or simulator version, or a
malformed or corrupt one, raises :class:`StoreError` naming the file and the array, and is left
untouched. One writer at a time: the writer holds an exclusive lock on the store folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from qdp import SIM_VERSION, __version__
from qdp.common.files import TMP_MARK, atomic_path, fsync_dir, fsync_file

SCHEMA = "qdp.demonstrations"
SCHEMA_VERSION = 2
CHUNK_STEPS = 2048
META_CHUNK = 1024
RANDOMNESS_CODES = {"low": 0, "med": 1, "high": 2}
_CREATING = ".creating-"  # hidden sibling folder a new store is built in: .<name>.creating-<pid>

# Test instrumentation: when set, called as ``hook(kind, path)`` just before every change the
# writer makes on disk (kind: "write" or "delete" for a Zarr key, "commit" before the commit
# record's temporary file is written, "commit-rename" before it replaces zarr.json, "create-rename"
# before a new store's folder is renamed into place). A test makes the process exit there.
write_hook: Callable[[str, Path], None] | None = None


def _fire(kind: str, path: Path) -> None:
    h = write_hook
    if h is not None:
        h(kind, path)


class StoreError(RuntimeError):
    """The store cannot be used as asked (wrong schema/version, malformed, corrupt, mismatched)."""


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


ATTEMPT_KEYS = {"attempt_seed": KeySpec((), "int64"), "attempt_success": KeySpec((), "bool")}


def _import_zarr():
    import zarr

    return zarr


def _gather(coros: list, return_exceptions: bool = False) -> list:
    """Run Zarr coroutines concurrently on Zarr's event loop (one round trip for a batch)."""
    import asyncio

    from zarr.core.sync import sync

    async def run():
        return await asyncio.gather(*coros, return_exceptions=return_exceptions)

    return sync(run()) if coros else []


def _hooked_store_class():
    """A Zarr ``LocalStore`` that reports every write and delete (to :data:`write_hook`) and
    remembers the files it changed, so the writer can make them durable before it commits."""
    from zarr.storage import LocalStore

    class _HookedStore(LocalStore):
        def __init__(self, root, *, read_only: bool = False, log: dict | None = None):
            super().__init__(root, read_only=read_only)
            self.log = log if log is not None else {"written": set(), "folders": set()}

        def with_read_only(self, read_only: bool = False):
            return type(self)(self.root, read_only=read_only, log=self.log)

        def _note(self, kind: str, key: str) -> None:
            path = self.root / key
            _fire(kind, path)
            if kind == "write":
                self.log["written"].add(path)
            self.log["folders"].add(path.parent)

        async def _set(self, key, value, exclusive: bool = False):
            if exclusive and (self.root / key).exists():
                return None  # set_if_not_exists of a key that exists: no write
            self._note("write", key)
            return await super()._set(key, value, exclusive=exclusive)

        def set_sync(self, key, value):
            self._note("write", key)
            return super().set_sync(key, value)

        async def delete(self, key):
            self._note("delete", key)
            return await super().delete(key)

        def delete_sync(self, key):
            self._note("delete", key)
            return super().delete_sync(key)

        async def delete_dir(self, prefix):
            self._note("delete", prefix)
            return await super().delete_dir(prefix)

    return _HookedStore


def _check_header(attrs: dict, path: Path, expect: dict | None) -> None:
    if attrs.get("schema") != SCHEMA:
        raise StoreError(f"{path} is not a qdp demonstration store (schema {attrs.get('schema')!r})")
    if attrs.get("schema_version") != SCHEMA_VERSION:
        old = attrs.get("schema_version") == 1
        raise StoreError(
            f"{path} was written with store schema version {attrs.get('schema_version')}, this qdp reads "
            f"version {SCHEMA_VERSION}"
            + (" (version 1 had no commit record, so a kill could lock it or leave it inconsistent)" if old else "")
            + "; re-collect it with this version or use the qdp release that wrote it"
        )

    if attrs.get("sim_version") != SIM_VERSION:
        raise StoreError(
            f"{path} was recorded with simulator {attrs.get('sim_version')!r}, this qdp simulates "
            f"{SIM_VERSION!r}: its saved states would not replay; re-collect it"
        )
    for k, v in (expect or {}).items():
        if attrs.get(k) != v:
            raise StoreError(f"{path} holds {k}={attrs.get(k)!r}, but {v!r} was asked for; use another output path")


def _crc(x: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(x).reshape(-1).view(np.uint8))


def _chunk_file(path: Path, name: str, arr, i: int) -> Path:
    return path / name / arr.metadata.encode_chunk_key((i,) + (0,) * (arr.ndim - 1))


def check_out_path(path: str | Path) -> Path:
    """Refuse, with one clear sentence, an output path that can be neither created as a store
    nor resumed: a regular file, or a folder holding files that are not a store."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise StoreError(f"{path} is a file, not a store folder; give a new folder (or an existing store) as the output")
        if not (path / "zarr.json").is_file():
            entries = sorted(p.name for p in path.iterdir())
            if entries:
                shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
                raise StoreError(f"{path} is a folder holding other files ({shown}), not a demonstration store; "
                                 f"give a new or empty folder (or an existing store) as the output")
    else:
        for parent in path.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise StoreError(f"cannot create {path}: {parent} is a file, not a folder")
                break
    return path


class DemoStore:
    """Validating read access to a demonstration store (never writes).

    Only what the commit record holds is visible: rows an interrupted writer left past it are
    ignored.

    Args:
        path: the store folder.
        check_chunks: read every committed chunk once and compare it with its CRC in the commit
            record, to detect corrupt, truncated or missing files.
    """

    def __init__(self, path: str | Path, check_chunks: bool = False):
        self.path = Path(path)
        zarr = _import_zarr()
        if not (self.path / "zarr.json").is_file():
            raise StoreError(f"{self.path} is not a Zarr store (no zarr.json); check the path")
        try:
            self.root = zarr.open_group(str(self.path), mode="r")
            self.attrs = dict(self.root.attrs.asdict())
        except Exception as e:  # unreadable metadata
            raise StoreError(f"{self.path}: cannot open the store ({type(e).__name__}: {e})") from e
        _check_header(self.attrs, self.path, None)
        try:
            self.step_specs = {k: KeySpec(tuple(v[0]), v[1]) for k, v in self.attrs["step_keys"].items()}
            self.episode_specs = {k: KeySpec(tuple(v[0]), v[1]) for k, v in self.attrs["episode_keys"].items()}
            c = self.attrs["commit"]
            self.commit = {k: int(c[k]) for k in ("episodes", "steps", "attempts")}
            self.crc32 = {k: [int(x) for x in v] for k, v in c["crc32"].items()}
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise StoreError(f"{self.path} is malformed: its zarr.json lacks a valid header or commit record "
                             f"({type(e).__name__}: {e})") from None
        self._validate(check_chunks)

    # ---------------------------------------------------------------- validation
    def committed_rows(self) -> dict[str, int]:
        """Committed length of every array, by name."""
        E, T, A = self.commit["episodes"], self.commit["steps"], self.commit["attempts"]
        rows = {f"data/{k}": T for k in self.step_specs}
        rows.update({f"meta/episode_{k}": E for k in self.episode_specs})
        rows["meta/episode_ends"] = E
        rows.update({f"meta/{k}": A for k in ATTEMPT_KEYS})
        return rows

    def _arrays_of(self, names: list[str]) -> dict:
        zarr = _import_zarr()
        got = _gather([self.root._async_group.getitem(n) for n in names], return_exceptions=True)
        out = {}
        for name, a in zip(names, got):
            if isinstance(a, KeyError):
                raise StoreError(f"{self.path} is malformed: the array {name!r} is missing")
            if isinstance(a, BaseException):
                raise StoreError(f"{self.path}: cannot open the array {name!r} ({type(a).__name__}: {a}); "
                                 f"the store is corrupt")
            if not hasattr(a, "chunks") or not hasattr(a, "resize"):
                raise StoreError(f"{self.path} is malformed: {name!r} is not an array")
            out[name] = zarr.Array(a)
        return out

    def _validate(self, check_chunks: bool) -> None:
        E, T, A = self.commit["episodes"], self.commit["steps"], self.commit["attempts"]
        if min(E, T, A) < 0 or E > A or (E == 0) != (T == 0):
            raise StoreError(f"{self.path} is malformed: its commit record is inconsistent ({self.commit})")
        specs = {f"data/{k}": s for k, s in self.step_specs.items()}
        specs.update({f"meta/episode_{k}": s for k, s in self.episode_specs.items()})
        specs["meta/episode_ends"] = KeySpec((), "int64")
        specs.update({f"meta/{k}": s for k, s in ATTEMPT_KEYS.items()})
        rows = self.committed_rows()
        self.arrays = self._arrays_of(list(specs))
        for name, spec in specs.items():
            a = self.arrays[name]
            if tuple(a.shape[1:]) != spec.shape or str(a.dtype) != spec.dtype:
                raise StoreError(f"{self.path} is malformed: {name} has shape {a.shape} {a.dtype}, "
                                 f"expected (N, {spec.shape}) {spec.dtype}")
            if a.shape[0] < rows[name]:
                raise StoreError(f"{self.path} is malformed: {name} has {a.shape[0]} rows, the commit record "
                                 f"says {rows[name]}")
            crcs = self.crc32.get(name)
            if crcs is None or len(crcs) != -(-rows[name] // a.chunks[0]):
                raise StoreError(f"{self.path} is malformed: the commit record has no checksums for the "
                                 f"{rows[name]} rows of {name}")
        if check_chunks:
            self.verify_arrays()
        else:  # the index every read goes through: always checked (it is small)
            self.verify_arrays(["meta/episode_ends"])
        ends = self._read(self.arrays["meta/episode_ends"], "meta/episode_ends", slice(0, E))
        if len(ends) and (np.any(np.diff(ends) <= 0) or ends[0] <= 0 or int(ends[-1]) != T):
            raise StoreError(f"{self.path} is malformed: meta/episode_ends is not strictly increasing up to the "
                             f"{T} committed steps")
        self.episode_ends = ends.astype(np.int64)

    def verify_arrays(self, names: list[str] | None = None, batch_bytes: int = 1 << 28) -> None:
        """Decode every committed chunk of the arrays (all by default) and compare it with its CRC
        in the commit record; a corrupt, truncated or missing chunk raises :class:`StoreError`
        naming its file and array. Reads about ``batch_bytes`` of decoded data at a time."""
        rows = self.committed_rows()
        blocks = []  # (name, first chunk, end chunk)
        for name in names or list(self.arrays):
            a = self.arrays[name]
            row_bytes = a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64))
            per = max(1, batch_bytes // 8 // max(1, a.chunks[0] * row_bytes))
            n_chunks = len(self.crc32[name])
            blocks += [(name, i, min(n_chunks, i + per)) for i in range(0, n_chunks, per)]
        budget, group = 0, []
        for b in blocks + [None]:
            if b is not None:
                a = self.arrays[b[0]]
                size = (b[2] - b[1]) * a.chunks[0] * a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64))
            if group and (b is None or budget + size > batch_bytes):
                reads = [self.arrays[n].async_array.getitem(slice(i0 * self.arrays[n].chunks[0],
                                                                  min(i1 * self.arrays[n].chunks[0], rows[n])))
                         for n, i0, i1 in group]
                for (n, i0, i1), x in zip(group, _gather(reads, return_exceptions=True)):
                    self._check_block(n, i0, i1, x)
                budget, group = 0, []
            if b is not None:
                group.append(b)
                budget += size

    def _check_block(self, name: str, i0: int, i1: int, x) -> None:
        a, n, crcs = self.arrays[name], self.committed_rows()[name], self.crc32[name]
        C = a.chunks[0]
        for i in range(i0, i1):
            lo, hi = i * C, min((i + 1) * C, n)
            if isinstance(x, BaseException):  # find the chunk that does not decode
                try:
                    xi = np.asarray(a[lo:hi])
                except Exception as e:  # noqa: BLE001 -- codec errors name no file: we do
                    f = _chunk_file(self.path, name, a, i)
                    raise StoreError(f"{f}: chunk {i} (rows {lo}-{hi}) of {name} cannot be decoded "
                                     f"({type(e).__name__}: {e}); the store is corrupt and is not written "
                                     f"to: restore it or re-collect") from None
            else:
                xi = np.asarray(x)[lo - i0 * C: hi - i0 * C]
            if _crc(xi) != crcs[i]:
                f = _chunk_file(self.path, name, a, i)
                what = "is missing" if not f.exists() else "does not match its checksum"
                raise StoreError(f"{f}: chunk {i} (rows {lo}-{hi}) of {name} {what}; the store is corrupt "
                                 f"and is not written to: restore it or re-collect")
        if isinstance(x, BaseException):
            raise StoreError(f"{self.path}: {name} cannot be read ({type(x).__name__}: {x}); the store is corrupt")

    def _read(self, arr, name: str, sl=slice(None)) -> np.ndarray:
        try:
            return np.asarray(arr[sl])
        except Exception as e:
            raise StoreError(f"{self.path}: cannot read {name} ({type(e).__name__}: {e}); the store is corrupt "
                             f"(DemoStore(path, check_chunks=True) names the file)") from e

    # ------------------------------------------------------------------ reading
    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if self.n_episodes else 0

    @property
    def n_attempts(self) -> int:
        return self.commit["attempts"]

    def episode_slice(self, k: int) -> slice:
        if not 0 <= k < self.n_episodes:
            raise IndexError(f"episode {k} out of range: the store has {self.n_episodes} episodes")
        start = int(self.episode_ends[k - 1]) if k > 0 else 0
        return slice(start, int(self.episode_ends[k]))

    def step_array(self, key: str, sl: slice | None = None) -> np.ndarray:
        """``data/<key>`` over the committed steps (or a slice of them)."""
        if key not in self.step_specs:
            raise KeyError(f"unknown per-step key {key!r}; the store has {sorted(self.step_specs)}")
        start, stop, step = (sl or slice(0, self.n_steps)).indices(self.n_steps)
        return self._read(self.arrays[f"data/{key}"], f"data/{key}", slice(start, stop, step))

    def episode_array(self, key: str) -> np.ndarray:
        if key not in self.episode_specs:
            raise KeyError(f"unknown per-episode key {key!r}; the store has {sorted(self.episode_specs)}")
        return self._read(self.arrays[f"meta/episode_{key}"], f"meta/episode_{key}", slice(0, self.n_episodes))

    def attempt_array(self, key: str) -> np.ndarray:
        """``meta/attempt_<key>`` (``seed`` or ``success``) over the committed attempts."""
        name = f"meta/attempt_{key}"
        if name not in self.arrays:
            raise KeyError(f"unknown attempt key {key!r}; the store has seed, success")
        return self._read(self.arrays[name], name, slice(0, self.n_attempts))

    def episode(self, k: int) -> dict[str, np.ndarray]:
        sl = self.episode_slice(k)
        return {key: self.step_array(key, sl) for key in self.step_specs}


class DemoWriter:
    """Appends whole episodes to a store, creating it if needed (the only writer).

    Opening an existing store validates it completely (every committed chunk against its CRC)
    before anything is written, then removes what an interrupted append left past the commit.

    Args:
        path: the store folder (new, an empty folder, or an existing store).
        header: attributes of a new store (furniture, robot, randomness, jitter, collection
            settings); when the store exists they must match its own, or :class:`StoreError`.
        n_parts, n_contacts, state_size, max_legs: array shapes.
        durable: ``fsync`` every file an append wrote before committing it, so the commit also
            survives a power loss (a killed process loses nothing either way).
    """

    def __init__(self, path: str | Path, header: dict[str, Any], n_parts: int, n_contacts: int,
                 state_size: int, max_legs: int = 4, durable: bool = True):
        self.path = check_out_path(path)
        self.steps = step_keys(n_parts, n_contacts, state_size)
        self.eps = episode_keys(max_legs)
        self.max_legs = max_legs
        self.durable = durable
        self._lock_fd: int | None = None
        try:
            if (self.path / "zarr.json").is_file():
                existing = DemoStore(self.path)  # the header, shapes and commit record
                self._check_matches(existing, header)
                self._lock()
                existing.verify_arrays()  # every committed chunk, before anything is written
                self._open(existing)
                self._recover(existing)
            else:
                self._create(header)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ opening
    def _check_matches(self, existing: DemoStore, header: dict) -> None:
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
        for k, spec in self.eps.items():
            if existing.episode_specs.get(k) != spec:
                raise StoreError(f"{self.path}: meta/episode_{k} is {existing.episode_specs.get(k)}, expected {spec}")

    def _lock(self) -> None:
        import fcntl

        fd = os.open(str(self.path), os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreError(f"{self.path} is being written by another process; wait for it to finish or "
                             f"use another output path") from None
        except OSError:  # a file system without locks: go on unlocked
            pass
        self._lock_fd = fd

    def close(self) -> None:
        """Release the store's lock (the writer cannot append afterwards)."""
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        self.close()

    def _open_group(self, folder: Path, mode: str):
        zarr = _import_zarr()
        self._zstore = _hooked_store_class()(folder)
        return zarr.open_group(store=self._zstore, mode=mode)

    def _open(self, existing: DemoStore) -> None:
        self.root = self._open_group(self.path, "r+")
        self._doc = json.loads((self.path / "zarr.json").read_text())
        self._attrs = dict(self._doc["attributes"])
        self._n_eps, self._n_steps = existing.commit["episodes"], existing.commit["steps"]
        self._n_attempts = existing.commit["attempts"]
        self._crc32 = {k: list(v) for k, v in existing.crc32.items()}
        self._arrays = _reopen(self.root, list(existing.arrays))

    def _create(self, header: dict) -> None:
        parent, name = self.path.parent, self.path.name
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StoreError(f"cannot create {self.path} ({e.strerror or e})") from None
        _remove_stale_creations(parent, name)
        tmp = parent / f".{name}{_CREATING}{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        try:
            self._build(tmp, header)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _fire("create-rename", self.path)
        try:
            os.rename(tmp, self.path)  # atomic; replaces an empty folder, fails on a non-empty one
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            raise StoreError(f"cannot create {self.path} ({e.strerror or e}): another process may have created "
                             f"it meanwhile") from None
        if self.durable:
            fsync_dir(parent)
        self._lock()
        self.root = self._open_group(self.path, "r+")
        self._arrays = _reopen(self.root, self._names())

    def _build(self, tmp: Path, header: dict) -> None:
        """The empty store, with its commit record, in the hidden folder ``tmp``."""
        root = self._open_group(tmp, "w-")
        for k, s in self.steps.items():
            root.create_array(f"data/{k}", shape=(0,) + s.shape, chunks=(CHUNK_STEPS,) + s.shape, dtype=s.dtype)
        for k, s in self.eps.items():
            root.create_array(f"meta/episode_{k}", shape=(0,) + s.shape, chunks=(META_CHUNK,) + s.shape, dtype=s.dtype)
        root.create_array("meta/episode_ends", shape=(0,), chunks=(META_CHUNK,), dtype="int64")
        for k, s in ATTEMPT_KEYS.items():
            root.create_array(f"meta/{k}", shape=(0,), chunks=(META_CHUNK,), dtype=s.dtype)
        self._doc = json.loads((tmp / "zarr.json").read_text())
        self._attrs = {
            **header,
            "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "sim_version": SIM_VERSION,
            "qdp_version": __version__, "randomness_codes": RANDOMNESS_CODES,
            "step_keys": {k: [list(v.shape), v.dtype] for k, v in self.steps.items()},
            "episode_keys": {k: [list(v.shape), v.dtype] for k, v in self.eps.items()},
        }
        self._n_eps = self._n_steps = self._n_attempts = 0
        self._crc32 = {name: [] for name in self._names()}
        self._commit(tmp, 0, 0, 0, self._crc32)  # the empty store's commit record, while it is still hidden
        if self.durable:
            for f in tmp.rglob("*"):
                if f.is_file():
                    fsync_file(f)
            for d in [tmp, *[d for d in tmp.rglob("*") if d.is_dir()]]:
                fsync_dir(d)

    def _names(self) -> list[str]:
        return ([f"data/{k}" for k in self.steps] + [f"meta/episode_{k}" for k in self.eps]
                + ["meta/episode_ends"] + [f"meta/{k}" for k in ATTEMPT_KEYS])

    def _rows(self) -> dict[str, int]:
        rows = {f"data/{k}": self._n_steps for k in self.steps}
        rows.update({f"meta/episode_{k}": self._n_eps for k in self.eps})
        rows["meta/episode_ends"] = self._n_eps
        rows.update({f"meta/{k}": self._n_attempts for k in ATTEMPT_KEYS})
        return rows

    def _recover(self, existing: DemoStore) -> None:
        """Bring every array back to its committed length, as an uninterrupted run leaves it."""
        for f in [*self.path.rglob("*.partial"), *self.path.rglob(f"*{TMP_MARK}*")]:
            with contextlib.suppress(OSError):
                f.unlink() if f.is_file() else shutil.rmtree(f)
        rows = {name: n for name, n in self._rows().items() if self._arrays[name].shape[0] != n}
        # 1. the committed chunk an interrupted append wrote into: clear its tail to the fill value
        clears = []
        for name, n in rows.items():
            a = self._arrays[name]
            end = min(a.shape[0], -(-n // a.chunks[0]) * a.chunks[0])
            if end > n:
                fill = np.full((end - n,) + a.shape[1:], a.fill_value, dtype=a.dtype)
                clears.append(a.async_array.setitem(slice(n, end), fill))
        _gather(clears)
        # 2. chunks that hold no committed row, then 3. the committed length
        dead = []
        for name in self._arrays:
            a, n = self._arrays[name], self._rows()[name]
            cdir = self.path / name / "c"
            for entry in sorted(cdir.iterdir()) if cdir.is_dir() else []:
                if entry.name.isdigit() and int(entry.name) >= -(-n // a.chunks[0]):
                    key = f"{name}/{a.metadata.encode_chunk_key((int(entry.name),) + (0,) * (a.ndim - 1))}"
                    if (self.path / key).is_file():
                        dead.append(key)
        _gather([self._zstore.delete(k) for k in dead])
        for key in dead:  # the empty folders of removed chunks (an uninterrupted run has none)
            d = (self.path / key).parent
            while d.name != "c" and d.is_dir() and not any(d.iterdir()):
                d.rmdir()
                d = d.parent
        _gather([self._arrays[k].async_array.resize((n,) + self._arrays[k].shape[1:]) for k, n in rows.items()])

    # ------------------------------------------------------------------ writing
    @property
    def n_episodes(self) -> int:
        return self._n_eps

    @property
    def n_attempts(self) -> int:
        return self._n_attempts

    def attempted_seeds(self) -> set[int]:
        return set(int(s) for s in self._arrays["meta/attempt_seed"][: self._n_attempts])

    def _write_rows(self, rows: dict[str, np.ndarray]) -> dict[str, list[int]]:
        """Write ``rows[name]`` after the committed rows of each array; return the CRCs the commit
        record will hold for those arrays (computed from what reads back)."""
        span = {}
        for name, values in rows.items():
            n0 = self._rows()[name]
            span[name] = (n0, n0 + len(values))
        arrs = {name: self._arrays[name].async_array for name in rows}
        _gather([arrs[k].resize((n1,) + arrs[k].shape[1:]) for k, (_, n1) in span.items()])
        _gather([arrs[k].setitem(slice(n0, n1), rows[k]) for k, (n0, n1) in span.items()])
        firsts = {k: n0 // arrs[k].chunks[0] for k, (n0, _) in span.items()}
        backs = _gather([arrs[k].getitem(slice(firsts[k] * arrs[k].chunks[0], n1)) for k, (_, n1) in span.items()])
        crc32 = {}
        for (k, (_, n1)), back in zip(span.items(), backs):
            C, i0 = arrs[k].chunks[0], firsts[k]
            back = np.asarray(back)
            crc32[k] = self._crc32[k][:i0] + [_crc(back[(i - i0) * C: min((i + 1) * C, n1) - i0 * C])
                                              for i in range(i0, -(-n1 // C))]
        return crc32

    def append(self, steps: dict[str, np.ndarray], episode: dict[str, Any], keep: bool = True) -> None:
        """Record one attempted episode; its steps are stored (and committed) when ``keep``.

        The episode (when kept) and the attempt are committed together by one atomic write.
        """
        if self._lock_fd is None:
            raise StoreError(f"{self.path}: this writer was closed")
        T = None
        if keep:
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
            order = -np.ones((self.max_legs, 2), dtype=np.int16)
            for r, (i, j) in enumerate(episode["order"][: self.max_legs]):
                order[r] = (i, j)
            values = {
                "seed": episode["seed"], "order": order, "success": bool(episode["success"]),
                "randomness": RANDOMNESS_CODES[episode["randomness"]], "length": T,
            }
        rows: dict[str, np.ndarray] = {}
        if keep:
            for k, spec in self.steps.items():
                rows[f"data/{k}"] = np.asarray(steps[k]).astype(spec.dtype, copy=False)
            for k, spec in self.eps.items():
                rows[f"meta/episode_{k}"] = np.asarray(values[k], dtype=spec.dtype)[None]
            rows["meta/episode_ends"] = np.array([self._n_steps + T], dtype=np.int64)
        rows["meta/attempt_seed"] = np.array([episode["seed"]], dtype=np.int64)
        rows["meta/attempt_success"] = np.array([bool(episode["success"])], dtype=bool)
        try:
            crc32 = {**self._crc32, **self._write_rows(rows)}
            self._make_durable()
            self._commit(self.path, self._n_eps + int(keep), self._n_steps + (T or 0), self._n_attempts + 1, crc32)
        except BaseException:
            # rows past the commit (or a commit of unknown outcome): reopen the store to go on
            self.close()
            raise
        self._crc32 = crc32
        if keep:
            self._n_eps, self._n_steps = self._n_eps + 1, self._n_steps + T
        self._n_attempts += 1

    def _make_durable(self) -> None:
        log = self._zstore.log
        if self.durable:
            for f in sorted(log["written"]):
                if f.is_file():
                    fsync_file(f)
            for d in sorted(log["folders"]):
                fsync_dir(d)
        log["written"].clear()
        log["folders"].clear()

    def _commit(self, folder: Path, episodes: int, steps: int, attempts: int, crc32: dict) -> None:
        """The commit: one atomic replace of ``zarr.json`` carrying the commit record."""
        attrs = {**self._attrs, "commit": {"episodes": episodes, "steps": steps, "attempts": attempts,
                                           "crc32": crc32}}
        doc = {**self._doc, "attributes": attrs}
        data = json.dumps(doc, indent=1).encode("utf-8")
        target = folder / "zarr.json"
        _fire("commit", target)
        with atomic_path(target, durable=self.durable) as tmp:
            with open(tmp, "wb") as f:
                f.write(data)
            _fire("commit-rename", target)


def _reopen(root, names: list[str]) -> dict:
    zarr = _import_zarr()
    return {n: zarr.Array(a) for n, a in zip(names, _gather([root._async_group.getitem(n) for n in names]))}


def _remove_stale_creations(parent: Path, name: str) -> None:
    """Remove hidden folders left by creations of ``name`` whose process is gone."""
    prefix = f".{name}{_CREATING}"
    for d in parent.glob(f"{prefix}*"):
        pid = d.name[len(prefix):]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
