"""Reading the In-Room Explorer's answers (the paper's NavGPT format).

An answer is a tool call ``Action: action_maker`` / ``Action Input: "<viewpoint id>"`` or a
final answer ``Final Answer: Not found!`` (``Not found``, ``NOT-FOUND``, ... too). As
``cache.llm.prompts.parse_explorer_answer`` reads it, the first decision in the text counts (a
weak model may keep writing past it). ``Final Answer: Found`` is read as ``found`` -- the agent
refuses it unless the detector confirms (FOUND is the detector's decision in ROAM). The parser
does not check that the id is a candidate: an invented id is the agent's ``invalid_viewpoint``.
An unreadable answer raises ``AnswerError`` whose ``reason`` is shown to the model when it is
asked again.
"""

from __future__ import annotations

import re

from agents import react
from agents.react import Decision


class AnswerError(react.AnswerError):
    """An answer the explorer's format cannot be read from; ``reason`` is shown to the model."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__(text, reason, "roam explorer")


_INPUT = re.compile(r"Action\s*Input\s*:[ \t]*(?P<v>[^\n]*)", re.IGNORECASE)

MISSING = ("Invalid Format: give either 'Action: action_maker' with 'Action Input: "
           "\"<viewpoint id>\"', or 'Final Answer: Not found!'")


def parse_answer(text: str) -> Decision:
    """The first decision in an explorer answer, or ``AnswerError``."""
    final, given = react.FINAL.search(text), _INPUT.search(text)
    if final and (given is None or final.start() < given.start()):
        decision = react.read_verdict(final.group("v"))
        if decision is None:
            raise AnswerError(text, f"Invalid Format: the Final Answer must be 'Not found!', "
                                    f"not {react.verdict_text(final.group('v'))}")
        return decision
    if given is None:
        raise AnswerError(text, MISSING)
    try:
        return react.read_viewpoint(text, given.group("v"), "roam explorer")
    except react.AnswerError as e:
        raise AnswerError(text, e.reason) from None
