"""NavGPT's three prompts, in our own words, with a NOT-FOUND final answer, and the observation
text they carry.

NavGPT (``nav_src/prompt/planner_prompt.py``) has an ACTION PLANNER (the instruction turned into
numbered steps, once per episode), a HISTORY summariser (after each move: the history updated
with the action taken and the new observation) and the navigator itself, a ReAct loop
``Thought / Action: action_maker / Action Input: "<viewpoint id>" / Observation`` that ends with
a ``Final Answer``. The VLN-NF version (paper, Sec. 5) adds the explicit ``Final Answer: Not
found`` and answers ``Final Answer: Found`` only when the target is visible; the agent, not the
model, grounds the object. Each template has a version that goes into the LLM cache key: edit a
text and bump its version.

The observation is NavGPT's relative-angle format (``observation.summarise``)::

    Current Viewpoint "vp0":
    Front, range (left 22.50 to right 22.50):
    'a kitchen with a stove and a sink'
    Front Objects in 3m: {'stove': 'right 5.10, 1.52m'}
    Front Navigable Viewpoints: {'vp1': 'right 3.00, 2.10m, free space 3.30m'}
    ... (seven more directions)
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

from agents.navgpt.observation import Direction, NavigableViewpoint, ViewpointSummary
from agents.surroundings import SeenObject, left_right
from cache.llm.prompts import PromptTemplate

#: The navigator's one tool, as NavGPT names it.
ACTION_MAKER = "action_maker"
FOUND_ANSWER = "Final Answer: Found"
NOT_FOUND_ANSWER = "Final Answer: Not found"
#: The environment, not the model, writes observations.
STOP: tuple[str, ...] = ("\nObservation:",)

# ------------------------------------------------------------------------------ planner

PLAN_MARKER = "Break the instruction into a numbered list of action steps"
PLAN_TEXT = """Here is a navigation instruction: {instruction}

Break the instruction into a numbered list of action steps, each with a short description of what to do and what to look for, in this format:
Action plan:
1. first step
2. second step
...

Action plan:"""
PLAN = PromptTemplate("navgpt-plan", "navgpt-plan-v1", PLAN_TEXT,
                      {"instruction": "{instruction}"})

# ------------------------------------------------------------------------------ history

HISTORY_MARKER = "rewrite the navigation history so that it includes the action"
HISTORY_TEXT = """You are an agent navigating an indoor environment. You have just reached a new viewpoint. You are given the navigation history so far, the action you just took and what you observe now.

Evaluate the new observation against the history, then rewrite the navigation history so that it includes the action and the new observation. Keep it short.

History: {history}
Previous action: {previous_action}
Observation: {observation}
Updated history:"""
HISTORY = PromptTemplate("navgpt-history", "navgpt-history-v1", HISTORY_TEXT, {
    "history": "{history}", "previous_action": "{previous_action}",
    "observation": "{observation}"})

# ------------------------------------------------------------------------------ navigator

#: Only the navigator's prompt says this (the mock LLM recognises the prompt by it).
EXPLORER_MARKER = ("For each direction the observation lists its scene description, the "
                   "objects within 3 meters and the navigable viewpoints.")
TOOL_DESCRIPTION = (
    f'{ACTION_MAKER}: moves you to an adjacent navigable viewpoint. Its input is the ID of one '
    'viewpoint listed under "Navigable Viewpoints" in the current observation, in double '
    'quotes, for example:\n'
    f'Action: {ACTION_MAKER}\nAction Input: "<viewpoint id>"')

EXPLORER_SYSTEM_TEXT = """You are an embodied agent that follows a natural-language instruction in an indoor environment (Vision-and-Language Navigation). You move between the fixed viewpoints of a navigation graph. The instruction names a room and an object in it, but the object may not be there: then you must say so.

At the start you get the instruction, its action plan and the initial observation. Then, at each step, you see your past steps (your Thought, Action, Action Input and the Observation that followed, after the "Begin!" line) and the observation of your current viewpoint. {marker} The eight directions are each 45 degrees wide: Front, Front Right, Right, Rear Right, Rear, Rear Left, Left and Front Left. Angles run from -180 to 180 degrees: 0 is straight ahead, "right 90" is to your right, "left 90" to your left, "right 180" or "left 180" behind you. Distances are in meters.{free_text}

At each step, decide:
(1) Is the target object of the instruction visible in the current observation, named in a scene description or listed among the objects? Only then stop with '{found}'.
(2) If not, move on with the {tool} tool to a navigable viewpoint of the current observation. Prefer viewpoints you have not visited yet: compare their IDs with the Action Inputs of your past steps.
(3) If you are in the room of the instruction, have explored it (no unvisited viewpoint left there) and the target object is nowhere to be seen, it is not there: stop with '{not_found}'.
Show your reasoning in the Thought section.

Your tool:
{tool_description}
Never invent a viewpoint ID.

----
Follow exactly this format:

Instruction: the instruction to follow
Action plan: the instruction divided into steps
Initial Observation: what you observe at the start
Thought: what you should do next, and why
Action: the tool to use, one of [{tool}]
Action Input: "Viewpoint ID"
Observation: what you observe after the action
... (Thought/Action/Action Input/Observation repeat as often as needed)
Thought: I can see the target object of the instruction.
{found}

or

Thought: I have explored the target room and the target object is not in it.
{not_found}
----"""

EXPLORER_USER_TEXT = """Begin!
Instruction: {instruction}
Action plan: {action_plan}
Initial Observation: {init_observation}
Thought: I should start navigation according to the instruction, {agent_scratchpad}{constraint}"""

EXPLORER_SYSTEM = PromptTemplate("navgpt-explorer-system", "navgpt-explorer-v1",
                                 EXPLORER_SYSTEM_TEXT, {
                                     "marker": "{marker}", "found": "{found}",
                                     "not_found": "{not_found}", "tool": "{tool}",
                                     "tool_description": "{tool_description}",
                                     "free_text": "{free_text}"})
EXPLORER_USER = PromptTemplate("navgpt-explorer-user", "navgpt-explorer-v1",
                               EXPLORER_USER_TEXT, {
                                   "instruction": "{instruction}",
                                   "action_plan": "{action_plan}",
                                   "init_observation": "{init_observation}",
                                   "agent_scratchpad": "{agent_scratchpad}",
                                   "constraint": "{constraint}"})
#: Goes into every navigator call's cache key (both halves share it: bump it on any edit).
EXPLORER_VERSION = "navgpt-explorer-v1"

#: Introduces the allowed answers in choice-constrained mode (the mock reads it).
CONSTRAINED_MARKER = "Answer with exactly one of these allowed answers and nothing else:"
NO_MOVES_LEFT = ("You have no moves left: give your Final Answer now.")


def move_answer(viewpoint: str) -> str:
    """The navigator's move answer for a viewpoint, as a constrained choice."""
    return f'Action: {ACTION_MAKER}\nAction Input: "{viewpoint}"'


def allowed_answers(candidates: Sequence[str], can_move: bool = True) -> tuple[str, ...]:
    """The choices of a constrained call: a move to each candidate, then the two final
    answers (only the final answers when no move is left)."""
    moves = tuple(move_answer(c) for c in candidates) if can_move else ()
    return (*moves, FOUND_ANSWER, NOT_FOUND_ANSWER)


#: What the navigator is told of FREE when its observation shows it (``use_free``).
FREE_TEXT = (' "free space" is how far the floor extends towards a viewpoint before a wall or a '
             'door frame: more free space means more room left to explore.')


@functools.cache  # one text per use_free, the same for every call of a run
def explorer_system(use_free: bool) -> str:
    """The system prompt; ``use_free`` (no default: NavGPT's is False, ROAM's explorer's
    True) adds what the agent is told of FREE."""
    return EXPLORER_SYSTEM.render(marker=EXPLORER_MARKER, found=FOUND_ANSWER,
                                  not_found=NOT_FOUND_ANSWER, tool=ACTION_MAKER,
                                  tool_description=TOOL_DESCRIPTION,
                                  free_text=FREE_TEXT if use_free else "")


def explorer_user(instruction: str, action_plan: str, init_observation: str,
                  scratchpad: str, choices: Sequence[str] = (), note: str = "") -> str:
    """The episode half of the navigator prompt. ``choices``: the allowed answers of a
    constrained call (listed after the scratchpad); ``note``: a line for the model (no moves
    left)."""
    constraint = ""
    if note:
        constraint += f"\n\n{note}"
    if choices:
        constraint += "\n\n" + CONSTRAINED_MARKER + "\n" + "\n\n".join(choices)
    return EXPLORER_USER.render(instruction=" ".join(instruction.split()),
                                action_plan=action_plan.strip(),
                                init_observation=init_observation,
                                agent_scratchpad=scratchpad, constraint=constraint)


def build_plan_prompt(instruction: str) -> str:
    return PLAN.render(instruction=" ".join(instruction.split()))


def build_history_prompt(history: str, previous_action: str, observation: str) -> str:
    return HISTORY.render(history=history, previous_action=previous_action,
                          observation=observation)


# ------------------------------------------------------------------------------ observation


def _object_entry(o: SeenObject) -> str:
    where = left_right(o.heading_deg)
    dist = "distance unknown" if o.distance_m is None else f"{o.distance_m:.2f}m"
    return f"{o.label!r}: '{where}, {dist}'"


def _navigable_entry(n: NavigableViewpoint, free_available: bool) -> str:
    desc = f"{left_right(n.heading_deg)}, {n.distance_m:.2f}m"
    if n.free_m is not None:
        desc += f", free space {n.free_m:.2f}m"
    elif free_available:
        desc += ", free space unknown"
    return f"{n.viewpoint!r}: '{desc}'"


def format_direction(d: Direction, summary: ViewpointSummary) -> str:
    lines = [f"{d.name}, range ({left_right(d.low_deg)} to {left_right(d.high_deg)}):"]
    if d.captions is None:
        lines.append("(scene description unavailable)")
    else:
        lines.append("; ".join(repr(c) for c in d.captions))
    if summary.object_note is not None:
        lines.append(f"{d.name} Objects in 3m: unavailable")
    else:
        body = ", ".join(_object_entry(o) for o in d.objects)
        lines.append(f"{d.name} Objects in 3m: " + ("{" + body + "}" if body else "None"))
    free_available = summary.free_shown and summary.free_note is None
    body = ", ".join(_navigable_entry(n, free_available) for n in d.navigable)
    lines.append(f"{d.name} Navigable Viewpoints: " + ("{" + body + "}" if body else "None"))
    return "\n".join(lines)


def format_observation(summary: ViewpointSummary) -> str:
    """The full observation of a viewpoint (the module docstring shows its form). A kind the
    cache does not have is said to be unavailable, with the reason, never made up."""
    parts = [f'Current Viewpoint "{summary.viewpoint}":']
    parts += [format_direction(d, summary) for d in summary.directions]
    if summary.caption_note is not None:
        parts.append(f"Scene descriptions are unavailable: {summary.caption_note}.")
    if summary.object_note is not None:
        parts.append(f"Object detections are unavailable: {summary.object_note}.")
    if summary.free_shown and summary.free_note is not None:
        parts.append(f"Free space (FREE clearance) is unavailable: {summary.free_note}.")
    if not summary.navigable:
        parts.append("There is no navigable viewpoint from here.")
    return "\n".join(parts)


def format_scene(summary: ViewpointSummary) -> str:
    """A short scene description for the history: each direction's caption."""
    if summary.caption_note is not None:
        return f"unknown (scene descriptions are unavailable: {summary.caption_note})"
    return "; ".join(f"{d.name}: {' / '.join(d.captions or ())}" for d in summary.directions)


def initial_history(summary: ViewpointSummary) -> str:
    """NavGPT's first history entry (no model call)."""
    return (f'Navigation started at viewpoint "{summary.viewpoint}", no actions taken yet. '
            f"Scene from the viewpoint: {format_scene(summary)}")


def template_history(previous: str, previous_action: str, summary: ViewpointSummary) -> str:
    """The history without the summariser (NavGPT's ``get_history``): the action and the new
    scene, appended."""
    return (f"{previous}\n{previous_action} Now at viewpoint \"{summary.viewpoint}\". "
            f"Scene from the viewpoint: {format_scene(summary)}")


def turn_description(old_heading_deg: float, new_heading_deg: float, viewpoint: str) -> str:
    """NavGPT's description of a move: the turn, then where it led."""
    from agents.surroundings import wrap_deg

    turned = wrap_deg(new_heading_deg - old_heading_deg)
    return (f"Turned heading direction {turned:.2f} degrees from "
            f"{left_right(wrap_deg(old_heading_deg))} to {left_right(wrap_deg(new_heading_deg))} "
            f'and moved to viewpoint "{viewpoint}".')


