"""The paper's high-level evaluation, independent of the low level's randomness.

Each episode resets a seeded ``square_table`` scene; the planner chooses queries; an oracle
reads the true simulator state and says which queries are correct next (stabilize when the
tabletop is out of the corner; insert a held leg into any free hole; screw an inserted leg;
grasp any free leg; done when every leg is screwed). A chosen query that is not correct ends
the episode as an **incorrect skill query** (wrong skill, or "done" too early) or an
**incorrect object query** (right skill, wrong part or contact point). A correct query is
executed by the scripted expert; when it fails, the simulator state from before it is restored
and the skill retried (another expert seed) up to ``retries`` times; if it never succeeds the
episode ends as **skill failed** (a low-level failure, not the planner's).

Skill outcomes are memoised per episode on the sequence of queries executed so far: every
variant that chooses the same queries sees the same states and images, so variants differ only
by their decisions. Scenarios: ``nominal`` (a fresh medium-randomness layout) and
``perturbed`` (after the first leg is screwed, the leg is taken out of its hole and stood back
on the table (even seeds) or the tabletop is pushed out of the corner (odd seeds)).
After every successful skill that leaves the hand empty, the hand is opened and moved up out
of the camera's view (:func:`clear_view`), as a robot does before it takes the picture for its
planner.
"""

from __future__ import annotations

import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qdp.assembly import predicates as P
from qdp.assembly.skills import NO_CONTACT, Query, Skill
from qdp.assembly.transforms import quat_to_mat, rot6d_action, wrap_angle, yaw_of
from qdp.evaluation.rollout import run_task
from qdp.expert.policy import ExpertPolicy
from qdp.planner.loop import PlannerAnswerError, PlannerConfig, VlmPlanner
from qdp.sim.core import resting_pose
from qdp.sim.env import AssemblyEnv

VARIANTS: dict[str, dict] = {
    "qdp": dict(history=3),
    "w/o VLM-PC": dict(history=3, replan=False),
    "w/o marks": dict(history=3, use_marks=False),
    "w/o history": dict(history=0),
    **{f"n={n}": dict(history=n) for n in range(6)},
}
"""Planner variants of the paper's Fig. 6: (a) the ablations, (b) history length n."""

SCENARIOS = ("nominal", "perturbed")
MUST_STABILIZE = (0.03, np.deg2rad(10.0))
"""Tabletop offset from the corner pose (m, rad) beyond which stabilize is the only correct query."""
OUTCOMES = ("success", "incorrect_skill", "incorrect_object", "skill_failed", "invalid_answer", "query_limit")


# ===================================================================== oracle
def true_status(spec, obs: dict) -> dict:
    """The true progress: ``{"stabilized": bool, "corner_offset": (m, rad), "legs": {leg id:
    (state, hole or -1)}}`` with state ``free``, ``held``, ``inserted`` or ``screwed``."""
    st = P.scene_state_from_obs(obs)
    engaged = np.asarray(obs["engaged"])
    legs = {}
    for name in spec.targets:
        i = spec.part_id(name)
        js = np.nonzero(engaged == i)[0]
        if len(js):
            j = int(js[0])
            legs[i] = ("screwed" if P.is_assembled(spec, st, i, j) else "inserted", j)
        elif P.grasped(spec, st, i):
            legs[i] = ("held", -1)
        else:
            legs[i] = ("free", -1)

    T, tgt = st.part_poses[spec.part_id(spec.base)], st.stabilize_target
    sym = 2 * np.pi / spec.parts[spec.part_id(spec.base)].symmetry
    off = (float(np.linalg.norm(T[:2, 3] - tgt[:2, 3])),
           abs(float(wrap_angle(yaw_of(T[:3, :3]) - yaw_of(tgt[:3, :3]), sym))))
    return {"stabilized": bool(P.stabilized(spec, st)), "corner_offset": off, "legs": legs}


def correct_queries(spec, obs: dict) -> tuple[set[Query], bool]:
    """(the set of correct next queries, whether the task is done)."""
    s = true_status(spec, obs)
    legs = s["legs"]
    if all(v[0] == "screwed" for v in legs.values()):
        return set(), True
    base = spec.part_id(spec.base)
    stab = {Query(Skill.STABILIZE, base, NO_CONTACT)}
    if s["corner_offset"][0] > MUST_STABILIZE[0] or s["corner_offset"][1] > MUST_STABILIZE[1]:
        return stab, False
    # Between the stabilize predicate (1 cm, 5 deg) and MUST_STABILIZE, pushing the tabletop
    # back is as correct as going on (screwing nudges it by a centimetre or so).
    extra = set() if s["stabilized"] else stab
    busy = {int(k) for k, e in enumerate(np.asarray(obs["engaged"])) if e >= 0}
    free_holes = [j for j in range(spec.n_contacts) if j not in busy]
    held = [i for i, v in legs.items() if v[0] == "held"]
    if held:
        return extra | {Query(Skill.INSERT, i, j) for i in held for j in free_holes}, False
    ins = [(i, v[1]) for i, v in legs.items() if v[0] == "inserted"]
    if ins:
        return extra | {Query(Skill.SCREW, i, j) for i, j in ins}, False
    return extra | {Query(Skill.GRASP, i, NO_CONTACT) for i, v in legs.items() if v[0] == "free"}, False


def classify(q: Query | None, correct: set[Query], done: bool) -> str:
    """``correct``, ``incorrect_skill`` or ``incorrect_object``."""
    if q is None:
        return "correct" if done else "incorrect_skill"
    if done:
        return "incorrect_skill"
    if q in correct:
        return "correct"
    return "incorrect_object" if any(c.skill == q.skill for c in correct) else "incorrect_skill"


# ===================================================================== perturbations
def _hold(env, obs: dict, steps: int) -> dict:
    a = rot6d_action(obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), -1.0)
    for _ in range(steps):
        obs, *_ = env.step(a)
    return obs


def clear_view(env, obs: dict, steps: int = 15, lateral: bool = False) -> dict:
    """Move the empty hand out of the camera's way before the planner looks: open the gripper
    in place (5 control steps), then go straight up to 0.30 m keeping the orientation, then,
    with ``lateral``, over the robot's base side to ``(0.35, 0.0, 0.30)``. ``steps`` control
    steps per leg of the motion. Not used while a leg is held (the grasp skill lifts it)."""
    R = quat_to_mat(obs["robot"]["ee_quat"])
    p0 = np.asarray(obs["robot"]["ee_pos"], dtype=float)
    for _ in range(5):
        obs, *_ = env.step(rot6d_action(p0, R, -1.0))
    legs = [np.array([p0[0], p0[1], max(p0[2], 0.30)])]
    if lateral:
        legs.append(np.array([0.35, 0.0, 0.30]))
    start = p0
    for goal in legs:
        for k in range(1, steps + 1):
            obs, *_ = env.step(rot6d_action(start + (goal - start) * k / steps, R, -1.0))
        start = goal
    return obs


def knock_leg_out(env, leg: int, x: float, y: float, yaw: float, obs: dict, settle: int = 10) -> dict:
    """Perturbation: take ``leg`` out of its hole (thread disengaged) and stand it on the table
    at ``(x, y)`` (m, world) with ``yaw`` (rad). Returns the observation after settling."""
    import mujoco

    u = env.unwrapped
    sim, spec = u.sim, u.furniture
    table = sim.threads.as_array().reshape(-1, 8)
    js = np.nonzero(table[:, 0].round() == leg)[0]
    if len(js) == 0:
        raise ValueError(f"part {leg} is not engaged in any hole; nothing to knock out")
    j = int(js[0])
    table[j] = 0.0
    table[j, 0] = -1
    sim.threads.load_array(sim.data, table.ravel())
    h = sim.threads.holes[j]
    s = spec.thread.engage_height
    sim.data.qpos[h.slide_qpos] = s
    sim.data.qpos[h.turn_qpos] = s / sim.threads.k
    sim.move_part(leg, resting_pose(spec, leg, x, y, yaw))
    d = sim.part_dofs[leg]
    sim.data.qvel[d:d + 6] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    return _hold(env, obs, settle)


def push_tabletop(env, obs: dict, velocity=(-0.35, 0.0, 0.0), settle: int = 15) -> dict:
    """Perturbation: kick the tabletop (engaged legs follow) and let it come to rest."""
    env.unwrapped.push_part(env.unwrapped.furniture.base, linear_velocity=velocity)
    return _hold(env, obs, settle)


# ===================================================================== executor
@dataclass
class _Node:
    state: np.ndarray
    obs: dict
    frame: object
    perturbation: str | None = None
    attempts: int = 0
    steps: int = 0
    track: list = field(default_factory=list)  # (frame, obs) seen by the tracker before `frame`


class EpisodeWorld:
    """One seeded episode whose skill outcomes are memoised on the executed-query prefix.

    Args:
        env: an :class:`~qdp.sim.env.AssemblyEnv` (square_table) with a long step limit.
        seed: layout seed.
        scenario: ``"nominal"`` or ``"perturbed"``.
        camera: camera rendered for the planner.
        retries: re-executions of a failed skill from its restored start state.
        options: reset options (e.g. ``assembled``, ``tabletop_in_corner``).
        track_every: during grasp and insert (the skills that carry a leg far), a depth +
            segmentation frame every this many control steps is kept for the planner's mask
            tracker (0: none); the planner sees them through :meth:`VlmPlanner.track`.
    """

    def __init__(self, env, seed: int, scenario: str = "nominal", camera: str = "front", retries: int = 3,
                 options: dict | None = None, track_every: int = 0):
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; choose from {SCENARIOS}")
        self.env, self.seed, self.scenario, self.camera, self.retries = env, seed, scenario, camera, retries
        self.track_every = track_every
        self.spec = env.unwrapped.furniture
        obs, _ = env.reset(seed=seed, options=options)
        self.initial_parts = np.asarray(obs["parts"]).copy()
        self.nodes: dict[tuple, _Node] = {(): _Node(env.unwrapped.get_state(), obs, env.unwrapped.render_camera(camera))}
        self.executed_steps = 0

    def node(self, prefix: tuple) -> _Node:
        return self.nodes[prefix]

    def perturb(self, prefix: tuple, kind: str, part: int | None = None,
                at: tuple[float, float, float] | None = None) -> None:
        """Apply a perturbation to the state after ``prefix`` (in place): ``"leg_out"`` takes
        leg ``part`` out of its hole and stands it at ``at`` = (x, y, yaw) (m, rad; default:
        where it stood at reset); ``"push"`` pushes the tabletop out of the corner."""
        u = self.env.unwrapped
        node = self.nodes[prefix]
        u.set_state(node.state)
        if kind == "leg_out":
            if at is None:
                x, y = self.initial_parts[part, :2]
                at = (x, y, yaw_of(quat_to_mat(self.initial_parts[part, 3:7])))
            obs = knock_leg_out(self.env, part, *(float(v) for v in at), node.obs)
            what = f"leg {self.spec.parts[part].name} taken out of its hole"
        elif kind == "push":
            obs = push_tabletop(self.env, node.obs)
            what = "tabletop pushed out of the corner"
        else:
            raise ValueError(f"unknown perturbation {kind!r}; choose 'leg_out' or 'push'")
        self.nodes[prefix] = _Node(u.get_state(), obs, u.render_camera(self.camera), what, node.attempts, node.steps,
                                   node.track + [(node.frame, node.obs)])

    def execute(self, prefix: tuple, q: Query) -> tuple[bool, tuple]:
        """Run ``q`` from the state after ``prefix``; (success, new prefix)."""
        key = prefix + (q,)
        if key in self.nodes:
            return self.nodes[key] is not None, key

        u = self.env.unwrapped
        start = self.nodes[prefix]
        ok, obs, steps = False, None, 0
        for attempt in range(self.retries + 1):
            u.set_state(start.state)
            pol = ExpertPolicy(self.spec, seed=int(self.seed * 1000 + len(prefix) * 10 + attempt))
            track: list = []
            hook = None
            if q.skill in (Skill.GRASP, Skill.INSERT) and self.track_every:
                def hook(o, a, qq, first, _n=[0], _track=track):  # noqa: B006 -- frames for the tracker
                    _n[0] += 1
                    if _n[0] % self.track_every == 0:
                        _track.append((u.render_camera(self.camera, rgb=False), o))
            res, obs = run_task(self.env, pol, [q], seed=self.seed, order=[], obs=start.obs, on_step=hook)
            steps += res.steps
            ok = bool(res.outcomes and res.outcomes[0].success)
            if ok:
                break
        self.executed_steps += steps
        if not ok:
            self.nodes[key] = None
            return False, key
        if q.skill != Skill.GRASP:
            obs = clear_view(self.env, obs)
        self.nodes[key] = _Node(u.get_state(), obs, u.render_camera(self.camera), None, attempt + 1, steps, track)
        if self.scenario == "perturbed" and q.skill == Skill.SCREW and sum(p.skill == Skill.SCREW for p in key) == 1:
            self.perturb(key, "leg_out" if self.seed % 2 == 0 else "push", part=q.part)
        return True, key


@dataclass
class EpisodeRecord:
    seed: int
    scenario: str
    variant: str
    outcome: str
    queries: list = field(default_factory=list)
    failure: dict | None = None
    perturbation: str | None = None

    def as_dict(self) -> dict:
        return self.__dict__.copy()


def _qj(q: Query | None):
    return None if q is None else [Skill(q.skill).name.lower(), int(q.part), int(q.contact)]


def _qname(spec, q: Query | None) -> str:
    """``"insert leg1 -> hole2"`` (part and contact names, not mark numbers)."""
    if q is None:
        return "done"
    out = f"{Skill(q.skill).name.lower()} {spec.parts[q.part].name}"
    return out + (f" -> {spec.contacts[q.contact].name}" if q.contact >= 0 else "")


def run_planner_episode(world: EpisodeWorld, planner: VlmPlanner, variant: str = "", max_queries: int = 30) -> EpisodeRecord:
    """One episode of the high-level evaluation (see the module docstring)."""
    spec = world.spec
    rec = EpisodeRecord(world.seed, world.scenario, variant, "query_limit")
    prefix: tuple = ()
    n0 = world.node(())
    try:
        planner.reset(n0.frame, n0.obs)
    except PlannerAnswerError as e:
        rec.outcome, rec.failure = "invalid_answer", {"errors": e.errors}
        return rec
    for _ in range(max_queries):
        node = world.node(prefix)
        for fr, ob in node.track:  # frames between decisions: the masks are tracked through them
            planner.track(fr, ob)
        try:
            q = planner.next_query(node.frame, node.obs)
        except PlannerAnswerError as e:
            rec.outcome, rec.failure = "invalid_answer", {"errors": e.errors}
            return rec
        correct, done = correct_queries(spec, node.obs)
        verdict = classify(q, correct, done)
        rec.queries.append(_qj(q))
        if q is None and verdict == "correct":
            rec.outcome = "success"
            return rec
        if verdict != "correct":
            rec.outcome = verdict
            rec.failure = {"query": _qj(q), "correct": sorted(_qj(c) for c in correct), "done": done,
                           "status": {spec.parts[i].name: v for i, v in true_status(spec, node.obs)["legs"].items()}}
            return rec
        ok, prefix = world.execute(prefix, q)
        if not ok:
            rec.outcome, rec.failure = "skill_failed", {"query": _qj(q)}
            return rec
        if world.node(prefix).perturbation:
            rec.perturbation = world.node(prefix).perturbation
    return rec


# ===================================================================== the benchmark
def summarize(records: list[EpisodeRecord]) -> dict:
    n = len(records)
    counts = {o: sum(r.outcome == o for r in records) for o in OUTCOMES}
    return {"episodes": n, "success_rate": round(counts["success"] / max(n, 1), 4),
            "counts": counts, "rates": {o: round(c / max(n, 1), 4) for o, c in counts.items()}}


def evaluate(make_client, variants: list[str], scenarios: list[str], episodes: int, seed: int = 0,
             retries: int = 3, camera: str = "front", progress=None) -> dict:
    """The high-level evaluation over ``variants`` x ``scenarios`` with ``episodes`` seeds each.

    ``make_client()`` gives a fresh :class:`~qdp.planner.vlm.VlmClient` per episode.
    Returns the results dictionary written as JSON (per variant and scenario: counts of each
    outcome, success rate, every episode's record).
    """
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}; choose from {list(VARIANTS)}")
    env = AssemblyEnv(furniture="square_table", randomness="med", max_episode_steps=10**7)
    t0 = time.time()
    records: dict[str, dict[str, list[EpisodeRecord]]] = {v: {s: [] for s in scenarios} for v in variants}
    steps = 0
    client_name = None
    for scen in scenarios:
        for k in range(episodes):
            world = EpisodeWorld(env, seed + k, scen, camera, retries)
            for v in variants:
                client = make_client()
                client_name = client.name
                planner = VlmPlanner(world.spec, client, config=PlannerConfig(camera=camera, **VARIANTS[v]))
                records[v][scen].append(run_planner_episode(world, planner, v))
            steps += world.executed_steps
            if progress:
                progress(f"{scen} seed {seed + k}: " + ", ".join(f"{v}={records[v][scen][-1].outcome}" for v in variants))
    env.close()
    out = {
        "benchmark": "high-level planner evaluation (paper Sec. V, Fig. 6)",
        "backend": client_name, "furniture": "square_table", "randomness": "med", "camera": camera,
        "episodes_per_scenario": episodes, "first_seed": seed, "skill_retries": retries,
        "scenarios": scenarios, "variants": {v: VARIANTS[v] for v in variants},
        "wall_time_s": round(time.time() - t0, 1), "expert_steps_executed": int(steps),
        "results": {v: {s: summarize(records[v][s]) for s in scenarios} |
                    {"all": summarize([r for s in scenarios for r in records[v][s]])} for v in variants},
        "episodes": {v: {s: [r.as_dict() for r in records[v][s]] for s in scenarios} for v in variants},
    }
    return out


# ===================================================================== plots (PIL)
COLORS = {"success": (76, 153, 76), "incorrect_skill": (214, 69, 65), "incorrect_object": (242, 153, 74),
          "invalid": (148, 103, 189), "other": (160, 160, 160)}


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def plot_results(results: dict, path: str | Path) -> Path:
    """A PNG in the style of the paper's Fig. 6: (a) outcome shares per variant and scenario
    (success, incorrect skill query, incorrect object query, answer rejected, skill failed),
    (b) success rate
    against history length n."""
    from PIL import Image, ImageDraw

    res = results["results"]
    scen = results["scenarios"]
    main = [v for v in ("qdp", "w/o VLM-PC", "w/o marks", "w/o history") if v in res]
    hist = [v for v in (f"n={n}" for n in range(6)) if v in res]
    W, H = 1400, 560
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    f, fs, fb = _font(16), _font(13), _font(19)
    d.text((20, 10), f"High-level planner evaluation -- backend: {results['backend']}; "
                     f"{results['episodes_per_scenario']} episodes per scenario", fill="black", font=fb)

    def axes(x0, y0, x1, y1, title, ylabel):
        d.rectangle([x0, y0, x1, y1], outline="black")
        for t in range(0, 11, 2):
            y = y1 - (y1 - y0) * t / 10
            d.line([x0 - 5, y, x0, y], fill="black")
            d.line([x0, y, x1, y], fill=(225, 225, 225))
            d.text((x0 - 40, y - 8), f"{t / 10:.1f}", fill="black", font=fs)
        d.text((x0, y0 - 28), title, fill="black", font=f)
        tw = int(d.textlength(ylabel, font=fs)) + 4
        lab = Image.new("RGB", (tw, 20), "white")
        ImageDraw.Draw(lab).text((2, 2), ylabel, fill="black", font=fs)
        lab = lab.rotate(90, expand=True)
        img.paste(lab, (int(x0 - 70), int((y0 + y1) / 2 - tw / 2)))

    # (a) stacked bars
    x0, y0, x1, y1 = 90, 80, 820, 460
    axes(x0, y0, x1, y1, "(a) outcome of each variant (share of episodes)", "fraction")
    groups = [(v, s) for v in main for s in scen]
    bw = (x1 - x0) / max(len(groups), 1)
    for k, (v, s) in enumerate(groups):
        r = res[v][s]["rates"]
        parts = [("success", r["success"]), ("incorrect_skill", r["incorrect_skill"]),
                 ("incorrect_object", r["incorrect_object"]), ("invalid", r["invalid_answer"]),
                 ("other", r["skill_failed"] + r["query_limit"])]
        bx0 = x0 + k * bw + bw * 0.15 + (bw * 0.1 if k % len(scen) == 0 else -bw * 0.05)
        bx1 = bx0 + bw * 0.7
        y = y1
        for name, frac in parts:
            h = (y1 - y0) * frac
            if h > 0:
                d.rectangle([bx0, y - h, bx1, y], fill=COLORS[name], outline="black")
            y -= h
        d.text((bx0, y1 + 6), s, fill="black", font=fs)
        if k % len(scen) == 0:
            d.text((bx0, y1 + 24), v, fill="black", font=f)
    ly = y1 + 52
    lx = x0
    for name, label in [("success", "success"), ("incorrect_skill", "incorrect skill query"),
                        ("incorrect_object", "incorrect object query"), ("invalid", "answer rejected"),
                        ("other", "skill failed (low level)")]:
        d.rectangle([lx, ly, lx + 16, ly + 16], fill=COLORS[name], outline="black")
        d.text((lx + 22, ly), label, fill="black", font=fs)
        lx += 160

    # (b) success vs n
    x0, y0, x1, y1 = 920, 80, 1360, 460
    axes(x0, y0, x1, y1, "(b) success rate vs history length n", "success")
    if hist:
        xs = {v: x0 + 30 + (x1 - x0 - 60) * k / max(len(hist) - 1, 1) for k, v in enumerate(hist)}
        for v, x in xs.items():
            d.text((x - 12, y1 + 6), v, fill="black", font=fs)
        for si, s in enumerate(scen):
            col = [(31, 119, 180), (214, 39, 40), (44, 160, 44)][si % 3]
            pts = [(xs[v], y1 - (y1 - y0) * res[v][s]["success_rate"]) for v in hist]
            d.line(pts, fill=col, width=3)
            for p in pts:
                d.ellipse([p[0] - 5, p[1] - 5, p[0] + 5, p[1] + 5], fill=col)
            d.line([x0 + 10, y1 + 40 + 20 * si, x0 + 40, y1 + 40 + 20 * si], fill=col, width=3)
            d.text((x0 + 48, y1 + 32 + 20 * si), s, fill="black", font=fs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path


# ===================================================================== one episode, to look at
def write_episode_report(planner: VlmPlanner, record: EpisodeRecord, out: str | Path, columns: int = 4) -> dict:
    """``qdp plan``'s output: ``index.html`` (each step's annotated image, prompt, answer and
    query), ``strip.png`` (the annotated images with the chosen query under each) and
    ``episode.json``. Returns the paths."""
    from io import BytesIO

    from PIL import Image, ImageDraw

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cards, tiles = [], []
    for k, st in enumerate(planner.steps):
        name = f"step_{k:02d}_{st.kind}.png"
        (out / name).write_bytes(st.image)
        ans = json.dumps(st.parsed, indent=1) if st.parsed is not None else st.answer
        q = "" if st.kind == "identify" else f"query: {_qname(planner.spec, st.query)}"
        rej = "".join(f"<p class=rej>rejected: {html.escape(e)}</p>" for e in st.errors)
        cards.append(f"<div class=card><h3>step {st.step} &middot; {st.kind}</h3><img src='{name}'>"
                     f"<p><b>{html.escape(q)}</b></p>{rej}<details><summary>prompt</summary><pre>{html.escape(st.prompt)}</pre>"
                     f"</details><pre>{html.escape(ans or '')}</pre></div>")
        im = Image.open(BytesIO(st.image)).convert("RGB")
        cap = Image.new("RGB", (im.width, 40), "white")
        dd = ImageDraw.Draw(cap)
        label = "identify components" if st.kind == "identify" else (
            "plan once" if st.kind == "plan_once" else (q or ""))
        if st.kind == "replan" and st.parsed and st.parsed.get("perturbation"):
            label += "  (!)"
        dd.text((4, 2), f"step {st.step}: {label}", fill="black", font=_font(13))
        if st.kind == "replan" and st.parsed:
            dd.text((4, 20), st.parsed.get("reasoning", "")[:48], fill=(90, 90, 90), font=_font(11))
        tile = Image.new("RGB", (im.width, im.height + 40), "white")
        tile.paste(im, (0, 0))
        tile.paste(cap, (0, im.height))
        tiles.append(tile)
    summary = f"<p>seed {record.seed}, scenario {record.scenario}, variant {html.escape(record.variant)}: " \
              f"<b>{record.outcome}</b>" + (f"; perturbation: {html.escape(record.perturbation)}" if record.perturbation else "") + \
              (f"; failure: {html.escape(json.dumps(record.failure))}" if record.failure else "") + "</p>"
    page = ("<!doctype html><meta charset=utf-8><title>qdp plan</title><style>body{font-family:sans-serif}"
            ".card{display:inline-block;vertical-align:top;width:340px;margin:6px;padding:6px;border:1px solid #ccc}"
            ".card img{width:320px}pre{white-space:pre-wrap;font-size:11px}.rej{color:#b00}</style>"
            f"<h2>qdp plan &mdash; backend {html.escape(planner.client.name)}</h2>{summary}" + "".join(cards))
    (out / "index.html").write_text(page)
    paths = {"html": str(out / "index.html")}
    if tiles:
        tw, th = tiles[0].width, tiles[0].height
        rows = (len(tiles) + columns - 1) // columns
        strip = Image.new("RGB", (tw * min(columns, len(tiles)), th * rows), "white")
        for k, t in enumerate(tiles):
            strip.paste(t, ((k % columns) * tw, (k // columns) * th))
        strip.save(out / "strip.png")
        paths["png"] = str(out / "strip.png")
    (out / "episode.json").write_text(json.dumps({**record.as_dict(), "backend": planner.client.name,
                                                  "steps": [{"step": s.step, "kind": s.kind, "answer": s.answer,
                                                             "rejected": s.rejected, "errors": s.errors,
                                                             "query": _qj(s.query)} for s in planner.steps]}, indent=1))
    paths["json"] = str(out / "episode.json")
    return paths
