"""Reading the navigator's answers, as NavGPT's output parser does, plus NOT-FOUND.

An answer is either a tool call ``Action: action_maker`` / ``Action Input: "<viewpoint id>"``
or a final answer ``Final Answer: Found`` / ``Final Answer: Not found`` (``Not found!``,
``NOT-FOUND``, ... are read too). The error's ``reason`` is what the model is shown when it is
asked again (NavGPT's ``handle_parsing_errors``). The parser does not check that the id is a
candidate: an invented id is the agent's ``invalid_viewpoint``, not a format error.

``strict`` (the default, NavGPT's ``NavGPTOutputParser``): an action is read only with a
32-character hexadecimal viewpoint id (quoted or not) as its input; such a parse-able action
beside a final answer is an error, while a final answer beside an action that does not parse
is the final answer; with neither, a missing ``Action:`` or ``Action Input:`` is named, and an
input that is no such id is an error. Not strict (for worlds of other ids): any quoted id is
read, and any action line beside a final answer is an error.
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


#: NavGPT's parse-able action: any text, then an Action Input that is a 32-hex viewpoint id.
_STRICT_ACTION = re.compile(
    r"Action\s*\d*\s*:[\s]*(?P<tool>.*?)[\s]*Action\s*\d*\s*Input\s*\d*\s*:[\s]*\"?"
    r"(?P<id>[a-fA-F0-9]{32})\"?", re.DOTALL)
NOT_AN_ID = ("Invalid Format: the Action Input must be the 32-character hexadecimal ID of a "
             "navigable viewpoint")


def parse_answer(text: str, strict: bool = True) -> Decision:
    """The decision in a navigator answer, or ``AnswerError`` (see the module docstring)."""
    if strict:
        return _parse_strict(text)
    final = react.FINAL.search(text)
    action = _ACTION.search(text)
    if final and action:
        raise AnswerError(text, BOTH)
    if final:
        return _verdict(text, final)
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


def _verdict(text: str, final: re.Match[str]) -> Decision:
    decision = react.read_verdict(final.group("v"))
    if decision is None:
        raise AnswerError(text, f"Invalid Format: the Final Answer must be 'Found' or "
                                f"'Not found', not {react.verdict_text(final.group('v'))}")
    return decision


def _parse_strict(text: str) -> Decision:
    action = _STRICT_ACTION.search(text)
    final = react.FINAL.search(text)
    if action:
        if final:
            raise AnswerError(text, BOTH)
        tool = action.group("tool").strip().strip("'\"`*").strip()
        if tool.lower() != ACTION_MAKER:
            raise AnswerError(text, f"{tool[:60]!r} is not a valid tool, use {ACTION_MAKER}")
        return Decision("move", action.group("id"))
    if final:
        return _verdict(text, final)
    found = _ACTION.search(text)
    if not found:
        raise AnswerError(text, MISSING_ACTION)
    if not _INPUT.search(text, found.end()):
        raise AnswerError(text, MISSING_INPUT)
    raise AnswerError(text, NOT_AN_ID)
