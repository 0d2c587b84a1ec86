"""``qdp export lerobot`` / ``qdp import lerobot``: a store as a LeRobot v3.0 dataset, and back.

The layout and fields are checked against LeRobot's released source, lerobot 0.4.4 (PyPI wheel;
``src/lerobot/datasets/utils.py`` and ``lerobot_dataset.py`` in huggingface/lerobot):

- ``utils.create_empty_dataset_info``: ``meta/info.json`` holds codebase_version ("v3.0",
  ``lerobot_dataset.CODEBASE_VERSION``), robot_type, total_episodes, total_frames, total_tasks,
  chunks_size (1000), data_files_size_in_mb (100), video_files_size_in_mb (200), fps, splits,
  data_path (``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet``), video_path
  (``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`` or None), features;
- ``utils.DEFAULT_FEATURES``: timestamp float32, frame_index, episode_index, index, task_index int64,
  shape (1,); ``utils.get_hf_features_from_features``: shape (1,) -> a value column, (n,) -> a
  fixed-length sequence;
- ``video_utils.get_video_info``: a video feature's info (video.height, video.width, video.codec,
  video.pix_fmt, video.is_depth_map, video.fps, video.channels, has_audio);
- ``LeRobotDatasetMetadata.save_episode`` / ``_save_episode_metadata`` and ``LeRobotDataset._save_episode_data`` /
  ``_save_episode_video``: ``meta/episodes/chunk-000/file-000.parquet`` rows of episode_index, tasks, length,
  data/chunk_index, data/file_index, dataset_from_index, dataset_to_index, videos/<key>/{chunk_index,
  file_index, from_timestamp, to_timestamp}, meta/episodes/{chunk_index, file_index}, stats/<feature>/<stat>;
- ``save_episode_tasks`` / ``write_tasks``: ``meta/tasks.parquet`` is a pandas frame indexed by the task
  string with a task_index column; ``compute_stats.get_feature_stats``: min, max, mean, std, count and
  q01, q10, q50, q90, q99 (``meta/stats.json``).

pyarrow reads the files here; :func:`test_lerobot_loads_the_export` also loads them with
``LeRobotDataset`` where lerobot is installed (it is not in the base install: lerobot 0.4.4 pins
torch<2.11).
"""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
import pyarrow.parquet as pq  # noqa: E402

from qdp.cli.export import parse_episodes  # noqa: E402
from qdp.data.lerobot import (  # noqa: E402
    STATE_NAMES,
    LeRobotFormatError,
    export_lerobot,
    import_lerobot,
)
from qdp.data.store import DemoStore  # noqa: E402

INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
             "features"}
EPISODE_KEYS = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"}
VIDEO_INFO_KEYS = {"video.height", "video.width", "video.codec", "video.pix_fmt", "video.is_depth_map",
                   "video.fps", "video.channels", "has_audio"}
STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


@pytest.fixture(scope="module")
def exported(small_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    report = export_lerobot(small_store, out, video=False)
    return out, report


def _col(table, name) -> np.ndarray:
    c = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(c.type):
        return c.flatten().to_numpy(zero_copy_only=False).reshape(len(table), -1)
    return c.to_numpy(zero_copy_only=False)


def test_parse_episodes():
    assert parse_episodes("0-3,7") == [0, 1, 2, 3, 7]
    assert parse_episodes(None) is None
    for bad in ("a", "3-1", "1,1", ","):
        with pytest.raises(ValueError):
            parse_episodes(bad)


def test_missing_pyarrow_says_which_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    for call in (lambda: export_lerobot(tmp_path / "none.zarr", tmp_path / "o"),
                 lambda: import_lerobot(tmp_path / "ds", tmp_path / "s")):
        with pytest.raises(RuntimeError, match=r"pyarrow.*'lerobot'.*pip install 'qdp\[lerobot\]'"):
            call()


@pytest.mark.slow
def test_info_follows_lerobot_v3(exported, small_store):
    out, report = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS
    store = DemoStore(small_store)
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "panda"
    assert (info["total_episodes"], info["total_frames"]) == (2, store.n_steps)
    assert info["fps"] == 10 and info["splits"] == {"train": "0:2"} and info["video_path"] is None
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    f = info["features"]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert f[k] == {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    assert f["observation.state"] == {"dtype": "float32", "shape": [15], "names": STATE_NAMES}
    assert f["action"]["shape"] == [10] and f["query"] == {"dtype": "int64", "shape": [3],
                                                           "names": ["skill", "part", "contact"]}
    assert f["observation.environment_state"]["shape"] == [7 * len(store.attrs["parts"])]
    for ft in f.values():
        assert set(ft) >= {"dtype", "shape", "names"} and isinstance(ft["shape"], list)
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert _col(tasks, "task_index").tolist() == list(range(info["total_tasks"]))
    assert report["episodes"] == 2 and report["video"] is None


@pytest.mark.slow
def test_frames_and_episodes_equal_the_store(exported, small_store):
    out, _ = exported
    store = DemoStore(small_store)
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    assert EPISODE_KEYS <= set(eps.column_names)
    tasks = _col(pq.read_table(out / "meta/tasks.parquet"), "__index_level_0__").tolist()
    a = {k: store.step_array(k) for k in store.step_specs}
    T = store.n_steps
    assert len(data) == T
    state = np.concatenate([a["ee_pos"], a["ee_quat"], a["gripper_width"], a["joint_pos"]], axis=1)
    np.testing.assert_array_equal(_col(data, "observation.state"), state)
    np.testing.assert_array_equal(_col(data, "action"), a["action"])
    np.testing.assert_array_equal(_col(data, "observation.environment_state"),
                                  a["part_poses"].reshape(T, -1).astype(np.float32))
    np.testing.assert_array_equal(_col(data, "query"), a["query"])
    for key in ("ee_vel", "joint_vel", "action_delta", "sim_state", "part_poses", "contact_poses",
                "finger_contact", "engaged", "transition"):
        np.testing.assert_array_equal(_col(data, f"qdp.{key}").reshape(a[key].shape), a[key], err_msg=key)
    assert _col(data, "index").tolist() == list(range(T))
    ends = store.episode_ends
    for k in range(2):
        sl = store.episode_slice(k)
        e = eps.slice(k, 1).to_pylist()[0]
        assert (e["episode_index"], e["length"], e["dataset_from_index"], e["dataset_to_index"]) == (
            k, sl.stop - sl.start, sl.start, sl.stop)
        assert (e["data/chunk_index"], e["data/file_index"]) == (0, 0)
        assert e["qdp/seed"] == store.episode_array("seed")[k]
        assert e["qdp/order"] == store.episode_array("order")[k].reshape(-1).tolist()
        assert e["qdp/success"] == bool(store.episode_array("success")[k])
        fi = _col(data, "frame_index")[sl]
        assert fi.tolist() == list(range(sl.stop - sl.start))
        np.testing.assert_allclose(_col(data, "timestamp")[sl], fi / 10.0, atol=1e-6)
        assert set(_col(data, "episode_index")[sl]) == {k}
        ti = _col(data, "task_index")[sl]
        assert e["tasks"] == list(dict.fromkeys(tasks[i] for i in ti))  # sub-tasks, in order
        assert e["tasks"][0].startswith(store.attrs["furniture"] + ": stabilize")
        assert {s.split("/")[-1] for s in eps.column_names if s.startswith("stats/action/")} == STATS
        assert e["stats/action/count"] == [sl.stop - sl.start]
        np.testing.assert_allclose(e["stats/action/min"], a["action"][sl].min(0), rtol=1e-6)
    assert int(ends[-1]) == T
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats["observation.state"]) == STATS and stats["index"]["count"] == [T]
    np.testing.assert_allclose(stats["action"]["mean"], a["action"].astype(np.float64).mean(0), rtol=1e-6)


@pytest.mark.slow
def test_import_gives_back_the_store(exported, small_store, tmp_path):
    out, _ = exported
    report = import_lerobot(out, tmp_path / "back.zarr", durable=False)
    orig, back = DemoStore(small_store), DemoStore(tmp_path / "back.zarr", check_chunks=True)
    assert report["episodes"] == 2 and back.n_episodes == orig.n_episodes
    np.testing.assert_array_equal(back.episode_ends, orig.episode_ends)
    for k in orig.step_specs:
        a, b = orig.step_array(k), back.step_array(k)
        assert a.dtype == b.dtype, k
        np.testing.assert_array_equal(a, b, err_msg=k)
    for k in orig.episode_specs:
        np.testing.assert_array_equal(orig.episode_array(k), back.episode_array(k), err_msg=k)
    for k in ("furniture", "robot", "randomness", "jitter", "parts", "contacts", "control_hz", "expert_version"):
        assert back.attrs[k] == orig.attrs[k], k
    with pytest.raises(RuntimeError, match="already a store"):
        import_lerobot(out, tmp_path / "back.zarr")


@pytest.mark.slow
def test_import_refuses_a_dataset_without_qdp_fields(exported, tmp_path):
    out, _ = exported
    ds = tmp_path / "ds"
    shutil.copytree(out, ds)
    info = json.loads((ds / "meta/info.json").read_text())
    del info["features"]["qdp.sim_state"]
    (ds / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match=r"lacks the feature\(s\) qdp.sim_state that a qdp store needs"):
        import_lerobot(ds, tmp_path / "s.zarr")
    (ds / "meta/qdp_store.json").unlink()
    with pytest.raises(LeRobotFormatError, match="lacks meta/qdp_store.json"):
        import_lerobot(ds, tmp_path / "s.zarr")
    info["codebase_version"] = "v2.1"
    (ds / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match="version 'v2.1'"):
        import_lerobot(ds, tmp_path / "s.zarr")
    assert not (tmp_path / "s.zarr").exists()
    with pytest.raises(FileExistsError, match="not an empty folder"):
        export_lerobot(tmp_path / "whatever.zarr", ds, video=False)


@pytest.mark.slow
def test_export_with_a_short_video(small_store, tmp_path):
    """Two episodes at 1 frame a second (every 10th step): rendering costs ~0.25 s a frame here."""
    import imageio.v2 as imageio

    store = DemoStore(small_store)
    out = tmp_path / "v"
    report = export_lerobot(small_store, out, video=True, size=(48, 64), fps=1, episodes=[1, 0])
    info = json.loads((out / "meta/info.json").read_text())
    key = "observation.images.front"
    assert report["video"] == key and report["video_s_per_episode"] > 0
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["fps"] == 1 and info["features"][key]["shape"] == [48, 64, 3]
    assert info["features"][key]["names"] == ["height", "width", "channels"]
    assert set(info["features"][key]["info"]) == VIDEO_INFO_KEYS
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    for e, k in zip(eps, (1, 0)):  # renumbered in the order given
        sl = store.episode_slice(k)
        n = len(range(sl.start, sl.stop, 10))
        assert e["qdp/store_episode"] == k and e["length"] == n
        assert e[f"videos/{key}/file_index"] == e["episode_index"] and e[f"videos/{key}/from_timestamp"] == 0.0
        assert e[f"videos/{key}/to_timestamp"] == pytest.approx(n / 1.0)
        assert np.asarray(e[f"stats/{key}/mean"]).shape == (3, 1, 1)
        rows = data.slice(e["dataset_from_index"], n)
        np.testing.assert_array_equal(_col(rows, "qdp.sim_state"), store.step_array("sim_state", slice(sl.start, sl.stop, 10)))
        path = out / "videos" / key / "chunk-000" / f"file-{e['episode_index']:03d}.mp4"
        reader = imageio.get_reader(path)
        meta = reader.get_meta_data()
        frames = [f for f in reader]
        reader.close()
        assert len(frames) == n and frames[0].shape == (48, 64, 3)
        assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")


@pytest.mark.slow
def test_lerobot_loads_the_export(exported, small_store):
    """LeRobot's own loader (skipped where lerobot is not installed)."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except Exception as e:  # noqa: BLE001 -- absent, or its torchvision does not load beside our torch
        pytest.skip(f"lerobot is not importable here ({type(e).__name__}: {e})")
    out, _ = exported
    store = DemoStore(small_store)
    ds = LeRobotDataset(repo_id="qdp/small_store", root=out)
    assert (len(ds), ds.num_episodes, ds.fps) == (store.n_steps, 2, 10)
    last = ds[len(ds) - 1]
    np.testing.assert_array_equal(last["action"].numpy(), store.step_array("action")[-1])
    np.testing.assert_array_equal(last["query"].numpy(), store.step_array("query")[-1])
    assert int(last["episode_index"]) == 1 and last["task"].startswith(store.attrs["furniture"] + ": ")
    assert list(ds.meta.tasks.index)[int(last["task_index"])] == last["task"]
    np.testing.assert_allclose(ds.meta.stats["action"]["mean"], store.step_array("action").mean(0), rtol=1e-5)
