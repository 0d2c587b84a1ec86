"""Collecting scripted demonstrations into a store, in parallel, resumably.

Episode ``k`` of a collection uses seed ``seed + k`` for the layout, the assembly order, the
expert's noise and the jitter, so an episode is a pure function of its seed. The main process
is the only writer; workers return whole episodes. Killing the collection loses at most the
episodes in flight; running the same command again skips every seed already attempted
(kept or rejected) and continues to the target number of kept episodes.

SIGTERM or SIGINT to the main process stops the collection: a commit in progress finishes first,
the workers are terminated, and :class:`Stopped` is raised (``qdp collect`` exits 143 or 130).
Workers also watch the main process and exit when it is gone, so even a SIGKILL of the main
process alone leaves no worker (and so no forkserver or resource tracker) behind.
"""

from __future__ import annotations

import os
import signal
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from qdp.assembly.furniture import FURNITURE
from qdp.assembly.transforms import mat_from_rot6d, mat_to_quat, quat_to_mat
from qdp.common.checks import Checker
from qdp.common.procs import Stopped, StopOnSignals, check_ray_address, end_pool, ray_pool, worker_init
from qdp.data.store import DemoStore, DemoWriter, check_out_path
from qdp.expert.config import EXPERT_VERSION
from qdp.expert.policy import ExpertPolicy, random_assembly_order, task_queries
from qdp.rollout.runner import run_task
from qdp.sim.env import AssemblyEnv
from qdp.sim.randomness import LEVELS


@dataclass(frozen=True)
class JitterConfig:
    """Per-step jitter of asset states during collection (uniform half-ranges)."""

    pos: float = 0.001  # m
    yaw: float = float(np.deg2rad(0.5))  # rad
    enabled: bool = True

    def __post_init__(self):
        with Checker(self) as c:
            c.number("pos", 0.0)
            c.number("yaw", 0.0)
            c.flag("enabled")


@dataclass(frozen=True)
class CollectConfig:
    """A collection: ``episodes`` kept episodes of ``furniture`` at ``randomness``, from seed
    ``seed`` on (episode ``k``: ``seed + k``), by ``workers`` processes (or, with ``ray`` an
    address, ``workers`` Ray actors: :func:`qdp.common.procs.ray_pool`; execution only, as
    ``workers``: the store records neither)."""

    furniture: str = "square_table"
    randomness: str = "med"
    episodes: int = 300
    seed: int = 0
    workers: int = 2
    keep_failed: bool = False
    jitter: JitterConfig = JitterConfig()
    robot: str = "panda"
    ray: str | None = None

    def __post_init__(self):
        check_ray_address(self.ray)
        with Checker(self) as c:
            c.one_of("furniture", FURNITURE)
            c.one_of("randomness", LEVELS)
            c.integer("episodes", 1)
            c.integer("seed", 0)
            c.integer("workers", 1)
            c.flag("keep_failed")
            c.require("jitter", isinstance(self.jitter, JitterConfig),
                      f"must be a JitterConfig, got {type(self.jitter).__name__}")


_ENV_CACHE: dict = {}


def _env(furniture: str, randomness: str, robot: str):
    key = (furniture, randomness, robot)
    if _ENV_CACHE.get("key") != key:
        _ENV_CACHE.clear()
        _ENV_CACHE.update(key=key, env=AssemblyEnv(furniture=furniture, randomness=randomness, robot=robot))
    return _ENV_CACHE["env"]


STEP_ROW_KEYS = ("ee_pos", "ee_quat", "ee_vel", "gripper_width", "joint_pos", "joint_vel", "action", "action_delta",
                 "sim_state", "part_poses", "contact_poses", "finger_contact", "engaged", "query", "transition")


def empty_rows() -> dict[str, list]:
    return {k: [] for k in STEP_ROW_KEYS}


def append_row(rows: dict[str, list], env, o: dict, action: np.ndarray, query, first: bool) -> None:
    """Append one step's store row (the observation ``o`` before ``action`` is applied)."""
    r = o["robot"]
    for k in ("ee_pos", "ee_quat", "ee_vel", "gripper_width", "joint_pos", "joint_vel"):
        rows[k].append(r[k])
    action = np.asarray(action, dtype=np.float64)
    rows["action"].append(action)
    R_t = mat_from_rot6d(action[3:9])
    dq = mat_to_quat(R_t @ quat_to_mat(r["ee_quat"]).T)  # world-frame rotation, wxyz
    rows["action_delta"].append(np.concatenate([action[:3] - r["ee_pos"], dq[[1, 2, 3, 0]], action[9:10]]))
    rows["sim_state"].append(env.unwrapped.get_state())
    rows["part_poses"].append(o["parts"])
    rows["contact_poses"].append(o["contacts"])
    rows["finger_contact"].append(np.asarray(o["finger_contact"]).astype(bool))
    rows["engaged"].append(o["engaged"])
    rows["query"].append(query.as_array())
    rows["transition"].append(bool(first))


def record_episode(cfg: CollectConfig, seed: int) -> tuple[dict[str, np.ndarray], dict]:
    """Run the expert on one seeded episode and return (per-step arrays, episode info)."""
    env = _env(cfg.furniture, cfg.randomness, cfg.robot)
    spec = env.furniture
    obs, _ = env.reset(seed=seed)
    order = random_assembly_order(spec, np.random.default_rng(seed), parts=obs["parts"])
    policy = ExpertPolicy(spec, seed=seed, robot=cfg.robot)
    jitter_rng = np.random.default_rng([seed, 1])
    rows = empty_rows()

    def on_step(o: dict, action: np.ndarray, query, first: bool) -> None:
        append_row(rows, env, o, action, query, first)
        if cfg.jitter.enabled:
            env.jitter_parts(jitter_rng, cfg.jitter.pos, cfg.jitter.yaw)

    result, _ = run_task(env, policy, task_queries(spec, order), seed=seed, order=order, obs=obs, on_step=on_step)
    steps = {k: np.asarray(v) for k, v in rows.items()}
    info = {"seed": seed, "order": order, "success": result.success, "randomness": cfg.randomness,
            "outcomes": [asdict(o) for o in result.outcomes], "steps": result.steps}
    return steps, info


def _worker(args):
    cfg, seed = args
    return record_episode(cfg, seed)


def collect(cfg: CollectConfig, out: str | Path, progress: bool = True) -> dict:
    """Collect until the store at ``out`` holds ``cfg.episodes`` kept episodes.

    A store begun by another version of the scripted expert is refused (its episodes would be
    mixed with the current expert's). Returns a summary: episodes kept and attempted in this run,
    wall time, steps per second.
    """
    check_out_path(out)  # a bad output path fails before the simulator is built
    probe = AssemblyEnv(furniture=cfg.furniture, randomness=cfg.randomness, robot=cfg.robot)
    spec = probe.furniture
    header = {
        "furniture": cfg.furniture, "robot": cfg.robot, "randomness": cfg.randomness,
        "jitter": asdict(cfg.jitter), "collection": {"seed": cfg.seed, "keep_failed": cfg.keep_failed},
        "parts": [p.name for p in spec.parts], "contacts": [c.name for c in spec.contacts],
        "control_hz": probe.sim.config.control_hz, "expert_version": EXPERT_VERSION,
    }
    writer = DemoWriter(out, header, spec.n_parts, spec.n_contacts, probe.sim.state_size)
    probe.close()
    existing = DemoStore(out)
    done_seeds = writer.attempted_seeds() | set(int(s) for s in existing.episode_array("seed"))
    kept0 = writer.n_episodes

    def seeds():
        k = 0
        while True:
            s = cfg.seed + k
            k += 1
            if s not in done_seeds:
                yield s

    gen = seeds()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=kept0, unit="ep", desc=f"collect {cfg.furniture}")
    t0 = time.perf_counter()
    attempted = kept = steps_total = successes = 0
    workers = max(1, cfg.workers)
    stop = StopOnSignals()

    def commit(steps, info):
        nonlocal attempted, kept, steps_total, successes
        with stop.commit():
            attempted, kept, steps_total, successes = _commit(writer, cfg, steps, info, bar, t0,
                                                              attempted, kept, steps_total, successes)

    def run_pool(pool):
        inflight = set()
        while writer.n_episodes < cfg.episodes or inflight:
            while writer.n_episodes + len(inflight) < cfg.episodes + (workers - 1) \
                    and len(inflight) < 2 * workers and writer.n_episodes < cfg.episodes:
                inflight.add(pool.submit(_worker, (cfg, next(gen))))
            finished, inflight = wait(inflight, return_when=FIRST_COMPLETED)
            for f in finished:
                steps, info = f.result()
                if writer.n_episodes >= cfg.episodes:
                    continue  # target reached by episodes that finished first
                commit(steps, info)

    try:
        with stop:
            if cfg.ray is not None:
                with ray_pool(workers, address=cfg.ray) as pool:  # any exception kills the actors
                    run_pool(pool)
            elif workers == 1:
                while writer.n_episodes < cfg.episodes:
                    commit(*record_episode(cfg, next(gen)))
            else:
                ctx = get_context("forkserver")
                pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=worker_init,
                                           initargs=(os.getpid(),))
                try:
                    run_pool(pool)
                except BaseException:
                    end_pool(pool)
                    raise
                pool.shutdown(wait=True)
    except Stopped as e:
        raise Stopped(e.signum, f"stopped by {signal.Signals(e.signum).name}: {out} holds {writer.n_episodes} "
                                f"committed episodes; run the same command again to resume") from None
    finally:
        writer.close()
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    return {
        "store": str(out), "episodes_in_store": writer.n_episodes, "kept_this_run": kept,
        "attempted_this_run": attempted, "success_rate_this_run": (successes / attempted) if attempted else None,
        "steps_this_run": steps_total, "wall_time_s": round(wall, 1),
        "steps_per_s_per_worker": round(steps_total / wall / workers, 1) if wall > 0 else None,
        "workers": workers, "store_bytes": _du(Path(out)),
    }


def _commit(writer, cfg, steps, info, bar, t0, attempted, kept, steps_total, successes):
    keep = bool(info["success"]) or cfg.keep_failed
    writer.append(steps, info, keep=keep)
    attempted += 1
    successes += int(bool(info["success"]))
    steps_total += int(len(steps["action"]))
    if keep:
        kept += 1
        if bar is not None:
            bar.update(1)
    if bar is not None:
        dt = time.perf_counter() - t0
        bar.set_postfix(ep_per_s=f"{attempted / dt:.2f}", success=f"{successes}/{attempted}")
    return attempted, kept, steps_total, successes


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
