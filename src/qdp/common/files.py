"""Crash-safe file writes: every file qdp commits is written whole or not at all.

A write goes to a temporary file in the same folder (so the rename cannot cross file systems),
is flushed and ``fsync``-ed, then renamed over the target with :func:`os.replace`, which POSIX
makes atomic; the folder is ``fsync``-ed too so the rename itself survives a power loss. A kill at
any instant leaves either the old file or the new one, plus at most a stray ``*.tmp-*`` file that
readers ignore and the next write replaces.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Iterator

TMP_MARK = ".tmp-"


def fsync_file(path: str | Path) -> None:
    """Flush a written file's contents to disk."""
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: str | Path) -> None:
    """Make a rename or a new file in ``folder`` durable (no-op where the OS cannot open folders)."""
    try:
        fd = os.open(str(folder), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on normal exit it replaces ``path`` atomically.

    Whatever the body writes to the yielded path (a file by any library: imageio, PIL,
    safetensors) appears at ``path`` only once the body has finished; an exception removes it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}{path.suffix}")
    try:
        yield tmp
        if durable and tmp.is_file():
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    if durable:
        fsync_dir(path.parent)


def write_bytes_atomic(path: str | Path, data: bytes, *, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` whole or not at all."""
    with atomic_path(path, durable=durable) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str, *, durable: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` whole or not at all."""
    return write_bytes_atomic(path, text.encode("utf-8"), durable=durable)


def write_json_atomic(path: str | Path, obj, *, indent: int | None = 2, durable: bool = True) -> Path:
    """Write ``obj`` as JSON (a trailing newline) to ``path`` whole or not at all."""
    return write_text_atomic(path, json.dumps(obj, indent=indent) + "\n", durable=durable)


def append_line_durable(path: str | Path, line: str) -> None:
    """Append one line to a log (JSON lines) and ``fsync`` it.

    A kill mid-append can leave at most a final line without its newline; readers of such logs
    (see :func:`read_jsonl`) drop that torn tail, so every line they return was written whole.
    """
    if "\n" in line:
        raise ValueError("append_line_durable writes one line: the text must not contain a newline")
    path = Path(path)
    with open(path, "ab") as f:
        f.write((line + "\n").encode("utf-8"))
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | Path) -> list:
    """The records of a JSON-lines log, dropping a torn last line (no newline) left by a kill.

    A malformed line that *is* newline-terminated is corruption, not a torn write: it raises
    ``ValueError`` naming the file and the line.
    """
    path = Path(path)
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    complete, tail = lines[:-1], lines[-1]  # tail: b"" when the file ends in a newline
    out = []
    for k, ln in enumerate(complete, 1):
        if not ln.strip():
            continue
        try:
            out.append(json.loads(ln))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: line {k} is not valid JSON ({e}); the log is corrupt — move it away "
                             f"and re-run to rebuild it") from None
    del tail  # a torn final write: never returned
    return out
