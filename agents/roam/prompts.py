"""ROAM's prompts: the Room-Object Extractor (ours: the paper names the model, Gemini 1.5 Flash,
not its prompt) and the In-Room Explorer (the paper's appendix listing, ``cache.llm.prompts``),
with the observation text the explorer reads.

* **Extractor** (``EXTRACTOR``): the instruction in, one JSON object out,
  ``{"room": "<room type>", "object": "<target object>"}``.
* **Explorer, full** (``cache.llm.prompts.EXPLORER``, verbatim) and **explorer without FREE**
  (``EXPLORER_NO_FREE``: the same text without its two paragraphs about the distance
  information, for the paper's ablation (2) and for worlds without FREE). The slots get:
  the instruction with the extracted target room and object (``{action_plan}``), ROAM's tool
  description (which also says that the detector, not the model, decides FOUND), the
  observation at the hand-off viewpoint and the scratchpad of past steps.

Observations keep the format of ``cache.llm.prompts.format_explorer_observation`` (one
``Current Viewpoint`` line, an ``Objects`` line, the ``Navigable Viewpoints`` one per line),
with NavGPT's eight directions written into the scene line and each object's direction::

    Current Viewpoint "vp0": Front: 'a kitchen with a stove'; Front Right: '...'; ...
    Objects: stove (front right, 1.52 m), painting (left, distance unknown)
    Navigable Viewpoints:
    "vp1": heading 30.0, elevation 0.0, distance 2.10 m, free space 4.50 m
    Target object "mirror": detector confidence 0.42 at this viewpoint (FOUND needs 0.75)

A kind the cache does not have is said to be unavailable with its reason, never invented.
Every template has a version that goes into the LLM cache key: edit a text, bump its version.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from cache.llm.prompts import (
    ACTION_MAKER,
    ACTION_MAKER_DESCRIPTION,
    EXPLORER,
    EXPLORER_STOP,
    EXPLORER_TEXT,
    PromptTemplate,
)

# ------------------------------------------------------------------------------ extractor

EXTRACTOR_MARKER = ("extract two things: the room the robot must go to and the target object "
                    "it must find there")
EXTRACTOR_TEXT = """You read navigation instructions given to an indoor robot and extract two things: the room the robot must go to and the target object it must find there.
The target object is the object the instruction asks the robot to act on or find (turn on, clean, take, ...). An object named only to say where the target is ("next to the bed", "near the door") is not the target.
Write the room type as a plain room name such as bedroom, kitchen, bathroom or living room; write "unknown" when the instruction names no room.
Answer with one JSON object and nothing else, for example:
Instruction: Go to the bedroom at the back of the house and turn on the lamp next to the bed
Answer: {"room": "bedroom", "object": "lamp"}

Instruction: {instruction}
Answer:"""
EXTRACTOR = PromptTemplate("roam-extractor", "roam-extractor-v1", EXTRACTOR_TEXT,
                           {"instruction": "{instruction}"})
#: What a re-ask says after the parser's error (the mock reads the last ``Instruction:``).
EXTRACTOR_RETRY = ('Your answer could not be read: {reason}. Answer again with only the JSON '
                   'object {{"room": "...", "object": "..."}}.')


def build_extractor_prompt(instruction: str) -> str:
    return EXTRACTOR.render(instruction=" ".join(instruction.split()))


# ------------------------------------------------------------------------------ explorer

#: The paper's paragraphs about FREE's distance information (left out without FREE).
FREE_PARAGRAPHS = (
    "And we will calculate how many meters extend in the direction of each viewpoint before "
    "hitting a wall. We hope this distance information can help you understand the spatial "
    "layout of the room. Please plan an effective exploration strategy based on this distance "
    "information.\n\nFor example, if I have 2 viewpoints to choose (A: 1m, B: 5m) but I cannot "
    "find the target object so I better choose viewpoint B because I may have more exploration "
    "space to find the target.\n\n")
if FREE_PARAGRAPHS not in EXPLORER_TEXT:  # pragma: no cover - guards an edit of the listing
    raise RuntimeError("cache.llm.prompts.EXPLORER_TEXT no longer holds the FREE paragraphs")

EXPLORER_NO_FREE = PromptTemplate("roam-explorer-no-free", f"{EXPLORER.version}-no-free",
                                  EXPLORER_TEXT.replace(FREE_PARAGRAPHS, ""), EXPLORER.slots)

#: Only ROAM's explorer prompt says this (the mock recognises the prompt by it).
ROAM_MARKER = ("The object detector, not you, decides FOUND: once it sees the target object "
               "with enough confidence the episode ends by itself.")
TOOL_DESCRIPTION = (f"{ACTION_MAKER_DESCRIPTION}\n{ROAM_MARKER} So never answer Found: move on, "
                    "or stop with 'Final Answer: Not found!' when the target room is explored.")
#: ROAM's own slot contents and observation format; part of every explorer call's version.
OBSERVATION_VERSION = "roam-obs-v1"
NOT_FOUND_ANSWER = "Final Answer: Not found!"
#: Introduces the viewpoints visited before the hand-off (the mock reads it).
VISITED_BEFORE = "Viewpoints visited before the hand-off:"
STOP: tuple[str, ...] = EXPLORER_STOP
#: Introduces the allowed answers of a constrained call (the mock reads it).
CONSTRAINED_MARKER = "Answer with exactly one of these allowed answers and nothing else:"
#: NavGPT's direction names, clockwise from the agent's heading.
DIRECTION_NAMES: tuple[str, ...] = ("Front", "Front Right", "Right", "Rear Right", "Rear",
                                    "Rear Left", "Left", "Front Left")


def explorer_template(free: bool) -> PromptTemplate:
    """The full listing with FREE, the one without FREE otherwise."""
    return EXPLORER if free else EXPLORER_NO_FREE


def explorer_version(free: bool) -> str:
    """The prompt version of an explorer call: the template's and ROAM's slot format."""
    return f"roam-{explorer_template(free).version}+{OBSERVATION_VERSION}"


def action_plan(instruction: str, room: str | None, target: str | None,
                before: Sequence[str] = ()) -> str:
    """The ``{action_plan}`` slot: the instruction, what the extractor read from it and the
    viewpoints the room navigator passed through before the hand-off (``before``)."""
    text = (" ".join(instruction.split()) + f"\nTarget room: {room or 'unknown'}"
            f"\nTarget object: {target or 'unknown'}")
    if before:
        text += "\n" + VISITED_BEFORE + " " + ", ".join(f'"{v}"' for v in before)
    return text


def move_answer(viewpoint: str) -> str:
    """A move as the explorer writes it (and as a constrained choice)."""
    return f'Action: {ACTION_MAKER}\nAction Input: "{viewpoint}"'


def allowed_answers(candidates: Sequence[str]) -> tuple[str, ...]:
    """The choices of a constrained call: a move to each candidate, then NOT-FOUND."""
    return (*(move_answer(c) for c in candidates), NOT_FOUND_ANSWER)


def build_explorer_prompt(free: bool, plan: str, init_observation: str, scratchpad: str,
                          choices: Sequence[str] = ()) -> str:
    """The explorer prompt for one call; ``choices``: a constrained call's allowed answers,
    listed after the prompt."""
    text = explorer_template(free).render(
        tool_descriptions=TOOL_DESCRIPTION, tool_names=ACTION_MAKER, action_plan=plan,
        init_observation=init_observation, agent_scratchpad=scratchpad)
    if choices:
        text += "\n\n" + CONSTRAINED_MARKER + "\n" + "\n\n".join(choices)
    return text


# ------------------------------------------------------------------------------ observation


@dataclass(frozen=True)
class ListedObject:
    """An object as an observation lists it: label, direction name, distance (None: unknown)."""

    label: str
    direction: str
    distance_m: float | None


@dataclass(frozen=True)
class ListedViewpoint:
    """A navigable neighbour: relative heading/elevation (degrees), distance (m), FREE
    clearance towards it (m; None: not shown or unknown)."""

    viewpoint: str
    heading_deg: float
    elevation_deg: float
    distance_m: float
    free_m: float | None = None


@dataclass(frozen=True)
class ObservationText:
    """Everything one observation shows.

    viewpoint: where. captions: direction name -> caption(s), None when captions are
    unavailable (``caption_note`` says why). objects: listed objects, None when detections are
    unavailable (``object_note``). navigable: the candidates. free_shown: whether the FREE
    column is shown (the full prompt with FREE available); free_note: why FREE is not shown
    although the config asks for it. target: the detection label the extracted object maps
    to and its confidence D here (None, None when it maps to none; ``target_note`` says why).
    confidence_shown: whether the observation states D and tau (``show_confidence``; the
    paper's prompt does not).
    """

    viewpoint: str
    captions: tuple[tuple[str, tuple[str, ...]], ...] | None
    objects: tuple[ListedObject, ...] | None
    navigable: tuple[ListedViewpoint, ...]
    free_shown: bool
    tau: float
    target: str | None = None
    score: float | None = None
    caption_note: str | None = None
    object_note: str | None = None
    free_note: str | None = None
    target_note: str | None = None
    confidence_shown: bool = True


def _scene(o: ObservationText) -> str:
    if o.captions is None:
        return f"(scene descriptions unavailable: {o.caption_note or 'not cached'})"
    return "; ".join(f"{name}: " + " / ".join(repr(" ".join(c.split())) for c in caps)
                     for name, caps in o.captions)


def _object(x: ListedObject) -> str:
    where = "distance unknown" if x.distance_m is None else f"{x.distance_m:.2f} m"
    return f"{x.label} ({x.direction.lower()}, {where})"


def format_observation(o: ObservationText) -> str:
    """One observation in the explorer's format (see the module docstring)."""
    lines = [f'Current Viewpoint "{o.viewpoint}": {_scene(o)}']
    if o.objects is None:
        lines.append(f"Objects: unavailable ({o.object_note or 'not cached'})")
    else:
        lines.append("Objects: " + (", ".join(map(_object, o.objects)) or "none"))
    lines.append("Navigable Viewpoints:" + ("" if o.navigable else " none"))
    for n in o.navigable:
        entry = (f'"{n.viewpoint}": heading {n.heading_deg:.1f}, elevation '
                 f"{n.elevation_deg:.1f}, distance {n.distance_m:.2f} m")
        if o.free_shown:
            entry += (f", free space {n.free_m:.2f} m" if n.free_m is not None
                      else ", free space unknown")
        lines.append(entry)
    if o.free_note is not None:
        lines.append(f"Free space (FREE clearance) is unavailable: {o.free_note}.")
    if not o.confidence_shown:
        pass
    elif o.target is not None and o.score is not None:
        lines.append(f'Target object "{o.target}": detector confidence {o.score:.2f} at this '
                     f"viewpoint (FOUND needs {o.tau:.2f})")
    elif o.target_note is not None:
        lines.append(f"Target object: {o.target_note}")
    return "\n".join(lines)


def visited_summary(viewpoint: str, objects: Sequence[str] | None) -> str:
    """How an older step's observation is shown in the scratchpad (the latest one is shown
    whole): the viewpoint and its objects."""
    seen = "unavailable" if objects is None else (", ".join(objects) or "none")
    return f'Current Viewpoint "{viewpoint}" (visited; objects: {seen})'


