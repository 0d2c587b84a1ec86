"""The demonstration store: collection, crash safety, resume, validation, sampling, replay."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from qdp.data.collect import CollectConfig, collect
from qdp.data.replay import replay_episode
from qdp.data.sampler import SequenceSampler, load_or_compute_stats, split_episodes, stats_path, window_indices
from qdp.data.store import DemoStore, DemoWriter, StoreError



def _snapshot(path):
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_collected_store_holds_annotated_episodes(small_store):
    s = DemoStore(small_store, check_chunks=True)
    assert s.n_episodes == 2 and s.n_steps == int(s.episode_ends[-1])
    assert s.episode_array("success").all()
    assert len(set(s.episode_array("seed").tolist())) == 2
    for k in range(2):
        ep = s.episode(k)
        q = ep["query"]
        # stabilize -> grasp -> insert -> screw, with one transition flag per query
        runs = [int(q[0, 0])] + [int(v) for i, v in enumerate(q[1:, 0], 1) if v != q[i - 1, 0]]
        assert runs == [0, 1, 2, 3]
        assert int(ep["transition"].sum()) == 4 and bool(ep["transition"][0])
        leg, hole = s.episode_array("order")[k][0]
        assert (q[q[:, 0] == 2][:, 1:] == [leg, hole]).all()
        assert ep["action"].shape[1] == 10 and ep["action_delta"].shape[1] == 8
        assert np.isfinite(ep["sim_state"]).all()
    assert s.attrs["jitter"]["enabled"] and s.attrs["furniture"] == "one_leg"


@pytest.mark.slow
def test_stored_states_replay_the_recorded_poses(small_store, tmp_path):
    report = replay_episode(small_store, 1, out=tmp_path / "ep1.mp4", size=(72, 96))
    assert report["states_reproduce_poses"], report
    import imageio.v2 as imageio

    frames = imageio.mimread(tmp_path / "ep1.mp4", memtest=False)
    assert len(frames) == report["steps"]


@pytest.mark.slow
def test_rerunning_a_finished_collection_adds_nothing_and_resuming_continues(small_store_cfg, small_store, tmp_path):
    path = tmp_path / "copy.zarr"
    shutil.copytree(small_store, path)
    before = _snapshot(path)
    collect(small_store_cfg, path, progress=False)
    assert DemoStore(path).n_episodes == 2
    collect(CollectConfig(**{**small_store_cfg.__dict__, "episodes": 3}), path, progress=False)
    s = DemoStore(path, check_chunks=True)
    assert s.n_episodes == 3 and len(set(s.episode_array("seed").tolist())) == 3
    # committed episodes are untouched
    old = DemoStore(small_store)
    for k in range(2):
        assert np.array_equal(s.step_array("sim_state", s.episode_slice(k)), old.step_array("sim_state", old.episode_slice(k)))
    assert before  # (snapshot taken)


@pytest.mark.slow
def test_kill_with_sigkill_then_resume_loses_nothing_committed(tmp_path):
    path = tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "qdp.cli.main", "collect", "--furniture", "one_leg", "--randomness", "low",
           "--episodes", "6", "--workers", "1", "--quiet", "--out", str(path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    try:
        while time.time() < deadline:
            time.sleep(0.5)
            try:
                if DemoStore(path).n_episodes >= 1:
                    break
            except Exception:  # noqa: BLE001 -- absent or mid-write while we poll; the checks below are strict
                pass
        time.sleep(1.3)  # let it get into the middle of the next episode
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    killed = DemoStore(path, check_chunks=True)
    n_killed = killed.n_episodes
    assert 1 <= n_killed < 6
    committed = killed.step_array("sim_state").copy()
    seeds_before = killed.episode_array("seed").tolist()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    s = DemoStore(path, check_chunks=True)
    assert s.n_episodes == 6
    seeds = s.episode_array("seed").tolist()
    assert len(set(seeds)) == 6 and seeds[:n_killed] == seeds_before
    assert np.array_equal(s.step_array("sim_state")[: len(committed)], committed)
    for k in ("ee_pos", "action", "query", "transition"):
        assert s.root[f"data/{k}"].shape[0] == s.n_steps


def test_store_of_another_schema_version_is_refused_and_left_alone(small_store_cfg, small_store, tmp_path):
    path = tmp_path / "old.zarr"
    shutil.copytree(small_store, path)
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"]["schema_version"] = 0
    (path / "zarr.json").write_text(json.dumps(meta))
    before = _snapshot(path)
    with pytest.raises(StoreError, match="schema version 0"):
        DemoStore(path)
    with pytest.raises(StoreError, match="schema version"):
        collect(CollectConfig(**{**small_store_cfg.__dict__, "episodes": 3}), path, progress=False)
    assert _snapshot(path) == before


def test_a_store_for_other_furniture_is_refused(small_store_cfg, small_store, tmp_path):
    path = tmp_path / "mismatch.zarr"
    shutil.copytree(small_store, path)
    before = _snapshot(path)
    with pytest.raises(StoreError, match="furniture"):
        collect(CollectConfig(**{**small_store_cfg.__dict__, "furniture": "square_table"}), path, progress=False)
    assert _snapshot(path) == before


def test_malformed_stores_give_clear_errors_and_are_never_written(small_store_cfg, small_store, tmp_path):
    missing = tmp_path / "missing.zarr"
    shutil.copytree(small_store, missing)
    shutil.rmtree(missing / "data" / "action")
    before = _snapshot(missing)
    with pytest.raises(StoreError, match="data/action.*missing"):
        DemoStore(missing)
    with pytest.raises(StoreError, match="missing"):
        collect(CollectConfig(**{**small_store_cfg.__dict__, "episodes": 3}), missing, progress=False)
    assert _snapshot(missing) == before

    truncated = tmp_path / "truncated.zarr"
    shutil.copytree(small_store, truncated)
    chunk = next((truncated / "data" / "sim_state" / "c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.write_bytes(chunk.read_bytes()[:50])
    before = _snapshot(truncated)
    with pytest.raises(StoreError, match="corrupt"):
        DemoStore(truncated, check_chunks=True)
    with pytest.raises(StoreError, match="corrupt"):
        DemoStore(truncated).step_array("sim_state")
    assert _snapshot(truncated) == before

    with pytest.raises(StoreError, match="not a Zarr store"):
        DemoStore(tmp_path / "nothing_here")


def test_writer_rejects_inconsistent_episodes(tmp_path):
    w = DemoWriter(tmp_path / "w.zarr", {"furniture": "one_leg", "robot": "panda", "randomness": "low", "jitter": {}},
                   n_parts=5, n_contacts=4, state_size=10)
    with pytest.raises(ValueError, match="missing per-step key"):
        w.append({"ee_pos": np.zeros((3, 3))}, {"seed": 0, "order": [], "success": True, "randomness": "low"})
    assert DemoStore(tmp_path / "w.zarr").n_episodes == 0


def test_window_indices_pad_at_segment_edges():
    idx = window_indices(np.array([[10, 15]]), horizon=4, pad_before=1, pad_after=2)
    assert idx.tolist() == [[10, 13, 1, 4], [10, 14, 0, 4], [11, 15, 0, 4], [12, 15, 0, 3], [13, 15, 0, 2]]


def test_sampler_windows_filters_and_padding(small_store):
    s = DemoStore(small_store)
    full = SequenceSampler(s, ["action", "query"], horizon=16, n_obs_steps=2, n_action_steps=8)
    assert len(full) == sum(int(e - b) - 16 + 1 + 1 + 7 for b, e in full.segments)
    w = full[0]  # first window: one step of padding in front repeats step 0
    a = s.step_array("action", slice(0, 15))
    assert np.array_equal(w["action"][0], a[0]) and np.array_equal(w["action"][1:], a)
    last = full[len(full) - 1]  # last window: padded at the back with the final step
    end = int(s.episode_ends[-1])
    assert np.array_equal(last["action"][-1], s.step_array("action", slice(end - 1, end))[0])
    insert = SequenceSampler(s, ["query"], skill="insert")
    assert len(insert) > 0 and all((insert[i]["query"][:, 0] == 2).all() for i in range(len(insert)))
    capped = SequenceSampler(s, ["query"], caps={"screw": 50})
    screw_lengths = [int(e - b) for b, e in capped.segments if s.step_array("query", slice(int(b), int(b) + 1))[0, 0] == 3]
    assert screw_lengths and max(screw_lengths) <= 50
    val = split_episodes(s.n_episodes, 0.5, seed=0)
    train = SequenceSampler(s, ["action"], episodes=~val)
    assert len(train.segments) == 1


def test_normalisation_stats_are_saved_beside_the_store_and_refreshed(small_store):
    p = stats_path(small_store)
    p.unlink(missing_ok=True)
    st = load_or_compute_stats(small_store, ["action", "ee_pos"])
    assert p.is_file() and len(st["keys"]["action"]["mean"]) == 10
    a = DemoStore(small_store).step_array("action")
    assert np.allclose(st["keys"]["action"]["max"], a.max(0))
    p.write_text("{broken")
    assert load_or_compute_stats(small_store, ["action"])["store_steps"] == DemoStore(small_store).n_steps


def test_writer_refuses_a_store_of_another_expert_version(tmp_path):
    head = {"furniture": "one_leg", "robot": "panda", "randomness": "low", "jitter": {}}
    DemoWriter(tmp_path / "w.zarr", {**head, "expert_version": 1}, n_parts=5, n_contacts=4, state_size=10)
    DemoWriter(tmp_path / "w.zarr", {**head, "expert_version": 1}, n_parts=5, n_contacts=4, state_size=10)  # same: fine
    with pytest.raises(StoreError, match="expert version 1.*current expert is version 2"):
        DemoWriter(tmp_path / "w.zarr", {**head, "expert_version": 2}, n_parts=5, n_contacts=4, state_size=10)
    DemoWriter(tmp_path / "old.zarr", head, n_parts=5, n_contacts=4, state_size=10)  # before versions were kept
    with pytest.raises(StoreError, match="expert version None"):
        DemoWriter(tmp_path / "old.zarr", {**head, "expert_version": 2}, n_parts=5, n_contacts=4, state_size=10)
