"""What an agent sees around it, per direction: the geometry NavGPT-style prompts share.

Eight 45-degree directions around the agent's heading (NavGPT's Front, Front Right, ... Front
Left), the level views nearest a direction, and the objects near the agent read off the cached
detections, with their distance from the box's bottom edge (the object standing on the floor,
``camera height`` below the camera). NavGPT's observation summary and ROAM's in-room explorer
both build on it, so one edit here changes both prompts on purpose, never one by accident.
Conventions: see ``agents.navgpt.observation``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

from cache.perception.proposals import Proposal, ProposalIndex
from cache.perception.types import VIEW_HEIGHT, VIEW_WIDTH, Deferred, Detection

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
    point, None when unknown (box bottom not below the horizon). obj_id: the proposal (REVERIE's
    grounding candidate) the box matches, None if none. view: the view it was seen in.
    """

    label: str
    score: float
    heading_deg: float
    distance_m: float | None
    obj_id: str | None
    view: int


def _best_per_box(detections: Sequence[Detection], proposals: Sequence[Proposal] | None
                  ) -> list[tuple[Detection, str | None]]:
    """One detection per object in a view, with the id of the proposal it matches: a box
    matched to a proposal keeps the best-scoring label among the detections matched to that
    proposal (a detector scores one object under several labels, each with its own box), an
    unmatched box the best among the detections of that very box (ties: the first label)."""
    best: dict[tuple[object, ...], tuple[Detection, str | None]] = {}
    dets = list(detections)
    for d, oid in zip(dets, ProposalIndex(proposals).detection_ids(dets), strict=True):
        if oid is not None:
            key: tuple[object, ...] = (d.view, oid)
        else:
            x, y, w, h = d.box
            key = (d.view, round(x, 1), round(y, 1), round(w, 1), round(h, 1))
        if key not in best or d.score > best[key][0].score:
            best[key] = (d, oid)
    return list(best.values())


#: (detection, its proposal's id, absolute heading of its floor point, its distance) of the
#: boxes near enough
_Sighting = tuple[Detection, str | None, float, float | None]
_MEMO_SIZE = 4096
_memo: OrderedDict[tuple[int, int, float, float, float],
                   tuple[Sequence[Detection], object, list[_Sighting]]]
_memo = OrderedDict()


def _sightings(detections: Sequence[Detection], proposals: Sequence[Proposal] | None,
               camera_height: float, radius_m: float, min_score: float) -> list[_Sighting]:
    """The best detection of each object, at least ``min_score`` and within ``radius_m`` (or
    of unknown distance), with where its floor point lies: none of it depends on the agent's
    heading, so an immutable sequence (a cached observation's detections, seen again at every
    visit of its viewpoint) is worked out once; the memo keeps the sequences themselves, so
    their ids cannot be reused while the entry lives."""
    memo = isinstance(detections, (tuple, Deferred)) and (
        proposals is None or isinstance(proposals, tuple))
    key = (id(detections), id(proposals), camera_height, radius_m, min_score)
    if memo:
        hit = _memo.get(key)
        if hit is not None and hit[0] is detections and hit[1] is proposals:
            _memo.move_to_end(key)
            return hit[2]
    out: list[_Sighting] = []
    for d, oid in _best_per_box(detections, proposals):
        if d.score < min_score:
            continue
        offset, dist = floor_point(d.box, d.view, camera_height)
        if dist is not None and dist > radius_m:
            continue
        out.append((d, oid, view_angles(d.view)[0] + offset, dist))
    if memo:
        _memo[key] = (detections, proposals, out)
        if len(_memo) > _MEMO_SIZE:
            _memo.popitem(last=False)
    return out


def _same_object(a: SeenObject, b: SeenObject) -> bool:
    if a.obj_id is not None or b.obj_id is not None:
        return a.obj_id == b.obj_id
    if a.label != b.label or abs(wrap_deg(a.heading_deg - b.heading_deg)) >= _SAME_HEADING_DEG:
        return False
    if a.distance_m is None or b.distance_m is None:
        return a.distance_m is None and b.distance_m is None
    return abs(a.distance_m - b.distance_m) < _SAME_DISTANCE_M


def nearby_objects(detections: Sequence[Detection], heading_deg: float, camera_height: float,
                   *, radius_m: float = 3.0, min_score: float = 0.5,
                   proposals: Sequence[Proposal] | None = None) -> list[SeenObject]:
    """The objects within ``radius_m`` (and those of unknown distance), one entry per object,
    nearest first (unknown distances last), each from its highest-scoring sighting; a
    detection's object is the proposal its box matches (``proposals``: the observation's)."""
    seen = [SeenObject(d.label, d.score, wrap_deg(at - heading_deg), dist, oid, d.view)
            for d, oid, at, dist in _sightings(detections, proposals, camera_height, radius_m,
                                               min_score)]
    # Highest score first, so the sighting kept for an object is its best one.
    seen.sort(key=lambda o: (-o.score, o.view, o.label))
    kept: list[SeenObject] = []
    for o in seen:
        if not any(_same_object(o, k) for k in kept):
            kept.append(o)
    kept.sort(key=lambda o: (o.distance_m is None, o.distance_m or 0.0, o.label, o.view))
    return kept
