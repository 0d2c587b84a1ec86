"""The one resumable episode log of ``qdp eval`` and ``qdp eval-hierarchy``.

A log is a folder beside the results JSON (``<out>.episodes/``) holding

- ``header.json``: what the episodes are of — the evaluation kind, its configuration and its
  provenance (:mod:`qdp.evaluation.provenance`) — written once, atomically
  (:func:`qdp.common.files.write_json_atomic`), before any episode;
- ``part-<k>.jsonl``: finished episodes, one JSON line each, appended and ``fsync``-ed one at a
  time (:func:`qdp.common.files.append_line_durable`); each writer (worker process, run) gets
  its own part, so no two processes append to one file.

How a kill at any instant is survived: before the header's rename, the folder has no header and
no parts, and the next run starts it afresh; after it, every complete line is a finished
episode, and a torn last line (a kill mid-append) is cut off when the log is reopened and never
read (:func:`qdp.common.files.read_jsonl`). Reopening a log compares its header with the
evaluation asked for: a different configuration (bar the fields named execution-only), simulator
version or model checksum is refused with :class:`LogMismatch`, which says what differs and
what to do; the git commit is recorded, not compared.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from qdp.common import files as _files
from qdp.evaluation.provenance import differences

HEADER = "header.json"
LOG_SCHEMA, LOG_VERSION = "qdp-episode-log", 1

KILL_ENV = "QDP_TEST_KILL_AT_WRITE"
"""Crash tests only: ``<kind>:<n>[:torn]`` kills the process group (SIGKILL: the command, its
worker processes and their forkserver, as a kill of the command does) at a process's n-th write
of that kind (``header``, ``episode``, ``results``), after writing half of it with ``torn``.
Read once per process, so the worker processes of ``qdp eval`` obey it too. Set it only for a
command started in a session of its own."""


def _kill_hook(spec: str | None):
    if not spec:
        return None
    kind, n, *torn = spec.split(":")
    seen = [0]

    def hook(k: str, path: Path, data: bytes) -> None:
        if k != kind:
            return
        seen[0] += 1
        if seen[0] != int(n):
            return
        if torn and k == "episode":
            with open(path, "ab") as f:
                f.write(data[: len(data) // 2])
        elif torn:  # an atomic write killed before its rename: a partial temporary file
            path.parent.mkdir(parents=True, exist_ok=True)
            (path.parent / f"{path.name}{_files.TMP_MARK}{os.getpid()}").write_bytes(data[: len(data) // 2])
        import signal

        os.killpg(os.getpgid(0), signal.SIGKILL)

    return hook


_before_write: Callable[[str, Path, bytes], None] | None = _kill_hook(os.environ.get(KILL_ENV))
"""Test hook: called before every write of the log (``kind`` ``header``, ``episode`` or
``results``, the path, the bytes). The crash tests set it (or :data:`KILL_ENV`) to end the
process at a chosen write."""


class LogMismatch(ValueError):
    """An existing episode log holds episodes of another evaluation (the message says how and what to do)."""


def log_folder(out: str | Path) -> Path:
    """The episode log of the results JSON ``out``: ``<out without .json>.episodes/``."""
    out = Path(out)
    return out.with_name(out.stem + ".episodes")


def _plain(x):
    """JSON for numpy scalars that slip into records (bools, ints, floats)."""
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serializable")


def _comparable(config: dict, ignore) -> dict:
    return {k: v for k, v in json.loads(json.dumps(config, default=_plain)).items() if k not in ignore}


def _cut_torn_tail(path: Path) -> None:
    """Cut a final line without its newline (a kill mid-append) off ``path``, durably."""
    raw = path.read_bytes()
    if not raw or raw.endswith(b"\n"):
        return
    keep = raw.rfind(b"\n") + 1
    with open(path, "r+b") as f:
        f.truncate(keep)
        f.flush()
        os.fsync(f.fileno())


class EpisodeLog:
    """An opened episode log (see the module docstring). Open with :meth:`open`."""

    def __init__(self, folder: Path, header: dict):
        self.folder, self.header = Path(folder), header

    @classmethod
    def open(cls, folder: str | Path, kind: str, config: dict, provenance: dict,
             ignore: tuple[str, ...] = ()) -> "EpisodeLog":
        """Create the log, or reopen it for resuming after checking that it is of the same
        evaluation: ``kind``, ``config`` (bar the keys in ``ignore``: execution-only or
        presentation fields; a key the log lacks whose value is None counts as absent, so a
        field added since at its default does not make an older log foreign), and the simulator
        version and model checksums of ``provenance``. Raises :class:`LogMismatch`."""
        folder = Path(folder)
        head = folder / HEADER
        mine = {"schema": LOG_SCHEMA, "schema_version": LOG_VERSION, "kind": kind,
                "config": json.loads(json.dumps(config, default=_plain)), "provenance": provenance}
        parts = sorted(folder.glob("part-*.jsonl")) if folder.is_dir() else []
        if head.is_file():
            theirs = json.loads(head.read_text())
            problems = cls._compare(theirs, mine, ignore)
            if problems:
                raise LogMismatch(f"{folder} holds episodes of another evaluation: " + "; ".join(problems)
                                  + f". Its episodes cannot be resumed by this one: pass another --out, or delete "
                                    f"{folder} (and its results JSON) to start over.")
            for p in parts:
                _cut_torn_tail(p)
            return cls(folder, theirs)
        if parts or (folder / "config.json").is_file():
            raise LogMismatch(f"{folder} holds episodes but no {HEADER}: it was written before episode logs recorded "
                              f"their simulator and models, so what made them cannot be checked. Pass another --out, "
                              f"or delete {folder} to re-run the evaluation.")
        folder.mkdir(parents=True, exist_ok=True)
        data = (json.dumps(mine, indent=1) + "\n").encode()
        if _before_write is not None:
            _before_write("header", head, data)
        _files.write_bytes_atomic(head, data)
        return cls(folder, mine)

    @staticmethod
    def _compare(theirs: dict, mine: dict, ignore) -> list[str]:
        if theirs.get("schema") != LOG_SCHEMA or theirs.get("kind") != mine["kind"]:
            return [f"it is a {theirs.get('kind') or theirs.get('schema')!r} log, not a {mine['kind']!r} one"]
        out = []
        a, b = _comparable(theirs.get("config") or {}, ignore), _comparable(mine["config"], ignore)
        for k in sorted(set(a) | set(b)):
            if k not in a and b.get(k) is None:
                continue
            if a.get(k) != b.get(k):
                out.append(f"configuration {k} = {a.get(k)!r} there, {b.get(k)!r} now")
        return out + differences(theirs.get("provenance"), mine["provenance"])

    # ------------------------------------------------------------------ episodes
    def records(self) -> list[dict]:
        """Every finished episode so far, in part then line order (a torn last line dropped)."""
        out = []
        for p in sorted(self.folder.glob("part-*.jsonl")):
            out += _files.read_jsonl(p)
        return out

    def new_parts(self, n: int) -> list[Path]:
        """``n`` part files no earlier writer used (numbered after the highest there)."""
        have = [int(p.stem.split("-")[1]) for p in self.folder.glob("part-*.jsonl") if p.stem.split("-")[1].isdigit()]
        k0 = max(have) + 1 if have else 0
        return [self.folder / f"part-{k0 + k:03d}.jsonl" for k in range(n)]


def append_record(part: str | Path, record: dict) -> None:
    """Append one finished episode to a part file of a log (whole line, ``fsync``-ed)."""
    line = json.dumps(record, default=_plain)
    if _before_write is not None:
        _before_write("episode", Path(part), (line + "\n").encode())
    _files.append_line_durable(part, line)


def write_results(path: str | Path, results: dict) -> Path:
    """Write a results JSON (rebuilt from a log's episodes) whole or not at all."""
    data = (json.dumps(results, indent=2, default=_plain) + "\n").encode()
    if _before_write is not None:
        _before_write("results", Path(path), data)
    return _files.write_bytes_atomic(path, data)


__all__ = ["EpisodeLog", "HEADER", "LogMismatch", "append_record", "log_folder", "write_results"]
