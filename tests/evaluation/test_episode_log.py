"""The one resumable episode log: a kill at every write resumes to the same bits; foreign logs are refused."""

import json
import os

import pytest

from qdp.evaluation import episode_log as L

PROV = {"sim_version": "qdp-mujoco-1", "qdp_version": "0.1.0", "git_commit": None,
        "models": {"encoder": {"path": "ck/encoder", "sha256": "a" * 64}}}
N = 4


def fake_eval(root, config=None, prov=PROV, ignore=()):
    """What ``qdp eval`` / ``qdp eval-hierarchy`` do with their log, with episodes computed from the
    seed instead of simulated: open (header), append each missing episode, write the results."""
    log = L.EpisodeLog.open(root / "r.episodes", "test-eval", config or {"seed": 1, "episodes": N}, prov, ignore)
    done = {e["seed"] for e in log.records()}
    (part,) = log.new_parts(1)
    for s in range(N):
        if s not in done:
            L.append_record(part, {"seed": s, "success": s % 2 == 0, "steps": 10 * s, "note": "é" * s})
    recs = sorted(log.records(), key=lambda e: e["seed"])
    L.write_results(root / "r.json", {"episodes": recs, "provenance": prov})
    return recs


def _kill_at(k: int, torn: bool):
    """A write hook ending the process at the k-th write, after writing part of it when ``torn``."""
    n = [0]

    def hook(kind, path, data):
        n[0] += 1
        if n[0] != k:
            return
        if torn and kind == "episode":
            with open(path, "ab") as f:
                f.write(data[: len(data) // 2])
        elif torn:  # an atomic write killed before its rename: a partial temporary file
            path.parent.mkdir(parents=True, exist_ok=True)
            (path.parent / f"{path.name}.tmp-999").write_bytes(data[: len(data) // 2])
        os._exit(17)

    return hook


def _run_killed(root, k: int, torn: bool) -> int:
    pid = os.fork()
    if pid == 0:  # the child: killed at write k
        try:
            L._before_write = _kill_at(k, torn)
            fake_eval(root)
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def test_a_kill_at_every_write_resumes_to_the_uninterrupted_result(tmp_path):
    ref_root = tmp_path / "ref"
    ref_root.mkdir()
    ref = fake_eval(ref_root)
    want = json.loads((ref_root / "r.json").read_text())
    writes = 1 + N + 1  # header, each episode, results
    for k in range(1, writes + 1):
        for torn in (False, True):
            root = tmp_path / f"k{k}{'t' if torn else ''}"
            root.mkdir()
            assert _run_killed(root, k, torn) == 17, f"the child was not killed at write {k}"
            recs = fake_eval(root)  # resume
            assert recs == ref, (k, torn)
            assert json.loads((root / "r.json").read_text()) == want
            lines = [ln for p in sorted((root / "r.episodes").glob("part-*.jsonl")) for ln in p.read_bytes().split(b"\n")]
            assert all(json.loads(ln) for ln in lines if ln)  # the torn tail was cut off, not kept
            assert fake_eval(root) == ref  # and resuming a complete log runs nothing more
    # a kill after the last write leaves nothing to do
    root = tmp_path / "done"
    root.mkdir()
    assert _run_killed(root, writes + 1, False) == 0
    assert fake_eval(root) == ref


def test_a_torn_tail_is_dropped_and_cut_on_reopen(tmp_path):
    fake_eval(tmp_path)
    part = next((tmp_path / "r.episodes").glob("part-*.jsonl"))
    part.write_bytes(part.read_bytes()[:-7])  # the last episode torn
    log = L.EpisodeLog.open(tmp_path / "r.episodes", "test-eval", {"seed": 1, "episodes": N}, PROV)
    assert [e["seed"] for e in log.records()] == [0, 1, 2]
    assert part.read_bytes().endswith(b"\n")
    assert [e["seed"] for e in fake_eval(tmp_path)] == [0, 1, 2, 3]


@pytest.mark.parametrize("change, says", [
    (dict(config={"seed": 2, "episodes": N}), "configuration seed = 1 there, 2 now"),
    (dict(prov={**PROV, "sim_version": "qdp-mujoco-2"}), "simulator version 'qdp-mujoco-1' there, 'qdp-mujoco-2' now"),
    (dict(prov={**PROV, "models": {"encoder": {"path": "ck/encoder", "sha256": "b" * 64}}}),
     "model encoder: sha256 aaaaaaaaaaaa… there, bbbbbbbbbbbb… now"),
    (dict(prov={**PROV, "models": {}}), "model encoder (ck/encoder) not used now"),
])
def test_resuming_another_evaluation_is_refused_saying_what_differs(tmp_path, change, says):
    fake_eval(tmp_path)
    with pytest.raises(L.LogMismatch) as e:
        fake_eval(tmp_path, **change)
    assert says in str(e.value) and "another --out" in str(e.value) and "delete" in str(e.value)


def test_what_does_not_decide_the_episodes_does_not_refuse(tmp_path):
    fake_eval(tmp_path, config={"seed": 1, "episodes": N, "workers": 2}, ignore=("workers",))
    # another worker count, another commit, another model path with the same bytes, a new field at None
    prov = {**PROV, "git_commit": "abc", "models": {"encoder": {"path": "elsewhere/encoder", "sha256": "a" * 64}}}
    recs = fake_eval(tmp_path, config={"seed": 1, "episodes": N, "workers": 5, "new_option": None}, prov=prov,
                     ignore=("workers",))
    assert len(recs) == N
    header = json.loads((tmp_path / "r.episodes" / L.HEADER).read_text())
    assert header["provenance"] == PROV  # the header says what made the episodes


def test_a_log_without_header_is_refused(tmp_path):
    old = tmp_path / "r.episodes"
    old.mkdir()
    (old / "config.json").write_text("{}")
    (old / "part-000.jsonl").write_text('{"seed": 0}\n')
    with pytest.raises(L.LogMismatch, match="no header.json.*cannot be checked"):
        fake_eval(tmp_path)


# ---------------------------------------------------------------- the real commands, killed at each write
def _cli(argv, env_extra=None):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root / "src")}
    env.pop(L.KILL_ENV, None)
    env.update(env_extra or {})
    # a session of its own: the kill hook SIGKILLs the command's whole process group
    return subprocess.run([sys.executable, "-m", "qdp.cli.main", *argv, "--quiet"], cwd=root, env=env,
                          capture_output=True, text=True, start_new_session=True, timeout=600).returncode


EVAL = ["eval", "--policy", "expert", "--furniture", "one_leg", "--randomness", "low", "--rollouts", "2",
        "--repetitions", "1", "--envs", "1", "--workers", "1", "--seed", "700"]
HIER = ["eval-hierarchy", "--furniture", "one_leg", "--low-level", "expert", "--episodes", "2", "--max-queries", "2",
        "--workers", "1", "--seed", "700"]
RUN_DEPENDENT = {"wall_time_s", "wall_time_s_this_run", "wall_time_s_per_episode"}


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in RUN_DEPENDENT}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _state(out):
    """(the results JSON, the episode records sorted by seed), run-dependent fields dropped."""
    recs = sorted(L.EpisodeLog(L.log_folder(out), {}).records(), key=lambda e: e["seed"])
    return _strip(json.loads(out.read_text())), _strip(recs)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    assert _cli(EVAL + ["--out", str(d / "e.json")]) == 0
    assert _cli(HIER + ["--out", str(d / "h.json")]) == 0
    return {"eval": _state(d / "e.json"), "hier": _state(d / "h.json")}


@pytest.mark.slow
@pytest.mark.parametrize("cmd, at", [("eval", "header:1:torn"), ("eval", "episode:1"), ("eval", "episode:2:torn"),
                                     ("eval", "results:1:torn"), ("hier", "episode:1:torn"), ("hier", "results:1")])
def test_a_command_killed_at_a_write_resumes_to_the_uninterrupted_result(tmp_path, uninterrupted, cmd, at):
    """``qdp eval`` / ``qdp eval-hierarchy`` as a user runs them, the process (or its worker) ended
    at one write of the log, then re-run with the same command."""
    out = tmp_path / "r.json"
    argv = (EVAL if cmd == "eval" else HIER) + ["--out", str(out)]
    assert _cli(argv, {L.KILL_ENV: at}) != 0
    assert not out.exists()
    assert _cli(argv) == 0
    assert _state(out) == uninterrupted[cmd]
