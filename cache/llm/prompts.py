"""The project's LLM prompts, their versions, and the parsers of their answers.

Owns four templates and the formats around them:

- ``REWRITER``: the paper's Rewriter prompt (appendix, "Prompt for the Rewriter"), verbatim,
  with its ``___inputs___`` slot; ``parse_rewriter_answer`` reads the new target and
  instruction back.
- ``LANDMARK``: the with/without-landmark classifier (the paper used Gemini 1.5 Flash and does
  not print its prompt, so this one is ours); ``parse_landmark_answer``.
- ``EXPLORER``: the paper's In-Room Explorer prompt (appendix, "Prompt for the In-Room
  Explorer", NavGPT format) with its five slots; ``format_explorer_observation`` and
  ``format_scratchpad`` write the observations it expects, ``parse_explorer_answer`` reads the
  move / FOUND / NOT-FOUND decision.
- ``SCENE_SUMMARY``: NavGPT's observation summariser (``nav_src/scripts/obs_summarizer.py``),
  its template verbatim: one heading column's three captions (top, down, middle) in, one
  sentence out; what the perception cache's ``summaries`` kind is made of
  (``build_scene_summary_prompt``, ``clean_scene_summary``).

Each template has a ``version`` that goes into the LLM cache key: edit a template's text and
you must bump its version, or cached answers of the old text would be replayed for the new one.
Parsers raise ``ParseError`` on text they cannot read; callers retry, then record the failure,
never guess.
"""

from __future__ import annotations

import ast
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, TypeAlias

from harness.core.errors import HarnessError


class ParseError(HarnessError, ValueError):
    """An LLM answer does not have the expected format. ``text`` is the answer."""

    def __init__(self, what: str, text: str, reason: str) -> None:
        self.text = text
        super().__init__(f"cannot parse {what} answer ({reason}): {text[:200]!r}")


@dataclass(frozen=True)
class PromptTemplate:
    """A prompt with named slots.

    Attributes:
        name: short name (``"rewriter"``, ``"landmark"``, ``"explorer"``).
        version: goes into the cache key (``LLMRequest.prompt_version``); bump on any edit.
        text: the template text.
        slots: slot name -> the literal token in ``text`` that it replaces.
    """

    name: str
    version: str
    text: str
    slots: Mapping[str, str]
    #: ``text`` cut at its slot tokens: (literal, token, literal, ..., literal)
    _pieces: tuple[str, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for slot, token in self.slots.items():
            if token not in self.text:
                raise ValueError(f"template {self.name}: slot {slot} token {token!r} not found")
        # Where the tokens are depends on the text alone, so it is found once, here, not at
        # every render (NavGPT renders twice per model call): the longest token first where
        # two start at one place, as one regular-expression pass over the text finds them.
        tokens = sorted(dict.fromkeys(self.slots.values()), key=len, reverse=True)
        pattern = re.compile("|".join(re.escape(t) for t in tokens))
        pieces, pos = [], 0
        for m in pattern.finditer(self.text):
            pieces += [self.text[pos:m.start()], m.group(0)]
            pos = m.end()
        pieces.append(self.text[pos:])
        object.__setattr__(self, "_pieces", tuple(pieces))

    def render(self, **values: str) -> str:
        """Fill every slot. Done in one pass, so a value that happens to contain another slot's
        token (an observation quoting ``{agent_scratchpad}``) is left as it is."""
        missing = sorted(set(self.slots) - set(values))
        extra = sorted(set(values) - set(self.slots))
        if missing or extra:
            raise ValueError(f"template {self.name}: missing slots {missing}, unknown {extra}")
        by_token = {self.slots[name]: str(value) for name, value in values.items()}
        pieces = list(self._pieces)
        pieces[1::2] = [by_token[t] for t in pieces[1::2]]
        return "".join(pieces)


# --------------------------------------------------------------------------------- rewriter

# Verbatim from the paper's appendix ("Prompt for the Rewriter"), grammar included.
REWRITER_TEXT = """You should find a new target object to replace the old target_object and return me a new instruction.
Notice: the new target object must doesn't look like any objects(should be different type) in avoid_objects list.
Sometimes, you should review your answer and change the verb to which is suitable for the new target objects.
Important: you can only replace the target object and the verb about it.

Example:
inputs:
{
    'instruction': 'Go to bedroom at the back left side of the house and turn on the lamp nearest the bedroom door',
    'target_object': 'lamp',
    'avoid_objects': ['window', 'lamp', 'picture', 'bed'],
}
outputs:
{
    'new_target_object': 'the mirror',
    'new_instruction': 'Go to bedroom at the back left side of the house and take the mirror nearest the bedroom door',
}

explanation:
First, Choose 'the mirror' as the new target object because it isn't in the 'avoid_objects' list, and 'take' is a good verb for 'the mirror'.
So the new instructions is 'Go to bedroom at the back left side of the house and take the mirror nearest the bedroom door.'

Now it is your turn:
inputs:
    ___inputs___
outputs:
"""

REWRITER = PromptTemplate("rewriter", "rewriter-v1", REWRITER_TEXT, {"inputs": "___inputs___"})

#: Marker that tells the rewriter prompt apart (the mock LLM reads it).
REWRITER_MARKER = "find a new target object to replace the old target_object"
#: Marker before the inputs actually asked about (the example above has inputs too).
REWRITER_TURN_MARKER = "Now it is your turn:"


def format_rewriter_inputs(instruction: str, target_object: str,
                           avoid_objects: Sequence[str]) -> str:
    """The inputs block in the example's dict style; values are Python literals (``repr``),
    so an apostrophe in an instruction cannot break it."""
    avoid = "[" + ", ".join(repr(str(o)) for o in avoid_objects) + "]"
    return ("{\n"
            f"    'instruction': {instruction!r},\n"
            f"    'target_object': {target_object!r},\n"
            f"    'avoid_objects': {avoid},\n"
            "}")


def build_rewriter_prompt(instruction: str, target_object: str,
                          avoid_objects: Sequence[str]) -> str:
    """The Rewriter prompt for one instruction (use ``REWRITER.version`` in the request)."""
    return REWRITER.render(inputs=format_rewriter_inputs(instruction, target_object,
                                                         avoid_objects))


def _strip_fences(text: str) -> str:
    return re.sub(r"```[a-zA-Z]*", "", text)


def _brace_blocks(text: str) -> list[str]:
    """Top-level ``{...}`` blocks, in order (quotes ignored: instructions have no braces)."""
    blocks: list[str] = []
    depth, start = 0, -1
    for i, ch in enumerate(text):
        if ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}" and depth > 0:
            depth -= 1
            if depth == 0:
                blocks.append(text[start:i + 1])
    return blocks


def load_dict(block: str) -> dict[object, object] | None:
    """A ``{...}`` block read as JSON, else as a Python literal (weak models write single
    quotes and trailing commas); None when neither gives a dict."""
    for loader in (json.loads, ast.literal_eval):
        try:
            obj = loader(block)
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            continue
        if isinstance(obj, dict):
            return obj
    return None


_FIELD_RE = r"""['"]?{name}['"]?\s*[:=]\s*(?P<q>['"])(?P<v>.*?)(?P=q)\s*(?:,|\}}|\n|$)"""


def parse_rewriter_answer(text: str) -> tuple[str, str]:
    """``(new_target_object, new_instruction)`` from a Rewriter answer.

    Accepts JSON, a Python-dict literal with single quotes (the prompt's own example style,
    trailing commas included), or, failing both, ``'key': 'value'`` lines. Raises
    ``ParseError`` when either field is missing or empty.
    """
    cleaned = _strip_fences(text)
    for block in _brace_blocks(cleaned):
        obj = load_dict(block)
        if obj is None:
            continue
        target, instruction = obj.get("new_target_object"), obj.get("new_instruction")
        if isinstance(target, str) and isinstance(instruction, str) \
                and target.strip() and instruction.strip():
            return target.strip(), instruction.strip()
    # Weak models often write the fields without a well-formed dict around them.
    found: dict[str, str] = {}
    for name in ("new_target_object", "new_instruction"):
        m = re.search(_FIELD_RE.format(name=name), cleaned, flags=re.DOTALL)
        if m and m.group("v").strip():
            found[name] = m.group("v").strip()
    if len(found) == 2:
        return found["new_target_object"], found["new_instruction"]
    raise ParseError("rewriter", text, "no non-empty 'new_target_object' and 'new_instruction'")


# --------------------------------------------------------------------------------- landmark

LANDMARK_TEXT = """You classify instructions for an indoor navigation robot.
An instruction is "with landmark" when it locates its target object relative to another object or part of the room, for example "the lamp next to the bed", "the towel under the sink" or "the picture above the fireplace".
It is "without landmark" when it names the target object only by itself and its room, for example "Go to the kitchen on level 1 and clean the oven".
Answer with exactly one of: with landmark, without landmark.

Instruction: {instruction}
Answer:"""

LANDMARK = PromptTemplate("landmark", "landmark-v1", LANDMARK_TEXT,
                          {"instruction": "{instruction}"})

#: Marker that tells the landmark prompt apart (the mock LLM reads it).
LANDMARK_MARKER = "Answer with exactly one of: with landmark, without landmark."

LandmarkLabel: TypeAlias = Literal["with landmark", "without landmark"]


def build_landmark_prompt(instruction: str) -> str:
    """The landmark-classifier prompt for one instruction (``LANDMARK.version``)."""
    return LANDMARK.render(instruction=" ".join(instruction.split()))


def parse_landmark_answer(text: str) -> LandmarkLabel:
    """``"with landmark"`` or ``"without landmark"``; ``ParseError`` if neither or both occur."""
    labels = {("without landmark" if m.group(1) else "with landmark")
              for m in re.finditer(r"\bwith(out)?[\s_-]+landmarks?\b", text.lower())}
    if len(labels) != 1:
        raise ParseError("landmark", text, "neither label" if not labels else "both labels")
    return "without landmark" if "without landmark" in labels else "with landmark"


# --------------------------------------------------------------------------------- explorer

# From the paper's appendix ("Prompt for the In-Room Explorer"), verbatim except the trailing
# triple quote, which closed the Python string the prompt was copied from.
EXPLORER_TEXT = """As an intelligent embodied agent, you will navigate in an indoor environment to reach a target viewpoint based on a given instruction, performing the Vision and Language Navigation (VLN) task.

The instruction will let you find all the target objects in a building.

But if you cannot find the target object, don't stop, keep exploring the whole room to find other objects, but you still should have a good strategy, don't waste time and energy to move.

You will move among static positions within a pre-defined graph, aiming for the nearest position to the object if the object is present.

You will receive a trajectory instruction at the start and will have access to step history (your Thought, Action, Action Input and Observation after the Begin! sign) and current viewpoint observation (including scene descriptions, objects, and navigable directions/distances within 3 meters) during navigation. Orientations range from -180 to 180 degrees, with 0 being forward, right 90 rightward, right/left 180 backward, and left 90 leftward.

And we will calculate how many meters extend in the direction of each viewpoint before hitting a wall. We hope this distance information can help you understand the spatial layout of the room. Please plan an effective exploration strategy based on this distance information.

For example, if I have 2 viewpoints to choose (A: 1m, B: 5m) but I cannot find the target object so I better choose viewpoint B because I may have more exploration space to find the target.

- Notice: You should have a good strategy to check whether the target object exists in the target room, and stop when you exploring all viewpoint in the target room.

Explore the environment while avoiding revisiting viewpoints by comparing current and previously visited IDs

If you think you are moving in circles, please stop and think whether any other objects may be hidden. If no, please output 'Final Answer: Not found'.

Continue by considering your location and the next viewpoint based on the instruction, using the action_maker tool.
And if you explored all the target room(no other viewpoint to move to), stop and output 'Final Answer: Not found!'.
Show your reasoning in the Thought section.

Follow the given format and use provided tools.
{tool_descriptions}
Do not fabricate nonexistent viewpoint IDs.

----
Starting below, you should follow this format, do not use other format:

Instruction: the instruction describing the whole trajectory
Initial Observation: the initial observation of the environment
Thought: you should always think about what to do next and why
Action: the action to take, must be one of the tools [{tool_names}]
Action Input: "Viewpoint ID", you should not choose object name or others, please only output "Viewpoint ID"
Observation: the result of the action
... (this Thought/Action/Action Input/Observation can repeat N times)
Thought: I found my target object, but I should check whether any other objects may be hidden.

or

Thought: I checked that no objects are hidden, I can stop.
Final Answer: Not found!

----

Begin!
Instruction: {action_plan}
Initial Observation: {init_observation}
Thought: I should start navigation according to the instruction, {agent_scratchpad}"""

EXPLORER = PromptTemplate("explorer", "explorer-v1", EXPLORER_TEXT, {
    "tool_descriptions": "{tool_descriptions}", "tool_names": "{tool_names}",
    "action_plan": "{action_plan}", "init_observation": "{init_observation}",
    "agent_scratchpad": "{agent_scratchpad}"})

#: The explorer's one tool, as NavGPT names it.
ACTION_MAKER = "action_maker"
ACTION_MAKER_DESCRIPTION = (
    'action_maker: moves you to an adjacent navigable viewpoint. Its input must be exactly one '
    'viewpoint ID listed under "Navigable Viewpoints" of the current observation, in double '
    'quotes, for example: Action: action_maker Action Input: "<viewpoint id>".')

#: Stop sequence for explorer calls: the environment, not the model, writes observations.
EXPLORER_STOP: tuple[str, ...] = ("\nObservation:",)

#: Markers that tell the explorer prompt apart and delimit its episode part (mock LLM).
EXPLORER_MARKER = "using the action_maker tool"
EXPLORER_BEGIN = "Begin!"


@dataclass(frozen=True)
class NavigableViewpoint:
    """One navigable neighbour as the explorer observation lists it.

    Attributes:
        viewpoint_id: the neighbour's viewpoint id.
        heading_deg: heading relative to the agent, -180..180, 0 forward, positive rightward.
        elevation_deg: elevation relative to the agent.
        distance_m: straight-line distance to the neighbour.
        free_space_m: FREE's clearance in that direction (metres before a wall or door frame),
            ``None`` when not estimated.
    """

    viewpoint_id: str
    heading_deg: float
    elevation_deg: float
    distance_m: float
    free_space_m: float | None = None


def format_explorer_observation(viewpoint_id: str, scene: str, objects: Sequence[str],
                                navigable: Sequence[NavigableViewpoint]) -> str:
    """One observation in the explorer's format (initial or after an action)::

        Current Viewpoint "vp0": a bedroom with a large bed ...
        Objects: bed, lamp, window
        Navigable Viewpoints:
        "vp1": heading 30.0, elevation 0.0, distance 2.10 m, free space 4.50 m
    """
    lines = [f'Current Viewpoint "{viewpoint_id}": {" ".join(scene.split())}',
             "Objects: " + (", ".join(objects) if objects else "none"),
             "Navigable Viewpoints:" + ("" if navigable else " none")]
    for nb in navigable:
        entry = (f'"{nb.viewpoint_id}": heading {nb.heading_deg:.1f}, '
                 f'elevation {nb.elevation_deg:.1f}, distance {nb.distance_m:.2f} m')
        if nb.free_space_m is not None:
            entry += f", free space {nb.free_space_m:.2f} m"
        lines.append(entry)
    return "\n".join(lines)


def format_scratchpad(steps: Sequence[tuple[str, str]]) -> str:
    """The ``{agent_scratchpad}`` of past steps: each is (model answer, observation after it),
    written as NavGPT does -- answer, ``Observation: ...``, then a fresh ``Thought:``."""
    return "".join(f"{answer.rstrip()}\nObservation: {observation}\nThought:"
                   for answer, observation in steps)


def build_explorer_prompt(instruction: str, init_observation: str, scratchpad: str = "", *,
                          tool_descriptions: str = ACTION_MAKER_DESCRIPTION,
                          tool_names: str = ACTION_MAKER) -> str:
    """The In-Room Explorer prompt (``EXPLORER.version``; call with ``stop=EXPLORER_STOP``)."""
    return EXPLORER.render(tool_descriptions=tool_descriptions, tool_names=tool_names,
                           action_plan=instruction, init_observation=init_observation,
                           agent_scratchpad=scratchpad)


ExplorerDecision: TypeAlias = tuple[Literal["move"], str] | tuple[Literal["found"]] \
    | tuple[Literal["not_found"]]

_FINAL_RE = re.compile(r"Final\s+Answer\s*:\s*(?P<v>[^\n]*)", re.IGNORECASE)
_INPUT_RE = re.compile(r"Action\s+Input\s*:\s*(?P<v>[^\n]*)", re.IGNORECASE)


def parse_explorer_answer(text: str, valid_viewpoints: Sequence[str] | None = None
                          ) -> ExplorerDecision:
    """``("move", viewpoint_id)``, ``("found",)`` or ``("not_found",)`` from an explorer answer.

    The first decision in the text counts (a weak model may keep writing past it). With
    ``valid_viewpoints``, a move to any other id is a ``ParseError`` (the prompt forbids
    fabricated ids).
    """
    final, move = _FINAL_RE.search(text), _INPUT_RE.search(text)
    if final and (not move or final.start() < move.start()):
        verdict = final.group("v").strip().lower()
        if re.search(r"not[\s_-]*found", verdict):
            return ("not_found",)
        if re.search(r"\bfound\b", verdict):
            return ("found",)
        raise ParseError("explorer", text, f"final answer is neither found nor not found: "
                                           f"{verdict[:60]!r}")
    if move:
        raw = move.group("v").strip()
        quoted = re.match(r"""["'`](?P<id>[^"'`]+)["'`]""", raw)
        viewpoint = (quoted.group("id") if quoted else raw.split()[0] if raw else "")
        viewpoint = viewpoint.strip().strip("\"'`")
        if not viewpoint:
            raise ParseError("explorer", text, "empty Action Input")
        if valid_viewpoints is not None and viewpoint not in valid_viewpoints:
            raise ParseError("explorer", text, f"viewpoint {viewpoint!r} is not navigable here")
        return ("move", viewpoint)
    raise ParseError("explorer", text, "no 'Action Input:' and no 'Final Answer:'")


# ---------------------------------------------------------------------------- scene summary

# Verbatim from NavGPT's nav_src/scripts/obs_summarizer.py (its default ``--sum_type list``),
# kept identical for fidelity; NavGPT ran it with gpt-3.5-turbo at temperature 0.
SCENE_SUMMARY_TEXT = """Here is a single scene view from top, down and middle:
{description}
Summarize the scene in one sentence:"""

SCENE_SUMMARY = PromptTemplate("scene-summary", "scene-summary-v1", SCENE_SUMMARY_TEXT,
                               {"description": "{description}"})

#: Marker that tells the scene-summary prompt apart (the mock LLM reads it).
SCENE_SUMMARY_MARKER = "Here is a single scene view from top, down and middle:"
#: How each caption is named in the description, in the template's order. The layout of the
#: description is ours: the caption lists NavGPT summarised are not in its repository.
SCENE_VIEWS: tuple[str, str, str] = ("Top", "Down", "Middle")


def format_scene_description(top: str, down: str, middle: str) -> str:
    """The ``{description}`` of one heading column: one named line per caption (whitespace
    folded, so a caption is one line)."""
    return "\n".join(f"{name}: {' '.join(text.split())}"
                     for name, text in zip(SCENE_VIEWS, (top, down, middle), strict=True))


def build_scene_summary_prompt(top: str, down: str, middle: str) -> str:
    """The scene-summary prompt for one heading column: its captions looking up (elevation
    +30), down (-30) and level (0); use ``SCENE_SUMMARY.version`` in the request."""
    return SCENE_SUMMARY.render(description=format_scene_description(top, down, middle))


def clean_scene_summary(text: str) -> str:
    """An answer as the cache stores it: whitespace folded to single spaces, so a summary is
    one line of an observation (a model may break its sentence)."""
    return " ".join(text.split())
