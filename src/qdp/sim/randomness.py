"""Initial layouts of the parts: FurnitureBench's low / med / high randomness.

* ``low``: every part's default pose perturbed by up to +-1.5 cm and +-15 degrees of yaw;
* ``med``: +-5 cm and +-45 degrees;
* ``high``: one of three stored layouts (``HIGH_LAYOUTS``), as FurnitureBench does.

Poses are resampled until no two parts' footprints overlap (with a margin that leaves room
for the fingers), no part touches the fixture and every part's centre lies in FurnitureBench's
workspace. Sampling uses only the ``numpy.random.Generator`` it is given, so a seed fixes the
layout exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.cell import WORKSPACE_X, WORKSPACE_Y, FixtureSpec


@dataclass(frozen=True)
class RandomnessLevel:
    name: str
    pos: float  # m, half-range of the uniform position noise per axis
    yaw: float  # rad, half-range of the uniform yaw noise


LEVELS = {
    "low": RandomnessLevel("low", 0.015, np.deg2rad(15.0)),
    "med": RandomnessLevel("med", 0.05, np.deg2rad(45.0)),
    "high": RandomnessLevel("high", 0.0, 0.0),
}

# Default (x, y, yaw) of the square table's parts in the world frame: tabletop in the middle
# of the workspace, the four legs standing in a row along its -y side, so that pushing the
# tabletop into the fixture corner (+x, +y) moves it away from them.
DEFAULT_LAYOUT = np.array(
    [
        [0.545, 0.02, 0.0],
        [0.39, -0.17, 0.0],
        [0.46, -0.17, 0.0],
        [0.53, -0.17, 0.0],
        [0.60, -0.17, 0.0],
    ]
)

# "High" randomness: three stored scattered layouts (x, y, yaw per part).
HIGH_LAYOUTS = np.array(
    [
        [[0.529, 0.049, -0.328], [0.415, 0.177, 0.367], [0.599, -0.1, 0.431], [0.526, -0.097, -0.47], [0.431, -0.154, 0.691]],
        [[0.396, -0.12, -0.188], [0.401, 0.06, -0.269], [0.532, -0.165, 0.211], [0.535, -0.068, -0.681], [0.437, 0.188, 0.446]],
        [[0.535, -0.007, 0.068], [0.585, -0.148, 0.664], [0.509, -0.126, -0.533], [0.429, -0.172, 0.202], [0.396, -0.047, -0.307]],
    ]
)
"""Drawn once (uniform over the workspace, yaw in +-45 degrees, numpy seed 2026, kept when
:func:`layout_ok` accepts them: nothing stands in the tabletop's corner pose) and stored."""

PART_MARGIN = 0.012  # m between footprints: room for a finger
MAX_TRIES = 1000


def level(name: str) -> RandomnessLevel:
    try:
        return LEVELS[name]
    except KeyError:
        raise ValueError(f"unknown randomness {name!r}; choose one of {sorted(LEVELS)}") from None


def _corners(spec: FurnitureSpec, i: int, x: float, y: float, yaw: float) -> np.ndarray:
    hx, _, hz = spec.parts[i].half_extents  # footprint half sizes (part x, part z)
    c, s = np.cos(yaw), np.sin(yaw)
    # Upright parts: part x -> world x, part z -> world -y before the yaw.
    local = np.array([[hx, hz], [hx, -hz], [-hx, -hz], [-hx, hz]])
    ax = np.array([c, s])
    ay = np.array([-s, c])
    return np.array([x, y]) + local[:, :1] * ax + (-local[:, 1:]) * ay


def _separated(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test of two convex polygons ``(4, 2)`` with a margin, m."""
    for poly in (a, b):
        for k in range(len(poly)):
            e = poly[(k + 1) % len(poly)] - poly[k]
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            pa, pb = a @ n, b @ n
            if pa.max() + margin <= pb.min() or pb.max() + margin <= pa.min():
                return True
    return False


def fixture_footprints(fixture: FixtureSpec) -> list[np.ndarray]:
    """``(4, 2)`` xy footprints of the fixture's front and side walls (as in the scene)."""
    fx, fy = fixture.corner
    t = fixture.thickness

    def rect(x0, x1, y0, y1):
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])

    return [
        rect(fx, fx + t, fy - fixture.front_length, fy),
        rect(fx - fixture.side_length + t, fx + t, fy, fy + t),
    ]


def layout_ok(spec: FurnitureSpec, layout: np.ndarray, fixture: FixtureSpec = FixtureSpec(),
              skip: tuple[int, ...] = ()) -> bool:
    """Whether a ``(P, 3)`` (x, y, yaw) layout is valid; parts in ``skip`` are ignored."""
    polys = {i: _corners(spec, i, *layout[i]) for i in range(len(layout)) if i not in skip}
    walls = fixture_footprints(fixture)
    # Nothing may stand where the tabletop must go: its pose pushed into the fixture corner.
    base = spec.part_id(spec.base)
    H = spec.parts[base].half_extents[0]
    corner = _corners(spec, base, fixture.corner[0] - H, fixture.corner[1] - H, 0.0)
    for i, p in polys.items():
        if i != base and not _separated(p, corner, PART_MARGIN):
            return False
    for i, p in polys.items():
        x, y = layout[i, :2]
        if not (WORKSPACE_X[0] <= x <= WORKSPACE_X[1] and WORKSPACE_Y[0] <= y <= WORKSPACE_Y[1]):
            return False
        if not all(_separated(p, w, 0.002) for w in walls):
            return False
    keys = sorted(polys)
    for a in range(len(keys)):
        for b in range(a + 1, len(keys)):
            if not _separated(polys[keys[a]], polys[keys[b]], PART_MARGIN):
                return False
    return True


def sample_layout(spec: FurnitureSpec, randomness: str, rng: np.random.Generator,
                  skip: tuple[int, ...] = ()) -> np.ndarray:
    """A valid ``(P, 3)`` layout of (x m, y m, yaw rad) for every part of ``spec``."""
    lv = level(randomness)
    if lv.name == "high":
        return HIGH_LAYOUTS[int(rng.integers(len(HIGH_LAYOUTS)))].copy()
    for _ in range(MAX_TRIES):
        noise = rng.uniform(-1.0, 1.0, size=DEFAULT_LAYOUT.shape)
        layout = DEFAULT_LAYOUT + noise * np.array([lv.pos, lv.pos, lv.yaw])
        if layout_ok(spec, layout, skip=skip):
            return layout
    raise RuntimeError(f"no valid layout found in {MAX_TRIES} draws at {randomness!r} randomness")
