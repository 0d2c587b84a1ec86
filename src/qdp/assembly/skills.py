"""Skills and queries: the vocabulary shared by the planner and the low-level policies.

A *query* is the triple (skill ``l``, part ``i``, contact point ``j``) of the paper's
equation 1: the one-hot element of ``{0,1}^(Ns x Np x Nc)``. Models embed each index with
lookup tables; :meth:`Query.one_hot` gives the dense form for anything that wants it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Skill(IntEnum):
    """The four skills of FurnitureBench's square table, in execution order per leg."""

    STABILIZE = 0
    GRASP = 1
    INSERT = 2
    SCREW = 3

    @classmethod
    def parse(cls, value: "str | int | Skill") -> "Skill":
        if isinstance(value, Skill):
            return value
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(
                    f"unknown skill {value!r}; choose one of {[s.name.lower() for s in cls]}"
                ) from None
        return cls(int(value))


SKILL_NAMES: tuple[str, ...] = tuple(s.name.lower() for s in Skill)
"""The skills' names in execution order (``"stabilize", "grasp", "insert", "screw"``), as configs,
prompts and stored records spell them."""

SKILL_TIMEOUTS: dict[Skill, int] = {Skill.STABILIZE: 300, Skill.GRASP: 150, Skill.INSERT: 150, Skill.SCREW: 450}
"""Control-step budget per skill (10 Hz): a skill still running after this many steps is ended
and judged (every evaluation; QDP's own terminal check gives up at the same count)."""

NO_CONTACT = -1
"""Contact id of a query that has no contact point (stabilize, grasp)."""


@dataclass(frozen=True)
class Query:
    """What the low level is asked to do next.

    Attributes:
        skill: which skill.
        part: id of the part acted on (index into ``FurnitureSpec.parts``).
        contact: id of the contact point involved (index into ``FurnitureSpec.contacts``),
            or :data:`NO_CONTACT`.
    """

    skill: Skill
    part: int
    contact: int = NO_CONTACT

    def one_hot(self, n_skills: int, n_parts: int, n_contacts: int) -> np.ndarray:
        """Dense ``(n_skills, n_parts, n_contacts + 1)`` one-hot; the last contact slot
        stands for "no contact"."""
        out = np.zeros((n_skills, n_parts, n_contacts + 1), dtype=np.float32)
        out[int(self.skill), self.part, self.contact if self.contact >= 0 else n_contacts] = 1
        return out

    def as_array(self) -> np.ndarray:
        """``(3,)`` int array ``[skill, part, contact]`` as stored in datasets."""
        return np.array([int(self.skill), self.part, self.contact], dtype=np.int64)
