"""How an LLM/VLM agent grounds its FOUND: the instruction's object among the cached detections.

REVERIE gives an agent the annotated object boxes of each viewpoint as grounding candidates;
the perception cache's detections carry the id of the box each one matches (``obj_id``, None
for a false positive). An agent that says FOUND names the best-scoring detection of a label the
instruction names; its ``obj_id`` is REVERIE's ``predObjId``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from cache.perception.types import Detection, ViewpointPerception


def singular(word: str) -> str:
    """An English plural's singular, by the common suffix rules (``lamps`` -> ``lamp``,
    ``shelves`` stays): enough to match instruction words to detection labels."""
    if len(word) > 3 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 3 and word.endswith(("ses", "xes", "ches", "shes")):
        return word[:-2]
    if len(word) > 2 and word.endswith("s") and not word.endswith("ss"):
        return word[:-1]
    return word


def named_labels(instruction: str, labels: Iterable[str]) -> list[str]:
    """The detection labels an instruction names (whole words, plural allowed), sorted."""
    text = " ".join(re.findall(r"[a-z0-9]+", instruction.lower()))
    out = []
    for lab in sorted(labels):
        words = re.findall(r"[a-z0-9]+", lab.lower())
        if words and re.search(r"\b" + r"\s+".join(map(re.escape, words)) + r"(?:e?s)?\b",
                               text):
            out.append(lab)
    return out


def ground(perception: ViewpointPerception | None, instruction: str) -> Detection | None:
    """The highest-scoring detection (all 36 views) of a label the instruction names; ties go
    to the first in the cache's (view, label) order. None when there is none."""
    if perception is None or perception.detections is None:
        return None
    wanted = set(named_labels(instruction, perception.labels))
    best: Detection | None = None
    for d in perception.detections:
        if d.label in wanted and (best is None or d.score > best.score):
            best = d
    return best
