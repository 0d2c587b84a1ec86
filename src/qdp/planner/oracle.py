"""The oracle of the high-level evaluation: from the true simulator state, which queries are correct next.

Stabilize when the tabletop is out of the corner; insert a held leg into any free hole; screw an
inserted leg; grasp any free leg; done when every leg is screwed. A chosen query that is not
correct is an **incorrect skill query** (wrong skill, or "done" too early) or an **incorrect
object query** (right skill, wrong part or contact point).
"""

from __future__ import annotations

import numpy as np

from qdp.assembly import predicates as P
from qdp.assembly.skills import NO_CONTACT, Query, Skill
from qdp.assembly.transforms import wrap_angle, yaw_of

MUST_STABILIZE = (0.03, np.deg2rad(10.0))
"""Tabletop offset from the corner pose (m, rad) beyond which stabilize is the only correct query.
Below it and above the stabilize predicate's own tolerance (:class:`qdp.assembly.predicates`),
stabilizing again is as correct as going on."""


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
