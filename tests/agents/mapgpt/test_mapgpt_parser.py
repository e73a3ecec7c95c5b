"""MapGPT's answer parser: what it accepts (MapGPT's rule, an exact option letter, and the
lenient former reading), what is a parse error and what is a made-up move
(invalid_viewpoint)."""

from __future__ import annotations

import pytest

from agents.mapgpt.parser import AnswerError, InvalidOption, parse_answer, planning_of
from agents.mapgpt.prompts import NO_PLANNING, PlaceView, build_options
from cache.llm.prompts import ParseError

VP3 = "0123456789abcdef0123456789abcdef"
OPTIONS = build_options([PlaceView(3, VP3, "turn left", "a bed"),
                         PlaceView(5, "h1", "go forward", "a sofa")], decide=True, mode="text")
# A: found, B: not found, C: Place 3 (VP3), D: Place 5 (h1)


#: Answers MapGPT's parse_json_action reads too: str(answer["Action"]) is an option letter.
EXACT = [
    ('{"Thought": "t", "New Planning": "p", "Action": "C"}', "C"),
    ('```json\n{"Thought": "t", "New Planning": "p", "Action": "D"}\n```', "D"),
    ("Sure. {'Thought': 'a {brace} inside', 'New Planning': 'p', 'Action': 'A',}", "A"),
    ('{"Thought": "x", "Action": "C"} On second thought: {"Thought": "y", "Action": "D"}', "D"),
    ('{"Thought": "brace } in a string", "Action": "A"}', "A"),
]


@pytest.mark.parametrize("text, letter", EXACT)
def test_mapgpts_rule_takes_exact_letters(text: str, letter: str) -> None:
    assert parse_answer(text, OPTIONS).option.letter == letter


@pytest.mark.parametrize("action", ["B. not found", "C. turn left to Place 3", "Option D",
                                    "(C)", "Place 5", VP3, "h1", "c", " C", "E"])
def test_mapgpts_rule_refuses_anything_but_a_letter(action: str) -> None:
    with pytest.raises(AnswerError) as err:
        parse_answer(f'{{"Action": "{action}"}}', OPTIONS)
    assert not isinstance(err.value, InvalidOption)
    assert err.value.reason == ("'Action' must be exactly one option letter (A, B, C, D), got "
                                f"{action!r}")


def test_the_plan_is_read_whether_or_not_the_action_is_usable() -> None:
    # MapGPT's parse_json_planning: the exact field, its text as written, else its default
    assert planning_of('{"New Planning": " go\\n left ", "Action": "Z"}', True) == " go\n left "
    assert planning_of('{"New Planning": "", "Action": "Z"}', True) == ""
    assert planning_of('{"new planning": "p", "Action": "A"}', True) == NO_PLANNING
    assert planning_of('{"New Planning": "a"} then {"New Planning": "b", "Action": 1}',
                       True) == "b"
    assert planning_of('{"New Planning": "only"}', True) == "only"
    assert planning_of("no JSON", True) == NO_PLANNING == planning_of('{"Action": "A"}', True)
    # the former reading folds whitespace and matches the name loosely
    assert planning_of('{"New Planning": " go\\n left ", "Action": "Z"}') == "go left"
    assert planning_of('{"new_planning": "p", "Action": "A"}') == "p"
    assert planning_of('{"New Planning": "", "Action": "Z"}') == NO_PLANNING


def test_mapgpts_rule_reads_the_exact_field_names() -> None:
    # MapGPT reads json_output["Action"]: "action" is no such field (option 0 there)
    with pytest.raises(AnswerError, match="no 'Action' field"):
        parse_answer('{"Thought": "t", "action": "B"}', OPTIONS)
    assert parse_answer('{"Thought": "t", "action": "B"}', OPTIONS,
                        strict=False).option.letter == "B"


@pytest.mark.parametrize("text, letter", [
    ('{"Thought": "t", "New Planning": "p", "Action": "C"}', "C"),
    ('```json\n{"Thought": "t", "New Planning": "p", "Action": "D"}\n```', "D"),
    ("Sure. {'Thought': 'a {brace} inside', 'New Planning': 'p', 'Action': 'A',}", "A"),
    ('{"thought": "t", "new_planning": "p", "action": "B. not found"}', "B"),
    ('{"Action": "C. turn left to Place 3"}', "C"),
    ('{"Action": "Option D"}', "D"),
    ('{"Action": "(C)"}', "C"),
    ('{"Action": "Place 5"}', "D"),  # a place that is an option
    (f'{{"Action": "{VP3}"}}', "C"),  # an option's viewpoint id
    ('{"Action": "h1"}', "D"),
    # A model that restates its answer means the last one.
    ('{"Thought": "x", "Action": "C"} On second thought: {"Thought": "y", "Action": "D"}', "D"),
    ('{"Thought": "brace } in a string", "Action": "A"}', "A"),
])
def test_the_lenient_reading_accepts(text: str, letter: str) -> None:
    assert parse_answer(text, OPTIONS, strict=False).option.letter == letter


def test_fields_carried() -> None:
    text = ('{"Thought": " I see\\n a bed ", "New Planning": "Go to Place 3,\\nthen Place 5.", '
            '"Action": "C"}')
    a = parse_answer(text, OPTIONS)
    assert (a.thought, a.planning) == ("I see a bed", "Go to Place 3,\nthen Place 5.")
    assert (a.option.kind, a.option.place, a.option.viewpoint) == ("move", 3, VP3)
    assert parse_answer(text, OPTIONS, strict=False).planning == "Go to Place 3, then Place 5."
    # No plan: MapGPT's default text; an empty one is kept as MapGPT keeps it.
    assert parse_answer('{"Action": "A"}', OPTIONS).planning == NO_PLANNING
    assert parse_answer('{"Action": "A", "New Planning": ""}', OPTIONS).planning == ""
    assert parse_answer('{"Action": "A", "New Planning": ""}', OPTIONS,
                        strict=False).planning == NO_PLANNING


@pytest.mark.parametrize("text, reason", [
    ("I will go to Place 3. Action: C", "no JSON object in the answer"),
    ("", "no JSON object in the answer"),
    ('{"Thought": "t", "New Planning": "p"}', "the JSON answer has no 'Action' field"),
    ('{"Action": ""}', "'Action' is empty"),
    ('{"Action": "E"}', "option 'E' does not exist at this step (options: A, B, C, D)"),
    ('{"Action": "stop"}', "'Action' must be one option letter (A, B, C, D), got 'stop'"),
    ('{"Action": ["C"]}', "'Action' is empty"),
])
def test_parse_errors(text: str, reason: str) -> None:
    with pytest.raises(AnswerError) as err:
        parse_answer(text, OPTIONS, strict=False)
    assert not isinstance(err.value, InvalidOption)
    assert isinstance(err.value, ParseError)  # the harness's parser error type
    assert err.value.reason == reason


@pytest.mark.parametrize("text, named", [
    ('{"Action": "Place 4"}', "Place 4"),  # a place that is not an option here
    ('{"Action": "go to Place 12"}', "Place 12"),
    ('{"Action": "ffffffffffffffffffffffffffffffff"}', "ffffffffffffffffffffffffffffffff"),
])
def test_made_up_moves(text: str, named: str) -> None:
    with pytest.raises(InvalidOption) as err:
        parse_answer(text, OPTIONS, strict=False)
    assert err.value.named == named
    assert "is not one of this step's options (options: A, B, C, D)" in err.value.reason
