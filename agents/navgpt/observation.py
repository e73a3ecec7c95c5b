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
* **scene descriptions** (``scene``): ``nearest-caption``, the caption of the elevation-0
  view nearest the direction's centre; ``summaries`` (NavGPT's own), the one-sentence LLM
  summary of that view's heading column (its captions looking up, down and level: the
  perception cache's ``summaries`` kind, ``cache.perception.summaries``). Both views' texts,
  joined, when two are equally near;
* **objects** come from the detections of all 36 views. Each object keeps its best-scoring
  label (a detector scores one object under several labels: the detections whose boxes match
  the same proposal, or share one box when they match none), and only boxes scoring at least
  ``min_score`` count. The distance is read off the box's bottom edge, assuming the object
  stands on the floor: the ray through the bottom-centre pixel meets the floor plane
  ``camera height`` below the camera. A box whose bottom edge is not below the horizon (a
  picture on a wall, a ceiling lamp) has no such intersection: it is **kept and marked
  "distance unknown"** (``distance_m`` None), so a wall-mounted target can still be seen;
  boxes whose estimated distance exceeds ``radius_m`` (3 m) are left out. One physical object
  seen in several views is listed once: same matched proposal, or -- for detections matched to
  no proposal -- same label within 20 degrees and 0.5 m; the highest-scoring sighting stays;
* **navigable viewpoints** are the observation's candidates, with relative heading and
  distance, and (``use_free``: ROAM's explorer, not NavGPT's own observation) FREE clearance
  where the cache has it (``None`` otherwise; ``free_note`` says why).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from agents.surroundings import (
    DIRECTIONS,
    SECTOR_DEG,
    SeenObject,
    direction_index,
    direction_range,
    nearby_objects,
    nearest_level_views,
)
from cache.perception.types import CAPTIONS, FREE, N_HEADINGS, SUMMARIES, ViewpointPerception
from harness.runtime.agent_config import ConfigError
from harness.runtime.env import Observation

#: Where a direction's scene description comes from (NavGPT's ``observation`` option).
SCENES: tuple[str, ...] = ("nearest-caption", "summaries")


def scene_of(option: str, perception: ViewpointPerception | None) -> str:
    """The scene rule an ``observation`` option gives for this perception: ``auto`` (which a
    replay settles before the run, ``settle_observation``) is ``summaries`` where the
    perception carries them, else ``nearest-caption``; the others are themselves."""
    if option != "auto":
        return option
    return "summaries" if perception is not None and perception.summaries is not None \
        else "nearest-caption"


def scene_texts(perception: ViewpointPerception | None, scene: str
                ) -> tuple[str, int, tuple[str, ...] | None]:
    """(the kind, the offset, the texts) a direction's description reads under ``scene``: a
    level view v's is ``texts[v - offset]``, its caption, or (``summaries``) the summary of
    its heading column (view 12 + h: column h); the texts are None when not cached."""
    if scene == "summaries":
        return SUMMARIES, N_HEADINGS, perception.summaries if perception is not None else None
    return CAPTIONS, 0, perception.captions if perception is not None else None


def settle_observation(config: Any, cached: frozenset[str], agent: str) -> Any:
    """``config`` with its ``observation=auto`` settled by the kinds a run's perception caches
    for every scan it replays: ``summaries`` (NavGPT's) where they are, else
    ``nearest-caption``. ``observation=summaries`` without them is refused before the run."""
    if config.observation == "summaries" and SUMMARIES not in cached:
        raise ConfigError(f"{agent}: observation=summaries needs the summaries kind cached for "
                          "every scan the run replays: harness precompute --kinds summaries "
                          "(same --backend, world and --cache-dir), or observation="
                          "nearest-caption")
    if config.observation != "auto":
        return config
    return dataclasses.replace(config, observation="summaries" if SUMMARIES in cached
                               else "nearest-caption")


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
    """One of the eight directions: its name, its relative heading range (degrees), its scene
    descriptions (``captions``: the captions of its nearest elevation-0 views, or the
    summaries of their heading columns; None when unavailable), its objects (nearest first)
    and its navigable viewpoints (by viewpoint id)."""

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
    scene: where the scene descriptions come from (``SCENES``).
    """

    viewpoint: str
    directions: tuple[Direction, ...]
    caption_note: str | None = None
    object_note: str | None = None
    free_note: str | None = None
    #: whether the observation speaks of FREE at all (NavGPT's own does not; ROAM's explorer,
    #: NavGPT plus FREE, does)
    free_shown: bool = True
    scene: str = "nearest-caption"

    @property
    def objects(self) -> tuple[SeenObject, ...]:
        return tuple(o for d in self.directions for o in d.objects)

    @property
    def navigable(self) -> tuple[NavigableViewpoint, ...]:
        return tuple(n for d in self.directions for n in d.navigable)


def _unavailable(p: ViewpointPerception | None, kind: str, present: bool) -> str | None:
    if p is None:
        return "no perception is attached to this replay"
    if kind in p.unavailable:
        return p.unavailable[kind]
    return None if present else f"{kind} are not in the perception cache"


def summarise(obs: Observation, camera_height: float, *, use_free: bool,
              radius_m: float = 3.0, min_score: float = 0.5,
              scene: str = "nearest-caption") -> ViewpointSummary:
    """The eight-direction summary of an observation (see the module docstring). ``use_free``
    has no default, so that no caller gets FREE by omission: False is NavGPT's own
    observation (nothing of FREE), True ROAM's explorer's; ``scene`` is where the
    directions' scene descriptions come from (``SCENES``)."""
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    p = obs.perception
    heading = math.degrees(obs.heading)
    # The texts by level view: a caption per view, or heading column h's summary for its
    # level view 12 + h.
    scene_kind, offset, texts = scene_texts(p, scene)
    detections = p.detections if p is not None and p.detections is not None else None
    free = p.free if use_free and p is not None and p.free is not None \
        and FREE not in p.unavailable else None
    objects = (nearby_objects(detections, heading, camera_height, radius_m=radius_m,
                              min_score=min_score, proposals=p.proposals if p is not None
                              else None) if detections is not None else [])
    navigable = [NavigableViewpoint(
        c.viewpoint, math.degrees(c.heading), math.degrees(c.elevation), c.distance,
        free[c.viewpoint].clearance if free is not None and c.viewpoint in free else None)
        for c in obs.candidates]
    free_note = _unavailable(p, "free", free is not None) if use_free else None
    directions = []
    for i, name in enumerate(DIRECTIONS):
        low, high = direction_range(i)
        caps = None if texts is None else tuple(
            texts[v - offset] for v in nearest_level_views(i * SECTOR_DEG, heading))
        directions.append(Direction(
            name, low, high, caps,
            tuple(o for o in objects if direction_index(o.heading_deg) == i),
            tuple(n for n in navigable if direction_index(n.heading_deg) == i)))
    return ViewpointSummary(
        obs.viewpoint, tuple(directions),
        caption_note=_unavailable(p, scene_kind, texts is not None),
        object_note=_unavailable(p, "detections", detections is not None),
        free_note=free_note, free_shown=use_free, scene=scene)
