"""Reading the navigator's answers, as NavGPT's output parser does, plus NOT-FOUND.

An answer is either a tool call ``Action: action_maker`` / ``Action Input: "<viewpoint id>"``
or a final answer ``Final Answer: Found`` / ``Final Answer: Not found`` (``Not found!``,
``NOT-FOUND``, ... are read too). As in NavGPT, an answer with both a final answer and a tool
call is an error, and so is one with neither; the error's ``reason`` is what the model is shown
when it is asked again (NavGPT's ``handle_parsing_errors``). The parser does not check that the
id is a candidate: an invented id is the agent's ``invalid_viewpoint``, not a format error.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from agents.navgpt.prompts import ACTION_MAKER
from harness.prompts import ParseError


class AnswerError(ParseError):
    """An answer the navigator's format cannot be read from; ``reason`` is shown to the model."""

    def __init__(self, text: str, reason: str) -> None:
        self.reason = reason
        super().__init__("navgpt", text, reason)


@dataclass(frozen=True)
class Decision:
    """A parsed answer: ``move`` (with ``viewpoint``), ``found`` or ``not_found``."""

    kind: Literal["move", "found", "not_found"]
    viewpoint: str | None = None

    def describe(self) -> str:
        return f'move "{self.viewpoint}"' if self.kind == "move" else self.kind


_FINAL = re.compile(r"Final\s*Answer\s*:\s*(?P<v>[^\n]*)", re.IGNORECASE)
_ACTION = re.compile(r"Action\s*\d*\s*:[ \t]*(?P<tool>[^\n]*)", re.IGNORECASE)
_INPUT = re.compile(r"Action\s*\d*\s*Input\s*\d*\s*:[ \t]*(?P<v>[^\n]*)", re.IGNORECASE)
_QUOTED = re.compile(r"""^["'`](?P<id>[^"'`\n]+)["'`]""")

MISSING_ACTION = "Invalid Format: Missing 'Action:' after 'Thought:'"
MISSING_INPUT = "Invalid Format: Missing 'Action Input:' after 'Action:'"
BOTH = ("Invalid Format: the answer has both a Final Answer and an action; give only one of "
        "them")


def parse_answer(text: str) -> Decision:
    """The decision in a navigator answer, or ``AnswerError`` (see the module docstring)."""
    final = _FINAL.search(text)
    action = _ACTION.search(text)
    if final and action:
        raise AnswerError(text, BOTH)
    if final:
        verdict = final.group("v").strip().strip("'\"`*.!").lower()
        if re.match(r"not[\s_-]*found\b", verdict):
            return Decision("not_found")
        if re.match(r"found\b", verdict):
            return Decision("found")
        raise AnswerError(text, f"Invalid Format: the Final Answer must be 'Found' or "
                                f"'Not found', not {verdict[:60]!r}")
    if not action:
        raise AnswerError(text, MISSING_ACTION)
    tool = action.group("tool").strip().strip("'\"`*").strip()
    if tool.lower() != ACTION_MAKER:
        raise AnswerError(text, f"{tool[:60]!r} is not a valid tool, use {ACTION_MAKER}")
    given = _INPUT.search(text, action.end())
    if not given:
        raise AnswerError(text, MISSING_INPUT)
    raw = given.group("v").strip()
    quoted = _QUOTED.match(raw)
    viewpoint = (quoted.group("id") if quoted else (raw.split()[0] if raw else "")).strip()
    viewpoint = viewpoint.strip("\"'`")
    if not viewpoint:
        raise AnswerError(text, "Invalid Format: empty 'Action Input:'; give a viewpoint ID "
                                "in double quotes")
    return Decision("move", viewpoint)
