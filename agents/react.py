"""The pieces of NavGPT's ReAct answer format that every agent speaking it shares.

An answer is a tool call, ``Action: action_maker`` then ``Action Input: "<viewpoint id>"``, or
a final answer, ``Final Answer: Found`` / ``Final Answer: Not found!``. NavGPT's navigator
(``agents.navgpt.parser``) and ROAM's in-room explorer (``agents.roam.parser``) differ in what
they accept around these pieces (NavGPT refuses an answer holding both; ROAM takes the first
decision), not in how a piece is read, which lives here.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from cache.llm.prompts import ParseError

FINAL = re.compile(r"Final\s*Answer\s*:\s*(?P<v>[^\n]*)", re.IGNORECASE)
_QUOTED = re.compile(r"""^["'`](?P<id>[^"'`\n]+)["'`]""")

EMPTY_INPUT = "Invalid Format: empty 'Action Input:'; give a viewpoint ID in double quotes"


class AnswerError(ParseError):
    """An answer whose format cannot be read; ``reason`` is what the model is shown when it
    is asked again (NavGPT's ``handle_parsing_errors``)."""

    def __init__(self, text: str, reason: str, who: str = "react") -> None:
        self.reason = reason
        super().__init__(who, text, reason)


@dataclass(frozen=True)
class Decision:
    """A parsed answer: ``move`` (with ``viewpoint``), ``found`` or ``not_found``."""

    kind: Literal["move", "found", "not_found"]
    viewpoint: str | None = None

    def describe(self) -> str:
        return f'move "{self.viewpoint}"' if self.kind == "move" else self.kind


def read_verdict(value: str) -> Decision | None:
    """A final answer's value (``Found``, ``Not found!``, ``NOT-FOUND``, ...), or None."""
    verdict = value.strip().strip("'\"`*.!").lower()
    if re.match(r"not[\s_-]*found\b", verdict):
        return Decision("not_found")
    if re.match(r"found\b", verdict):
        return Decision("found")
    return None


def verdict_text(value: str) -> str:
    """The final answer's value as an error message quotes it."""
    return repr(value.strip().strip("'\"`*.!").lower()[:60])


def format_scratchpad(entries: Sequence[tuple[str, str]], max_chars: int) -> str:
    """Past steps as the ReAct format writes them -- answer, ``Observation: ...``, a fresh
    ``Thought: `` -- within ``max_chars`` characters (NavGPT's scratchpad cap): the oldest
    steps are dropped whole, the latest is always kept."""
    parts = [f"{answer.strip()}\nObservation: {observation}\nThought: "
             for answer, observation in entries]
    kept: list[str] = []
    size = 0
    for part in reversed(parts):
        if kept and size + len(part) > max_chars:
            break
        kept.append(part)
        size += len(part)
    return "".join(reversed(kept))


def read_viewpoint(text: str, raw: str, who: str) -> Decision:
    """The move an ``Action Input:`` value names (quoted or bare; the parser does not check
    that it is a candidate: an invented id is the agent's ``invalid_viewpoint``)."""
    raw = raw.strip()
    quoted = _QUOTED.match(raw)
    viewpoint = (quoted.group("id") if quoted else (raw.split()[0] if raw else "")).strip()
    viewpoint = viewpoint.strip("\"'`")
    if not viewpoint:
        raise AnswerError(text, EMPTY_INPUT, who)
    return Decision("move", viewpoint)
