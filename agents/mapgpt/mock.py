"""How the mock LLM answers MapGPT's prompt: it reads the prompt text only.

From the prompt's text (in image mode the images' labels, then the text) it reads the
instruction, the trajectory, the map, the supplementary (seen but
unvisited) places, the objects detected at the current place, the step and the lettered
options with their captions. Then, under the model id's profile (``cache.llm.mock_kit``), with
every choice drawn from a hash of the prompt:

1. With the profile's ``error_rate`` it answers badly: malformed (no JSON, a JSON without
   ``Action``, or a letter past the last option) or a made-up move (a place that is not an
   option, or an invented viewpoint id).
2. FOUND when an object detected here is one the instruction names: a commonsense draw tells
   the target from a landmark ("the mirror beside the stove" is not found by seeing a stove),
   otherwise any named object counts.
3. Once it has made ``min_moves`` moves: NOT-FOUND early with chance ``stop_bias``.
4. A commonsense draw moves to the unvisited option whose caption names most of the
   instruction's words, when one names any.
5. NOT-FOUND once the share of this place's options already visited reaches ``thoroughness``
   (and ``min_moves`` are made).
6. Otherwise the first unvisited option; when none is left, the first step of the shortest
   path on the map to a seen-but-unvisited place (MapGPT's backtracking); when there is none,
   NOT-FOUND.

Decision options only exist from MapGPT's ``stop_after`` step on; before that it moves. In
choice-constrained mode (the prompt asks for the canonical form) it answers with the canonical
answer of its letter and never fails: a constrained call cannot return malformed text.
"""

from __future__ import annotations

import json
import re
from collections import deque
from dataclasses import dataclass

from agents.mapgpt.prompts import CANONICAL_MARKER, MARKER, canonical_answer
from cache.llm.mock import instruction_targets
from cache.llm.mock_kit import MockDraw, MockProfile, invented_id, prompt_reader, relevance


@dataclass(frozen=True)
class _Opt:
    letter: str
    kind: str  # found / not_found / move
    place: int | None
    caption: str


@dataclass(frozen=True)
class _Read:
    instruction: str
    trajectory: tuple[int, ...]
    edges: dict[int, tuple[int, ...]]
    ghosts: tuple[int, ...]
    objects: tuple[str, ...]
    step: int
    options: tuple[_Opt, ...]
    constrained: bool


def _section(prompt: str, start: str, end: str) -> str:
    i = prompt.find(start)
    if i < 0:
        return ""
    i += len(start)
    j = prompt.find(end, i)
    return prompt[i:j if j >= 0 else len(prompt)]


def read_prompt(prompt: str) -> _Read | None:
    """The parts of a MapGPT prompt the mock uses (None when it has no options)."""
    # In image mode the "Image k:" labels of the images come first, on the same line once
    # the parts' text is joined (MapGPT's layout: label, image, ..., then the prompt text).
    instr = re.search(r"^(?:Image \d+:)*Instruction: (.*)$", prompt, flags=re.MULTILINE)
    traj = re.search(r"^Trajectory: Place ([\d ]+)$", prompt, flags=re.MULTILINE)
    head = re.search(r"^Action options \(step (\d+)\):$", prompt, flags=re.MULTILINE)
    if not (instr and traj and head):
        return None
    edges: dict[int, tuple[int, ...]] = {}
    for a, rest in re.findall(r"^Place (\d+) is connected with Places ([\d, ]+)$",
                              _section(prompt, "\nMap:", "\nSupplementary Info:"),
                              flags=re.MULTILINE):
        edges[int(a)] = tuple(int(x) for x in re.findall(r"\d+", rest))
    ghosts = tuple(int(x) for x in re.findall(
        r"^Place (\d+)", _section(prompt, "\nSupplementary Info:", "\nCurrent Place:"),
        flags=re.MULTILINE))
    cur = re.search(r"^Current Place: Place \d+\. Objects detected around you: (.*)\.$",
                    prompt, flags=re.MULTILINE)
    objects: tuple[str, ...] = ()
    if cur and cur.group(1) != "none" and not cur.group(1).startswith("unavailable"):
        objects = tuple(o.strip() for o in cur.group(1).split(",") if o.strip())
    options = []
    for line in prompt[head.end():].split("\n")[1:]:
        m = re.match(r"^([A-Z]{1,2})\. (.*)$", line)
        if m is None:
            break
        letter, text = m.groups()
        if text.startswith("stop:"):
            options.append(_Opt(letter, "found", None, ""))
        elif text.startswith("not found:"):
            options.append(_Opt(letter, "not_found", None, ""))
        else:
            place = re.search(r"to Place (\d+)", text)
            caption = text.split("which shows: ", 1)[1] if "which shows: " in text else ""
            options.append(_Opt(letter, "move", int(place.group(1)) if place else None,
                                caption))
    if not options:
        return None
    return _Read(instr.group(1), tuple(int(x) for x in traj.group(1).split()), edges, ghosts,
                 objects, int(head.group(1)), tuple(options), CANONICAL_MARKER in prompt)


def _path_first_step(r: _Read, here: int, moves: list[_Opt]) -> _Opt | None:
    """The option on a shortest map path from ``here`` to the nearest unvisited place."""
    targets = set(r.ghosts)
    if not targets:
        return None
    by_place = {m.place: m for m in moves}
    prev: dict[int, int] = {here: here}
    queue = deque([here])
    while queue:
        v = queue.popleft()
        if v in targets:
            while prev[v] != here:
                v = prev[v]
            return by_place.get(v)
        for n in r.edges.get(v, ()):  # only visited places have edges; ghosts end a path
            if n not in prev:
                prev[n] = v
                queue.append(n)
    return None


def _answer(thought: str, plan: str, letter: str) -> str:
    return json.dumps({"Thought": thought, "New Planning": plan, "Action": letter})


def _failure(kind: str, r: _Read, draw: MockDraw) -> str:
    if kind == "malformed":
        how = draw.pick("malformed", ["prose", "no_action", "bad_letter"])
        if how == "prose":
            return "I think I should keep exploring; the next place looks promising."
        if how == "no_action":
            return json.dumps({"Thought": "I am not sure where I am.",
                               "New Planning": "Look around first."})
        last = r.options[-1].letter
        bad = chr(ord(last[-1]) + 1) if last[-1] != "Z" else "ZZ"
        return _answer("That option looks best.", "Keep going.", bad)
    known = {*r.trajectory, *r.ghosts, *(o.place for o in r.options if o.place is not None)}
    if draw.uniform("invented-kind") < 0.5:
        return _answer("I will go to that place.", "Go there, then look around.",
                       f"Place {max(known) + 1 + int(draw.uniform('invented-n') * 5)}")
    return _answer("I will go to that viewpoint.", "Go there.", invented_id(draw))


@prompt_reader("mapgpt", MARKER)
def answer_mapgpt(prompt: str, profile: MockProfile, draw: MockDraw) -> str:
    """The mock's answer to a MapGPT prompt (see the module docstring)."""
    r = read_prompt(prompt)
    if r is None:
        return "I cannot read the action options of this prompt."
    if not r.constrained:
        failure = draw.failure(profile)
        if failure is not None:
            return _failure(failure, r, draw)
    letter, thought, plan = _decide(r, profile, draw)
    return canonical_answer(letter) if r.constrained else _answer(thought, plan, letter)


def _decide(r: _Read, profile: MockProfile, draw: MockDraw) -> tuple[str, str, str]:
    found = next((o for o in r.options if o.kind == "found"), None)
    not_found = next((o for o in r.options if o.kind == "not_found"), None)
    moves = [o for o in r.options if o.kind == "move"]
    visited = set(r.trajectory)
    here = r.trajectory[-1]
    unvisited = [m for m in moves if m.place not in visited]
    moved = r.step
    commonsense = draw.uniform("commonsense") < profile.commonsense
    seen = (instruction_targets(r.instruction, list(r.objects)) if commonsense
            else [o for o in r.objects if relevance(o, r.instruction) > 0])
    if found is not None and seen:
        return (found.letter, f"I can see the {seen[0]} here, which the instruction asks for.",
                "The target is found: stop here.")
    may_decide = not_found is not None and moved >= profile.min_moves()
    if may_decide and draw.uniform("stop") < profile.stop_bias:
        assert not_found is not None
        return (not_found.letter, "I have looked around enough; the object is not here.",
                "Stop and report NOT-FOUND.")
    if unvisited and draw.uniform("commonsense-move") < profile.commonsense:
        best = max(unvisited, key=lambda m: relevance(m.caption, r.instruction))
        if relevance(best.caption, r.instruction) > 0:
            return (best.letter, f"Place {best.place} shows {best.caption}, which matches the "
                                 "instruction.",
                    f"Go to Place {best.place}, look for the object, then explore the rest.")
    explored = 1.0 - len(unvisited) / len(moves) if moves else 1.0
    if may_decide and explored >= profile.thoroughness:
        assert not_found is not None
        return (not_found.letter, "I explored the places around here and did not see the "
                                  "object.", "Stop and report NOT-FOUND.")
    if unvisited:
        m = unvisited[0]
        rest = ", ".join(str(u.place) for u in unvisited[1:]) or "none"
        return (m.letter, f"Place {m.place} is unvisited; I will explore it.",
                f"Go to Place {m.place}, then the other unvisited Places ({rest}).")
    back = _path_first_step(r, here, moves)
    if back is not None:
        return (back.letter, "Every place next to me is visited; I will go back toward a "
                             "place I have seen but not visited.",
                f"Backtrack through Place {back.place} to the unvisited places.")
    if not_found is not None:
        return (not_found.letter, "Every place I have seen is visited and the object is "
                                  "not there.", "Stop and report NOT-FOUND.")
    if moves:
        m = moves[int(draw.uniform("wander") * len(moves)) % len(moves)]
        return (m.letter, "I cannot decide yet; I will keep moving.",
                f"Go to Place {m.place} and keep exploring.")
    assert found is not None
    return found.letter, "No other option is left.", "Stop here."
