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


@functools.lru_cache(maxsize=1 << 16)
def _words(label: str) -> tuple[str, ...]:
    return tuple(_WORD.findall(label.lower()))


class _LabelIndex:
    """A vocabulary's labels by their words (labels without any left out), and the most
    words a label has."""

    __slots__ = ("labels", "by_words", "longest")

    def __init__(self, labels: frozenset[str]) -> None:
        self.labels = labels  # held, so its id is not reused while the index lives
        self.by_words: dict[tuple[str, ...], list[str]] = {}
        for lab in labels:
            words = _words(lab)
            if words:
                self.by_words.setdefault(words, []).append(lab)
        self.longest = max(map(len, self.by_words), default=0)


#: the last vocabularies indexed (a scan's viewpoints share theirs), by id
_INDEXES: dict[int, _LabelIndex] = {}
_INDEXES_KEPT = 64


def _index(labels: frozenset[str]) -> _LabelIndex:
    hit = _INDEXES.get(id(labels))
    if hit is not None and hit.labels is labels:
        return hit
    index = _LabelIndex(labels)
    if len(_INDEXES) >= _INDEXES_KEPT:
        del _INDEXES[next(iter(_INDEXES))]
    _INDEXES[id(labels)] = index
    return index


def _named_by_index(words: list[str], index: _LabelIndex) -> list[str]:
    """``named_labels`` of a vocabulary: a label is named exactly when its words are a run
    of the instruction's words, the last one perhaps followed by "s" or "es" there, so the
    runs of the instruction (at most ``longest`` words) are looked up, not the labels."""
    out: set[str] = set()
    for i in range(len(words)):
        for j in range(i, min(len(words), i + index.longest)):
            head, last = tuple(words[i:j]), words[j]
            for end in _ENDINGS:
                if last.endswith(end) and len(last) > len(end):
                    out.update(index.by_words.get((*head, last[:len(last) - len(end)]), ()))
    return sorted(out)


def named_labels(instruction: str, labels: Iterable[str]) -> list[str]:
    """The detection labels an instruction names, sorted: the label's words, in order, as
    whole words of the instruction, the last one also with an "s" or "es" (``lamps`` names
    ``lamp``; ``bedroom`` does not name ``bed``).

    Both are cut into their runs of ``[a-z0-9]`` (lower-cased), so the instruction padded
    with spaces holds " <label words><ending> " exactly when it names the label. (A regular
    expression per label did the same and was recompiled on most calls: real REVERIE has more
    labels than the ``re`` module keeps compiled, and that was most of a NavGPT replay.)"""
    if isinstance(labels, frozenset):  # an observation's vocabulary: indexed once
        return _named_by_index(_WORD.findall(instruction.lower()), _index(labels))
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
