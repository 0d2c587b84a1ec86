"""The planner's strict JSON answer schema and its parser.

Every answer of a VLM client is parsed here before anything acts on it. An answer is accepted
only if it is exactly one JSON object (optionally inside one fenced ```json block), with
exactly the keys of its kind, no duplicate keys, values of the right types, a skill from the
skill library and mark ids that exist in the current annotation with the right kind. Anything
else raises :class:`AnswerError`; the loop retries and then reports it, and a rejected answer is
never executed. Free text (``reasoning``, ``perturbation``) is kept only as text: whatever it
says, the only actions that can come out of this module are :class:`StepAnswer` values whose
skill is one of ``stabilize, grasp, insert, screw, done``.

Targets are mark ids (``int``) with Set-of-Mark, or pixel points ``[u, v]`` in the *w/o marks*
variant, where the system grounds a point to the segment under it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

from qdp.assembly.skills import SKILL_NAMES

SKILLS = SKILL_NAMES
ACTIONS = SKILLS + ("done",)
STATES = ("in_corner", "out_of_corner", "on_table", "held", "inserted", "screwed", "unknown")
MAX_TEXT = 2000
MAX_PLAN = 40


class AnswerError(ValueError):
    """A VLM answer that does not meet the schema (the message says what is wrong)."""


@dataclass(frozen=True)
class Target:
    """What an answer points at: a mark id, or a pixel ``(u, v)`` without marks."""

    mark: int | None = None
    point: tuple[int, int] | None = None

    def as_json(self):
        return self.mark if self.mark is not None else list(self.point)


@dataclass
class AnswerContext:
    """What an answer is validated against.

    Attributes:
        mode: ``"marks"`` (targets are mark ids) or ``"points"`` (targets are pixels).
        regions: ids of the region marks that exist.
        holes: ids of the hole marks that exist.
        components: ids the identification named as components (primary + secondary); when
            given, a skill's part must be one of them.
        image_size: ``(W, H)``: points must lie inside.
    """

    mode: str = "marks"
    regions: frozenset = frozenset()
    holes: frozenset = frozenset()
    components: frozenset | None = None
    image_size: tuple[int, int] = (320, 240)


@dataclass
class Identification:
    primary: Target
    secondary: list[Target]
    contacts: list[Target]
    gripper: Target | None

    def as_json(self) -> dict:
        return {"primary": self.primary.as_json(), "secondary": [t.as_json() for t in self.secondary],
                "contacts": [t.as_json() for t in self.contacts],
                "gripper": None if self.gripper is None else self.gripper.as_json()}


@dataclass
class StepAnswer:
    skill: str
    part: Target | None
    contact: Target | None
    progress: list[tuple[Target, str]] = field(default_factory=list)
    perturbation: str | None = None
    reasoning: str = ""

    def as_json(self) -> dict:
        return {"reasoning": self.reasoning,
                "progress": [{"target": t.as_json(), "state": s} for t, s in self.progress],
                "perturbation": self.perturbation, "skill": self.skill,
                "part": None if self.part is None else self.part.as_json(),
                "contact": None if self.contact is None else self.contact.as_json()}


@dataclass
class PlanAnswer:
    steps: list[StepAnswer]
    reasoning: str = ""


_FENCE = re.compile(r"^```(?:json)?[ \t]*\n(.*)\n[ \t]*```$", re.DOTALL)


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise AnswerError(f"duplicate key {k!r} in the answer")
        out[k] = v
    return out


def extract_json(text: str) -> dict:
    """The single JSON object of an answer; raises :class:`AnswerError` otherwise."""
    if not isinstance(text, str) or not text.strip():
        raise AnswerError("empty answer; reply with one JSON object")
    s = text.strip()
    m = _FENCE.match(s)
    if m:
        s = m.group(1).strip()
    if not (s.startswith("{") and s.endswith("}")):
        raise AnswerError("the answer must be exactly one JSON object and nothing else (no text around it)")
    try:
        obj = json.loads(s, object_pairs_hook=_no_duplicates)
    except AnswerError:
        raise
    except (json.JSONDecodeError, RecursionError) as e:
        raise AnswerError(f"the answer is not valid JSON: {e}") from None
    if not isinstance(obj, dict):
        raise AnswerError("the answer must be a JSON object")
    return obj


def _keys(obj: dict, required: set[str], where: str) -> None:
    missing, extra = required - set(obj), set(obj) - required
    if missing or extra:
        raise AnswerError(f"{where}: missing keys {sorted(missing)}, unexpected keys {sorted(extra)}; "
                          f"exactly {sorted(required)} are required")


def _text(v, where: str, nullable: bool = False) -> str | None:
    if v is None and nullable:
        return None
    if not isinstance(v, str):
        raise AnswerError(f"{where} must be a string" + (" or null" if nullable else ""))
    if len(v) > MAX_TEXT:
        raise AnswerError(f"{where} is longer than {MAX_TEXT} characters")
    return v


def _target(v, ctx: AnswerContext, where: str, kinds: str) -> Target:
    """``kinds``: "region", "component", "hole"."""
    if ctx.mode == "marks":
        if isinstance(v, bool) or not isinstance(v, int):
            raise AnswerError(f"{where} must be an integer mark id, got {v!r}")
        pool = {"region": ctx.regions, "hole": ctx.holes,
                "component": ctx.components if ctx.components is not None else ctx.regions}[kinds]
        if v not in pool:
            kind = {"region": "region", "hole": "contact-point", "component": "component"}[kinds]
            raise AnswerError(f"{where}: mark {v} is not a {kind} mark of this image; valid: {sorted(pool)}")
        return Target(mark=v)
    if (not isinstance(v, list) or len(v) != 2
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
        raise AnswerError(f"{where} must be a pixel point [u, v], got {v!r}")
    u, w = int(round(v[0])), int(round(v[1]))
    W, H = ctx.image_size
    if not (0 <= u < W and 0 <= w < H):
        raise AnswerError(f"{where}: point {[u, w]} is outside the {W}x{H} image")
    return Target(point=(u, w))


def _list(v, where: str) -> list:
    if not isinstance(v, list):
        raise AnswerError(f"{where} must be a list")
    if len(v) > 64:
        raise AnswerError(f"{where} has too many entries")
    return v


def parse_identification(text: str, ctx: AnswerContext) -> Identification:
    obj = extract_json(text)
    _keys(obj, {"primary", "secondary", "contacts", "gripper"}, "identification")
    ident = Identification(
        primary=_target(obj["primary"], ctx, "primary", "region"),
        secondary=[_target(x, ctx, f"secondary[{k}]", "region") for k, x in enumerate(_list(obj["secondary"], "secondary"))],
        contacts=[_target(x, ctx, f"contacts[{k}]", "hole" if ctx.mode == "marks" else "region")
                  for k, x in enumerate(_list(obj["contacts"], "contacts"))],
        gripper=None if obj["gripper"] is None else _target(obj["gripper"], ctx, "gripper", "region"),
    )
    if ctx.mode == "marks":
        ids = [ident.primary.mark] + [t.mark for t in ident.secondary]
        if len(set(ids)) != len(ids):
            raise AnswerError("a mark is named more than once among primary and secondary components")
        if ident.gripper is not None and ident.gripper.mark in ids:
            raise AnswerError("the gripper mark is also named as a component")
    return ident


def _step(obj: dict, ctx: AnswerContext, where: str) -> tuple[str, Target | None, Target | None]:
    skill = obj["skill"]
    if not isinstance(skill, str) or skill.strip().lower() not in ACTIONS:
        raise AnswerError(f"{where}skill must be one of {list(ACTIONS)}, got {skill!r}")
    skill = skill.strip().lower()
    part, contact = obj["part"], obj["contact"]
    if skill == "done":
        if part is not None or contact is not None:
            raise AnswerError(f"{where}'done' takes no part and no contact (both null)")
        return skill, None, None
    if part is None:
        raise AnswerError(f"{where}skill {skill!r} needs a part")
    p = _target(part, ctx, f"{where}part", "component")
    if skill in ("stabilize", "grasp"):
        if contact is not None:
            raise AnswerError(f"{where}skill {skill!r} takes no contact point (null)")
        return skill, p, None
    if contact is None:
        raise AnswerError(f"{where}skill {skill!r} needs a contact point")
    return skill, p, _target(contact, ctx, f"{where}contact", "hole")


def parse_step(text: str, ctx: AnswerContext) -> StepAnswer:
    obj = extract_json(text)
    _keys(obj, {"reasoning", "progress", "perturbation", "skill", "part", "contact"}, "answer")
    skill, part, contact = _step(obj, ctx, "")
    progress = []
    for k, e in enumerate(_list(obj["progress"], "progress")):
        if not isinstance(e, dict):
            raise AnswerError(f"progress[{k}] must be an object {{'target': ..., 'state': ...}}")
        _keys(e, {"target", "state"}, f"progress[{k}]")
        if e["state"] not in STATES:
            raise AnswerError(f"progress[{k}].state must be one of {list(STATES)}, got {e['state']!r}")
        progress.append((_target(e["target"], ctx, f"progress[{k}].target", "region"), e["state"]))
    return StepAnswer(skill, part, contact, progress, _text(obj["perturbation"], "perturbation", True),
                      _text(obj["reasoning"], "reasoning"))


def parse_plan(text: str, ctx: AnswerContext) -> PlanAnswer:
    obj = extract_json(text)
    _keys(obj, {"reasoning", "plan"}, "plan answer")
    steps = []
    plan = _list(obj["plan"], "plan")
    if len(plan) > MAX_PLAN:
        raise AnswerError(f"plan has {len(plan)} steps; at most {MAX_PLAN}")
    for k, e in enumerate(plan):
        if not isinstance(e, dict):
            raise AnswerError(f"plan[{k}] must be an object")
        _keys(e, {"skill", "part", "contact"}, f"plan[{k}]")
        skill, part, contact = _step(e, ctx, f"plan[{k}].")
        if skill == "done":
            raise AnswerError(f"plan[{k}]: a plan lists skills only; leave out 'done'")
        steps.append(StepAnswer(skill, part, contact))
    return PlanAnswer(steps, _text(obj["reasoning"], "reasoning"))
