"""Reading the In-Room Explorer's answers (the paper's NavGPT format).

An answer is a tool call ``Action: action_maker`` / ``Action Input: "<viewpoint id>"`` or a
final answer ``Final Answer: Not found!`` (``Not found``, ``NOT-FOUND``, ... too). As
``harness.prompts.parse_explorer_answer`` reads it, the first decision in the text counts (a
weak model may keep writing past it). ``Final Answer: Found`` is read as ``found`` -- the agent
refuses it unless the detector confirms (FOUND is the detector's decision in ROAM). The parser
does not check that the id is a candidate: an invented id is the agent's ``invalid_viewpoint``.
An unreadable answer raises ``AnswerError`` whose ``reason`` is shown to the model when it is
asked again.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from harness.prompts import ParseError


class AnswerError(ParseError):
    """An answer the explorer's format cannot be read from; ``reason`` is shown to the model."""

    def __init__(self, text: str, reason: str) -> None:
        self.reason = reason
        super().__init__("roam explorer", text, reason)


@dataclass(frozen=True)
class Decision:
    """A parsed answer: ``move`` (with ``viewpoint``), ``found`` or ``not_found``."""

    kind: Literal["move", "found", "not_found"]
    viewpoint: str | None = None

    def describe(self) -> str:
        return f'move "{self.viewpoint}"' if self.kind == "move" else self.kind


_FINAL = re.compile(r"Final\s*Answer\s*:\s*(?P<v>[^\n]*)", re.IGNORECASE)
_INPUT = re.compile(r"Action\s*Input\s*:[ \t]*(?P<v>[^\n]*)", re.IGNORECASE)
_QUOTED = re.compile(r"""^["'`](?P<id>[^"'`\n]+)["'`]""")

MISSING = ("Invalid Format: give either 'Action: action_maker' with 'Action Input: "
           "\"<viewpoint id>\"', or 'Final Answer: Not found!'")
EMPTY_INPUT = "Invalid Format: empty 'Action Input:'; give a viewpoint ID in double quotes"


def parse_answer(text: str) -> Decision:
    """The first decision in an explorer answer, or ``AnswerError``."""
    final, given = _FINAL.search(text), _INPUT.search(text)
    if final and (given is None or final.start() < given.start()):
        verdict = final.group("v").strip().strip("'\"`*.!").lower()
        if re.match(r"not[\s_-]*found\b", verdict):
            return Decision("not_found")
        if re.match(r"found\b", verdict):
            return Decision("found")
        raise AnswerError(text, f"Invalid Format: the Final Answer must be 'Not found!', not "
                                f"{verdict[:60]!r}")
    if given is None:
        raise AnswerError(text, MISSING)
    raw = given.group("v").strip()
    quoted = _QUOTED.match(raw)
    viewpoint = (quoted.group("id") if quoted else (raw.split()[0] if raw else "")).strip()
    viewpoint = viewpoint.strip("\"'`")
    if not viewpoint:
        raise AnswerError(text, EMPTY_INPUT)
    return Decision("move", viewpoint)
