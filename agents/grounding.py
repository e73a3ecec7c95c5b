"""How an LLM/VLM agent grounds its FOUND: the instruction's object among the cached detections.

REVERIE gives an agent the annotated object boxes of each viewpoint as grounding candidates
(the observation's ``proposals``, without names); a detection says only label, score, box and
view. An agent that says FOUND names the best-scoring detection of a label the instruction
names; the proposal its box matches (``cache.perception.proposals.match``, the one matcher of
every backend) gives REVERIE's ``predObjId`` (``grounded_id``).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Iterable

from cache.perception.types import Detection, ViewpointPerception

_WORD = re.compile(r"[a-z0-9]+")
#: What may follow a label's last word where an instruction names it (a plural).
_ENDINGS = ("", "s", "es")


@functools.lru_cache(maxsize=1 << 16)
def _phrase(label: str) -> str:
    """A label's words, each after a space ("" for a label without any)."""
    return "".join(" " + w for w in _WORD.findall(label.lower()))


def named_labels(instruction: str, labels: Iterable[str]) -> list[str]:
    """The detection labels an instruction names, sorted: the label's words, in order, as
    whole words of the instruction, the last one also with an "s" or "es" (``lamps`` names
    ``lamp``; ``bedroom`` does not name ``bed``).

    Both are cut into their runs of ``[a-z0-9]`` (lower-cased), so the instruction padded
    with spaces holds " <label words><ending> " exactly when it names the label. (A regular
    expression per label did the same and was recompiled on most calls: real REVERIE has more
    labels than the ``re`` module keeps compiled, and that was most of a NavGPT replay.)"""
    text = " " + " ".join(_WORD.findall(instruction.lower())) + " "
    out = []
    for lab in labels:
        head = _phrase(lab)  # " <words>", or "" for a label without any
        # most labels are not in the instruction at all: one search tells
        if head and head in text and any(f"{head}{end} " in text for end in _ENDINGS):
            out.append(lab)
    return sorted(out)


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


def object_id(perception: ViewpointPerception | None, detection: Detection | None
              ) -> str | None:
    """The id of the proposal ``detection``'s box matches, None without one (or a match)."""
    if perception is None or detection is None:
        return None
    return perception.object_of(detection)


def grounded_id(perception: ViewpointPerception | None, instruction: str) -> str | None:
    """The object FOUND names: the proposal matched by ``ground``'s detection, or None."""
    return object_id(perception, ground(perception, instruction))
