"""How the mock LLM answers the Set-of-Marks prompt.

The mock cannot see the images (it reads only the prompt's text), so it acts on the legend:
it moves to unvisited marks (the farthest one when its commonsense draw says so: more room to
look), says NOT-FOUND once it has made its profile's minimum of moves and either every mark is
visited or its stop draw fires, and says FOUND only by a small draw (``1 - thoroughness`` of
10%): a blind VLM. Malformed answers and invented mark numbers come at the profile's error
rate.
"""

from __future__ import annotations

import re

from agents.som.prompts import MARKER
from cache.llm.mock_kit import MockDraw, MockProfile, prompt_reader

_MARK = re.compile(r"^Mark (\d+): [^\n]*?([0-9.]+) m away( \(visited\))?$", re.MULTILINE)


@prompt_reader("som", MARKER)
def answer(prompt: str, profile: MockProfile, draw: MockDraw) -> str:
    # The step's own text starts at its last "Instruction:" line.
    step = prompt[prompt.rfind("Instruction:"):]
    marks = [(int(n), float(d), bool(v)) for n, d, v in _MARK.findall(step)]
    moves = step.count("moved to mark")
    no_moves = "You have no moves left" in step
    failure = draw.failure(profile)
    if failure == "malformed":
        return "Thought: the pictures are hard to read.\nI think I should keep going."
    if failure == "invented":
        return f"Thought: that way looks open.\nAction: {len(marks) + 7}"
    if draw.uniform("found") < 0.1 * (1.0 - profile.thoroughness):
        return "Thought: I believe I can see the object in one of the images.\nAction: FOUND"
    unvisited = [m for m in marks if not m[2]]
    enough = moves >= profile.min_moves()
    if no_moves or not marks or (enough and (not unvisited
                                             or draw.uniform("stop") < profile.stop_bias)):
        return ("Thought: I have looked around this part of the house and the object is not "
                "here.\nAction: NOT-FOUND")
    pool = unvisited or marks
    if draw.uniform("commonsense") < profile.commonsense:
        number = max(pool, key=lambda m: (m[1], -m[0]))[0]
        why = "it is the farthest unexplored place"
    else:
        number = pool[0][0]
        why = "it is the first place I have not been to"
    return f"Thought: I do not see the object yet; mark {number} because {why}.\nAction: {number}"
