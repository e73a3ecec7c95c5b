"""Prompt templates (paper appendix) and the parsers of their answers."""

from __future__ import annotations

import ast
import re

import pytest
from where import REPO

from cache.llm.prompts import (
    EXPLORER,
    LANDMARK,
    REWRITER,
    NavigableViewpoint,
    ParseError,
    PromptTemplate,
    build_explorer_prompt,
    build_landmark_prompt,
    build_rewriter_prompt,
    format_explorer_observation,
    format_scratchpad,
    parse_explorer_answer,
    parse_landmark_answer,
    parse_rewriter_answer,
)

# shared/ lies beside the checkout (here and in CI's fresh clone).
PAPER = REPO.parent / "shared" / "paper" / "vln-nf.tex"


def _paper_listing(caption: str) -> str:
    tex = PAPER.read_text(encoding="utf-8")
    m = re.search(r"\\begin\{lstlisting\}\[language=, caption=\{" + re.escape(caption)
                  + r"\}\]\n(.*?)\\end\{lstlisting\}", tex, flags=re.DOTALL)
    assert m, caption
    return m.group(1)


@pytest.mark.skipif(not PAPER.exists(), reason="the paper source is not beside the checkout")
def test_templates_are_the_papers_verbatim() -> None:
    # The listing's blank line before \end{lstlisting} is layout, not prompt.
    assert REWRITER.text == _paper_listing("Prompt for the Rewriter").rstrip("\n") + "\n"
    explorer = _paper_listing("Prompt for the In-Room Explorer")
    # The listing closes with the triple quote of the Python string it was copied from.
    assert explorer.rstrip("\n").endswith('"""')
    assert EXPLORER.text == explorer.rstrip("\n")[:-3]


def test_versions_are_distinct_and_slots_declared() -> None:
    assert len({REWRITER.version, LANDMARK.version, EXPLORER.version}) == 3
    assert set(EXPLORER.slots) == {"tool_descriptions", "tool_names", "action_plan",
                                   "init_observation", "agent_scratchpad"}
    assert REWRITER.slots == {"inputs": "___inputs___"}


def test_render_is_single_pass_and_strict() -> None:
    t = PromptTemplate("t", "t-v1", "A={a} B={b}", {"a": "{a}", "b": "{b}"})
    assert t.render(a="{b}", b="x") == "A={b} B=x"  # a value quoting a slot stays as it is
    with pytest.raises(ValueError, match="missing"):
        t.render(a="1")
    with pytest.raises(ValueError, match="unknown"):
        t.render(a="1", b="2", c="3")


def _render_by_substitution(t: PromptTemplate, **values: str) -> str:
    """What render did before it cut the text once: one regular-expression pass per call."""
    by_token = {t.slots[name]: str(value) for name, value in values.items()}
    pattern = re.compile("|".join(re.escape(k) for k in sorted(by_token, key=len,
                                                                 reverse=True)))
    return pattern.sub(lambda m: by_token[m.group(0)], t.text)


def test_render_from_the_cut_text_is_the_substitution() -> None:
    # a token that begins another (the longer wins), repeated tokens, tokens at both ends,
    # two slots sharing a token, and values quoting tokens
    t = PromptTemplate("t", "t-v1", "$a$ab-$a$a [$ab]$b", {"a": "$a", "ab": "$ab", "b": "$b",
                                                            "c": "$b"})
    for values in ({"a": "1", "ab": "2", "b": "3", "c": "4"},
                   {"a": "$ab", "ab": "$a", "b": "", "c": "$b"}):
        assert t.render(**values) == _render_by_substitution(t, **values)
    from agents.navgpt.prompts import EXPLORER_SYSTEM, EXPLORER_USER
    for template in (REWRITER, LANDMARK, EXPLORER, EXPLORER_SYSTEM, EXPLORER_USER):
        values = {name: f"<{name} {{agent_scratchpad}} {t}>"
                  for name, t in template.slots.items()}
        assert template.render(**values) == _render_by_substitution(template, **values)


def test_rewriter_prompt_inputs_are_python_literals() -> None:
    prompt = build_rewriter_prompt("Go to the kid's bedroom and make the bed", "bed",
                                   ["bed", "lamp"])
    block = prompt.split("Now it is your turn:")[1].split("outputs:")[0]
    block = block[block.index("{"):block.rindex("}") + 1]
    assert ast.literal_eval(block) == {"instruction": "Go to the kid's bedroom and make the bed",
                                       "target_object": "bed", "avoid_objects": ["bed", "lamp"]}
    assert "___inputs___" not in prompt


@pytest.mark.parametrize("text", [
    "{'new_target_object': 'the mirror', 'new_instruction': 'Go and take the mirror'}",
    '{"new_target_object": "the mirror", "new_instruction": "Go and take the mirror"}',
    "outputs:\n{\n    'new_target_object': 'the mirror',\n"
    "    'new_instruction': 'Go and take the mirror',\n}\nexplanation: ...",
    "```json\n{\"new_target_object\": \"the mirror\", \"new_instruction\": "
    "\"Go and take the mirror\"}\n```",
    "'new_target_object': 'the mirror',\n'new_instruction': 'Go and take the mirror',",
])
def test_parse_rewriter_accepts_json_and_python_dicts(text: str) -> None:
    assert parse_rewriter_answer(text) == ("the mirror", "Go and take the mirror")


def test_parse_rewriter_keeps_apostrophes() -> None:
    text = "{'new_target_object': 'the vase', 'new_instruction': \"Go to the kid's room and move the vase\"}"
    assert parse_rewriter_answer(text) == ("the vase", "Go to the kid's room and move the vase")


@pytest.mark.parametrize("text", [
    "I think a mirror would be nice.",
    "{'new_target_object': 'the mirror'}",
    "{'new_target_object': '', 'new_instruction': 'Go'}",
    "",
])
def test_parse_rewriter_rejects(text: str) -> None:
    with pytest.raises(ParseError, match="rewriter"):
        parse_rewriter_answer(text)


def test_landmark_prompt_and_parser() -> None:
    prompt = build_landmark_prompt("Go to the office\n and  dust the lamp")
    assert prompt.endswith("Instruction: Go to the office and dust the lamp\nAnswer:")
    assert parse_landmark_answer("with landmark") == "with landmark"
    assert parse_landmark_answer(" Without Landmark.") == "without landmark"
    assert parse_landmark_answer("Answer: with landmarks") == "with landmark"
    for bad in ("maybe", "with landmark or without landmark", "landmark"):
        with pytest.raises(ParseError):
            parse_landmark_answer(bad)


def test_explorer_prompt_observation_and_scratchpad() -> None:
    obs = format_explorer_observation(
        "vp0", "a bedroom\n with a bed", ["bed", "lamp"],
        [NavigableViewpoint("vp1", 30.0, 0.0, 2.104, 4.5), NavigableViewpoint("vp2", -90, 0, 2, None)])
    assert obs == ('Current Viewpoint "vp0": a bedroom with a bed\nObjects: bed, lamp\n'
                   'Navigable Viewpoints:\n'
                   '"vp1": heading 30.0, elevation 0.0, distance 2.10 m, free space 4.50 m\n'
                   '"vp2": heading -90.0, elevation 0.0, distance 2.00 m')
    pad = format_scratchpad([(' go.\nAction: action_maker\nAction Input: "vp1"\n', "OBS1")])
    assert pad == ' go.\nAction: action_maker\nAction Input: "vp1"\nObservation: OBS1\nThought:'
    prompt = build_explorer_prompt("Find the lamp", obs, pad)
    assert "Instruction: Find the lamp\nInitial Observation: " + obs in prompt
    assert prompt.endswith("according to the instruction, " + pad)
    assert "[action_maker]" in prompt and "{" not in prompt.split("Begin!")[0]


@pytest.mark.parametrize("text,expected", [
    (' I go.\nAction: action_maker\nAction Input: "vp7"', ("move", "vp7")),
    ("Action: action_maker\nAction Input: 'vp7'\nObservation: made up", ("move", "vp7")),
    ("Action: action_maker\nAction Input: vp7", ("move", "vp7")),
    ("Thought: done.\nFinal Answer: Not found!", ("not_found",)),
    ("Final Answer: NOT-FOUND", ("not_found",)),
    ("Final Answer: Found", ("found",)),
    ("I see it.\nFinal answer: found the lamp", ("found",)),
    # The first decision counts when a weak model writes on.
    ('Final Answer: Found\nAction Input: "vp2"', ("found",)),
    ('Action Input: "vp2"\nFinal Answer: Not found!', ("move", "vp2")),
])
def test_parse_explorer(text: str, expected: tuple[str, ...]) -> None:
    assert parse_explorer_answer(text) == expected


def test_parse_explorer_rejects() -> None:
    for bad in ("I will go left.", "Final Answer: maybe", 'Action Input: ""'):
        with pytest.raises(ParseError, match="explorer"):
            parse_explorer_answer(bad)
    with pytest.raises(ParseError, match="not navigable"):
        parse_explorer_answer('Action Input: "vp9"', valid_viewpoints=["vp1", "vp2"])
    assert parse_explorer_answer('Action Input: "vp2"', valid_viewpoints=["vp2"]) == ("move", "vp2")
