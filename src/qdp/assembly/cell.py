"""The work cell's fixed layout, shared by the simulator's scene and perception's table cloud.

FurnitureBench places the parts inside a workspace in front of the robot (x, y ranges in the
world frame, m) and pushes the tabletop into a corner fixture standing on the work table.
"""

from __future__ import annotations

from dataclasses import dataclass

TAG_ORIGIN_X = 0.3015
"""World x (m) of FurnitureBench's base tag, the origin of its workspace ranges."""
WORKSPACE_X = (TAG_ORIGIN_X + 0.07, TAG_ORIGIN_X + 0.37)
WORKSPACE_Y = (-0.21, 0.21)


@dataclass(frozen=True)
class FixtureSpec:
    """The corner the tabletop is pushed into. ``corner`` is the inner corner (x, y), m;
    the front wall's inner face is at x = corner[0], the side wall's at y = corner[1]."""

    corner: tuple[float, float] = (0.65275, 0.16125)
    height: float = 0.030
    thickness: float = 0.02
    front_length: float = 0.34
    side_length: float = 0.20
