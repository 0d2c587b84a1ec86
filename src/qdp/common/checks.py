"""Checks of configuration dataclasses, for their ``__post_init__``.

A :class:`Checker` runs every check of one config and then raises one ``ValueError`` listing each
field that is wrong, what was wrong with its value and what is allowed (the choices or the range),
e.g. ``EncoderConfig: n_points must be an integer >= 1, got -5; pool 'avg' is not one of ['max',
'maxmean']``. A low room: it imports nothing of qdp, so every config may use it.

    def __post_init__(self):
        with Checker(self) as c:
            c.integer("n_points", 1)
            c.one_of("pool", ("max", "maxmean"))
            if c.ok("horizon", "down_dims"):   # relations only between fields that passed
                c.require("horizon", self.horizon % 4 == 0, "must be divisible by 4")
"""

from __future__ import annotations

import math
from numbers import Integral, Real
from typing import Any, Iterable


def _range_text(lo, hi, lo_open: bool, hi_open: bool) -> str:
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f" {'>' if lo_open else '>='} {lo}"
    if lo is None:
        return f" {'<' if hi_open else '<='} {hi}"
    return f" in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def _number_problem(v, integer: bool, lo, hi, lo_open: bool, hi_open: bool, optional: bool = False) -> str | None:
    kind = "an integer" if integer else "a number"
    want = f"must be {kind}{_range_text(lo, hi, lo_open, hi_open)}{' or None' if optional else ''}, got {v!r}"
    ok_type = isinstance(v, Integral) if integer else isinstance(v, Real)
    if isinstance(v, bool) or not ok_type or (not integer and not math.isfinite(float(v))):
        return want
    if (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and (v >= hi if hi_open else v > hi)):
        return want
    return None


class Checker:
    """Collects the problems of ``cfg``'s fields; raises them together on leaving the ``with``."""

    def __init__(self, cfg: Any):
        self.cfg = cfg
        self.problems: list[str] = []
        self.bad: set[str] = set()

    def __enter__(self) -> "Checker":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None and self.problems:
            raise ValueError(f"{type(self.cfg).__name__}: " + "; ".join(self.problems))
        return False

    def _add(self, name: str, why: str) -> bool:
        self.problems.append(f"{name} {why}")
        self.bad.add(name)
        return False

    def ok(self, *names: str) -> bool:
        """Whether all these fields passed their checks so far (guard relations with it)."""
        return not self.bad.intersection(names)

    def one_of(self, name: str, choices: Iterable, *, optional: bool = False) -> bool:
        """``name`` is one of ``choices`` (or ``None`` when ``optional``)."""
        v, choices = getattr(self.cfg, name), list(choices)
        if (optional and v is None) or (not isinstance(v, (list, dict, set)) and v in choices):
            return True
        return self._add(name, f"{v!r} is not one of {choices}" + (" or None" if optional else ""))

    def flag(self, *names: str) -> bool:
        """Each of ``names`` is a bool (not a number, ``None`` or a string standing in for one)."""
        ok = True
        for name in names:
            v = getattr(self.cfg, name)
            if not isinstance(v, bool):
                ok = self._add(name, f"must be True or False, got {v!r}")
        return ok

    def integer(self, name: str, lo: int | None = None, hi: int | None = None, *, optional: bool = False) -> bool:
        """``name`` is an int within ``[lo, hi]`` (``None``: that end open), or ``None`` when ``optional``."""
        v = getattr(self.cfg, name)
        if optional and v is None:
            return True
        why = _number_problem(v, True, lo, hi, False, False, optional)
        return self._add(name, why) if why else True

    def number(self, name: str, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
               hi_open: bool = False, optional: bool = False) -> bool:
        """``name`` is a finite real number within the range; ``lo_open``/``hi_open`` exclude the ends."""
        v = getattr(self.cfg, name)
        if optional and v is None:
            return True
        why = _number_problem(v, False, lo, hi, lo_open, hi_open, optional)
        return self._add(name, why) if why else True

    def sizes(self, name: str, *, min_length: int = 1, lo: int = 1) -> bool:
        """``name`` is a tuple (or list) of at least ``min_length`` ints ``>= lo``: layer widths."""
        v = getattr(self.cfg, name)
        if not isinstance(v, (tuple, list)):
            return self._add(name, f"must be a tuple of integers >= {lo}, got {v!r}")
        if len(v) < min_length:
            return self._add(name, f"must hold at least {min_length} value{'s' if min_length > 1 else ''}, "
                                   f"got {tuple(v)}")
        for x in v:
            if _number_problem(x, True, lo, None, False, False):
                return self._add(name, f"must be a tuple of integers >= {lo}, got {tuple(v)}")
        return True

    def numbers(self, name: str, *, length: int, lo: float | None = None) -> bool:
        """``name`` is a tuple of ``length`` finite numbers ``>= lo``."""
        v = getattr(self.cfg, name)
        if not isinstance(v, (tuple, list)) or len(v) != length \
                or any(_number_problem(x, False, lo, None, False, False) for x in v):
            return self._add(name, f"must be a tuple of {length} numbers{_range_text(lo, None, False, False)}, "
                                   f"got {v!r}")
        return True

    def require(self, name: str, ok: bool, why: str) -> bool:
        """A relation between fields: ``why`` says what must hold (recorded when ``ok`` is false)."""
        return True if ok else self._add(name, why)
