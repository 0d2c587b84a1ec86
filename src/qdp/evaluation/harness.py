"""``qdp eval``: the paper's evaluation protocol for any policy in our simulator.

A row = one policy (the scripted expert, QDP, QDP-A, BC, DP3, or an ablation's policy folder),
optionally under a breakdown, evaluated for ``repetitions`` x ``rollouts`` episodes (the paper:
5 x 50) at a randomness level, in ``envs`` environments stepped in lockstep per worker process
(inference batched across them). Repetition ``s`` uses the seeds ``seed + 1000 s + r``. Every
finished episode is appended to the row's episode log (``<out>.episodes/``,
:mod:`qdp.evaluation.episode_log`) at once, so an interrupted evaluation resumes where it stopped
— and only into a log of the same configuration, simulator and model weights; the results JSON
(schema ``qdp-eval``) is rebuilt from the episodes and written atomically, with the run's
provenance (:mod:`qdp.evaluation.provenance`).

Breakdowns (the paper's Table 1): ``shape`` — the task's leg replaced by the twisted variant (the
cloud shows the twisted leg too); ``order`` — square_table with three legs already screwed in,
the tabletop in its corner, and the final leg into the remaining hole (no stabilize);
``tabletop`` — the tabletop kicked once during stabilize, grasp and insert (0.15 m/s horizontally
in a random direction at a random step among the skill's first 20).

Cloud source (``cloud``, :mod:`qdp.evaluation.deployable`): ``synthetic`` — the paper's protocol,
clouds composed from the true part poses — or ``rendered``: the deployable path, the policy sees
only proprioception and the four depth cameras' frames through the rig pipeline.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from qdp.assembly.skills import Skill
from qdp.evaluation.episode_log import HEADER, EpisodeLog, append_record, log_folder, write_results
from qdp.evaluation.policies import POLICY_KINDS, PolicyChoice, model_folders, policy_factory
from qdp.rollout.runner import SKILL_NAMES, default_setup, run_lockstep
from qdp.assembly.skills import NO_CONTACT, Query
from qdp.assembly.furniture import FURNITURE
from qdp.common.checks import Checker
from qdp.common.procs import check_ray_address, executor, worker_pool
from qdp.common.files import read_jsonl
from qdp.common.video import VideoWriter, caption
from qdp.evaluation.deployable import CLOUDS, observer_factory
from qdp.evaluation.provenance import provenance
from qdp.evaluation.reports import ROW_KEYS
from qdp.models.diffusion import SPACINGS
from qdp.policies.chunk_policy import TERMINATIONS
from qdp.policies.qdp.refine import POSE_REFINE
from qdp.sim.env import AssemblyEnv
from qdp.sim.robots import ROBOTS
from qdp.sim.randomness import LEVELS

SCHEMA, SCHEMA_VERSION = "qdp-eval", 1
POLICIES = POLICY_KINDS
BREAKDOWNS = (None, "shape", "order", "tabletop")
SKILLS = SKILL_NAMES
LABELS = {"expert": "Expert (scripted)", "qdp": "QDP", "qdp-a": "QDP-A", "bc": "BC", "dp3": "DP3"}
DEFAULT_ROWS = {"bc": "bc", "dp3": "dp3", "qdp": "qdp", "qdp-a": "qdp_a", "qdp-shape": "qdp_v_shape",
                "qdp-order": "qdp_v_order", "qdp-tabletop": "qdp_v_tabletop"}
"""The Table 1 row (:data:`qdp.evaluation.reports.ROWS`) a result fills when its name is the
default one (policy[-breakdown]) and no ``row`` is given; any other name is a row of its own."""


@dataclass
class EvalConfig:
    policy: str = "qdp"
    policy_dir: str | None = "checkpoints/qdp_cpu_square_table"
    """The model folder (a ``qdp train`` run folder or a shipped ``checkpoints/`` one); unused
    by the expert. Default: the shipped QDP, as ``qdp eval-hierarchy --checkpoints``."""
    encoder_dir: str | None = None
    name: str | None = None
    label: str | None = None
    furniture: str = "one_leg"
    randomness: str = "med"
    rollouts: int = 50
    repetitions: int = 5
    envs: int = 10
    workers: int = 2
    seed: int = 20_000
    breakdown: str | None = None
    checkpoint_step: int | None = None
    encoder_step: int | None = None
    kick_speed: float = 0.15
    action_steps: int | None = None
    """QDP: actions executed per chunk before the next is sampled (default: the decoders' 8)."""
    inference_steps: int | None = None
    """QDP and QDP-A: DDIM steps per chunk (default: each decoder's ``inference_steps``, 8 in ``cpu``)."""
    timestep_spacing: str | None = None
    """QDP and QDP-A: where the DDIM steps lie (default: each decoder's, ``leading``)."""
    hold_until_at_hole: bool = True
    """QDP: insert keeps the leg until it is estimated at the hole (the runtime's default); False:
    the decoder may let go anywhere, as before that rule (``--release-anywhere``)."""
    jit: bool = False
    """QDP and QDP-A: sample with TorchScript-traced decoders (False: eager)."""
    pose_refine: str | None = None
    """QDP: ``"icp"`` refines the encoder's estimates by fitting the parts' meshes to the cloud
    (:mod:`qdp.policies.qdp.refine`); None keeps the encoder's estimates (the paper's low level;
    ``qdp eval``'s default, while ``qdp demo`` and ``qdp eval-hierarchy`` default to icp)."""
    cloud: str = "synthetic"
    """Where the cloud comes from (:mod:`qdp.evaluation.deployable`): ``synthetic`` (the paper's
    protocol) or ``rendered`` (the deployable path: four depth cameras, the rig pipeline)."""
    termination: str | None = None
    """BC and DP3: how a skill ends (:mod:`qdp.policies.chunk_policy`): ``learned`` (their progress
    head; the default, and the only one on the rendered cloud) or ``privileged`` (the simulator's
    success predicate, an oracle QDP does not get). None for the other policies."""
    done_progress: float | None = None
    """BC and DP3 with the learned termination: the progress at which a skill ends (None: the
    policy's 0.97)."""
    row: str | None = None
    """The paper's Table 1 row this result fills (a key of :data:`qdp.evaluation.reports.ROWS`:
    ``qdp``, ``qdp_wo_query``, ...; ``qdp report table`` finds rows by it). Default: from the
    default name (:data:`DEFAULT_ROWS`), else none (a row of its own, after the paper's)."""
    robot: str = "panda"
    """The simulated arm (a :data:`qdp.sim.robots.ROBOTS` name): ``kinova_gen3`` runs a policy
    trained on the Panda across arms, the paper's zero-shot transfer measured in simulation."""
    cloud_gripper: str | None = None
    """Whose gripper the synthetic clouds draw and the refinement removes (None: ``robot``'s own);
    ``panda`` with ``robot=kinova_gen3`` keeps the clouds the policy was trained on ("nothing
    changed")."""
    extra: dict = field(default_factory=dict)
    ray: str | None = None
    """Run the roll-outs on a Ray cluster at this address (``auto``, ``HOST:PORT``, ``local:N``:
    :func:`qdp.common.procs.parse_ray_address`) instead of ``workers`` local processes (on Ray:
    ``workers`` actors, each given batches of ``envs`` seeds); execution only, like ``workers``."""

    def __post_init__(self):
        check_ray_address(self.ray)
        with Checker(self) as c:
            c.require("policy", self.policy in POLICIES,
                      f"{self.policy!r}: unknown policy; choose one of {list(POLICIES)}")
            c.require("breakdown", self.breakdown in BREAKDOWNS,
                      f"{self.breakdown!r}: unknown breakdown; choose shape, order or tabletop (or None)")
            if c.ok("policy"):
                c.require("policy_dir", self.policy == "expert" or bool(self.policy_dir),
                          f"is missing: policy {self.policy} needs --policy-dir (a folder written by qdp train)")
            c.one_of("furniture", FURNITURE)
            c.one_of("randomness", LEVELS)
            c.integer("rollouts", 1)
            c.integer("repetitions", 1)
            c.integer("envs", 1)
            c.integer("workers", 1)
            c.integer("seed", 0)
            c.integer("checkpoint_step", 0, optional=True)
            c.integer("encoder_step", 0, optional=True)
            c.number("kick_speed", 0.0)
            c.integer("action_steps", 1, optional=True)
            c.integer("inference_steps", 1, optional=True)
            c.one_of("timestep_spacing", SPACINGS, optional=True)
            c.flag("hold_until_at_hole", "jit")
            c.require("pose_refine", self.pose_refine is None or self.pose_refine in POSE_REFINE,
                      f"{self.pose_refine!r}: unknown pose_refine; choose {', '.join(POSE_REFINE)} or None")
            if c.ok("policy", "pose_refine"):
                c.require("pose_refine", not self.pose_refine or self.policy == "qdp",
                          f"refines the encoder's estimates: only for policy qdp, not {self.policy}")
            c.one_of("cloud", CLOUDS)
            c.one_of("robot", tuple(ROBOTS))
            c.one_of("cloud_gripper", tuple(ROBOTS), optional=True)
            c.one_of("termination", TERMINATIONS, optional=True)
            c.number("done_progress", 0.0, 1.0, lo_open=True, optional=True)
            if c.ok("policy", "done_progress"):
                c.require("done_progress", self.done_progress is None or self.policy in ("bc", "dp3"),
                          f"{self.done_progress!r}: ends BC's and DP3's skills, not {self.policy}'s")
            if c.ok("policy", "termination"):
                c.require("termination", self.termination is None or self.policy in ("bc", "dp3"),
                          f"{self.termination!r}: chooses how BC and DP3 end a skill, not {self.policy}")
            if c.ok("termination", "cloud"):
                c.require("termination", not (self.termination == "privileged" and self.cloud == "rendered"),
                          "privileged: the success predicate reads the simulator's state, which the rendered "
                          "(deployable) path must not; use learned")
            if c.ok("policy", "cloud"):
                c.require("cloud", self.cloud == "synthetic" or self.policy not in ("expert", "qdp-a"),
                          f"rendered: policy {self.policy} reads the simulator's true state, which a rig does "
                          "not have; the deployable path serves qdp, bc and dp3")
        default_name = self.policy + (f"-{self.breakdown}" if self.breakdown else "")
        if self.row is None and self.name in (None, default_name):
            self.row = DEFAULT_ROWS.get(default_name)
        if self.row is not None:
            if self.row not in ROW_KEYS:
                raise ValueError(f"unknown table row {self.row!r}; choose one of {list(ROW_KEYS)} (or none)")
        self.name = self.name or default_name
        self.label = self.label or LABELS[self.policy] + (f" v/ {self.breakdown}" if self.breakdown else "")

    def seeds(self) -> list[tuple[int, int]]:
        return [(s, self.seed + 1000 * s + r) for s in range(self.repetitions) for r in range(self.rollouts)]

    def policy_choice(self) -> PolicyChoice:
        """The row's policy for :func:`qdp.evaluation.policies.policy_factory`."""
        return PolicyChoice(self.policy, None if self.policy == "expert" else self.policy_dir,
                            encoder_dir=self.encoder_dir, checkpoint_step=self.checkpoint_step,
                            encoder_step=self.encoder_step, pose_refine=self.pose_refine,
                            action_steps=self.action_steps, inference_steps=self.inference_steps,
                            timestep_spacing=self.timestep_spacing, hold_until_at_hole=self.hold_until_at_hole,
                            jit=self.jit, seed=self.seed, cloud=self.cloud, termination=self.termination,
                            done_progress=self.done_progress, robot=self.robot, cloud_gripper=self.cloud_gripper)


# ------------------------------------------------------------------ policies
def make_policy_factory(cfg: EvalConfig, spec, shape_variant=None):
    """``make(n)`` for the row's policy (:func:`qdp.evaluation.policies.policy_factory`)."""
    return policy_factory(cfg.policy_choice(), spec, shape_variant)


# ------------------------------------------------------------------ episodes
def _scene(cfg: EvalConfig):
    """``(furniture name, spec, shape variants or None)`` of an evaluation: the order breakdown runs
    on square_table, the shape breakdown with every target leg twisted."""
    furniture = "square_table" if cfg.breakdown == "order" else cfg.furniture
    env0 = AssemblyEnv(furniture=furniture)
    spec = env0.furniture
    env0.close()
    variants = {n: "twisted" for n in spec.targets} if cfg.breakdown == "shape" else None
    return furniture, spec, variants


def _episode_setup(cfg: EvalConfig):
    if cfg.breakdown != "order":
        return default_setup

    def setup(env, seed):
        spec = env.unwrapped.furniture
        rng = np.random.default_rng(seed)
        legs = [spec.part_id(p.name) for p in spec.parts if p.name != spec.base]
        legs = list(rng.permutation(legs))
        holes = list(rng.permutation(spec.n_contacts))
        assembled = {spec.parts[legs[k]].name: spec.contacts[holes[k]].name for k in range(len(legs) - 1)}
        obs, _ = env.reset(seed=seed, options={"assembled": assembled, "tabletop_in_corner": True})
        leg, hole = int(legs[-1]), int(holes[len(legs) - 1])
        qs = [Query(Skill.GRASP, leg, NO_CONTACT), Query(Skill.INSERT, leg, hole), Query(Skill.SCREW, leg, hole)]
        return obs, qs, [(leg, hole)]

    return setup


def _kicker(cfg: EvalConfig, base: str):
    if cfg.breakdown != "tabletop":
        return None
    plan: dict = {}

    def before_step(e, env, seed, query, step):
        key = (e, seed, int(query.skill), query.part)
        if Skill(query.skill) == Skill.SCREW:
            return
        if key not in plan:
            rng = np.random.default_rng([seed, int(query.skill)])
            a = rng.uniform(0, 2 * np.pi)
            plan[key] = (int(rng.integers(0, 20)), cfg.kick_speed * np.array([np.cos(a), np.sin(a), 0.0]))
        at, v = plan[key]
        if step == at:
            env.unwrapped.push_part(base, linear_velocity=v)

    return before_step


def _worker(args) -> int:
    cfg_d, seeds, part = args
    return _roll(cfg_d, seeds, lambda rec: append_record(part, rec))


def _ray_worker(cfg_d: dict, seeds: list[tuple[int, int]]) -> list[dict]:
    """On Ray: the records of one batch of seeds, returned (the main process appends them to the
    log: the log folder need not be on a file system the cluster's nodes share)."""
    out: list[dict] = []
    _roll(cfg_d, seeds, out.append)
    return out


def _roll(cfg_d: dict, seeds: list[tuple[int, int]], emit) -> int:
    import torch

    torch.set_num_threads(1)

    cfg = EvalConfig(**cfg_d)
    furniture, spec, variants = _scene(cfg)
    rep_of = dict((sd, rep) for rep, sd in seeds)

    def record(res):
        emit({**res.as_dict(), "repetition": rep_of[res.seed]})

    run_lockstep(lambda: AssemblyEnv(furniture=furniture, randomness=cfg.randomness, shape_variants=variants, robot=cfg.robot),
                 make_policy_factory(cfg, spec, variants and "twisted"), [sd for _, sd in seeds],
                 n_envs=cfg.envs, progress=False, on_episode=record, setup=_episode_setup(cfg),
                 before_step=_kicker(cfg, spec.base), make_observer=observer_factory(cfg.cloud))
    return len(seeds)


def read_episodes(folder: Path) -> list[dict]:
    """Episodes recorded so far in an episode log folder (a torn last line from a kill is ignored)."""
    return [e for p in sorted(Path(folder).glob("part-*.jsonl")) for e in read_jsonl(p)]


def summarize(cfg: EvalConfig, episodes: list[dict]) -> dict:
    reps = sorted({e["repetition"] for e in episodes})
    skills = SKILLS if cfg.breakdown != "order" else SKILLS[1:]
    per_skill, per_rep_task = {}, []
    causes = {s: {} for s in SKILLS}
    for s in SKILLS:
        rates, att, ok = [], 0, 0
        for rep in reps:
            a = k = 0
            for e in episodes:
                if e["repetition"] != rep:
                    continue
                for o in e["outcomes"]:
                    if o["skill"] == s:
                        a += 1
                        k += int(o["success"])
            if a:
                rates.append(k / a)
            att, ok = att + a, ok + k
        per_skill[s] = {"mean": float(np.mean(rates)) if rates else None,
                        "std": float(np.std(rates)) if rates else None,
                        "per_repetition": rates, "attempts": att, "successes": ok}
    for rep in reps:
        eps = [e for e in episodes if e["repetition"] == rep]
        per_rep_task.append(float(np.mean([e["success"] for e in eps])))
    for e in episodes:
        for o in e["outcomes"]:
            if not o["success"]:
                c = o.get("cause") or "manipulation"
                causes[o["skill"]][c] = causes[o["skill"]].get(c, 0) + 1
    lengths = [e["steps"] for e in episodes]
    return {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "name": cfg.name, "label": cfg.label, "row": cfg.row,
        "policy": cfg.policy, "policy_dir": cfg.policy_dir, "cloud": cfg.cloud, "furniture": cfg.furniture,
        "randomness": cfg.randomness,
        "breakdown": cfg.breakdown, "rollouts": cfg.rollouts, "repetitions": cfg.repetitions,
        "training_step": cfg.checkpoint_step if cfg.checkpoint_step is not None else cfg.extra.get("training_step"),
        "skills": skills, "per_skill": per_skill,
        "task_success": {"mean": float(np.mean(per_rep_task)) if per_rep_task else None,
                         "std": float(np.std(per_rep_task)) if per_rep_task else None,
                         "per_repetition": per_rep_task},
        "failure_causes": causes,
        "episode_length": {"median": float(np.median(lengths)) if lengths else None,
                           "mean": float(np.mean(lengths)) if lengths else None},
        "config": asdict(cfg),
        "safe_stops": sum(1 for e in episodes if e.get("safe_stop")),
        "episodes": sorted(({"seed": e["seed"], "repetition": e["repetition"], "success": e["success"],
                             "steps": e["steps"], "outcomes": e["outcomes"],
                             **({"safe_stop": e["safe_stop"]} if e.get("safe_stop") else {})} for e in episodes),
                           key=lambda e: (e["repetition"], e["seed"])),
    }


def record_videos(cfg: EvalConfig, n: int, out_dir: str | Path, camera: str = "front",
                  size: tuple[int, int] = (240, 320)) -> list[Path]:
    """Videos of the first ``n`` roll-outs of repetition 0, captioned with the current query."""

    furniture, spec, variants = _scene(cfg)
    out_dir = Path(out_dir)
    paths = []
    kick = _kicker(cfg, spec.base)
    for _, seed in cfg.seeds()[:n]:
        path = out_dir / f"{cfg.name}_seed{seed}.mp4"
        with VideoWriter(path) as vw:
            def frame(e, env, sd, query, step):
                if kick is not None:
                    kick(e, env, sd, query, step)
                img = env.unwrapped.render_camera(camera, depth=False, segmentation=False).rgb
                part = spec.parts[query.part].name
                hole = spec.contacts[query.contact].name if query.contact >= 0 else "-"
                vw.add(caption(img, f"{cfg.label}  seed {sd}  {Skill(query.skill).name.lower()}({part}, {hole})  t={step}"))

            res = run_lockstep(lambda: AssemblyEnv(furniture=furniture, randomness=cfg.randomness,
                                                   shape_variants=variants, image_size=size, robot=cfg.robot),
                               make_policy_factory(cfg, spec, variants and "twisted"), [seed], n_envs=1,
                               progress=False, setup=_episode_setup(cfg), before_step=frame,
                               make_observer=observer_factory(cfg.cloud))
        paths.append(path)
        (out_dir / f"{cfg.name}_seed{seed}.json").write_text(json.dumps(res[0].as_dict(), indent=1))
    return paths


def add_rollout_arguments(ap) -> None:
    """The arguments of a one-repetition diagnostic run (``--policy``, ``--policy-dir``,
    ``--encoder-dir``, ``--rollouts``, ``--seed``, ``--envs``, ``--threads``, ``--out``)."""
    ap.add_argument("--policy", default="qdp-a", choices=["qdp-a", "qdp"])
    ap.add_argument("--policy-dir", default="runs/qdp_sq")
    ap.add_argument("--encoder-dir", default=None)
    ap.add_argument("--rollouts", type=int, default=50)
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--envs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--out", default=None, help="results JSON")


def run_rollouts(cfg: EvalConfig, on_step=None, progress: bool = False) -> list[dict]:
    """Run every roll-out of ``cfg`` in one process (``cfg.envs`` environments in lockstep) with an
    ``on_step(slot, env, seed, query, obs, action)`` hook (see :func:`run_lockstep`), and return
    the episodes as dicts; nothing is written. For diagnostics that need the privileged state of
    the steps (``benchmarks/inhand_offset.py``, ``benchmarks/grasp_failures.py``)."""
    furniture, spec, variants = _scene(cfg)
    results = run_lockstep(lambda: AssemblyEnv(furniture=furniture, randomness=cfg.randomness, shape_variants=variants, robot=cfg.robot),
                           make_policy_factory(cfg, spec, variants and "twisted"), [s for _, s in cfg.seeds()],
                           n_envs=cfg.envs, progress=progress, on_step=on_step, setup=_episode_setup(cfg),
                           before_step=_kicker(cfg, spec.base), make_observer=observer_factory(cfg.cloud))
    return [r.as_dict() for r in results]


LOG_IGNORE = ("envs", "workers", "ray", "name", "label", "row", "policy_dir", "encoder_dir", "rollouts", "repetitions")
"""Configuration fields that do not make a log foreign: execution (envs, workers, ray), presentation
(a row's name and label only present it: renaming a row resumes its episodes), the model
folders' paths (the models' checksums in the provenance decide, wherever the folders lie) and
the row's size: an episode is named by its repetition and seed (``seed + 1000 s + r``), the same
in every size, so a 2 x 50 log grows into a 5 x 50 one across sessions (the results count only
the episodes the configuration asks for)."""

LOG_LEGACY = {"hold_until_at_hole": True, "jit": False, "cloud": "synthetic", "robot": "panda",
              "cloud_gripper": None}
"""Fields that were tri-state (None: the runtime's default) before they became plain bools, or
that older logs lack (``cloud``: every log before the setting was synthetic), with the value None
or absence stood for: such a log was run with that value, so it resumes under it and only under it."""


def legacy_ignore(folder: Path, cfg, legacy: dict | None = None) -> tuple[str, ...]:
    """The fields of ``legacy`` (default :data:`LOG_LEGACY`) an existing log at ``folder``
    records as None (or lacks) where ``cfg`` asks for the value None meant: equal, so not compared."""
    legacy = LOG_LEGACY if legacy is None else legacy
    try:
        theirs = json.loads((Path(folder) / HEADER).read_text()).get("config") or {}
    except (OSError, ValueError, AttributeError):
        return ()  # no log yet (or not one of ours): EpisodeLog.open decides
    return tuple(k for k, meant in legacy.items() if theirs.get(k) is None and getattr(cfg, k) == meant)


def _evaluate_on_ray(cfg: EvalConfig, log: EpisodeLog, todo: list, n_done: int, folder: Path, progress: bool) -> None:
    """The roll-outs ``todo`` on Ray (:func:`qdp.common.procs.executor`): batches of ``cfg.envs``
    seeds, each an actor's lockstep run, whose records the main process appends to one new part
    of the log as each batch returns (an interruption loses the batches in flight)."""
    from concurrent.futures import as_completed

    (part,) = log.new_parts(1)
    batches = [todo[i:i + cfg.envs] for i in range(0, len(todo), cfg.envs)]
    w = max(1, min(cfg.workers, len(batches)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(cfg.seeds()), initial=n_done, desc=f"eval {cfg.name} (ray)", dynamic_ncols=True)
    with executor(w, what=f"{folder} keeps the recorded episodes; run the same command again to resume",
                  ray=cfg.ray) as (ex, stop):
        cfg_d = asdict(cfg)
        for fu in as_completed([ex.submit(_ray_worker, cfg_d, b) for b in batches]):
            records = fu.result()
            with stop.commit():
                for rec in records:
                    append_record(part, rec)
            if bar is not None:
                bar.update(len(records))
    if bar is not None:
        bar.close()


def evaluate(cfg: EvalConfig, out: str | Path, progress: bool = True) -> dict:
    """Run (or resume) the evaluation of one row and write its results JSON to ``out``."""
    out = Path(out)
    prov = provenance(model_folders(cfg.policy_choice()))  # also: a missing model fails here, not in a worker
    folder = log_folder(out)
    log = EpisodeLog.open(folder, "qdp-eval", asdict(cfg), prov, ignore=LOG_IGNORE + legacy_ignore(folder, cfg))
    done = {(e["repetition"], e["seed"]) for e in log.records()}
    todo = [x for x in cfg.seeds() if x not in done]
    t0 = time.perf_counter()
    if todo and cfg.ray is not None:
        _evaluate_on_ray(cfg, log, todo, len(done), folder, progress)
    elif todo:
        w = max(1, min(cfg.workers, len(todo)))
        chunks = [todo[k::w] for k in range(w)]
        jobs = [(asdict(cfg), c, part) for c, part in zip(chunks, log.new_parts(w))]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(cfg.seeds()), initial=len(done), desc=f"eval {cfg.name}", dynamic_ncols=True)
        with worker_pool(w, what=f"{folder} keeps the recorded episodes; run the same command again to resume") \
                as (ex, _):
            futs = [ex.submit(_worker, j) for j in jobs]
            while not all(f.done() for f in futs):
                time.sleep(1.0)
                if bar is not None:
                    bar.n = len(log.records())
                    bar.refresh()
            for f in futs:
                f.result()  # re-raise a worker's error
        if bar is not None:
            bar.n = len(log.records())
            bar.close()
    want = set(cfg.seeds())
    episodes: dict = {}
    for e in log.records():
        if (e["repetition"], e["seed"]) in want:
            episodes.setdefault((e["repetition"], e["seed"]), e)
    res = summarize(cfg, list(episodes.values()))
    res["provenance"] = prov
    res["wall_time_s_this_run"] = round(time.perf_counter() - t0, 1)
    write_results(out, res)
    return res
