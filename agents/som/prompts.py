"""The Set-of-Marks prompt: the instruction, the marked places, the marked views as images.

Set-of-Mark prompting (Yang et al., 2023) draws numbered marks on an image and lets a VLM
answer by number. Here each navigable neighbour is a red numbered circle at its projected
position in the views; the VLM answers with a mark number, FOUND or NOT-FOUND (paper, Sec. 5:
"we overlay candidate viewpoints with red markers and numeric labels, and query Gemini to
select the next action (navigate, stop/FOUND, or NOT-FOUND)"). It is captioning-free: no
caption or detection is written into the prompt; a short legend gives each mark's direction
and distance, as a VLM looking at the marked views would read them off.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

#: Bumped whenever the text below changes (it is in every cache key).
PROMPT_VERSION = "som-v1"

#: The one sentence only this prompt contains (the mock LLM recognises it by it).
MARKER = "Red circles with white numbers mark the places you can move to next."

SYSTEM = f"""You are a robot in a house, following a person's instruction to find an object.
At every step you receive photographs of what is around you. {MARKER}
The person may be wrong: the object the instruction names may not be in the room it describes, or anywhere. Look through that room before deciding.
- If you see the object the instruction names, answer FOUND.
- If you have looked through the room the instruction describes and the object is not there, answer NOT-FOUND.
- Otherwise move on: answer with the number of one marked place.
Answer in exactly this format, and nothing after it:
Thought: <what you see, and why you choose your action>
Action: <a mark number, FOUND or NOT-FOUND>"""


@dataclass(frozen=True)
class MarkInfo:
    """One marked place: its number, direction (degrees, + right) and distance (m)."""

    number: int
    heading_deg: float
    distance_m: float
    visited: bool


def side(heading_deg: float) -> str:
    """``straight ahead``, ``40 degrees right``, ``behind you`` ..."""
    h = (heading_deg + 180.0) % 360.0 - 180.0
    if abs(h) < 7.5:
        return "straight ahead"
    if abs(h) > 172.5:
        return "behind you"
    return f"{abs(h):.0f} degrees {'right' if h > 0 else 'left'}"


def view_name(rel_deg: float) -> str:
    """A view direction relative to the agent: front, front right, right, ..."""
    names = ("front", "front right", "right", "rear right", "rear", "rear left", "left",
             "front left")
    return names[round((rel_deg % 360.0) / 45.0) % 8]


def legend(marks: Sequence[MarkInfo]) -> str:
    if not marks:
        return "Marked places: none (you cannot move from here)."
    lines = ["Marked places:"]
    for m in marks:
        lines.append(f"Mark {m.number}: {side(m.heading_deg)}, {m.distance_m:.1f} m away"
                     + (" (visited)" if m.visited else ""))
    return "\n".join(lines)


def step_text(instruction: str, step: int, steps_left: int, history: Sequence[str],
              marks: Sequence[MarkInfo]) -> str:
    """The text that goes before the images."""
    lines = [f"Instruction: {' '.join(instruction.split())}",
             f"Step {step}; moves left: {steps_left}."]
    lines.append("Your previous actions: " + ("; ".join(history) if history else "none") + ".")
    lines.append(legend(marks))
    if steps_left <= 0:
        lines.append("You have no moves left: answer FOUND or NOT-FOUND.")
    return "\n".join(lines)


def image_caption(k: int, rel_deg: float, marks: Sequence[int]) -> str:
    shown = f", marks {', '.join(map(str, marks))}" if marks else ""
    return f"Image {k} (looking {view_name(rel_deg)}{shown}):"


CLOSING = "What is your action?"


def retry_text(error: str, allowed: str) -> str:
    return (f"Your answer could not be used: {error}. Answer again in the format "
            f"'Thought: ...' then 'Action: ...', where the action is {allowed}.")


def allowed_text(numbers: Sequence[int]) -> str:
    if not numbers:
        return "FOUND or NOT-FOUND"
    return f"one of the mark numbers {', '.join(map(str, numbers))}, FOUND or NOT-FOUND"


def choices(numbers: Sequence[int]) -> tuple[str, ...]:
    """The allowed answers of a choice-constrained call."""
    return (*(f"Action: {n}" for n in numbers), "Action: FOUND", "Action: NOT-FOUND")


def degrees(rad: float) -> float:
    return math.degrees(rad)
