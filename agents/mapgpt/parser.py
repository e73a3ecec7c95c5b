"""Reading MapGPT's JSON answer: ``{"Thought": ..., "New Planning": ..., "Action": "C"}``.

``parse_answer(text, options, strict)`` returns the chosen option and the new plan, or raises:

- ``AnswerError`` (a ``cache.llm.prompts.ParseError``) when the answer cannot be read: no JSON
  object, no ``Action`` field, or an option letter that this step does not have (the agent
  re-asks with the error shown);
- ``InvalidOption`` (an ``AnswerError``) when ``Action`` names a place or a viewpoint id that is
  not one of this step's options: a made-up move, refused (the agent stays where it is).

The JSON object is found leniently (MapGPT asks GPT-4o for a JSON object, so its answers are
JSON by construction; a local model's need not be): code fences and text around the object
are ignored, a Python-dict literal with single quotes is accepted. With ``strict`` (MapGPT's ``parse_json_action`` and ``parse_json_planning``) the
fields are read by their exact names, ``Action`` must be exactly one of this step's option
letters (``str(answer["Action"])`` among them) and the plan is kept as written; without it
(this project's former reading) names match case- and space-insensitively, the plan's
whitespace is folded, and ``Action`` may also be ``"C."``, ``"C. turn left ..."``,
``"Option C"``, ``"Place 3"`` when Place 3 is an option, or an option's viewpoint id.
``planning_of(text)`` is the plan an answer carries whether or not its action is usable
(MapGPT's ``parse_json_planning``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from agents.mapgpt.prompts import NO_PLANNING, Option
from cache.llm.prompts import ParseError, load_dict


class AnswerError(ParseError):
    """An answer the agent cannot use; ``reason`` is what the re-ask shows the model."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__("mapgpt", text, reason)
        self.reason = reason


class InvalidOption(AnswerError):
    """The answer names a place or viewpoint that is not one of this step's options."""

    def __init__(self, text: str, named: str, reason: str) -> None:
        super().__init__(text, reason)
        self.named = named


@dataclass(frozen=True)
class Answer:
    """A usable answer: the chosen ``option``, the ``thought`` and the ``planning`` to carry
    to the next step (MapGPT's default when the answer has none)."""

    option: Option
    thought: str
    planning: str


def _json_objects(text: str) -> list[dict[object, object]]:
    """Every top-level ``{...}`` block that loads as a dict (JSON first, then Python)."""
    cleaned = re.sub(r"```[a-zA-Z]*", "", text)
    out: list[dict[object, object]] = []
    depth, start, quote, escape = 0, -1, "", False
    for i, ch in enumerate(cleaned):
        if quote:  # braces inside strings do not count
            if escape:
                escape = False
            elif ch == "\\":
                escape = True
            elif ch == quote:
                quote = ""
            continue
        if ch == '"' and depth > 0:
            quote = ch
        elif ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}" and depth > 0:
            depth -= 1
            if depth == 0:
                obj = load_dict(cleaned[start:i + 1])
                if obj is not None:
                    out.append(obj)
    return out


def _field(obj: dict[object, object], name: str, strict: bool = False) -> object | None:
    """Field ``name`` of ``obj``: by its exact name with ``strict`` (MapGPT's
    ``json_output[name]``), else matched case-, space-, "_"- and "-"-insensitively."""
    if strict:
        return obj.get(name)
    want = re.sub(r"[\s_-]", "", name.lower())
    for k, v in obj.items():
        if isinstance(k, str) and re.sub(r"[\s_-]", "", k.lower()) == want:
            return v
    return None


_LETTER = re.compile(r"^(?i:option\s+)?\(?([A-Z]{1,2})\)?(?:$|[\s.:,)\-])")
_PLACE = re.compile(r"^(?:go\s+to\s+)?place\s*(\d+)\b", re.IGNORECASE)


def planning_of(text: str, strict: bool = False) -> str:
    """The ``New Planning`` of an answer's JSON object (the last one with an ``Action``, else
    the last one), or MapGPT's "No plans currently." when it has none. With ``strict``
    (MapGPT's ``parse_json_planning``) the field's exact name and its text as it is; without,
    whitespace folded and an empty plan read as none."""
    objs = _json_objects(text)
    with_action = [o for o in objs if _field(o, "Action", strict) is not None]
    found = with_action or objs
    return _plan(found[-1], strict) if found else NO_PLANNING


def _plan(obj: dict[object, object], strict: bool) -> str:
    """``planning_of`` for the answer's object ``obj``."""
    planning = _field(obj, "New Planning", strict)
    if strict:
        return NO_PLANNING if planning is None else str(planning)
    plan = " ".join(str(planning).split()) if planning not in (None, "") else ""
    return plan or NO_PLANNING


def parse_answer(text: str, options: Sequence[Option], strict: bool = True) -> Answer:
    """The option an answer chooses (see the module docstring for what raises)."""
    found = _json_objects(text)
    objs = [o for o in found if _field(o, "Action", strict) is not None]
    if not objs:
        if found:
            raise AnswerError(text, "the JSON answer has no 'Action' field")
        raise AnswerError(text, "no JSON object in the answer")
    obj = objs[-1]  # a model that restates its answer means the last one
    raw = _field(obj, "Action", strict)
    by_letter = {o.letter: o for o in options}
    letters = ", ".join(by_letter)
    if strict:
        if str(raw) not in by_letter:
            raise AnswerError(text, f"'Action' must be exactly one option letter ({letters}), "
                               f"got {str(raw)[:40]!r}")
        return Answer(option=by_letter[str(raw)],
                      thought=" ".join(str(_field(obj, "Thought", True) or "").split()),
                      planning=_plan(obj, strict=True))
    action = " ".join(str(raw).split()) if not isinstance(raw, dict | list) else ""
    if not action:
        raise AnswerError(text, "'Action' is empty")
    chosen = next((o for o in options if o.viewpoint is not None and o.viewpoint == action),
                  None)
    m = _LETTER.match(action)
    place = _PLACE.match(action)
    if chosen is not None:
        pass
    elif m is not None:
        letter = m.group(1)
        if letter not in by_letter:
            raise AnswerError(text, f"option {letter!r} does not exist at this step (options: "
                               f"{letters})")
        chosen = by_letter[letter]
    elif place is not None:
        n = int(place.group(1))
        chosen = next((o for o in options if o.place == n), None)
        if chosen is None:
            raise InvalidOption(text, f"Place {n}",
                                f"Place {n} is not one of this step's options (options: "
                                f"{letters})")
    elif re.fullmatch(r"[0-9a-fA-F]{6,}", action):
        chosen = next((o for o in options if o.viewpoint == action), None)
        if chosen is None:
            raise InvalidOption(text, action,
                                f"viewpoint {action!r} is not one of this step's options "
                                f"(options: {letters})")
    else:
        raise AnswerError(text, f"'Action' must be one option letter ({letters}), got "
                           f"{action[:40]!r}")
    thought = _field(obj, "Thought")
    return Answer(option=chosen, thought=" ".join(str(thought or "").split()),
                  planning=_plan(obj, strict=False))
