"""How the mock LLM answers ROAM's two prompts, reading only the prompt text.

* **Room-Object Extractor** (``EXTRACTOR_MARKER``): the instruction is the last
  ``Instruction:`` line. The room is the first room name it contains (``ROOM_NAMES``); the
  object is the first ``the <noun phrase>`` that is neither a room, nor a place word (level,
  floor, house, ...), nor right after a spatial cue (``mock_llm.has_spatial_cue``: "beside the
  stove" is a landmark); the phrase ends at a preposition or conjunction. Answer: one JSON
  object. With the profile's ``error_rate`` (``MockDraw.failure``) the answer is unreadable
  instead (half of those a JSON object without the object), so the re-ask and fallback paths
  run; a re-ask changes the prompt, hence the draw.
* **In-Room Explorer** (``ROAM_MARKER``), under the model id's profile:

  1. with ``error_rate`` a malformed answer or a move to an invented viewpoint id (in
     constrained mode a random allowed answer instead);
  2. ``Final Answer: Not found!`` when no candidate of the latest observation is unvisited,
     or once ``min_moves`` explorer moves are made and either the share of unvisited
     candidates is below ``1 - thoroughness`` or a ``stop_bias`` draw says stop;
  3. else a move to an unvisited candidate: with chance ``commonsense`` the one whose
     direction (its caption and the objects seen that way) names most words of the
     instruction and target, ties to more free space; otherwise the one with the most free
     space when the prompt shows FREE (the paper's "A: 1m, B: 5m" example), else the first.

  Visited viewpoints are the ``Current Viewpoint "<id>"`` mentions, the ``Action Input``
  ids after ``Begin!`` and those the instruction block lists as visited before the hand-off; the latest observation is the last ``Current Viewpoint`` block. The
  mock never answers Found: in ROAM the detector decides FOUND.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from agents.roam.extractor import ROOM_NAMES
from agents.roam.prompts import (
    CONSTRAINED_MARKER,
    DIRECTION_NAMES,
    EXTRACTOR_MARKER,
    NOT_FOUND_ANSWER,
    ROAM_MARKER,
    VISITED_BEFORE,
    move_answer,
)
from cache.llm.mock_kit import (
    MockDraw,
    MockProfile,
    invented_id,
    listed_choices,
    prompt_reader,
    relevance,
)

# ------------------------------------------------------------------------------ extractor

_PLACE_WORDS = frozenset("level floor house home building story storey side end corner way "
                         "top bottom back front left right middle first second third room "
                         "area".split())
_PHRASE_END = frozenset("of in on at by near next beside to from with and then or that which "
                        "where under above behind between into onto inside for".split())


def read_target(instruction: str) -> tuple[str | None, str | None]:
    """(room, object) as the mock reads an instruction (see the module docstring)."""
    from cache.llm.mock import has_spatial_cue

    text = " ".join(re.findall(r"[a-z']+", instruction.lower()))
    rooms = [(m.start(), r) for r in ROOM_NAMES
             for m in [re.search(r"\b" + re.escape(r) + r"s?\b", text)] if m]
    room = min(rooms)[1] if rooms else None
    words = text.split()
    for i, w in enumerate(words):
        if w not in ("the", "a", "an"):
            continue
        phrase: list[str] = []
        for nxt in words[i + 1:]:
            if nxt in _PHRASE_END or nxt in ("the", "a", "an"):
                break
            phrase.append(nxt)
        if not phrase:
            continue
        name = " ".join(phrase)
        if any(name == r or name.endswith(" " + r) or name == r + "s" for r in ROOM_NAMES):
            continue
        if phrase[-1] in _PLACE_WORDS:
            continue
        if has_spatial_cue(" ".join(words[max(0, i - 4):i + 1])):
            continue
        return room, name
    return room, None


@prompt_reader("roam-extractor", EXTRACTOR_MARKER)
def answer_extractor(prompt: str, profile: MockProfile, draw: MockDraw) -> str:
    lines = re.findall(r"^Instruction:\s*(.*)$", prompt, flags=re.MULTILINE)
    room, target = read_target(lines[-1] if lines else "")
    failure = draw.failure(profile)
    if failure == "malformed":
        return "The robot should go to the room the instruction names."
    if failure == "invented" or target is None:
        return json.dumps({"room": room or "unknown"})
    return json.dumps({"room": room or "unknown", "object": target})


# ------------------------------------------------------------------------------ explorer


@dataclass(frozen=True)
class _Candidate:
    viewpoint: str
    heading: float
    free: float | None
    description: str


_VIEWPOINT = re.compile(r'Current Viewpoint "([^"]+)"')
_NAV = re.compile(r'^"(?P<id>[^"]+)": heading (?P<h>-?[0-9.]+), elevation [-0-9.]+, distance '
                  r"[0-9.]+ m(?:, free space (?P<f>[0-9.]+) m)?", re.MULTILINE)
_DIR_ALT = "|".join(re.escape(d) for d in sorted(DIRECTION_NAMES, key=len, reverse=True))
_CAPTION = re.compile(rf"(?P<d>{_DIR_ALT}): (?P<q>['\"])(?P<c>.*?)(?P=q)(?=; |$| / )")
_OBJECT = re.compile(rf"(?P<l>[^,()]+?) \((?P<d>{_DIR_ALT.lower()}), ")


def _direction(heading_deg: float) -> str:
    i = int(((heading_deg + 22.5) % 360.0) // 45.0) % len(DIRECTION_NAMES)
    return DIRECTION_NAMES[i]


def _latest(episode: str) -> tuple[str | None, list[_Candidate]]:
    start = episode.rfind('Current Viewpoint "')
    if start == -1:
        return None, []
    block = episode[start:]
    for mark in ("\nThought:", "\n\n" + CONSTRAINED_MARKER):
        cut = block.find(mark)
        if cut != -1:
            block = block[:cut]
    first, _, rest = block.partition("\n")
    vp = _VIEWPOINT.match(first)
    captions: dict[str, list[str]] = {}
    for m in _CAPTION.finditer(first):
        captions.setdefault(m.group("d"), []).append(m.group("c"))
    objects: dict[str, list[str]] = {}
    obj_line = re.search(r"^Objects: (.*)$", rest, flags=re.MULTILINE)
    if obj_line:
        for m in _OBJECT.finditer(obj_line.group(1)):
            objects.setdefault(m.group("d"), []).append(m.group("l").strip())
    cands = []
    for m in _NAV.finditer(rest):
        d = _direction(float(m.group("h")))
        desc = " ".join(captions.get(d, []) + objects.get(d.lower(), []))
        cands.append(_Candidate(m.group("id"), float(m.group("h")),
                                float(m.group("f")) if m.group("f") else None, desc))
    return (vp.group(1) if vp else None), cands


def _say(thought: str, answer: str, constrained: bool, episode: str) -> str:
    if constrained:
        return answer
    if episode.rstrip().endswith(","):  # continuing "... according to the instruction, "
        thought = thought[0].lower() + thought[1:]
    return f" {thought}\n{answer}"


@prompt_reader("roam", ROAM_MARKER)
def answer_explorer(prompt: str, profile: MockProfile, draw: MockDraw) -> str:
    episode = prompt.rsplit("Begin!", 1)[-1]
    constrained = CONSTRAINED_MARKER in episode
    past = episode.split(CONSTRAINED_MARKER)[0]  # the allowed answers name every candidate
    instr = re.search(r"^Instruction:\s*(.*)$", past, flags=re.MULTILINE)
    target = re.search(r"^Target object:\s*(.*)$", past, flags=re.MULTILINE)
    wanted = (instr.group(1) if instr else "") + " " + (target.group(1) if target else "")
    failure = draw.failure(profile)
    if failure is not None:
        choices = listed_choices(episode, CONSTRAINED_MARKER)
        if constrained and choices:
            return draw.pick("noisy-choice", choices)
        if failure == "malformed":
            return " I am not sure where to go; let me look around once more."
        return _say("The next viewpoint should be this one.", move_answer(invented_id(draw)),
                    constrained, episode)
    here, cands = _latest(past)
    visited = set(_VIEWPOINT.findall(past)) | set(re.findall(r'Action Input:\s*"([^"]+)"', past))
    before = re.search("^" + re.escape(VISITED_BEFORE) + "(.*)$", past, flags=re.MULTILINE)
    if before:
        visited |= set(re.findall(r'"([^"]+)"', before.group(1)))
    moves = len(re.findall(r'Action Input:\s*"([^"]+)"\nObservation: Current Viewpoint', past))
    unvisited = [c for c in cands if c.viewpoint not in visited]
    share = len(unvisited) / len(cands) if cands else 0.0
    ready = moves >= profile.min_moves()
    if not unvisited or (ready and (share < 1.0 - profile.thoroughness
                                    or draw.uniform("stop") < profile.stop_bias)):
        return _say("I checked that no objects are hidden, I can stop.", NOT_FOUND_ANSWER,
                    constrained, episode)
    shows_free = any(c.free is not None for c in cands)
    if draw.uniform("commonsense") < profile.commonsense:
        scores = [relevance(c.description, wanted) for c in unvisited]
        best = max(range(len(unvisited)),
                   key=lambda i: (scores[i], unvisited[i].free or 0.0, -i))
        choice = unvisited[best]
        why = ("its direction matches the instruction best" if scores[best] else
               "it leaves the most free space to explore" if shows_free else
               "it is the first unvisited viewpoint")
    elif shows_free:
        choice = max(unvisited, key=lambda c: c.free or 0.0)
        why = f"it has the most free space ({choice.free or 0.0:.2f} m) to explore"
    else:
        choice, why = unvisited[0], "it is the first unvisited viewpoint"
    return _say(f'The target object is not found yet. I go to viewpoint "{choice.viewpoint}" '
                f"because {why}.", move_answer(choice.viewpoint), constrained, episode)
