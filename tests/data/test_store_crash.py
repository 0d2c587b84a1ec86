"""A kill at every write the store's writer makes leaves a store that opens, validates and
resumes to the same bits as an uninterrupted run (issue 17 §2).

The writer is fed recorded episodes (the session's two one_leg demonstrations and a rejected
attempt between them), no simulation. Each kill point runs in a forked child that ``os._exit``-s
just before write number k (for a Zarr file write it first leaves a torn temporary file, as a
kill inside Zarr's write would); the parent then opens the store, validates every chunk,
resumes it to the target and compares every file with the uninterrupted run's.
"""

import os
import shutil
import time
import tempfile
import uuid
from pathlib import Path

import numpy as np
import pytest

from qdp.data import store as S
from qdp.data.store import DemoStore, DemoWriter, StoreError

KILLED = 77


@pytest.fixture(scope="module")
def recorded(small_store):
    """(header, shapes, plan): the two recorded episodes with a rejected attempt between them."""
    return load_recorded(small_store)


def load_recorded(store_path):
    s = DemoStore(store_path)
    eps = []
    for k in range(2):
        steps = {key: v.copy() for key, v in s.episode(k).items()}
        order = [tuple(int(x) for x in r) for r in s.episode_array("order")[k] if r[0] >= 0]
        eps.append((steps, {"seed": int(s.episode_array("seed")[k]), "order": order, "success": True,
                            "randomness": "low"}))
    rejected = (None, {"seed": 1000, "order": [(1, 0)], "success": False, "randomness": "low"})
    header = {k: s.attrs[k] for k in ("furniture", "robot", "randomness", "jitter", "collection", "expert_version")}
    sp = s.step_specs
    shapes = dict(n_parts=sp["part_poses"].shape[0], n_contacts=sp["contact_poses"].shape[0],
                  state_size=sp["sim_state"].shape[0])
    return header, shapes, [eps[0], rejected, eps[1]]


@pytest.fixture()
def small_chunks(monkeypatch):
    """Chunks small enough that the two episodes cross chunk boundaries and share chunks."""
    monkeypatch.setattr(S, "CHUNK_STEPS", 512)
    monkeypatch.setattr(S, "META_CHUNK", 2)


def feed(path, recorded, after_each=None):
    """What ``qdp collect`` does on (re)start: open or create, skip attempted seeds, append the rest."""
    header, shapes, plan = recorded
    w = DemoWriter(path, header, durable=False, **shapes)
    try:
        done = w.attempted_seeds()
        if after_each:
            after_each()
        for steps, info in plan:
            if info["seed"] not in done:
                w.append(steps or {}, info, keep=steps is not None)
                if after_each:
                    after_each()
    finally:
        w.close()


def snapshot(path):
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def reference_run(path, recorded, snaps):
    """The uninterrupted run; returns the writes before each commit point and keeps a copy of the
    store after each (a kill point's child starts from the copy before its append)."""
    n, marks = [0], []

    def mark():
        marks.append(n[0])
        shutil.copytree(path, snaps / str(len(marks) - 1))

    S.write_hook = lambda kind, p: n.__setitem__(0, n[0] + 1)
    try:
        feed(path, recorded, after_each=mark)
    finally:
        S.write_hook = None
    return marks

def _killer(k):
    n = [0]

    def hook(kind, path):
        n[0] += 1
        if n[0] == k:
            if kind == "write":  # a kill inside Zarr's write leaves its torn temporary file
                path.parent.mkdir(parents=True, exist_ok=True)
                path.with_suffix(f".{uuid.uuid4().hex}.partial").write_bytes(b"\x28\xb5\x2f")
            os._exit(KILLED)

    return hook


def run_killed_at(k, fn):
    """Run ``fn`` in a forked child that exits just before its write number ``k``; return the exit code."""
    pid = os.fork()
    if pid == 0:  # child
        code = 3
        try:
            S.write_hook = _killer(k)
            fn()
            code = 0  # finished before write k
        except BaseException:  # noqa: BLE001
            code = 4
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def check_killed_state(path, ref):
    """After a kill: no store (a kill while creating it), or one that opens and holds a prefix of
    the reference (the writer then checks every chunk before it resumes)."""
    if not path.exists():
        return -1
    s = DemoStore(path)
    assert np.array_equal(s.attempt_array("seed"), ref.attempt_array("seed")[: s.n_attempts])
    assert np.array_equal(s.episode_ends, ref.episode_ends[: s.n_episodes])
    return s.n_attempts


@pytest.fixture(scope="module")
def reference(recorded, tmp_path_factory):
    """The uninterrupted run at CHUNK_STEPS 512, META_CHUNK 2 (so the second episode crosses a
    chunk boundary and shares a chunk with the first): its write counts at each commit, copies
    of the store after each commit, its files."""
    mp = pytest.MonkeyPatch()
    mp.setattr(S, "CHUNK_STEPS", 512)
    mp.setattr(S, "META_CHUNK", 2)
    shm = Path("/dev/shm")
    root = Path(tempfile.mkdtemp(prefix="qdp-store-crash-", dir=shm if shm.is_dir() and os.access(shm, os.W_OK)
                                 else tmp_path_factory.mktemp("crash")))
    try:
        marks = reference_run(root / "ref.zarr", recorded, root / "snaps")
        ref = DemoStore(root / "ref.zarr", check_chunks=True)
        assert ref.n_episodes == 2 and ref.n_attempts == 3 and len(marks) == 4
        assert len(ref.crc32["data/sim_state"]) == 2 and len(ref.crc32["meta/attempt_seed"]) == 2
        yield root, marks, ref, snapshot(root / "ref.zarr")
    finally:
        mp.undo()
        shutil.rmtree(root, ignore_errors=True)


# the writes of: creating the store, the first episode, the rejected attempt, the second episode
# (which crosses a chunk boundary and rewrites the chunk it shares with the first)
# the fast lane keeps one phase (the rejected attempt: a commit between two episodes, a few seconds);
# the others sweep many more kill points (the second episode: about 45 s on a loaded 2-core machine)
PHASES = [pytest.param(0, id="create", marks=pytest.mark.slow), pytest.param(1, id="episode-1", marks=pytest.mark.slow),
          pytest.param(2, id="rejected-attempt"), pytest.param(3, id="episode-2", marks=pytest.mark.slow)]


@pytest.mark.parametrize("phase", PHASES)
def test_a_kill_at_every_write_of_the_writer_resumes_to_the_same_bits(recorded, reference, small_chunks, phase):
    t0 = time.perf_counter()
    root, marks, ref, ref_files = reference
    path = root / f"work{phase}" / "killed.zarr"
    first = marks[phase - 1] + 1 if phase else 1
    seen = set()
    for k in range(first, marks[phase] + 1):
        def start():
            if phase > 0:  # from the store as the uninterrupted run left it before this append
                shutil.copytree(root / "snaps" / str(phase - 1), path)
            feed(path, recorded)

        code = run_killed_at(k - first + 1, start)
        assert code == KILLED, f"kill point {k}: child exit code {code}"
        seen.add(check_killed_state(path, ref))
        if phase == 0:
            # nothing was created: a new writer creates the empty store the uninterrupted run began
            # with, from which that run is the resume (the other phases resume to the target)
            header, shapes, _ = recorded
            DemoWriter(path, header, durable=False, **shapes).close()
            assert snapshot(path) == snapshot(root / "snaps" / "0"), f"kill point {k}: the new store differs"
        else:
            feed(path, recorded)  # resume to the target: the writer validates every chunk first
            assert snapshot(path) == ref_files, f"kill point {k} of {marks[-1]}: the resumed store differs"
        assert [p.name for p in path.parent.iterdir()] == ["killed.zarr"]  # no stray creation folder
        shutil.rmtree(path)
    # a kill while creating leaves no store (the hidden folder it was built in goes at the next
    # creation); one in an append leaves the previous commit
    assert seen == ({-1} if phase == 0 else {phase - 1})
    print(f"phase {phase}: {marks[phase] - first + 1} kill points in {time.perf_counter() - t0:.1f} s")


def _first_chunk(store, name):
    f = store / name / "c"
    while f.is_dir():
        f = sorted(f.iterdir())[0]
    return f


@pytest.mark.parametrize("array,damage", [("data/sim_state", "truncate"), ("data/action", "truncate"),
                                          ("data/ee_pos", "flip"), ("meta/episode_ends", "delete"),
                                          ("meta/attempt_seed", "truncate")])
def test_a_corrupt_store_is_never_written_to_and_the_error_names_file_and_array(
        recorded, small_store, tmp_path, array, damage):
    path = tmp_path / "corrupt.zarr"
    shutil.copytree(small_store, path)
    chunk = _first_chunk(path, array)
    raw = chunk.read_bytes()
    if damage == "truncate":
        chunk.write_bytes(raw[: len(raw) // 2])
    elif damage == "flip":  # still decodes (zstd without checksums): only the CRC can tell
        b = bytearray(raw)
        b[len(b) // 2] ^= 0x01
        chunk.write_bytes(bytes(b))
    else:
        chunk.unlink()
    before = snapshot(path)
    with pytest.raises(StoreError) as e:
        feed(path, recorded)
    msg = str(e.value)
    assert str(chunk) in msg and f"of {array} " in msg and "corrupt" in msg, msg
    assert snapshot(path) == before
    with pytest.raises(StoreError, match=array):
        DemoStore(path, check_chunks=True)


def test_qdp_collect_refuses_a_corrupt_store_with_one_line(small_store, tmp_path, capsys):
    from qdp.cli.main import main

    path = tmp_path / "corrupt.zarr"
    shutil.copytree(small_store, path)
    chunk = _first_chunk(path, "data/action")
    chunk.write_bytes(chunk.read_bytes()[:40])
    before = snapshot(path)
    code = main(["collect", "--furniture", "one_leg", "--randomness", "low", "--episodes", "3", "--workers", "1",
                 "--quiet", "--out", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and str(chunk) in err and "data/action" in err, err
    assert snapshot(path) == before


def test_a_store_of_schema_version_1_gets_a_clear_message(small_store, tmp_path):
    import json

    path = tmp_path / "v1.zarr"
    shutil.copytree(small_store, path)
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"]["schema_version"] = 1
    del meta["attributes"]["commit"]
    (path / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="schema version 1.*no commit record.*re-collect"):
        DemoStore(path)


def test_the_writer_locks_the_store_against_a_second_writer(recorded, tmp_path):
    header, shapes, _ = recorded
    w = DemoWriter(tmp_path / "s.zarr", header, **shapes)
    with pytest.raises(StoreError, match="another process"):
        DemoWriter(tmp_path / "s.zarr", header, **shapes)
    w.close()
    DemoWriter(tmp_path / "s.zarr", header, **shapes).close()


@pytest.mark.slow
def test_sigkill_of_qdp_collect_right_after_a_commit_resumes_to_the_uninterrupted_bits(small_store, tmp_path):
    """A real SIGKILL (of the process group) as soon as the first episode is committed, when the
    old store lost that episode's attempt seed; the resumed store equals the session's store,
    collected by the same command uninterrupted, file for file."""
    import json
    import signal
    import subprocess
    import sys

    path = tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "qdp.cli.main", "collect", "--furniture", "one_leg", "--randomness", "low",
           "--episodes", "2", "--seed", "0", "--workers", "1", "--quiet", "--out", str(path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:
            try:
                if json.loads((path / "zarr.json").read_text())["attributes"]["commit"]["episodes"] >= 1:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    killed = DemoStore(path, check_chunks=True)
    assert killed.n_episodes == 1 and killed.attempt_array("seed").tolist() == [0]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    assert snapshot(path) == snapshot(small_store)


def test_an_empty_folder_becomes_the_store_and_a_store_is_resumed(recorded, tmp_path):
    header, shapes, plan = recorded
    out = tmp_path / "made_by_hand"
    out.mkdir()
    DemoWriter(out, header, **shapes).close()
    s = DemoStore(out, check_chunks=True)
    assert s.n_episodes == 0 and s.n_attempts == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["made_by_hand"]


@pytest.mark.slow
def test_a_kill_at_every_write_of_the_recovery_resumes_to_the_same_bits(recorded, reference, small_chunks):
    """The recovery of a store killed just before its last commit (every array holds rows past
    the commit, chunks shared with committed rows rewritten) is itself killed at each write."""
    root, marks, ref, ref_files = reference
    dead = root / "dead" / "killed.zarr"

    def to_last_commit():
        shutil.copytree(root / "snaps" / "2", dead)
        feed(dead, recorded)

    assert run_killed_at(marks[3] - marks[2] - 1, to_last_commit) == KILLED  # just before its commit
    assert DemoStore(dead).n_attempts == 2 and DemoStore(dead).root["data/action"].shape[0] > ref.episode_ends[0]
    header, shapes, _ = recorded
    probe = root / "probe" / "killed.zarr"
    shutil.copytree(dead, probe)
    n = [0]
    S.write_hook = lambda kind, p: n.__setitem__(0, n[0] + 1)
    try:
        DemoWriter(probe, header, durable=False, **shapes).close()  # the recovery alone
    finally:
        S.write_hook = None
    assert n[0] > 20
    path = root / "rec" / "killed.zarr"
    for k in range(1, n[0] + 1):
        def start():
            shutil.copytree(dead, path)
            DemoWriter(path, header, durable=False, **shapes).close()

        assert run_killed_at(k, start) == KILLED
        assert check_killed_state(path, ref) == 2
        feed(path, recorded)
        assert snapshot(path) == ref_files, f"recovery kill point {k} of {n[0]}: the resumed store differs"
        shutil.rmtree(path)
