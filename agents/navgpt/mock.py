"""How the mock LLM answers the NavGPT agent's three prompts, reading only the prompt text.

* **planner** (``PLAN_MARKER``): the instruction split into numbered steps at commas, "and",
  "then" and full stops (so every word of it survives into the plan).
* **history** (``HISTORY_MARKER``): a compact summary: every viewpoint the old history and the
  action name, in order, the last action and the new observation's front caption.
* **navigator** (``EXPLORER_MARKER``), under the model id's profile:

  1. with the profile's ``error_rate`` (``MockDraw.failure``) a malformed answer (no action)
     or a move to an invented viewpoint id; in constrained mode a random allowed answer
     instead, as a noisy scoring model would pick;
  2. ``Final Answer: Found`` when an object listed in the latest observation is a target the
     instruction names (not a landmark: ``mock_llm.instruction_targets``);
  3. ``Final Answer: Not found`` when there is nowhere to go, no move is left, or at least
     ``min_moves`` viewpoints have been visited and either the share of unvisited candidates
     is below ``1 - thoroughness`` or a ``stop_bias`` draw says stop;
  4. else a move: with chance ``commonsense`` to the unvisited candidate whose direction
     (captions and objects) names most of the instruction's words (ties: more free space, then
     the listed order), otherwise to the first unvisited one; when every candidate is visited,
     a drawn candidate.

  Visited viewpoints are the ``viewpoint "<id>"`` mentions and the ``Action Input`` ids after
  ``Begin!``; the latest observation is the last ``Current Viewpoint`` block. In constrained
  mode (``CONSTRAINED_MARKER``) the answer is exactly one allowed answer, without a Thought.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from agents.navgpt.prompts import (
    CONSTRAINED_MARKER,
    EXPLORER_MARKER,
    FOUND_ANSWER,
    HISTORY_MARKER,
    NO_MOVES_LEFT,
    NOT_FOUND_ANSWER,
    PLAN_MARKER,
    move_answer,
)
from agents.surroundings import DIRECTIONS
from cache.llm.mock_kit import (
    MockDraw,
    MockProfile,
    invented_id,
    listed_choices,
    prompt_reader,
    relevance,
)

# ------------------------------------------------------------------------------ planner


@prompt_reader("navgpt-plan", PLAN_MARKER)
def answer_plan(prompt: str, profile: MockProfile, draw: MockDraw) -> str:
    m = re.search(r"navigation instruction:\s*(.*)", prompt)
    instruction = m.group(1).strip() if m else ""
    parts = [p.strip(" .") for p in re.split(r",|;|\.\s|\band\b|\bthen\b", instruction)]
    steps = [p[:1].upper() + p[1:] for p in parts if p]
    return " " + "\n".join(f"{i}. {s}." for i, s in enumerate(steps, 1))


# ------------------------------------------------------------------------------ history

_HISTORY_RE = re.compile(r"^History: (?P<h>.*?)\nPrevious action: (?P<a>.*?)\n"
                         r"Observation: (?P<o>.*?)\nUpdated history:", re.DOTALL | re.MULTILINE)


@prompt_reader("navgpt-history", HISTORY_MARKER)
def answer_history(prompt: str, profile: MockProfile, draw: MockDraw) -> str:
    m = _HISTORY_RE.search(prompt)
    if m is None:
        return "I could not read the history."
    visited: list[str] = []
    for vp in re.findall(r'viewpoint "([^"]+)"', m.group("h") + " " + m.group("a"),
                         flags=re.IGNORECASE):
        if vp not in visited:
            visited.append(vp)
    front = re.search(r"Front: ([^;]*)", m.group("o"))
    seen = f" In front: {front.group(1).strip()}." if front else ""
    path = ", ".join(f'viewpoint "{vp}"' for vp in visited)
    return f" Visited so far: {path}. Last action: {m.group('a').strip()}{seen}"


# ------------------------------------------------------------------------------ navigator


@dataclass(frozen=True)
class _Candidate:
    viewpoint: str
    direction: str
    free: float | None
    description: str


@dataclass(frozen=True)
class _Latest:
    viewpoint: str | None
    objects: tuple[str, ...]
    candidates: tuple[_Candidate, ...]


_ENTRY = re.compile(r"""(['"])(?P<k>.+?)\1: '(?P<v>[^']*)'""")
_DIR = "|".join(re.escape(d) for d in sorted(DIRECTIONS, key=len, reverse=True))
_BLOCK = re.compile(rf"^(?P<d>{_DIR}), range \([^)]*\):\n(?P<cap>.*)\n(?P=d) Objects in 3m: "
                    rf"(?P<obj>.*)\n(?P=d) Navigable Viewpoints: (?P<nav>.*)$", re.MULTILINE)


def _latest(episode: str) -> _Latest:
    start = episode.rfind('Current Viewpoint "')
    if start == -1:
        return _Latest(None, (), ())
    block = episode[start:]
    for end_mark in ("\nThought:", "\n\n" + CONSTRAINED_MARKER, "\n\n" + NO_MOVES_LEFT):
        cut = block.find(end_mark)
        if cut != -1:
            block = block[:cut]
    vp = re.match(r'Current Viewpoint "([^"]+)"', block)
    objects: list[str] = []
    cands: list[_Candidate] = []
    for m in _BLOCK.finditer(block):
        labels = [e.group("k") for e in _ENTRY.finditer(m.group("obj"))]
        objects += labels
        description = m.group("cap") + " " + " ".join(labels)
        for e in _ENTRY.finditer(m.group("nav")):
            free = re.search(r"free space ([0-9.]+)m", e.group("v"))
            cands.append(_Candidate(e.group("k"), m.group("d"),
                                    float(free.group(1)) if free else None, description))
    return _Latest(vp.group(1) if vp else None, tuple(objects), tuple(cands))


def _say(thought: str, answer: str, constrained: bool, episode: str) -> str:
    if constrained:
        return answer
    # The first call continues "... according to the instruction, "; later ones a "Thought: ".
    if episode.rstrip().endswith(",") and not thought.startswith("I "):
        thought = thought[0].lower() + thought[1:]
    return f"{thought}\n{answer}"


@prompt_reader("navgpt", EXPLORER_MARKER)
def answer_navigator(prompt: str, profile: MockProfile, draw: MockDraw) -> str:
    from cache.llm.mock import instruction_targets

    episode = prompt.rsplit("Begin!", 1)[-1]
    constrained = CONSTRAINED_MARKER in episode
    instr = re.search(r"^Instruction:\s*(.*)$", episode, flags=re.MULTILINE)
    instruction = instr.group(1) if instr else ""
    latest = _latest(episode)
    failure = draw.failure(profile)
    if failure is not None:
        if constrained:
            choices = listed_choices(episode, CONSTRAINED_MARKER)
            if choices:
                return draw.pick("noisy-choice", choices)
        elif failure == "malformed":
            return "I am not sure where I am; let me look around once more before I decide."
        else:
            return _say("The next viewpoint should be this one.",
                        move_answer(invented_id(draw)), False, episode)
    seen = instruction_targets(instruction, latest.objects)
    if seen:
        return _say(f"I can see the {seen[0]}, the target object of the instruction.",
                    FOUND_ANSWER, constrained, episode)
    past = episode.split(CONSTRAINED_MARKER)[0]  # the allowed answers name every candidate
    places = set(re.findall(r'viewpoint "([^"]+)"', past, flags=re.IGNORECASE))
    inputs = set(re.findall(r'Action Input:\s*"([^"]+)"', past))
    moves = max(0, len(places) - 1)
    cands = list(latest.candidates)
    unvisited = [c for c in cands if c.viewpoint not in places | inputs]
    ready = moves >= profile.min_moves()
    share = len(unvisited) / len(cands) if cands else 0.0
    if not cands or NO_MOVES_LEFT in episode or (ready and (
            not unvisited or share < 1.0 - profile.thoroughness
            or draw.uniform("stop") < profile.stop_bias)):
        return _say("The target object is not in view and I have explored enough of the "
                    "target room, so it is not there.", NOT_FOUND_ANSWER, constrained, episode)
    pool = unvisited or cands
    if not unvisited:
        pick = draw.pick("revisit", [c.viewpoint for c in cands])
        choice = next(c for c in cands if c.viewpoint == pick)
        why = "every navigable viewpoint is visited, so I go back through one"
    elif draw.uniform("commonsense") < profile.commonsense:
        scores = [relevance(c.description, instruction) for c in pool]
        best = max(range(len(pool)), key=lambda i: (scores[i], pool[i].free or 0.0, -i))
        choice = pool[best]
        why = (f"the {choice.direction} matches the instruction best" if scores[best] else
               f"the {choice.direction} has the most free space to explore")
    else:
        choice = pool[0]
        why = "it is the first unvisited viewpoint"
    return _say(f"The target object is not in view. I go to viewpoint \"{choice.viewpoint}\" "
                f"because {why}.", move_answer(choice.viewpoint), constrained, episode)
