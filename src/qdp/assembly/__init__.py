"""Pure domain model: furniture parts, contact points, skills, queries and predicates."""

from qdp.assembly.furniture import (
    AssemblyTolerance,
    ContactPoint,
    FurnitureSpec,
    Part,
    PartKind,
    ThreadSpec,
    get_furniture,
    one_leg,
    square_table,
)
from qdp.assembly.skills import NO_CONTACT, Query, Skill

__all__ = [
    "AssemblyTolerance", "ContactPoint", "FurnitureSpec", "Part", "PartKind", "ThreadSpec",
    "get_furniture", "one_leg", "square_table", "NO_CONTACT", "Query", "Skill",
]
