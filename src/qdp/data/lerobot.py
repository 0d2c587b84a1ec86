"""Demonstration stores as LeRobot datasets (format v3.0), and back.

:func:`export_lerobot` writes a :class:`~qdp.data.store.DemoStore` in the layout of LeRobot's
``LeRobotDataset`` (``codebase_version`` ``"v3.0"``, as written by lerobot 0.4.x:
``src/lerobot/datasets/lerobot_dataset.py`` and ``utils.py``)::

    <out>/
      meta/info.json                                   codebase_version, fps, features, path templates, totals
      meta/stats.json                                  per feature: min, max, mean, std, count, q01..q99
      meta/tasks.parquet                               task string (pandas index) -> task_index
      meta/episodes/chunk-000/file-000.parquet         one row per episode: episode_index, tasks, length,
                                                       data/ and videos/<key>/ chunk and file indices,
                                                       dataset_from/to_index, from/to_timestamp, stats/...
      meta/qdp_store.json                              the store's header (what `import` needs, not LeRobot)
      data/chunk-000/file-000.parquet                  one row per frame (all episodes, up to 100 MB a file)
      videos/observation.images.<camera>/chunk-000/file-<k>.mp4   (optional) one H.264 MP4 per episode

Frame features (one row per control step; ``fps`` = the store's ``control_hz``, 10 Hz)::

    observation.state               float32 (15,)  tool position [x, y, z] (m, world frame), tool quaternion
                                                   [qw, qx, qy, qz], gripper width (m), joint positions
                                                   joint_0..joint_6 (rad): ``names`` lists this order
    action                          float32 (10,)  the absolute tool target: [x, y, z] (m), rotation 6-D
                                                   (first two columns of the rotation matrix), grip command
    observation.environment_state   float32 (P*7,) part poses [x, y, z, qw, qx, qy, qz] per part, flattened
    query                           int64 (3,)     the query (skill, part, contact; contact -1 for none)
    observation.images.<camera>     video (H, W, 3) the camera re-rendered from the stored simulator states
    qdp.ee_vel float32 (6,), qdp.joint_vel float32 (7,), qdp.action_delta float32 (8,),
    qdp.sim_state float64 (S,), qdp.part_poses float64 (P*7,), qdp.contact_poses float64 (C*7,),
    qdp.finger_contact bool (P*2,), qdp.engaged int8 (C,), qdp.transition bool (1,)
                                                   the rest of the store, exactly (for :func:`import_lerobot`);
                                                   LeRobot's policies ignore keys outside observation./action
    timestamp float32, frame_index, episode_index, index, task_index int64    LeRobot's own columns

Tasks: one per *query* by default (``"one_leg: insert leg1 into hole1"``), the frame's
``task_index`` naming the sub-task it belongs to, and an episode's ``tasks`` listing its
sub-tasks in order: QDP's policy is conditioned on exactly that query, so a LeRobot
language-conditioned policy (SmolVLA, pi0) sees the same conditioning, while the others
ignore the text. ``tasks="episode"`` gives every frame of an episode one task,
``"assemble <furniture>"``.

Videos cost: each frame is a MuJoCo render of the restored state plus H.264 encoding. Measured on
the project's 2-core CPU machine (software EGL rendering, both cores busy with other jobs, the export
at ``nice 19``): 0.25-0.3 s a frame at 320x240 and hardly less at 64x48 (restoring a state takes
0.25 ms; the render dominates), so 84 s for each of two one_leg episodes of ~283 steps
(``data/one_leg_med.zarr`` episodes 0 and 1), against 0.12 s an episode for the parquet rows and
statistics. A GPU (hardware EGL) renders far faster; the report :func:`export_lerobot` returns gives
``video_s_per_episode`` for each run. ``video=False`` (``--no-video``) skips them; ``fps`` below the
control rate shortens them.

Videos are H.264 (libx264, yuv420p, through imageio-ffmpeg), not LeRobot's default AV1: LeRobot
decodes both (torchcodec or PyAV). Each episode has its own file (``from_timestamp`` 0), which the
v3.0 layout allows (LeRobot itself appends episodes into files up to 200 MB).

pyarrow is the optional extra ``lerobot``; it is imported only by the functions that need it.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np

from qdp import SIM_VERSION
from qdp.assembly.skills import SKILL_NAMES
from qdp.common.video import VideoWriter
from qdp.data.store import RANDOMNESS_CODES, DemoStore, DemoWriter, StoreError, check_out_path
from qdp.sim.env import AssemblyEnv

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000            # files per chunk folder (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILES_SIZE_IN_MB = 100   # LeRobot's DEFAULT_DATA_FILE_SIZE_IN_MB
VIDEO_FILES_SIZE_IN_MB = 200  # LeRobot's DEFAULT_VIDEO_FILE_SIZE_IN_MB
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH, STATS_PATH, TASKS_PATH, QDP_PATH = "meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/qdp_store.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES -> stats q01, q10, q50, q90, q99
STATE_NAMES = ["ee_x", "ee_y", "ee_z", "ee_qw", "ee_qx", "ee_qy", "ee_qz", "gripper_width"] + [f"joint_{i}" for i in range(7)]
ACTION_NAMES = ["x", "y", "z"] + [f"rot6d_{i}" for i in range(6)] + ["grip"]
POSE_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz"]
DEFAULT_FEATURES = {  # LeRobot's utils.DEFAULT_FEATURES, appended after the dataset's own
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
# store key -> exact-copy feature (dtype as stored)
EXTRA = {"ee_vel": "qdp.ee_vel", "joint_vel": "qdp.joint_vel", "action_delta": "qdp.action_delta",
         "sim_state": "qdp.sim_state", "part_poses": "qdp.part_poses", "contact_poses": "qdp.contact_poses",
         "finger_contact": "qdp.finger_contact", "engaged": "qdp.engaged", "transition": "qdp.transition"}
EPISODE_COLUMNS = ("qdp/seed", "qdp/order", "qdp/success", "qdp/randomness")
_HEADER_KEYS_SET_BY_WRITER = ("schema", "schema_version", "sim_version", "qdp_version", "randomness_codes",
                              "step_keys", "episode_keys", "commit")


class LeRobotFormatError(ValueError):
    """A LeRobot dataset that qdp cannot import (wrong version, a field qdp needs is missing)."""


def _pyarrow():
    """``(pyarrow, pyarrow.parquet)``, or a RuntimeError saying how to install them."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise RuntimeError("LeRobot datasets need pyarrow, the optional extra 'lerobot': "
                           "pip install 'qdp[lerobot]' (or pip install pyarrow==26.0.1)") from None
    return pa, pq


def _chunk_file(k: int) -> dict:
    """The chunk and file index of the ``k``-th file of a kind (LeRobot's update_chunk_file_indices)."""
    return {"chunk_index": k // CHUNKS_SIZE, "file_index": k % CHUNKS_SIZE}


def _features(store: DemoStore, video_key: str | None, size: tuple[int, int], fps: float) -> dict:
    parts, contacts = store.attrs["parts"], store.attrs["contacts"]
    S = store.step_specs["sim_state"].shape[0]
    f = {
        "observation.state": {"dtype": "float32", "shape": [15], "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": [10], "names": ACTION_NAMES},
        "observation.environment_state": {"dtype": "float32", "shape": [7 * len(parts)],
                                          "names": [f"{p}.{n}" for p in parts for n in POSE_NAMES]},
        "query": {"dtype": "int64", "shape": [3], "names": ["skill", "part", "contact"]},
        "qdp.ee_vel": {"dtype": "float32", "shape": [6], "names": ["vx", "vy", "vz", "wx", "wy", "wz"]},
        "qdp.joint_vel": {"dtype": "float32", "shape": [7], "names": [f"joint_{i}" for i in range(7)]},
        "qdp.action_delta": {"dtype": "float32", "shape": [8], "names": [f"delta_{i}" for i in range(8)]},
        "qdp.sim_state": {"dtype": "float64", "shape": [S], "names": None},
        "qdp.part_poses": {"dtype": "float64", "shape": [7 * len(parts)],
                           "names": [f"{p}.{n}" for p in parts for n in POSE_NAMES]},
        "qdp.contact_poses": {"dtype": "float64", "shape": [7 * len(contacts)],
                              "names": [f"{c}.{n}" for c in contacts for n in POSE_NAMES]},
        "qdp.finger_contact": {"dtype": "bool", "shape": [2 * len(parts)],
                               "names": [f"{p}.{s}" for p in parts for s in ("left", "right")]},
        "qdp.engaged": {"dtype": "int8", "shape": [len(contacts)], "names": list(contacts)},
        "qdp.transition": {"dtype": "bool", "shape": [1], "names": None},
    }
    if video_key:
        H, W = size
        f[video_key] = {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
                        "info": {"video.height": H, "video.width": W, "video.codec": "h264",
                                 "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                 "video.channels": 3, "has_audio": False}}
    return {**f, **DEFAULT_FEATURES}


def _task_text(furniture: str, parts: list[str], contacts: list[str], q) -> str:
    s, i, j = (int(v) for v in q)
    skill = SKILL_NAMES[s] if 0 <= s < len(SKILL_NAMES) else "idle"
    part = parts[i] if 0 <= i < len(parts) else "none"
    return f"{furniture}: {skill} {part}" + (f" into {contacts[j]}" if 0 <= j < len(contacts) else "")


def _stats(x: np.ndarray) -> dict:
    """LeRobot's per-feature statistics of ``(N, n)`` values (exact quantiles)."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0)):
        out[f"q{int(round(q * 100)):02d}"] = v
    return {k: v.tolist() for k, v in out.items()}


def _video_stats(frames: np.ndarray, count: int) -> dict:
    """Per-channel statistics of ``(N, H, W, 3)`` uint8 frames in [0, 1], shaped (3, 1, 1) as LeRobot's."""
    x = frames.reshape(-1, 3).astype(np.float64) / 255.0
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0)):
        out[f"q{int(round(q * 100)):02d}"] = v
    res = {k: v.reshape(3, 1, 1).tolist() for k, v in out.items()}
    res["count"] = [int(count)]
    return res


def _merge_video_stats(stats: list[dict]) -> dict:
    """Aggregate per-episode image statistics as LeRobot's aggregate_feature_stats does (weighted)."""
    n = np.array([s["count"][0] for s in stats], dtype=np.float64)
    get = lambda k: np.array([s[k] for s in stats], dtype=np.float64)  # noqa: E731
    w = (n / n.sum())[:, None, None, None]
    mean = (get("mean") * w).sum(0)
    var = ((get("std") ** 2 + (get("mean") - mean) ** 2) * w).sum(0)
    out = {"min": get("min").min(0), "max": get("max").max(0), "mean": mean, "std": np.sqrt(var)}
    for q in QUANTILES:
        k = f"q{int(round(q * 100)):02d}"
        out[k] = (get(k) * w).sum(0)
    res = {k: v.tolist() for k, v in out.items()}
    res["count"] = [int(n.sum())]
    return res


def _arrow_column(pa, x: np.ndarray, dtype: str, shape: list[int]):
    """A column as LeRobot's ``datasets`` features store it: a value for shape (1,), else a
    fixed-size list (``datasets.Sequence(length=n)``)."""
    x = np.ascontiguousarray(np.asarray(x).astype(dtype, copy=False))
    if shape == [1]:
        return pa.array(x.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), int(shape[0]))


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet as pandas writes LeRobot's ``DataFrame({"task_index": ...}, index=tasks)``."""
    meta = {"index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                                "metadata": {"encoding": "UTF-8"}}],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}],
            "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3"}
    t = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                  "__index_level_0__": pa.array(tasks, type=pa.string())})
    return t.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})


def _check_new_out(out: Path) -> Path:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty folder; give a new output folder")
    return out


def _new_out_folder(out: Path) -> Path:
    _check_new_out(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.exporting-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    return tmp


def export_lerobot(store_path: str | Path, out: str | Path, *, episodes: list[int] | None = None,
                   video: bool = True, camera: str = "front", size: tuple[int, int] = (240, 320),
                   fps: float | None = None, tasks: str = "query",
                   progress: Callable[[str], None] | None = None) -> dict:
    """Write the store at ``store_path`` (or its ``episodes``) as a LeRobot v3.0 dataset in ``out``.

    Args:
        episodes: store episode indices to export (default all), renumbered 0..E-1 in that order
            (``qdp/store_episode`` in the episodes table keeps the store's index).
        video: render ``camera`` from the stored simulator states into ``observation.images.<camera>``
            (H.264 MP4, ``size`` = (H, W) pixels); costs ~20 ms a frame (module docstring).
        fps: frames per second of the dataset; the store's ``control_hz`` (default) or a divisor
            of it, keeping every ``control_hz / fps``-th step.
        tasks: ``"query"`` (a task per sub-task query, default) or ``"episode"`` (``assemble <furniture>``).

    ``out`` must be new or an empty folder; the dataset is built in a hidden sibling folder and
    renamed into place, so an interrupted export leaves no half-written dataset.

    Returns a report: episodes, frames, tasks, files, ``video_s_per_episode`` (render + encode) and
    ``data_s_per_episode`` (reading the store, statistics, parquet).
    """
    pa, pq = _pyarrow()
    if tasks not in ("query", "episode"):
        raise ValueError(f"tasks must be 'query' or 'episode', got {tasks!r}")
    out = _check_new_out(Path(out))  # before the store is read
    store = DemoStore(store_path)
    sel = list(range(store.n_episodes)) if episodes is None else [int(k) for k in episodes]
    if not sel:
        raise ValueError(f"{store.path} has no episodes to export")
    for k in sel:
        store.episode_slice(k)  # IndexError for an episode the store lacks
    hz = float(store.attrs.get("control_hz", 10.0))
    fps = hz if fps is None else float(fps)
    stride = hz / fps
    if fps <= 0 or abs(stride - round(stride)) > 1e-9:
        raise ValueError(f"--fps {fps:g}: give the store's control rate {hz:g} Hz or a divisor of it")
    stride = int(round(stride))
    fps_out = int(fps) if float(fps).is_integer() else fps
    furniture, parts, contacts = store.attrs["furniture"], list(store.attrs["parts"]), list(store.attrs["contacts"])
    video_key = f"observation.images.{camera}" if video else None
    features = _features(store, video_key, size, fps_out)
    tmp = _new_out_folder(out)
    t_start = time.perf_counter()
    env = None
    try:
        if video:
            env = AssemblyEnv(furniture=furniture, robot=store.attrs.get("robot", "panda"), image_size=tuple(size))
            if env.sim.state_size != features["qdp.sim_state"]["shape"][0]:
                raise StoreError(f"{store.path}: stored states have size {features['qdp.sim_state']['shape'][0]}, "
                                 f"the simulator's are {env.sim.state_size}")
            env.reset(seed=0)
        task_ids: dict[str, int] = {}
        ep_order, ep_seed, ep_success, ep_rand = (store.episode_array(k) for k in ("order", "seed", "success", "randomness"))
        code_names = {v: k for k, v in RANDOMNESS_CODES.items()}
        columns: dict[str, list] = {}  # over all frames, for stats.json
        video_stats, rows, data_files = [], [], []
        writer, file_bytes, n_files, index0 = None, 0, 0, 0
        t_video = t_data = 0.0
        for e, k in enumerate(sel):
            t0 = time.perf_counter()
            sl = store.episode_slice(k)
            sl = slice(sl.start, sl.stop, stride)
            raw = {key: store.step_array(key, sl) for key in store.step_specs}
            T = len(raw["action"])
            q = raw["query"].astype(np.int64)
            texts = ([_task_text(furniture, parts, contacts, x) for x in q] if tasks == "query"
                     else [f"assemble {furniture}"] * T)
            ep_tasks = list(dict.fromkeys(texts))
            for t in ep_tasks:
                task_ids.setdefault(t, len(task_ids))
            frame = {
                "observation.state": np.concatenate([raw["ee_pos"], raw["ee_quat"], raw["gripper_width"],
                                                     raw["joint_pos"]], axis=1),
                "action": raw["action"],
                "observation.environment_state": raw["part_poses"].reshape(T, -1),
                "query": q,
                **{EXTRA[key]: raw[key].reshape(T, -1) for key in EXTRA},
                "timestamp": np.arange(T, dtype=np.float32) / np.float32(fps),
                "frame_index": np.arange(T, dtype=np.int64),
                "episode_index": np.full(T, e, dtype=np.int64),
                "index": np.arange(index0, index0 + T, dtype=np.int64),
                "task_index": np.array([task_ids[t] for t in texts], dtype=np.int64),
            }
            frame = {key: np.asarray(v).astype(features[key]["dtype"], copy=False) for key, v in frame.items()}
            table = pa.table({key: _arrow_column(pa, v, features[key]["dtype"], features[key]["shape"])
                              for key, v in frame.items()})
            if writer is not None and file_bytes + table.nbytes > DATA_FILES_SIZE_IN_MB * 2**20:
                writer.close()
                writer, file_bytes = None, 0
                n_files += 1
            if writer is None:
                path = tmp / DATA_PATH.format(**_chunk_file(n_files))
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, table.schema, compression="snappy")
                data_files.append(path)
            writer.write_table(table)
            file_bytes += table.nbytes
            for key, v in frame.items():
                columns.setdefault(key, []).append(v.reshape(T, -1))
            row = {"episode_index": e, "tasks": ep_tasks, "length": T,
                   "data/chunk_index": _chunk_file(n_files)["chunk_index"],
                   "data/file_index": _chunk_file(n_files)["file_index"],
                   "dataset_from_index": index0, "dataset_to_index": index0 + T}
            stats = {key: _stats(v) for key, v in frame.items()}
            t_data += time.perf_counter() - t0
            if video:
                t0 = time.perf_counter()
                cf = _chunk_file(e)
                vpath = tmp / VIDEO_PATH.format(video_key=video_key, **cf)
                sample = []
                with VideoWriter(vpath, fps=fps_out) as vw:
                    for t in range(T):
                        env.set_state(raw["sim_state"][t])
                        rgb = env.render_camera(camera, depth=False, segmentation=False).rgb
                        vw.add(rgb)
                        if t % max(1, T // 30) == 0:
                            sample.append(rgb[::4, ::4])
                stats[video_key] = _video_stats(np.stack(sample), T)
                video_stats.append(stats[video_key])
                row.update({f"videos/{video_key}/chunk_index": cf["chunk_index"],
                            f"videos/{video_key}/file_index": cf["file_index"],
                            f"videos/{video_key}/from_timestamp": 0.0,
                            f"videos/{video_key}/to_timestamp": T / fps})
                t_video += time.perf_counter() - t0
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            row.update({f"stats/{key}/{s}": v for key, st in stats.items() for s, v in st.items()})
            row.update({"qdp/store_episode": k, "qdp/seed": int(ep_seed[k]),
                        "qdp/order": ep_order[k].astype(np.int64).reshape(-1).tolist(),
                        "qdp/success": bool(ep_success[k]), "qdp/randomness": code_names[int(ep_rand[k])]})
            rows.append(row)
            index0 += T
            if progress:
                progress(f"episode {k}: {T} frames")
        if writer is not None:
            writer.close()
        (tmp / "meta").mkdir(exist_ok=True)
        ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), ep_path, compression="snappy")
        pq.write_table(_tasks_table(pa, list(task_ids)), tmp / TASKS_PATH)
        all_stats = {key: _stats(np.concatenate(v)) for key, v in columns.items()}
        if video:
            all_stats[video_key] = _merge_video_stats(video_stats)
        (tmp / STATS_PATH).write_text(json.dumps(all_stats, indent=4))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": store.attrs.get("robot", "panda"),
            "total_episodes": len(sel), "total_frames": index0, "total_tasks": len(task_ids),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": fps_out,
            "splits": {"train": f"0:{len(sel)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video else None, "features": features,
        }
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4))
        header = {k: v for k, v in store.attrs.items() if k != "commit"}
        (tmp / QDP_PATH).write_text(json.dumps({"store": header, "source": str(store.path), "stride": stride,
                                                "tasks": tasks}, indent=1))
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if env is not None:
            env.close()
    E = len(sel)
    return {"out": str(out), "episodes": E, "frames": index0, "tasks": len(task_ids), "fps": fps_out,
            "video": video_key, "data_files": len(data_files),
            "video_s_per_episode": round(t_video / E, 3) if video else None,
            "data_s_per_episode": round(t_data / E, 3), "wall_s": round(time.perf_counter() - t_start, 2)}


# ---------------------------------------------------------------------------------- import
def _numpy(pa, col, T: int) -> np.ndarray:
    """A parquet column (a value, or a fixed-size or variable list, per row) as a ``(T, n)`` array."""
    col = col.combine_chunks()
    t = col.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        col = col.flatten()
    return np.asarray(col.to_numpy(zero_copy_only=False)).reshape(T, -1)


def _required(header: dict) -> dict[str, list[int]]:
    P, C = len(header["parts"]), len(header["contacts"])
    S = int(header["step_keys"]["sim_state"][0][0])
    return {"observation.state": [15], "action": [10], "query": [3], "qdp.ee_vel": [6], "qdp.joint_vel": [7],
            "qdp.action_delta": [8], "qdp.sim_state": [S], "qdp.part_poses": [7 * P], "qdp.contact_poses": [7 * C],
            "qdp.finger_contact": [2 * P], "qdp.engaged": [C], "qdp.transition": [1],
            "episode_index": [1], "frame_index": [1], "index": [1]}


def read_lerobot_header(dataset: str | Path) -> tuple[dict, dict]:
    """``(info, qdp header)`` of a dataset, checked for what :func:`import_lerobot` needs, else
    :class:`LeRobotFormatError` naming what is missing."""
    root = Path(dataset)
    if not (root / INFO_PATH).is_file():
        raise LeRobotFormatError(f"{root} is not a LeRobot dataset (no {INFO_PATH})")
    info = json.loads((root / INFO_PATH).read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise LeRobotFormatError(f"{root} is a LeRobot dataset of version {info.get('codebase_version')!r}; qdp "
                                 f"imports {CODEBASE_VERSION!r} (convert it with LeRobot's "
                                 f"lerobot.datasets.v30.convert_dataset_v21_to_v30 first)")
    if not (root / QDP_PATH).is_file():
        raise LeRobotFormatError(f"{root} lacks {QDP_PATH} (the furniture, robot, part and contact names and the "
                                 f"simulator version a qdp store needs); only datasets written by "
                                 f"`qdp export lerobot` can be imported")
    meta = json.loads((root / QDP_PATH).read_text())
    header = dict(meta.get("store", {}))
    missing = [k for k in ("furniture", "robot", "parts", "contacts", "sim_version", "step_keys") if k not in header]
    if missing:
        raise LeRobotFormatError(f"{root / QDP_PATH} lacks {', '.join(missing)}, which a qdp store needs")
    if header["sim_version"] != SIM_VERSION:
        raise LeRobotFormatError(f"{root} was recorded with simulator {header['sim_version']!r}, this qdp simulates "
                                 f"{SIM_VERSION!r}: its simulator states would not replay")
    feats = info.get("features", {})
    need = _required(header)
    missing = [k for k in need if k not in feats]
    if missing:
        raise LeRobotFormatError(f"{root} lacks the feature(s) {', '.join(missing)} that a qdp store needs "
                                 f"(simulator states, poses, contacts and queries, as `qdp export lerobot` writes "
                                 f"them); it cannot be imported")
    bad = [f"{k} has shape {feats[k].get('shape')}, expected {v}" for k, v in need.items()
           if list(feats[k].get("shape", [])) != v]
    if feats["observation.state"].get("names") != STATE_NAMES:
        bad.append(f"observation.state's names are {feats['observation.state'].get('names')}, expected {STATE_NAMES}")
    if bad:
        raise LeRobotFormatError(f"{root}: " + "; ".join(bad))
    return info, meta


def import_lerobot(dataset: str | Path, out: str | Path, *, durable: bool = True,
                   progress: Callable[[str], None] | None = None) -> dict:
    """Write the LeRobot v3.0 dataset ``dataset`` (as :func:`export_lerobot` writes it) into a new
    demonstration store ``out``, through :class:`~qdp.data.store.DemoWriter`.

    Every per-step array of the store comes back exactly (floats keep their stored precision:
    ``observation.state`` and ``action`` are float32 as in the store, part and contact poses and
    simulator states float64 from the ``qdp.*`` columns); per-episode seed, assembly order, success
    and randomness from the episodes table's ``qdp/*`` columns; the header from ``meta/qdp_store.json``.
    The new store records one attempt per episode (an exported store's failed attempts are not
    exported). A dataset lacking any of these raises :class:`LeRobotFormatError`.
    """
    pa, pq = _pyarrow()
    import pyarrow.compute as pc

    root = Path(dataset)
    info, meta = read_lerobot_header(root)
    out = check_out_path(out)
    if (out / "zarr.json").is_file():
        raise StoreError(f"{out} is already a store; import into a new folder")
    header = {k: v for k, v in meta["store"].items() if k not in _HEADER_KEYS_SET_BY_WRITER}
    stride = int(meta.get("stride", 1))
    if stride != 1:
        header["control_hz"] = float(info["fps"])
    header["imported_from"] = {"lerobot": str(root), "stride": stride}
    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    data_files = sorted((root / "data").glob("*/*.parquet"))
    if not ep_files or not data_files:
        raise LeRobotFormatError(f"{root} has no {'meta/episodes' if not ep_files else 'data'} parquet files")
    eps = pa.concat_tables([pq.read_table(f) for f in ep_files])
    missing = [c for c in ("episode_index", "dataset_from_index", "dataset_to_index", *EPISODE_COLUMNS)
               if c not in eps.column_names]
    if missing:
        raise LeRobotFormatError(f"{root}'s episodes table lacks {', '.join(missing)}, which a qdp store needs "
                                 f"(per-episode seed, assembly order, success and randomness)")
    need = _required(meta["store"])
    data = pa.concat_tables([pq.read_table(f, columns=list(need)) for f in data_files])
    data = data.take(pc.sort_indices(data, sort_keys=[("index", "ascending")]))
    index = data.column("index").to_numpy()
    P, C = len(header["parts"]), len(header["contacts"])
    S = need["qdp.sim_state"][0]
    max_legs = len(eps.column("qdp/order")[0].as_py()) // 2
    eps = eps.sort_by("episode_index").to_pydict()
    writer = DemoWriter(out, header, P, C, S, max_legs=max_legs, durable=durable)
    steps_total = 0
    try:
        for e in range(len(eps["episode_index"])):
            lo = int(np.searchsorted(index, eps["dataset_from_index"][e]))
            hi = int(np.searchsorted(index, eps["dataset_to_index"][e]))
            T = hi - lo
            if T <= 0 or int(index[hi - 1]) - int(index[lo]) != T - 1:
                raise LeRobotFormatError(f"{root}: episode {eps['episode_index'][e]}'s frames "
                                         f"{eps['dataset_from_index'][e]}..{eps['dataset_to_index'][e]} are not in data/")
            rows = data.slice(lo, T)
            x = {k: _numpy(pa, rows.column(k), T) for k in need}
            if np.any(x["episode_index"][:, 0] != eps["episode_index"][e]) or np.any(x["frame_index"][:, 0] != np.arange(T)):
                raise LeRobotFormatError(f"{root}: the frames of episode {eps['episode_index'][e]} are out of order")
            s = x["observation.state"]
            steps = {"ee_pos": s[:, 0:3], "ee_quat": s[:, 3:7], "gripper_width": s[:, 7:8], "joint_pos": s[:, 8:15],
                     "action": x["action"], "query": x["query"].astype(np.int16),
                     "ee_vel": x["qdp.ee_vel"], "joint_vel": x["qdp.joint_vel"], "action_delta": x["qdp.action_delta"],
                     "sim_state": x["qdp.sim_state"], "part_poses": x["qdp.part_poses"].reshape(T, P, 7),
                     "contact_poses": x["qdp.contact_poses"].reshape(T, C, 7),
                     "finger_contact": x["qdp.finger_contact"].reshape(T, P, 2).astype(bool),
                     "engaged": x["qdp.engaged"].astype(np.int8),
                     "transition": x["qdp.transition"].reshape(T).astype(bool)}
            order = np.asarray(eps["qdp/order"][e], dtype=np.int16).reshape(-1, 2)
            episode = {"seed": int(eps["qdp/seed"][e]), "order": [tuple(int(v) for v in r) for r in order],
                       "success": bool(eps["qdp/success"][e]), "randomness": eps["qdp/randomness"][e]}
            if episode["randomness"] not in RANDOMNESS_CODES:
                raise LeRobotFormatError(f"{root}: episode {e} has randomness {episode['randomness']!r}, "
                                         f"not one of {sorted(RANDOMNESS_CODES)}")
            writer.append(steps, episode, keep=True)
            steps_total += T
            if progress:
                progress(f"episode {e}: {T} steps")
    finally:
        writer.close()
    return {"out": str(out), "episodes": len(eps["episode_index"]), "steps": steps_total,
            "furniture": header["furniture"]}
