"""Relative heading, elevation and distance between viewpoints, with MP3D's conventions.

Matterport3DSimulator measures heading from the +y axis, clockwise seen from above (toward +x),
and elevation up from the horizontal plane; both in radians. Relative values of a neighbour
are taken from the vector between the two pose translations (camera positions) and are then
made relative to the agent's current heading/elevation, heading wrapped to [-pi, pi).
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def absolute_heading_elevation(src: Sequence[float], dst: Sequence[float]) -> tuple[float, float, float]:
    """(heading, elevation, distance) of dst seen from src, in the world frame."""
    dx, dy, dz = dst[0] - src[0], dst[1] - src[1], dst[2] - src[2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    heading = math.atan2(dx, dy) % (2 * math.pi)
    elevation = math.atan2(dz, math.hypot(dx, dy))
    return heading, elevation, dist


def relative_heading_elevation(src: Sequence[float], dst: Sequence[float], heading: float,
                               elevation: float = 0.0) -> tuple[float, float, float]:
    """(rel_heading, rel_elevation, distance) of dst from src for an agent facing heading/elevation."""
    h, e, d = absolute_heading_elevation(src, dst)
    return wrap_angle(h - heading), e - elevation, d


def view_index(heading: float, elevation: float) -> int:
    """The discretised MP3D view (0..35) nearest to an absolute heading/elevation.

    Elevation index 0, 1, 2 for -30, 0, +30 degrees; heading index k for k*30 degrees.
    """
    k = int(round((heading % (2 * math.pi)) / (math.pi / 6))) % 12
    e_deg = math.degrees(elevation)
    e_idx = 0 if e_deg < -15 else (2 if e_deg > 15 else 1)
    return e_idx * 12 + k


def view_heading_elevation(index: int) -> tuple[float, float]:
    """Absolute (heading, elevation) in radians of MP3D view ``index`` (0..35)."""
    if not 0 <= index < 36:
        raise ValueError(f"view index {index} is outside 0..35")
    return (index % 12) * math.pi / 6, math.radians((index // 12 - 1) * 30.0)
