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

from agents import react
from agents.navgpt.prompts import ACTION_MAKER
from agents.react import Decision


class AnswerError(react.AnswerError):
    """An answer the navigator's format cannot be read from; ``reason`` is shown to the model."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__(text, reason, "navgpt")


_ACTION = re.compile(r"Action\s*\d*\s*:[ \t]*(?P<tool>[^\n]*)", re.IGNORECASE)
_INPUT = re.compile(r"Action\s*\d*\s*Input\s*\d*\s*:[ \t]*(?P<v>[^\n]*)", re.IGNORECASE)

MISSING_ACTION = "Invalid Format: Missing 'Action:' after 'Thought:'"
MISSING_INPUT = "Invalid Format: Missing 'Action Input:' after 'Action:'"
BOTH = ("Invalid Format: the answer has both a Final Answer and an action; give only one of "
        "them")


def parse_answer(text: str) -> Decision:
    """The decision in a navigator answer, or ``AnswerError`` (see the module docstring)."""
    final = react.FINAL.search(text)
    action = _ACTION.search(text)
    if final and action:
        raise AnswerError(text, BOTH)
    if final:
        decision = react.read_verdict(final.group("v"))
        if decision is None:
            raise AnswerError(text, f"Invalid Format: the Final Answer must be 'Found' or "
                                    f"'Not found', not {react.verdict_text(final.group('v'))}")
        return decision
    if not action:
        raise AnswerError(text, MISSING_ACTION)
    tool = action.group("tool").strip().strip("'\"`*").strip()
    if tool.lower() != ACTION_MAKER:
        raise AnswerError(text, f"{tool[:60]!r} is not a valid tool, use {ACTION_MAKER}")
    given = _INPUT.search(text, action.end())
    if not given:
        raise AnswerError(text, MISSING_INPUT)
    try:
        return react.read_viewpoint(text, given.group("v"), "navgpt")
    except react.AnswerError as e:
        raise AnswerError(text, e.reason) from None
