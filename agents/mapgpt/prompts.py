"""MapGPT's prompt, adapted to VLN-NF: the task description, the per-step environment prompt
and the lettered action options (Chen et al. 2024, "MapGPT: Map-Guided Prompting with Adaptive
Path Planning"; its one-stage prompt manager, JSON response format).

The structure follows MapGPT: a system message describing the task and each section, then one
user message per step with ``Instruction``, ``History``, ``Trajectory``, ``Map``,
``Supplementary Info``, ``Previous Planning`` and ``Action options (step t)``, answered with a
JSON object holding ``Thought``, ``New Planning`` and ``Action`` (one option letter). The
wording is ours. VLN-NF adds two terminal options (STOP = FOUND, and NOT-FOUND) and a
``Current Place`` line with the objects detected around the agent, which the FOUND /
NOT-FOUND decision needs; the ``Distance`` part of MapGPT's string format is left out, as in
its JSON format. A move is named as MapGPT names it, by the view the neighbour is seen in
(``view_direction``); ``angle_direction`` is the former rule, by the neighbour's own angles.

Two modes: ``text`` describes every place by the caption of the view it was seen in; ``image``
sends those views as images (``Image k:`` before each, MapGPT's GPT-4V layout) and writes
``which is corresponding to Image k`` in the options. Anything the perception cache does not
have here is said in the prompt (``Note: ...``), never made up.

Edit any text here and bump ``PROMPT_VERSION``: it goes into the LLM cache key.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, TypeAlias

from harness.world.geometry import view_index, wrap_angle

PROMPT_VERSION = "mapgpt-nf-v1"

Mode: TypeAlias = Literal["text", "image"]
OptionKind: TypeAlias = Literal["found", "not_found", "move"]
#: How a move is named: by the view the neighbour is seen in (MapGPT) or by its own angles.
DirectionWords: TypeAlias = Literal["views", "angles"]

#: A sentence only this agent's prompt contains (the mock LLM's reader looks for it).
MARKER = "NOT-FOUND means that the instructed object is not in the room the instruction names."
#: The line that asks for the canonical answer in choice-constrained mode (the mock reads it).
CANONICAL_MARKER = "Answer in exactly this form, with X the letter of your option:"
#: What starts the re-ask after a refused answer.
RETRY_MARKER = "Your last answer was refused:"

INIT_HISTORY = "The navigation has just begun, with no history."
INIT_PLANNING = "Navigation has just started, with no planning yet."
NO_PLANNING = "No plans currently."
NOTHING_YET = "Nothing yet."


def _system_text(mode: Mode) -> str:
    seen = ("a series of images of the places you have explored and observed"
            if mode == "image" else
            "a caption of the view of each place you have explored and observed")
    with_seen = "with their images" if mode == "image" else "with their captions"
    return "\n".join([
        "You are an embodied robot that navigates in the real world. You need to explore "
        "between places marked with IDs, reach the room the instruction names, and find the "
        f"instructed object there. At each step, {seen} will be given to you.",
        "The instruction may be wrong: the instructed object may not exist in that room. "
        f"{MARKER} Report it only after exploring that room.",
        "'Instruction' is global, step-by-step guidance, but you may already have carried out "
        "some of its commands. Work out carefully which commands are still to be done.",
        f"'History' lists the places you moved to at each previous step, {with_seen}. It may "
        "include landmarks the 'Instruction' mentions as well as earlier wrong turns.",
        "'Trajectory' lists the IDs of the places you have been to, in order. You start from "
        "Place 0.",
        "'Map' gives the connections between the places you have been to and the other places "
        "you have observed.",
        f"'Supplementary Info' lists places you have seen but not visited yet, {with_seen}. "
        "Consider them only when you have gone the wrong way and decide to backtrack.",
        "'Current Place' says where you are and which objects were detected around you.",
        "'Previous Planning' is your multi-step plan from the previous step, for you to refer "
        "to now.",
        "'Action options' are the actions you can take at this step.",
        "For each place, combine the 'Instruction' with what you are shown of it: scene, "
        "landmarks and objects. Align the 'Instruction' with the 'History' to estimate how far "
        "you have got, and use the 'Map' to plan your path. Check the Place IDs in 'History' "
        "and 'Trajectory' so that you do not explore in circles, unless you need to backtrack "
        "to a particular place.",
        "Choose 'stop' (FOUND) only when the instructed object is at your current place. "
        "Choose 'not found' (NOT-FOUND) when you have reached the room the instruction names, "
        "explored it, and the object is not there. Otherwise move to a place.",
        "Your answer must be in JSON format with three fields: 'Thought', 'New Planning' and "
        "'Action'. Combine 'Instruction', 'Trajectory', 'Map', 'Supplementary Info', "
        "'Current Place', your 'History', 'Previous Planning' and 'Action options' "
        f"{'and the images ' if mode == 'image' else ''}to think about what to do next and "
        "why, and write that thinking into 'Thought'.",
        "From your 'Map', 'Previous Planning' and 'Thought', update your multi-step path plan "
        "and write it into 'New Planning'.",
        "In 'Action' put only the single capital letter of the option you choose, such as "
        "\"Action\": \"A\".",
    ])


@dataclass(frozen=True)
class Option:
    """One lettered action option.

    letter: ``A``, ``B``, ... (``AA``, ``AB``, ... past ``Z``).
    kind: ``found`` (stop: the object is here), ``not_found``, or ``move``.
    text: the action as History records it (``turn left to Place 3``).
    place: the place a move goes to; viewpoint: its viewpoint id (moves only).
    description: what the prompt adds after the action (caption, image reference), "" if none.
    """

    letter: str
    kind: OptionKind
    text: str
    place: int | None = None
    viewpoint: str | None = None
    description: str = ""

    def line(self) -> str:
        return f"{self.letter}. {self.text}{self.description}"


def option_letter(index: int) -> str:
    """``A``..``Z``, then ``AA``, ``AB``, ... (spreadsheet columns)."""
    if index < 0:
        raise ValueError(f"option index must be >= 0, got {index}")
    out = ""
    index += 1
    while index:
        index, r = divmod(index - 1, 26)
        out = chr(65 + r) + out
    return out


FOUND_TEXT = "stop: the instructed object is here (FOUND)"
NOT_FOUND_TEXT = "not found: the instructed object is not in the target room (NOT-FOUND)"


def view_direction(view: int, facing: int) -> str:
    """MapGPT's action concept of a neighbour seen in MP3D view ``view`` (0..35) by an agent
    facing heading column ``facing`` (0..11: its heading to the nearest 30 degrees, as the
    simulator's discretised heading is). As MapGPT's prompt manager names it: ``go up`` /
    ``go down`` for a view in the row above / below the horizon, whatever its heading; else
    by the view's heading against the agent's: ``go forward`` in the same column, ``turn
    right`` / ``turn left`` one to three columns (up to 90 degrees) clockwise / anticlockwise,
    ``turn around`` four to eight columns."""
    if not 0 <= view < 36 or not 0 <= facing < 12:
        raise ValueError(f"view must be in 0..35 and facing in 0..11, got {view}, {facing}")
    if view // 12 == 2:
        return "go up"
    if view // 12 == 0:
        return "go down"
    # MapGPT compares the two headings unwrapped, 90 and 270 degrees included on the turn
    # side; in columns that is the clockwise difference modulo 12.
    d = (view % 12 - facing) % 12
    if d == 0:
        return "go forward"
    if d <= 3:
        return "turn right"
    if d >= 9:
        return "turn left"
    return "turn around"


def angle_direction(heading: float, elevation: float) -> str:
    """The project's former action concept of a neighbour at relative ``heading`` /
    ``elevation`` (radians), from its own angles: ``go up`` / ``go down`` beyond 15 degrees of
    elevation, else ``go forward`` within 15 degrees of heading, ``turn left`` / ``turn
    right`` up to 90 degrees, ``turn around`` beyond."""
    if math.degrees(elevation) > 15.0:
        return "go up"
    if math.degrees(elevation) < -15.0:
        return "go down"
    h = math.degrees(wrap_angle(heading))
    if abs(h) < 15.0:
        return "go forward"
    if abs(h) > 90.0:
        return "turn around"
    return "turn right" if h > 0 else "turn left"


def direction(heading: float, elevation: float, facing: float,
              words: DirectionWords = "views") -> str:
    """The action concept of a neighbour at relative ``heading`` / ``elevation`` (radians)
    for an agent facing absolute heading ``facing``: by the view it is seen in
    (``view_direction``, MapGPT's rule) or by its own angles (``angle_direction``)."""
    if words == "angles":
        return angle_direction(heading, elevation)
    return view_direction(view_index(facing + heading, elevation), view_index(facing, 0.0) % 12)


@dataclass(frozen=True)
class PlaceView:
    """A navigable place as this step shows it: its place id, viewpoint, direction, and the
    caption / image reference of the view it was seen in (``None``: not available)."""

    place: int
    viewpoint: str
    direction: str
    caption: str | None = None
    image: bool = False


def place_description(mode: Mode, place: int, caption: str | None, image: bool) -> str:
    """How an option or a Supplementary-Info entry describes a place."""
    if mode == "image" and image:
        return f" which is corresponding to Image {place}"
    if caption is None:
        return ", whose view has no caption"
    return f", which shows: {' '.join(caption.split())}"


def build_options(moves: Sequence[PlaceView], *, decide: bool, mode: Mode) -> list[Option]:
    """The step's options: the two decisions first (when offered; MapGPT puts stop first),
    then one per navigable place in the order given."""
    out: list[Option] = []
    if decide:
        out.append(Option(option_letter(len(out)), "found", FOUND_TEXT))
        out.append(Option(option_letter(len(out)), "not_found", NOT_FOUND_TEXT))
    for m in moves:
        out.append(Option(option_letter(len(out)), "move", f"{m.direction} to Place {m.place}",
                          place=m.place, viewpoint=m.viewpoint,
                          description=place_description(mode, m.place, m.caption, m.image)))
    return out


def canonical_answer(letter: str) -> str:
    """The one allowed answer for option ``letter`` in choice-constrained mode. Every letter's
    answer has the same words, so summed log-likelihoods compare letters, not lengths."""
    return json.dumps({"Thought": f"I will take option {letter}.",
                       "New Planning": f"Take option {letter}, then follow the plan.",
                       "Action": letter}, ensure_ascii=False)


@dataclass(frozen=True)
class StepPrompt:
    """Everything one step's prompt says (rendered by ``render_user``)."""

    instruction: str
    history: str
    trajectory: str
    map_lines: tuple[str, ...]
    supplementary: tuple[str, ...]
    current: str
    planning: str
    step: int
    options: tuple[Option, ...]
    notes: tuple[str, ...] = ()
    constrained: bool = False


def render_user(p: StepPrompt) -> str:
    """The per-step environment prompt (the user message's text)."""
    lines = [f"Instruction: {' '.join(p.instruction.split())}",
             f"History: {p.history}",
             f"Trajectory: {p.trajectory}",
             "Map:", *p.map_lines,
             "Supplementary Info:", *(p.supplementary or (NOTHING_YET,)),
             f"Current Place: {p.current}",
             *(f"Note: {n}" for n in p.notes),
             "Previous Planning:", p.planning,
             f"Action options (step {p.step}):", *(o.line() for o in p.options)]
    letters = ", ".join(o.letter for o in p.options)
    if p.constrained:
        lines.append(f"{CANONICAL_MARKER} {canonical_answer('X')}")
    else:
        lines.append(f"Answer with one JSON object; 'Action' is one of: {letters}.")
    return "\n".join(lines)


def system_prompt(mode: Mode) -> str:
    return _system_text(mode)


def retry_text(reason: str, options: Sequence[Option], place: int) -> str:
    """The re-ask after a refused answer: why, where the agent still is, what is allowed."""
    letters = ", ".join(o.letter for o in options)
    return (f"{RETRY_MARKER} {reason}. You are still at Place {place}. Answer again with one "
            "JSON object with the fields 'Thought', 'New Planning' and 'Action', where "
            f"'Action' is one of the option letters {letters}.")
