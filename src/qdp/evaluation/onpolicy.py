"""States the learned low level visits, for training the encoder on them (DAgger-style aggregation).

The encoder is trained on the scripted expert's states. In closed loop the learned decoders,
acting on the encoder's own estimates, drive the scene to states the expert never visits (a
tabletop pushed at another angle, the hand beside a leg rather than over it), and there the
estimates are worst — most of QDP's failed skills are attributed to pose estimation. The encoder
needs no expert label for such a state: its targets are the simulator's true poses. So this
module rolls out the learned policy (encoder + decoders, as ``qdp eval`` runs it), records every
step it takes into a demonstration store of the usual schema, and ``qdp train encoder
--extra-store`` mixes those states into the encoder's training set (the clouds are composed from
the recorded poses, as for the demonstrations).

A failed skill ends an episode, so late skills would be visited rarely. With ``expert_prefix``
each episode first lets the scripted expert execute the first ``k`` of its queries (``k`` drawn
uniformly from ``0 .. len(queries) - 1`` with the episode's seed; those steps are not recorded),
then the learned policy takes over: every skill gets its share of on-policy states.

The actions in such a store are the learned policy's, not demonstrations: the decoders' training
refuses it (``source: onpolicy`` in its attributes, :func:`qdp.data.sources.check_demonstrations`).
Where it sits: it runs its episodes on the one episode runner (:mod:`qdp.rollout.runner`, lockstep
stepping) and writes the store of ``data``, neither of which needs the evaluation harness; but it
builds the learned policy with the one policy factory (:func:`qdp.evaluation.policies.policy_factory`,
the same loading as ``qdp eval``), which lives in ``evaluation``, so it does too. ``data``, below
``policies``, may not import a policy and so cannot hold it.
"""

from __future__ import annotations

import time
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qdp.assembly.furniture import FURNITURE, get_furniture
from qdp.common.checks import Checker
from qdp.common.procs import check_ray_address, executor
from qdp.data.collect import append_row, empty_rows
from qdp.data.sources import ONPOLICY_SOURCE
from qdp.data.store import DemoStore, DemoWriter, StoreError
from qdp.evaluation.deployable import CLOUDS, observer_factory
from qdp.evaluation.policies import PolicyChoice, policy_factory
from qdp.expert.policy import ExpertPolicy
from qdp.rollout.runner import default_setup, run_lockstep, run_task
from qdp.sim.env import AssemblyEnv
from qdp.sim.randomness import LEVELS


@dataclass(frozen=True)
class StateCollectConfig:
    """What to roll out and how.

    ``policy_dir``: a folder of ``qdp train`` (its ``encoder/`` and ``decoder_<skill>/``);
    ``encoder_dir``: take the encoder from this folder instead (a later aggregation round).
    ``episodes`` start at seed ``seed`` (keep them apart from evaluation seeds, 20000+).
    ``envs`` environments per worker are stepped in lockstep (batched inference); ``chunk``
    episodes go to a worker at a time and are stored together when it returns (a kill loses
    the chunks in flight). Each chunk's policy draws its noise from the chunk's first seed, so
    another ``chunk`` collects other on-policy states (the same seeds, layouts and expert prefixes).
    ``cloud``: where the policy's cloud comes from (:mod:`qdp.evaluation.deployable`); the
    stored rows are the simulator's states either way (the expert prefix runs on them).
    """

    policy_dir: str
    encoder_dir: str | None = None
    furniture: str = "one_leg"
    randomness: str = "med"
    episodes: int = 100
    seed: int = 30_000
    envs: int = 5
    workers: int = 2
    chunk: int = 10
    expert_prefix: bool = True
    cloud: str = "synthetic"
    ray: str | None = None
    """Roll the chunks out on a Ray cluster at this address (``auto``, ``HOST:PORT``, ``local:N``:
    :func:`qdp.common.procs.parse_ray_address`) with ``workers`` actors; execution only (not in
    :meth:`identity`)."""

    def __post_init__(self):
        check_ray_address(self.ray)
        with Checker(self) as c:
            c.require("policy_dir", isinstance(self.policy_dir, str) and bool(self.policy_dir),
                      f"must name a folder of qdp train (--policy-dir), got {self.policy_dir!r}")
            c.one_of("furniture", FURNITURE)
            c.one_of("randomness", LEVELS)
            for name in ("episodes", "envs", "workers", "chunk"):
                c.integer(name, 1)
            c.integer("seed", 0)
            c.flag("expert_prefix")
            c.one_of("cloud", CLOUDS)

    def identity(self) -> dict:
        """What a store records of its collection; resuming needs the same."""
        ident = {"kind": ONPOLICY_SOURCE, "policy_dir": self.policy_dir, "encoder_dir": self.encoder_dir,
                 "seed": self.seed, "expert_prefix": self.expert_prefix}
        if self.cloud != "synthetic":  # stores from before the setting were synthetic: they resume as they are
            ident["cloud"] = self.cloud
        return ident


def prefix_length(seed: int, n_queries: int) -> int:
    """How many of an episode's queries the expert executes before the learned policy takes over."""
    return int(np.random.default_rng([seed, 7]).integers(0, n_queries))


def _setup(cfg: StateCollectConfig, prefixes: dict[int, int]):
    def setup(env, seed):
        obs, queries, order = default_setup(env, seed)
        k = prefix_length(seed, len(queries)) if cfg.expert_prefix else 0
        prefixes[seed] = k
        if k:
            expert = ExpertPolicy(env.unwrapped.furniture, seed=seed)
            _, obs = run_task(env, expert, queries[:k], seed=seed, order=order, obs=obs)
        return obs, queries[k:], order

    return setup


def collect_chunk(cfg: StateCollectConfig, seeds: list[int]) -> list[tuple[dict[str, np.ndarray], dict]]:
    """Roll the learned policy out on ``seeds``; per episode ``(steps, info)`` as the store wants them."""
    import torch

    torch.set_num_threads(1)
    choice = PolicyChoice("qdp", cfg.policy_dir, encoder_dir=cfg.encoder_dir, seed=int(seeds[0]), cloud=cfg.cloud)
    make_policy = policy_factory(choice, get_furniture(cfg.furniture))
    rows: dict[int, dict] = {}
    last_query: dict[int, object] = {}
    out: list[tuple[dict, dict]] = []
    prefixes: dict[int, int] = {}

    def on_step(slot, env, seed, query, obs, action):
        r = rows.setdefault(seed, empty_rows())
        first = last_query.get(seed) != query
        last_query[seed] = query
        append_row(r, env, obs, action, query, first)

    def on_episode(res):
        r = rows.pop(res.seed, None)
        last_query.pop(res.seed, None)
        info = {"seed": int(res.seed), "order": res.order, "success": bool(res.success), "randomness": cfg.randomness,
                "outcomes": [asdict(o) for o in res.outcomes], "steps": int(res.steps),
                "sim_unstable": bool(res.sim_unstable), "expert_prefix": prefixes.pop(res.seed, 0)}
        steps = {k: np.asarray(v) for k, v in r.items()} if r and r["action"] else None
        out.append((steps, info))

    run_lockstep(lambda: AssemblyEnv(furniture=cfg.furniture, randomness=cfg.randomness), make_policy,
                 [int(s) for s in seeds], n_envs=cfg.envs, progress=False, on_episode=on_episode,
                 setup=_setup(cfg, prefixes), on_step=on_step, make_observer=observer_factory(cfg.cloud))
    return out


def _worker(args):
    return collect_chunk(*args)


def collect_states(cfg: StateCollectConfig, out: str | Path, progress: bool = True) -> dict:
    """Collect until the store at ``out`` has attempted ``cfg.episodes`` seeds (resumable:
    seeds already attempted are skipped; a kill loses only the chunks in flight).

    Episodes whose simulation went unstable, or in which the learned policy took no step, are
    attempted but not stored. Returns a summary (episodes stored, steps, wall time, the learned
    skills' outcomes in this run).
    """
    probe = AssemblyEnv(furniture=cfg.furniture, randomness=cfg.randomness)
    spec = probe.furniture
    header = {
        "furniture": cfg.furniture, "robot": "panda", "randomness": cfg.randomness, "jitter": None,
        "source": ONPOLICY_SOURCE, "collection": cfg.identity(),
        "parts": [p.name for p in spec.parts], "contacts": [c.name for c in spec.contacts],
        "control_hz": probe.sim.config.control_hz,
    }
    out = Path(out)
    if (out / "zarr.json").is_file():
        attrs = DemoStore(out).attrs
        if attrs.get("source") != ONPOLICY_SOURCE:
            raise StoreError(f"{out} is a store of demonstrations, not of on-policy states; use another output path")
        if attrs.get("collection") != cfg.identity():
            raise StoreError(f"{out} was collected with {attrs.get('collection')}, not {cfg.identity()}; "
                             f"use another output path")
    writer = DemoWriter(out, header, spec.n_parts, spec.n_contacts, probe.sim.state_size)
    probe.close()
    done = writer.attempted_seeds()
    todo = [cfg.seed + k for k in range(cfg.episodes) if cfg.seed + k not in done]
    chunks = [todo[i:i + cfg.chunk] for i in range(0, len(todo), cfg.chunk)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), unit="ep", desc="on-policy states")
    t0 = time.perf_counter()
    stats = {"stored": 0, "attempted": 0, "steps": 0, "skills": {}}

    def commit(results):
        for steps, info in results:
            keep = steps is not None and not info["sim_unstable"]
            writer.append(steps if keep else {}, info, keep=keep)
            stats["attempted"] += 1
            if keep:
                stats["stored"] += 1
                stats["steps"] += int(len(steps["action"]))
            for o in info["outcomes"]:
                s = stats["skills"].setdefault(o["skill"], [0, 0])
                s[0] += int(o["success"])
                s[1] += 1
            if bar is not None:
                bar.update(1)

    if cfg.ray is None and (cfg.workers == 1 or len(chunks) <= 1):
        for c in chunks:
            commit(collect_chunk(cfg, c))
    elif chunks:
        w = cfg.workers if cfg.ray is None else min(cfg.workers, len(chunks))  # no idle actors
        with executor(w, what=f"{out} holds the committed chunks; run the same command again to "
                                        "resume", ray=cfg.ray) as (pool, stop):
            pending = list(chunks)
            inflight = set()
            while pending or inflight:
                while pending and len(inflight) < cfg.workers:
                    inflight.add(pool.submit(_worker, (cfg, pending.pop(0))))
                finished, inflight = wait(inflight, return_when=FIRST_COMPLETED)
                for f in finished:
                    with stop.commit():
                        commit(f.result())
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    return {"store": str(out), "episodes_in_store": writer.n_episodes, "stored_this_run": stats["stored"],
            "attempted_this_run": stats["attempted"], "steps_this_run": stats["steps"],
            "wall_time_s": round(wall, 1),
            "learned_skills_this_run": {k: {"successes": v[0], "attempts": v[1]} for k, v in stats["skills"].items()},
            "config": asdict(cfg)}
