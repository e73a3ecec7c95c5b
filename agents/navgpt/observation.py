"""NavGPT's view of one viewpoint: eight 45-degree directions around the agent's heading.

NavGPT (Zhou et al., 2024) turns a panorama into text per direction -- Front, Front Right,
Right, Rear Right, Rear, Rear Left, Left, Front Left, each 45 degrees wide and centred on
0, 45, ..., 315 degrees clockwise from the agent's heading -- with a scene description, the
objects within 3 m and the navigable viewpoints of that direction. This module computes that
summary from the cached perception; ``prompts.format_observation`` writes it as text.

Conventions (MP3D's):

* headings are clockwise seen from above (positive = to the right), relative headings wrapped
  to [-180, 180) degrees;
* view ``v`` of the 36 has absolute heading ``(v % 12) * 30`` degrees and elevation
  ``(v // 12 - 1) * 30`` degrees (index 12..23 look straight ahead, elevation 0); VFOV 60
  degrees at 640x480 with square pixels, so the focal length is ``240 / tan(30 deg)`` px;
* **captions**: a direction's description is the caption of the elevation-0 view nearest its
  centre (both, joined, when two are equally near);
* **objects** come from the detections of all 36 views. Each box keeps its best-scoring label
  (a detector scores one box under several labels), and only boxes scoring at least
  ``min_score`` count. The distance is read off the box's bottom edge, assuming the object
  stands on the floor: the ray through the bottom-centre pixel meets the floor plane
  ``camera height`` below the camera. A box whose bottom edge is not below the horizon (a
  picture on a wall, a ceiling lamp) has no such intersection: it is **kept and marked
  "distance unknown"** (``distance_m`` None), so a wall-mounted target can still be seen;
  boxes whose estimated distance exceeds ``radius_m`` (3 m) are left out. One physical object
  seen in several views is listed once: same ``obj_id``, or -- for detections matched to no
  annotated box -- same label within 20 degrees and 0.5 m; the highest-scoring sighting stays;
* **navigable viewpoints** are the observation's candidates, with relative heading, distance
  and FREE clearance where the cache has it (``None`` otherwise; ``free_note`` says why).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from cache.perception.types import FREE, VIEW_HEIGHT, VIEW_WIDTH, Detection, ViewpointPerception
from harness.env import Observation

#: NavGPT's direction names, clockwise from the agent's heading, 45 degrees apart.
DIRECTIONS: tuple[str, ...] = ("Front", "Front Right", "Right", "Rear Right", "Rear",
                               "Rear Left", "Left", "Front Left")
SECTOR_DEG = 45.0
VFOV_DEG = 60.0
#: Focal length in pixels of every cached view (VFOV 60 degrees over 480 rows).
FOCAL_PX = (VIEW_HEIGHT / 2) / math.tan(math.radians(VFOV_DEG / 2))
#: Views looking straight ahead (elevation index 1: elevation 0).
LEVEL_VIEWS: tuple[int, ...] = tuple(range(12, 24))
_SAME_HEADING_DEG = 20.0
_SAME_DISTANCE_M = 0.5


def wrap_deg(a: float) -> float:
    """An angle in degrees wrapped to [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def left_right(angle_deg: float) -> str:
    """NavGPT's way of writing a relative angle: ``left 30.00`` / ``right 12.50``."""
    return f"left {-angle_deg:.2f}" if angle_deg < 0 else f"right {angle_deg:.2f}"


def direction_index(rel_heading_deg: float) -> int:
    """Which of ``DIRECTIONS`` a relative heading falls in (sector [c - 22.5, c + 22.5))."""
    return int(((rel_heading_deg + SECTOR_DEG / 2) % 360.0) // SECTOR_DEG) % len(DIRECTIONS)


def direction_range(index: int) -> tuple[float, float]:
    """The relative headings (degrees) bounding direction ``index``, wrapped."""
    c = index * SECTOR_DEG
    return wrap_deg(c - SECTOR_DEG / 2), wrap_deg(c + SECTOR_DEG / 2)


def view_angles(view: int) -> tuple[float, float]:
    """Absolute heading and elevation of view ``view`` (0..35), degrees."""
    if not 0 <= view < 36:
        raise ValueError(f"view index {view} is outside 0..35")
    return (view % 12) * 30.0, (view // 12 - 1) * 30.0


def nearest_level_views(center_rel_deg: float, heading_deg: float) -> list[int]:
    """The elevation-0 view(s) whose heading is nearest a direction's centre.

    center_rel_deg: the direction's centre relative to the agent; heading_deg: the agent's
    absolute heading. Two views are returned when they are equally near (within 1e-6 deg).
    """
    target = heading_deg + center_rel_deg
    gaps = [(abs(wrap_deg(view_angles(v)[0] - target)), v) for v in LEVEL_VIEWS]
    best = min(g for g, _ in gaps)
    return [v for g, v in gaps if g - best <= 1e-6]


def floor_point(box: Sequence[float], view: int, camera_height: float
                ) -> tuple[float, float | None]:
    """Where the bottom-centre of a box meets the floor, seen from the camera.

    Returns (heading offset from the view's heading in degrees, positive to the right;
    horizontal distance in metres, or None when the bottom edge is not below the horizon).
    """
    x, y, w, h = (float(v) for v in box)
    _, elev = view_angles(view)
    pitch = math.radians(elev)
    a = (x + w / 2 - VIEW_WIDTH / 2) / FOCAL_PX  # rightward, per unit forward
    b = -(y + h - VIEW_HEIGHT / 2) / FOCAL_PX  # upward (image rows grow downward)
    # The ray forward + a*right + b*up, with forward/up pitched by the view's elevation.
    up = math.sin(pitch) + b * math.cos(pitch)
    ahead = math.cos(pitch) - b * math.sin(pitch)
    offset = math.degrees(math.atan2(a, ahead))
    if up >= -1e-9 or camera_height <= 0:
        return offset, None
    t = camera_height / -up
    return offset, t * math.hypot(ahead, a)


@dataclass(frozen=True)
class SeenObject:
    """One object near the agent.

    label: the detector's label. score: its confidence. heading_deg: relative heading of its
    floor point (-180..180, positive right). distance_m: horizontal distance of its floor
    point, None when unknown (box bottom not below the horizon). obj_id: the annotated object
    the box matches (REVERIE's grounding candidate), None if none. view: the view it was seen in.
    """

    label: str
    score: float
    heading_deg: float
    distance_m: float | None
    obj_id: str | None
    view: int


@dataclass(frozen=True)
class NavigableViewpoint:
    """A candidate as NavGPT lists it: relative heading/elevation (degrees), distance (m),
    FREE clearance towards it (m, None when unavailable)."""

    viewpoint: str
    heading_deg: float
    elevation_deg: float
    distance_m: float
    free_m: float | None


@dataclass(frozen=True)
class Direction:
    """One of the eight directions: its name, its relative heading range (degrees), the
    captions of its nearest elevation-0 views (None when captions are unavailable), its
    objects (nearest first) and its navigable viewpoints (by viewpoint id)."""

    name: str
    low_deg: float
    high_deg: float
    captions: tuple[str, ...] | None
    objects: tuple[SeenObject, ...]
    navigable: tuple[NavigableViewpoint, ...]


@dataclass(frozen=True)
class ViewpointSummary:
    """The eight directions of one viewpoint and why a kind is missing, if it is.

    caption_note / object_note / free_note: None when that kind was available, else the
    reason it is not (said in the prompt rather than invented). With FREE available, a
    neighbour the cache has no ray for has ``free_m`` None ("free space unknown").
    """

    viewpoint: str
    directions: tuple[Direction, ...]
    caption_note: str | None = None
    object_note: str | None = None
    free_note: str | None = None

    @property
    def objects(self) -> tuple[SeenObject, ...]:
        return tuple(o for d in self.directions for o in d.objects)

    @property
    def navigable(self) -> tuple[NavigableViewpoint, ...]:
        return tuple(n for d in self.directions for n in d.navigable)


def _best_per_box(detections: Sequence[Detection]) -> list[Detection]:
    """One detection per (view, box): its best-scoring label (ties: the first label)."""
    best: dict[tuple[int, tuple[float, ...]], Detection] = {}
    for d in detections:
        key = (d.view, tuple(round(v, 1) for v in d.box))
        if key not in best or d.score > best[key].score:
            best[key] = d
    return list(best.values())


def _same_object(a: SeenObject, b: SeenObject) -> bool:
    if a.obj_id is not None or b.obj_id is not None:
        return a.obj_id == b.obj_id
    if a.label != b.label or abs(wrap_deg(a.heading_deg - b.heading_deg)) >= _SAME_HEADING_DEG:
        return False
    if a.distance_m is None or b.distance_m is None:
        return a.distance_m is None and b.distance_m is None
    return abs(a.distance_m - b.distance_m) < _SAME_DISTANCE_M


def nearby_objects(detections: Sequence[Detection], heading_deg: float, camera_height: float,
                   *, radius_m: float = 3.0, min_score: float = 0.5) -> list[SeenObject]:
    """The objects within ``radius_m`` (and those of unknown distance), one entry per object,
    nearest first (unknown distances last), each from its highest-scoring sighting."""
    seen: list[SeenObject] = []
    for d in _best_per_box(detections):
        if d.score < min_score:
            continue
        offset, dist = floor_point(d.box, d.view, camera_height)
        if dist is not None and dist > radius_m:
            continue
        rel = wrap_deg(view_angles(d.view)[0] + offset - heading_deg)
        seen.append(SeenObject(d.label, d.score, rel, dist, d.obj_id, d.view))
    # Highest score first, so the sighting kept for an object is its best one.
    seen.sort(key=lambda o: (-o.score, o.view, o.label))
    kept: list[SeenObject] = []
    for o in seen:
        if not any(_same_object(o, k) for k in kept):
            kept.append(o)
    kept.sort(key=lambda o: (o.distance_m is None, o.distance_m or 0.0, o.label, o.view))
    return kept


def _unavailable(p: ViewpointPerception | None, kind: str, present: bool) -> str | None:
    if p is None:
        return "no perception is attached to this replay"
    if kind in p.unavailable:
        return p.unavailable[kind]
    return None if present else f"{kind} are not in the perception cache"


def summarise(obs: Observation, camera_height: float, *, radius_m: float = 3.0,
              min_score: float = 0.5) -> ViewpointSummary:
    """The eight-direction summary of an observation (see the module docstring)."""
    p = obs.perception
    heading = math.degrees(obs.heading)
    captions = p.captions if p is not None and p.captions is not None else None
    detections = p.detections if p is not None and p.detections is not None else None
    free = p.free if p is not None and p.free is not None and FREE not in p.unavailable \
        else None
    objects = (nearby_objects(detections, heading, camera_height, radius_m=radius_m,
                              min_score=min_score) if detections is not None else [])
    navigable = [NavigableViewpoint(
        c.viewpoint, math.degrees(c.heading), math.degrees(c.elevation), c.distance,
        free[c.viewpoint].clearance if free is not None and c.viewpoint in free else None)
        for c in obs.candidates]
    free_note = _unavailable(p, "free", free is not None)
    directions = []
    for i, name in enumerate(DIRECTIONS):
        low, high = direction_range(i)
        caps = None if captions is None else tuple(
            captions[v] for v in nearest_level_views(i * SECTOR_DEG, heading))
        directions.append(Direction(
            name, low, high, caps,
            tuple(o for o in objects if direction_index(o.heading_deg) == i),
            tuple(n for n in navigable if direction_index(n.heading_deg) == i)))
    return ViewpointSummary(
        obs.viewpoint, tuple(directions),
        caption_note=_unavailable(p, "captions", captions is not None),
        object_note=_unavailable(p, "detections", detections is not None),
        free_note=free_note)
