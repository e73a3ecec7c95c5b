"""The Room-Object Extractor: the target room type and the target object of an instruction.

One LLM call per episode (at ``reset``, so it is recorded in step 0), through the context's
model handle and cache like every call (paper, appendix "ROAM Framework": Gemini 1.5 Flash in
the paper; any model id here). The answer is one JSON object ``{"room": ..., "object": ...}``
(``parse_extraction``; a Python-dict literal or ``room: ... / object: ...`` lines are read too).

Failure path, recorded in the step log: an unreadable answer is a ``parse_error`` event, then
(``retry``) the same chat with the answer and the parser's error appended, at most
``extractor_retries`` times; after that the **fallback** is explicit and recorded (an ``ok``
event naming it): ``heuristic_extraction`` -- the first room name of ``ROOM_NAMES`` the
instruction contains, and no object (the explorer then maps the instruction itself onto the
detection vocabulary, see ``agent``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from agents.roam.prompts import EXTRACTOR, EXTRACTOR_RETRY, build_extractor_prompt
from cache.llm import Message
from cache.llm.prompts import ParseError, load_dict
from harness.runtime.agent_api import ModelHandle, StepLog

#: Room names the heuristic fallback looks for, longest first (MP3D region types as
#: instructions write them).
ROOM_NAMES: tuple[str, ...] = tuple(sorted((
    "bathroom", "bedroom", "closet", "dining room", "entryway", "foyer", "lobby",
    "family room", "garage", "hallway", "hall", "library", "laundry room", "mudroom",
    "kitchen", "living room", "meeting room", "conference room", "lounge", "office", "study",
    "porch", "terrace", "deck", "balcony", "rec room", "game room", "stairs", "staircase",
    "toilet", "restroom", "utility room", "tool room", "tv room", "gym", "workout room",
    "bar", "classroom", "sauna", "spa", "nursery", "pantry", "basement", "attic",
), key=lambda r: (-len(r), r)))

_UNKNOWN = frozenset({"", "unknown", "none", "null", "n/a", "-"})


class ExtractionError(ParseError):
    """An extractor answer without a readable target object; ``reason`` is shown to the
    model when it is asked again."""

    def __init__(self, text: str, reason: str) -> None:
        self.reason = reason
        super().__init__("room-object extractor", text, reason)


@dataclass(frozen=True)
class Extraction:
    """What the extractor read from an instruction.

    room: the target room type (None: unknown). object: the target object phrase (None: the
    fallback found none). source: ``llm`` (a parsed answer) or ``fallback`` (the heuristic,
    after every re-ask failed).
    """

    room: str | None
    object: str | None
    source: Literal["llm", "fallback"] = "llm"

    def describe(self) -> str:
        return (f"room={self.room or 'unknown'!s}, object={self.object or 'unknown'!s} "
                f"({self.source})")


def _clean(value: object) -> str | None:
    if not isinstance(value, str):
        return None
    text = " ".join(value.strip().strip("'\"`.").split())
    return None if text.lower() in _UNKNOWN else text


def _dicts(text: str) -> list[dict[object, object]]:
    out = []
    for block in re.findall(r"\{[^{}]*\}", text):
        obj = load_dict(block)
        if obj is not None:
            out.append(obj)
    return out


_LINE = r"""^\s*["']?{key}["']?\s*[:=]\s*(?P<v>[^\n,}}]+)"""


def parse_extraction(text: str) -> Extraction:
    """``Extraction(room, object)`` from an answer; ``ExtractionError`` without an object."""
    for obj in _dicts(text):
        keys = {str(k).lower(): v for k, v in obj.items()}
        target = _clean(keys.get("object", keys.get("target_object", keys.get("target"))))
        if target:
            return Extraction(_clean(keys.get("room", keys.get("room_type"))), target)
    found: dict[str, str | None] = {}
    for key in ("room", "object"):
        m = re.search(_LINE.format(key=key), text, flags=re.IGNORECASE | re.MULTILINE)
        found[key] = _clean(m.group("v")) if m else None
    if found["object"]:
        return Extraction(found["room"], found["object"])
    if "{" in text:
        raise ExtractionError(text, 'the JSON object has no non-empty "object"')
    raise ExtractionError(text, 'no JSON object with "room" and "object"')


def heuristic_extraction(instruction: str) -> Extraction:
    """The recorded fallback: the first room name the instruction contains (else unknown),
    no object."""
    text = " ".join(re.findall(r"[a-z]+", instruction.lower()))
    hits = [(m.start(), room) for room in ROOM_NAMES
            for m in [re.search(r"\b" + re.escape(room) + r"s?\b", text)] if m]
    room = min(hits)[1] if hits else None
    return Extraction(room, None, "fallback")


def extract(llm: ModelHandle, log: StepLog, instruction: str, *, retries: int,
            max_tokens: int, temperature: float, seed: int) -> Extraction:
    """Ask the extractor (re-asking on unreadable answers), else the recorded fallback."""
    messages = [Message.user(build_extractor_prompt(instruction))]
    options = {"prompt_version": EXTRACTOR.version, "max_tokens": max_tokens,
               "temperature": temperature, "seed": seed}
    for attempt in range(retries + 1):
        answer = llm.chat(messages, **options).text
        try:
            got = parse_extraction(answer)
        except ExtractionError as e:
            last = attempt == retries
            log.event("parse_error", f"room-object extractor: {e.reason}"
                                     + ("; no re-ask left" if last else ""))
            if last:
                break
            log.event("retry", f"room-object extractor: asking again ({attempt + 1}/"
                               f"{retries}) with the error")
            messages += [Message.assistant(answer),
                         Message.user(EXTRACTOR_RETRY.format(reason=e.reason))]
            continue
        log.event("ok", f"room-object extractor: {got.describe()}")
        return got
    got = heuristic_extraction(instruction)
    log.event("ok", f"room-object extractor fallback after {retries + 1} unreadable answers: "
                    f"{got.describe()}; the target object is read off the instruction against "
                    "the detection vocabulary")
    return got


#: Words that make the object after them a landmark ("the lamp next to the bed").
_SPATIAL = ("next to", "beside", "besides", "near", "nearest", "by", "under", "underneath",
            "beneath", "below", "above", "over", "on top of", "between", "in front of",
            "behind", "across from", "opposite", "against", "facing", "close to",
            "closest to", "of", "on", "in", "inside", "at")


def fallback_label(instruction: str, labels: frozenset[str] | set[str]) -> str | None:
    """The fallback's target among the detection labels an instruction names: the first one
    in the instruction not right after a spatial word (a landmark) and not a room name; else
    the first one named; None when it names none."""
    text = " ".join(re.findall(r"[a-z0-9]+", instruction.lower()))
    hits: list[tuple[int, bool, str]] = []
    rooms = set(ROOM_NAMES)
    for lab in sorted(labels):
        words = re.findall(r"[a-z0-9]+", lab.lower())
        if not words or " ".join(words) in rooms:
            continue
        m = re.search(r"\b" + r"\s+".join(map(re.escape, words)) + r"(?:e?s)?\b", text)
        if m is None:
            continue
        before = " ".join(text[:m.start()].split()[-4:])
        before = re.sub(r"\b(?:the|a|an|this|that)\b", " ", before).strip()
        landmark = any(before.endswith(cue) for cue in _SPATIAL)
        hits.append((m.start(), landmark, lab))
    if not hits:
        return None
    targets = [h for h in hits if not h[1]]
    return min(targets or hits)[2]
