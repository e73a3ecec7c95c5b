"""The explorer's reading of one observation: captions per direction, nearby objects, the
candidates with FREE clearance, and the detector's confidence D(v_t, o') for the target.

The geometry is NavGPT's (``agents.navgpt.observation``: eight 45-degree directions around the
agent's heading, each described by NavGPT's summary of its nearest heading column, or by the
caption of its nearest level view (``observation``); objects within 3 m estimated from the
box's bottom edge, one entry per physical object), reused rather than copied. What is ROAM's own:

* **FREE** (paper, Sec. 4.3): the clearance ``obs.perception.free[neighbour].clearance`` per
  candidate, shown only in the full mode (``use_free`` and FREE in the cache). On a world
  without FREE (real REVERIE data: no depth) the cache records it as unavailable and the
  explorer runs as the no-FREE ablation, with the reason in the observation.
* **the target's label**: the extracted object mapped onto the detection vocabulary
  (``target_label``); an object outside it is a miss the explorer handles itself (no D, so no
  FOUND by the detector), never a lookup that would stop the run.
* **D(v_t, o')** (paper, Sec. 4.2): ``perception.score(label)``, the best confidence over the
  36 views, and the detection that gives it (the proposal its box matches grounds FOUND).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

from agents.navgpt.observation import scene_texts
from agents.roam.prompts import ListedObject, ListedViewpoint, ObservationText
from agents.surroundings import (
    DIRECTIONS,
    SECTOR_DEG,
    direction_index,
    nearby_objects,
    nearest_level_views,
)
from cache.perception.types import DETECTIONS, FREE, Detection, ViewpointPerception
from cache.perception.vocab import canonical_label, singular
from harness.runtime.env import Observation

_DETERMINERS = frozenset("the a an this that these those some any its his her their your my "
                         "one".split())


def _norm(phrase: str) -> list[str]:
    words = re.findall(r"[a-z0-9]+", canonical_label(phrase))
    while words and words[0] in _DETERMINERS:
        words = words[1:]
    return [singular(w) for w in words]


def target_label(target: str, labels: Iterable[str]) -> str | None:
    """The detection label an extracted object names, or None.

    In order: the same words (determiners dropped, plurals singular: "the Mirrors" ->
    "mirror"); else the longest label whose words end the phrase (its head noun: "small
    wooden chair" -> "chair"); else the longest label whose words occur in it as a run.
    """
    want = _norm(target)
    if not want:
        return None
    normed = {lab: _norm(lab) for lab in sorted(labels)}
    for lab, words in normed.items():
        if words == want:
            return lab
    ending = [lab for lab, w in normed.items() if w and want[-len(w):] == w]
    if ending:
        return max(ending, key=lambda lab: (len(normed[lab]), lab))
    inside = [lab for lab, w in normed.items()
              if w and any(want[i:i + len(w)] == w for i in range(len(want)))]
    return max(inside, key=lambda lab: (len(normed[lab]), lab)) if inside else None


def best_detection(perception: ViewpointPerception, label: str) -> Detection | None:
    """The highest-scoring detection of ``label`` over the 36 views (ties: the first in the
    cache's (view, label) order), None when there is none. Its score is D(v_t, o')."""
    best: Detection | None = None
    for d in perception.detections_of(label):
        if best is None or d.score > best.score:
            best = d
    return best


def free_status(perception: ViewpointPerception | None) -> str | None:
    """None when this viewpoint has FREE clearances, else why not."""
    if perception is None:
        return "no perception is attached to this replay"
    if FREE in perception.unavailable:
        return perception.unavailable[FREE]
    if perception.free is None:
        return "FREE clearance is not in the perception cache"
    return None


def detections_status(perception: ViewpointPerception | None) -> str | None:
    """None when this viewpoint has detections, else why not."""
    if perception is None:
        return "no perception is attached to this replay"
    if DETECTIONS in perception.unavailable:
        return perception.unavailable[DETECTIONS]
    if perception.detections is None:
        return "detections are not in the perception cache"
    return None


def describe(obs: Observation, camera_height: float, *, free_shown: bool, tau: float,
             target: str | None, score: float | None, target_note: str | None,
             free_note: str | None, radius_m: float, min_score: float,
             confidence_shown: bool = True, scene: str = "nearest-caption") -> ObservationText:
    """The observation as the explorer shows it (``prompts.format_observation``); ``scene``:
    a direction's description is the caption of its nearest level views, or (``summaries``,
    NavGPT's) the summary of their heading columns."""
    p = obs.perception
    heading = math.degrees(obs.heading)
    captions = None
    caption_note = None
    kind, offset, texts = scene_texts(p, scene)
    if p is not None and texts is not None:
        captions = tuple((name, tuple(texts[v - offset] for v in nearest_level_views(
            i * SECTOR_DEG, heading))) for i, name in enumerate(DIRECTIONS))
    else:
        caption_note = ("no perception is attached to this replay" if p is None else
                        p.unavailable.get(kind, f"{kind} are not in the perception cache"))
    objects = None
    object_note = detections_status(p)
    if p is not None and object_note is None:
        assert p.detections is not None
        seen = nearby_objects(p.detections, heading, camera_height, radius_m=radius_m,
                              min_score=min_score, proposals=p.proposals)
        objects = tuple(ListedObject(o.label, DIRECTIONS[direction_index(o.heading_deg)],
                                     o.distance_m) for o in seen)
    free = p.free if p is not None and free_shown and free_status(p) is None else None
    navigable = tuple(ListedViewpoint(
        c.viewpoint, math.degrees(c.heading), math.degrees(c.elevation), c.distance,
        free[c.viewpoint].clearance if free is not None and c.viewpoint in free else None)
        for c in obs.candidates)
    return ObservationText(
        viewpoint=obs.viewpoint, captions=captions, objects=objects, navigable=navigable,
        free_shown=free_shown, tau=tau, target=target, score=score,
        caption_note=caption_note, object_note=object_note, free_note=free_note,
        target_note=target_note, confidence_shown=confidence_shown)
