"""NavGPT's observation summariser: its prompt (NavGPT's own template) and the mock LLM's
answer to it (a function of the three captions alone, worked out here by hand).
"""

from __future__ import annotations

from cache.llm.mock import MockLLM
from cache.llm.prompts import SCENE_SUMMARY, build_scene_summary_prompt, clean_scene_summary


def _rule(top: str, down: str, middle: str) -> str:
    """The mock's summary, written out from its documented rule: the level caption, then the
    top one above and the down one below, each left out when it repeats an earlier one."""
    parts, seen = [], []
    for text, where in ((middle, ""), (top, " above"), (down, " below")):
        text = text.strip().rstrip(".")
        if text.lower() not in seen:
            seen.append(text.lower())
            parts.append(text + where)
    head = parts[0][0].upper() + parts[0][1:]
    return head + (", with " + " and ".join(parts[1:]) if parts[1:] else "") + "."


# ---- the prompt and the mock's answer ---------------------------------------------------------

def test_the_prompt_is_navgpts_template_with_one_line_per_view() -> None:
    prompt = build_scene_summary_prompt("a ceiling  lamp", "a rug\non the floor", "a kitchen")
    assert prompt == ("Here is a single scene view from top, down and middle:\n"
                      "Top: a ceiling lamp\nDown: a rug on the floor\nMiddle: a kitchen\n"
                      "Summarize the scene in one sentence:")
    assert SCENE_SUMMARY.version == "scene-summary-v1"


def test_the_mock_summary_is_a_function_of_the_three_captions() -> None:
    mock = MockLLM()

    def summary(top: str, down: str, middle: str) -> str:
        return mock.answer(build_scene_summary_prompt(top, down, middle))

    assert summary("a ceiling lamp", "a rug", "a kitchen with a stove") == \
        "A kitchen with a stove, with a ceiling lamp above and a rug below."
    # a caption that repeats an earlier one is left out, case aside
    assert summary("A kitchen", "a rug", "a kitchen") == "A kitchen, with a rug below."
    assert summary("a wall", "a wall", "a wall.") == "A wall."
    # the same captions, the same answer, whatever the seed; another caption, another answer
    prompt = build_scene_summary_prompt("a lamp", "a rug", "a bed")
    assert mock.answer(prompt, seed=0) == mock.answer(prompt, seed=7) == "A bed, with a lamp " \
        "above and a rug below."
    assert summary("a lamp", "a rug", "a sofa") != summary("a lamp", "a rug", "a bed")
    for profile in ("mock-careful", "mock-noisy"):  # not a navigator: no profile's failures
        assert MockLLM(profile).answer(prompt) == mock.answer(prompt)
    assert clean_scene_summary("  A bed,\n with a lamp  above. ") == "A bed, with a lamp above."
