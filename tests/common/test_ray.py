"""Roll-outs on Ray (``--ray``): the same seeds, the same resumable output and the same results as
the local process pool, on a local two-CPU Ray instance started once for the module.

Ray is an optional extra (``pip install 'qdp[ray]'``): without it the Ray tests skip, and the
command fails with a message that says how to install it.
"""

from __future__ import annotations

import builtins
import json
import sys

import numpy as np
import pytest

from qdp.common.procs import RAY_MISSING, parse_ray_address


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray", reason="ray is an optional extra (pip install 'qdp[ray]')")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    if started:
        ray.shutdown()


# ------------------------------------------------------------------------------- no Ray needed
def test_ray_addresses_parse_and_bad_ones_fail_when_the_config_is_built():
    assert parse_ray_address("auto") == ("auto", None)
    assert parse_ray_address("ray://head:10001") == ("ray://head:10001", None)
    assert parse_ray_address("local") == (None, None)
    assert parse_ray_address("local:4") == (None, 4)
    from qdp.data.collect import CollectConfig

    with pytest.raises(ValueError, match="local:N"):
        CollectConfig(furniture="one_leg", ray="local:0")
    with pytest.raises(ValueError, match="address"):
        CollectConfig(furniture="one_leg", ray=" ")


def _hide_ray(monkeypatch):
    real_import = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray" or name.startswith("ray."):
            raise ModuleNotFoundError("No module named 'ray'")
        return real_import(name, *a, **kw)

    monkeypatch.delitem(sys.modules, "ray", raising=False)
    monkeypatch.setattr(builtins, "__import__", no_ray)


def test_without_ray_the_executor_says_how_to_install_it(monkeypatch):
    from qdp.common.procs import executor, ray_pool

    _hide_ray(monkeypatch)
    with pytest.raises(RuntimeError, match=r"pip install 'qdp\[ray\]'"):
        with ray_pool(1, address="local:1"):
            pass
    with pytest.raises(RuntimeError, match=r"pip install 'qdp\[ray\]'"):
        with executor(1, ray="auto"):
            pass
    assert "pip install 'qdp[ray]'" in RAY_MISSING


@pytest.mark.slow  # builds the simulator before it asks for Ray
def test_without_ray_qdp_collect_exits_2_with_the_message(monkeypatch, tmp_path, capsys):
    from qdp.cli.main import main

    _hide_ray(monkeypatch)
    out = tmp_path / "s.zarr"
    assert main(["collect", "--furniture", "one_leg", "--episodes", "1", "--ray", "auto", "--out", str(out),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "qdp collect: error: --ray needs Ray" in err and "pip install 'qdp[ray]'" in err


def test_ray_is_execution_only_in_the_logs_and_stores():
    from dataclasses import fields

    from qdp.agent.evaluate import LOG_IGNORE as HIER_IGNORE, HierarchyEvalConfig
    from qdp.data.collect import CollectConfig
    from qdp.evaluation.harness import LOG_IGNORE, EvalConfig
    from qdp.evaluation.onpolicy import StateCollectConfig

    assert "ray" in LOG_IGNORE and "ray" in HIER_IGNORE
    for cls in (EvalConfig, HierarchyEvalConfig, CollectConfig, StateCollectConfig):
        assert next(f for f in fields(cls) if f.name == "ray").default is None
    assert "ray" not in StateCollectConfig(policy_dir="p", ray="auto").identity()


def test_cli_passes_ray_to_every_command():
    from qdp.cli.main import build_parser

    p = build_parser()
    for argv in (["collect", "--out", "x.zarr"], ["collect-states", "--policy-dir", "p", "--out", "x.zarr"],
                 ["eval"], ["eval-hierarchy"]):
        assert p.parse_args(argv).ray is None
        assert p.parse_args(argv + ["--ray", "local:2"]).ray == "local:2"


# ---------------------------------------------------------------------------------- on Ray
@pytest.mark.slow
def test_ray_pool_balances_tasks_and_reraises_errors(ray_local):
    from concurrent.futures import as_completed

    from qdp.common.procs import ray_pool
    from qdp.evaluation.onpolicy import prefix_length

    with ray_pool(2, address="local:2") as pool:
        futs = {s: pool.submit(prefix_length, s, 5) for s in range(12)}
        assert {f.result(timeout=300) for f in as_completed(futs.values(), timeout=300)} <= set(range(5))
        assert {s: f.result() for s, f in futs.items()} == {s: prefix_length(s, 5) for s in range(12)}
        bad = pool.submit(prefix_length, 0, 0)  # integers(0, 0): numpy's ValueError, raised here
        with pytest.raises(ValueError):
            bad.result(timeout=300)
        assert pool.submit(prefix_length, 3, 5).result(timeout=300) == prefix_length(3, 5)  # the pool goes on
    assert ray_local.is_initialized()  # a Ray this process had started is left running


def _by_seed(path):
    from qdp.data.store import DemoStore

    st = DemoStore(path)
    seeds = [int(s) for s in st.episode_array("seed")]
    meta = {k: st.episode_array(k) for k in st.episode_specs}
    out = {}
    for k, s in enumerate(seeds):
        out[s] = ({key: v[k] for key, v in meta.items()}, st.episode(k))
    return out, sorted(int(s) for s in st.attempt_array("seed"))


def _collect_cfg(**kw):
    from qdp.data.collect import CollectConfig

    return CollectConfig(**{**dict(furniture="one_leg", randomness="low", episodes=3, seed=40, workers=2), **kw})


@pytest.mark.slow
def test_collect_on_ray_stores_the_local_runs_episodes_bit_for_bit(ray_local, tmp_path):
    from qdp.data.collect import collect

    local = collect(_collect_cfg(), tmp_path / "local.zarr", progress=False)
    on_ray = collect(_collect_cfg(ray="local:2"), tmp_path / "ray.zarr", progress=False)
    assert local["episodes_in_store"] == on_ray["episodes_in_store"] == 3
    a, a_tried = _by_seed(tmp_path / "local.zarr")
    b, b_tried = _by_seed(tmp_path / "ray.zarr")
    assert sorted(a) == sorted(b) == [40, 41, 42] and a_tried == b_tried  # the same seeds, kept and tried
    for s in a:
        (ma, sa), (mb, sb) = a[s], b[s]
        assert ma.keys() == mb.keys() and sa.keys() == sb.keys()
        for k in ma:
            np.testing.assert_array_equal(ma[k], mb[k], err_msg=f"seed {s}: meta {k}")
        for k in sa:
            assert sa[k].dtype == sb[k].dtype and sa[k].shape == sb[k].shape, (s, k)
            np.testing.assert_array_equal(sa[k], sb[k], err_msg=f"seed {s}: data/{k}")
    # the store records neither the workers nor Ray: a local run resumes the Ray one's store (one worker: with
    # two, the episode that finishes first of the two in flight is kept, whichever seed it has)
    more = collect(_collect_cfg(episodes=4, workers=1), tmp_path / "ray.zarr", progress=False)
    assert more["episodes_in_store"] == 4 and more["kept_this_run"] == 1
    assert sorted(_by_seed(tmp_path / "ray.zarr")[0]) == [40, 41, 42, 43]


def _eval_cfg(**kw):
    from qdp.evaluation.harness import EvalConfig

    base = dict(policy="expert", policy_dir=None, furniture="one_leg", randomness="low", rollouts=2, repetitions=1,
                envs=1, workers=2, seed=700)
    return EvalConfig(**{**base, **kw})


def _records(out):
    from qdp.evaluation.harness import read_episodes

    return sorted(read_episodes(out.with_name(out.stem + ".episodes")), key=lambda e: (e["repetition"], e["seed"]))


@pytest.mark.slow
def test_eval_on_ray_records_the_local_runs_episodes_and_resumes(ray_local, tmp_path):
    from qdp.evaluation.harness import evaluate

    ray_out, local_out = tmp_path / "ray.json", tmp_path / "local.json"
    # on Ray: two episodes, then the row grows to three; only the new one runs
    first = evaluate(_eval_cfg(ray="local:2"), ray_out, progress=False)
    assert [e["seed"] for e in first["episodes"]] == [700, 701]
    full = evaluate(_eval_cfg(ray="local:2", rollouts=3), ray_out, progress=False)
    assert [e["seed"] for e in full["episodes"]] == [700, 701, 702]
    parts = sorted(ray_out.with_name("ray.episodes").glob("part-*.jsonl"))
    assert [len(p.read_text().splitlines()) for p in parts] == [2, 1]  # 2 recorded, then 1 new
    assert [json.loads(x)["seed"] for x in parts[1].read_text().splitlines()] == [702]
    # the local pool, the same row: the same records, episode for episode
    local = evaluate(_eval_cfg(rollouts=3), local_out, progress=False)
    assert _records(ray_out) == _records(local_out)
    drop = ("config", "wall_time_s_this_run", "provenance")
    assert {k: v for k, v in full.items() if k not in drop} == {k: v for k, v in local.items() if k not in drop}
    assert {**full["config"], "ray": None} == local["config"]


@pytest.mark.slow
def test_eval_hierarchy_on_ray_records_the_local_runs_episodes(ray_local, tmp_path):
    from qdp.agent.evaluate import HierarchyEvalConfig, evaluate_hierarchy
    from qdp.evaluation.harness import read_episodes

    def cfg(**kw):
        return HierarchyEvalConfig(**{**dict(furniture="one_leg", randomness="low", low_level="expert",
                                             checkpoints=None, episodes=2, seed=5, workers=2, max_queries=2), **kw})

    def records(out):
        eps = read_episodes(out.with_name(out.stem + ".episodes"))
        return sorted(({k: v for k, v in e.items() if k != "wall_time_s"} for e in eps), key=lambda e: e["seed"])

    on_ray = evaluate_hierarchy(cfg(ray="local:2"), tmp_path / "ray.json", progress=False)
    assert on_ray["episodes"] == 2
    (part,) = (tmp_path / "ray.episodes").glob("part-*.jsonl")
    part.write_text(part.read_text().splitlines()[0] + "\n")  # as if stopped after the first episode
    on_ray = evaluate_hierarchy(cfg(ray="local:2"), tmp_path / "ray.json", progress=False)  # resumes: 1 new
    local = evaluate_hierarchy(cfg(), tmp_path / "local.json", progress=False)
    assert [len(p.read_text().splitlines()) for p in sorted((tmp_path / "ray.episodes").glob("part-*.jsonl"))] == [1, 1]
    assert records(tmp_path / "ray.json") == records(tmp_path / "local.json") and len(records(tmp_path / "ray.json")) == 2
    assert on_ray["per_episode"] == local["per_episode"] and on_ray["outcomes"] == local["outcomes"]


@pytest.fixture(scope="module")
def tiny_root(small_store, tmp_path_factory):
    from qdp.policies.qdp.config import get_preset
    from qdp.policies.qdp.train import train_decoder, train_encoder

    tiny = get_preset("tiny")
    root = tmp_path_factory.mktemp("ray_policy")
    train_encoder(small_store, root / "encoder", tiny.encoder, tiny.encoder_train, progress=False)
    for s in ("stabilize", "grasp", "insert", "screw"):
        train_decoder(small_store, s, root / f"decoder_{s}", tiny.decoder, tiny.decoder_train, progress=False)
    return root


@pytest.mark.slow
def test_collect_states_on_ray_stores_the_local_runs_states_bit_for_bit(ray_local, tiny_root, tmp_path):
    from qdp.evaluation.onpolicy import StateCollectConfig, collect_states

    def cfg(**kw):
        return StateCollectConfig(**{**dict(policy_dir=str(tiny_root), randomness="low", episodes=2, seed=500,
                                            envs=1, workers=2, chunk=1), **kw})

    local = collect_states(cfg(), tmp_path / "local.zarr", progress=False)
    on_ray = collect_states(cfg(ray="local:2"), tmp_path / "ray.zarr", progress=False)
    assert local["attempted_this_run"] == on_ray["attempted_this_run"] == 2
    assert local["learned_skills_this_run"] == on_ray["learned_skills_this_run"]
    a, a_tried = _by_seed(tmp_path / "local.zarr")
    b, b_tried = _by_seed(tmp_path / "ray.zarr")
    assert sorted(a) == sorted(b) and a_tried == b_tried == [500, 501]
    for s in a:
        for k in a[s][1]:
            np.testing.assert_array_equal(a[s][1][k], b[s][1][k], err_msg=f"seed {s}: data/{k}")


def _descendants(pid: int) -> set[int]:
    """Live (non-zombie) descendants of ``pid``, from /proc."""
    import os

    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                f = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if f[0] != "Z":
                parent[int(d)] = int(f[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - out
        out |= frontier
    return out


def _alive(pids) -> list[int]:
    left = []
    for p in pids:
        try:
            if open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[0] != "Z":
                left.append(p)
        except OSError:
            pass
    return left


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_to_an_evaluation_on_ray_ends_its_ray_and_says_how_to_resume(tmp_path):
    pytest.importorskip("ray", reason="ray is an optional extra (pip install 'qdp[ray]')")
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "row.json"
    cmd = [sys.executable, "-m", "qdp.cli.main", "eval", "--policy", "expert", "--furniture", "one_leg",
           "--randomness", "low", "--rollouts", "4", "--repetitions", "1", "--envs", "1", "--workers", "2",
           "--ray", "local:2", "--quiet", "--out", str(out)]
    err = open(tmp_path / "stderr.txt", "w+")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
                            env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    seen: set[int] = set()
    actors: list[int] = []
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            seen |= _descendants(proc.pid)
            actors = [p for p in _alive(seen) if "_RayActor" in open(f"/proc/{p}/cmdline").read()]
            if len(actors) >= 2:
                break
            time.sleep(0.3)
        assert proc.poll() is None and len(actors) >= 2, "the actors never started"
        time.sleep(2.0)
        seen |= _descendants(proc.pid)
        os.kill(proc.pid, signal.SIGTERM)  # the main process only
        code = proc.wait(timeout=300)
        deadline = time.time() + 30
        while time.time() < deadline and _alive(seen):
            time.sleep(0.2)
        left = _alive(seen)
    finally:
        for p in _alive(seen | {proc.pid}):
            os.kill(p, signal.SIGKILL)
    assert left == [], f"Ray processes left behind: {left}"
    err.seek(0)
    msg = err.read()
    assert code == 128 + signal.SIGTERM, msg
    assert "stopped by SIGTERM" in msg and "resume" in msg and "Traceback" not in msg, msg
    from qdp.evaluation.episode_log import HEADER, log_folder

    assert (log_folder(out) / HEADER).is_file()
