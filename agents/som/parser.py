"""Reading a Set-of-Marks answer: ``Action: <mark number> | FOUND | NOT-FOUND``."""

from __future__ import annotations

import re
from dataclasses import dataclass


class AnswerError(ValueError):
    """The answer names no action (the message says what was wrong, for the re-ask)."""


@dataclass(frozen=True)
class SoMAction:
    """kind: ``mark`` (with ``mark``), ``found`` or ``not_found``."""

    kind: str
    mark: int | None = None

    def text(self) -> str:
        return f"mark {self.mark}" if self.kind == "mark" else self.kind


_ACTION = re.compile(r"^\s*\**\s*Action\s*\**\s*:\s*(?P<v>.+?)\s*$", re.IGNORECASE | re.MULTILINE)


def parse_answer(text: str) -> SoMAction:
    """The action of the last ``Action:`` line (a model may restate its choice)."""
    found = list(_ACTION.finditer(text))
    if not found:
        raise AnswerError("there is no line starting with 'Action:'")
    value = found[-1].group("v").strip().strip("\"'`*.").strip()
    norm = re.sub(r"[\s_-]+", " ", value.lower())
    if norm in ("not found", "notfound"):
        return SoMAction("not_found")
    if norm == "found":
        return SoMAction("found")
    m = re.fullmatch(r"(?:mark\s*)?#?\s*(\d{1,3})", norm)
    if m:
        return SoMAction("mark", int(m.group(1)))
    raise AnswerError(f"the action {value[:40]!r} is not a mark number, FOUND or NOT-FOUND")
