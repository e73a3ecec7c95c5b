"""The deterministic mock LLM answers the project's prompts in their formats."""

from __future__ import annotations

import random

import pytest

from cache.llm import LLMBackend, LLMRequest, Message, create_backend
from cache.llm.mock import HOUSEHOLD_OBJECTS, MockLLM, ScriptedLLM
from cache.llm.prompts import (
    EXPLORER_STOP,
    NavigableViewpoint,
    ParseError,
    build_explorer_prompt,
    build_landmark_prompt,
    build_rewriter_prompt,
    format_explorer_observation,
    format_scratchpad,
    parse_explorer_answer,
    parse_landmark_answer,
    parse_rewriter_answer,
)

MOCK = MockLLM()
VERB_OF = dict(HOUSEHOLD_OBJECTS)


def ask(prompt: str, **kw: object) -> str:
    req = LLMRequest(backend="mock", model=MOCK.model, messages=(Message.user(prompt),), **kw)  # type: ignore[arg-type]
    return MOCK.complete(req).text


def test_registered_by_name() -> None:
    be = create_backend("mock")
    assert isinstance(be, MockLLM) and isinstance(be, LLMBackend)
    assert create_backend("mock", model="mock-hasty").model == "mock-hasty"
    with pytest.raises(ValueError, match="unknown mock model 'm2'; mock profiles: "):
        create_backend("mock", model="m2")
    assert isinstance(create_backend("scripted", answers=["a"]), ScriptedLLM)


ROOMS = ["bedroom", "kitchen", "bathroom", "office", "living room", "laundry room", "hallway"]
WHERE = ["on level 1", "at the back of the house", "on the second floor", "upstairs", ""]
TARGETS = [("lamp", "turn on"), ("towel", "fold"), ("sink", "clean"), ("picture", "straighten"),
           ("pillow", "fluff"), ("faucet", "turn off"), ("chair", "push in"), ("plant", "water"),
           ("door", "open"), ("tv", "switch off"), ("mirror", "wipe"), ("toilet", "flush")]
FILLER = ["window", "bed", "cabinet", "floor", "rug", "ceiling", "vent", "shelf", "counter"]


def test_rewriter_avoids_objects_across_50_random_prompts() -> None:
    rng = random.Random(1234)
    household = [o for o, _ in HOUSEHOLD_OBJECTS]
    chosen: set[str] = set()
    for i in range(50):
        room, where = rng.choice(ROOMS), rng.choice(WHERE)
        target, verb = rng.choice(TARGETS)
        prefix = " ".join(f"Go to the {room} {where}".split()) + " and "
        instruction = f"{prefix}{verb} the {target}"
        # Half the avoid list comes from the mock's own vocabulary, so avoidance is exercised.
        avoid = [target, *rng.sample(FILLER, 3), *rng.sample(household, 25)]
        text = ask(build_rewriter_prompt(instruction, target, avoid), seed=i)
        new_target, new_instruction = parse_rewriter_answer(text)
        assert new_target.startswith("the ")
        obj = new_target[4:]
        assert obj in household and obj not in avoid and obj != target
        assert not set(obj.split()) & {w for a in avoid for w in a.split()}
        # Only the verb and the target phrase changed.
        assert new_instruction.startswith(prefix), (instruction, new_instruction)
        assert new_instruction.endswith(f"the {obj}")
        middle = new_instruction[len(prefix):-len(f"the {obj}")].strip()
        assert middle in (verb, VERB_OF[obj]), (instruction, new_instruction)
        assert target not in new_instruction.split()
        chosen.add(obj)
    assert len(chosen) >= 15  # episodes get different answers


def test_rewriter_paper_example_keeps_landmark_and_swaps_verb() -> None:
    instruction = ("Go to bedroom at the back left side of the house and turn on the lamp "
                   "nearest the bedroom door")
    _, new_instruction = parse_rewriter_answer(
        ask(build_rewriter_prompt(instruction, "lamp", ["window", "lamp", "picture", "bed"])))
    head = "Go to bedroom at the back left side of the house and "
    tail = " nearest the bedroom door"
    assert new_instruction.startswith(head) and new_instruction.endswith(tail)
    verb_obj = new_instruction[len(head):-len(tail)]
    obj = next(o for o, _ in HOUSEHOLD_OBJECTS if verb_obj.endswith(f" the {o}"))
    # "turn on" suits a lamp, not the new object: it is replaced by the object's verb.
    assert verb_obj == f"{VERB_OF[obj]} the {obj}"


def test_rewriter_is_deterministic_and_varies_with_seed_and_sample() -> None:
    prompts = [build_rewriter_prompt(f"Go to the office and dust the lamp number {i}", "lamp",
                                     ["lamp"]) for i in range(20)]
    assert [ask(p) for p in prompts] == [ask(p) for p in prompts]
    by_sample = sum(ask(p) != ask(p, sample_index=1) for p in prompts)
    by_seed = sum(ask(p) != ask(p, seed=99) for p in prompts)
    assert by_sample >= 15 and by_seed >= 15


def test_rewriter_word_overlap_counts_as_alike_and_exhaustion_is_unparseable() -> None:
    household = [o for o, _ in HOUSEHOLD_OBJECTS]
    keep = "rocking chair"
    # Everything else avoided, plus plain "chair": "rocking chair" shares a word with it.
    avoid = [o for o in household if o != keep]
    text = ask(build_rewriter_prompt("Go to the den and dust the lamp", "lamp", avoid))
    assert parse_rewriter_answer(text)[0] == "the rocking chair"
    text = ask(build_rewriter_prompt("Go to the den and dust the lamp", "lamp", [*avoid, "chair"]))
    with pytest.raises(ParseError):
        parse_rewriter_answer(text)


def test_rewriter_target_missing_from_instruction_still_answers() -> None:
    text = ask(build_rewriter_prompt("Go to the den", "exhaust fan", ["fan"]))
    target, instruction = parse_rewriter_answer(text)
    assert instruction.startswith("Go to the den and ") and instruction.endswith(target)


@pytest.mark.parametrize("instruction,label", [
    ("Go to the bathroom and clean the sink next to the bathtub", "with landmark"),
    ("Go to the bedroom and take the pillow on top of the bed", "with landmark"),
    ("In the kitchen, wipe the counter beside the fridge", "with landmark"),
    ("Go to bedroom and turn on the lamp nearest the bedroom door", "with landmark"),
    ("Go to the office and grab the book under the desk", "with landmark"),
    ("Go to the laundry room on level 1 and turn off the exhaust fan", "without landmark"),
    ("Go to the kitchen upstairs and clean the oven", "without landmark"),
    ("Walk into the hallway and straighten the picture", "without landmark"),
])
def test_landmark_classification(instruction: str, label: str) -> None:
    assert parse_landmark_answer(ask(build_landmark_prompt(instruction))) == label


INSTR = "Go to the bedroom and take the mirror nearest the bedroom door"


def nav(*items: tuple[str, float | None]) -> list[NavigableViewpoint]:
    return [NavigableViewpoint(v, 0.0, 0.0, 2.0, f) for v, f in items]


def test_explorer_moves_to_largest_free_space() -> None:
    obs = format_explorer_observation("vp0", "a bedroom", ["bed", "door", "window"],
                                      nav(("vp1", 1.0), ("vp2", 5.0), ("vp3", 2.5)))
    text = ask(build_explorer_prompt(INSTR, obs), stop=EXPLORER_STOP)
    # "door" is a landmark of this instruction, not its target: no FOUND.
    assert parse_explorer_answer(text, ["vp1", "vp2", "vp3"]) == ("move", "vp2")
    # The prompt ends inside "Thought: ... instruction, ": the answer continues it.
    assert not text.lstrip().startswith("Thought:")


def test_explorer_skips_visited_and_stops_when_all_visited() -> None:
    obs0 = format_explorer_observation("vp0", "a bedroom", ["bed"], nav(("vp1", 1.0), ("vp2", 5.0)))
    step1 = ask(build_explorer_prompt(INSTR, obs0))
    assert parse_explorer_answer(step1) == ("move", "vp2")
    obs1 = format_explorer_observation("vp2", "a corner", ["rug"],
                                       nav(("vp0", 9.0), ("vp1", 3.0), ("vp4", 0.5)))
    step2 = ask(build_explorer_prompt(INSTR, obs0, format_scratchpad([(step1, obs1)])))
    assert parse_explorer_answer(step2) == ("move", "vp1")  # vp0 was visited despite 9 m
    obs2 = format_explorer_observation("vp1", "a wall", ["rug"], nav(("vp0", 9.0), ("vp2", 3.0)))
    step3 = ask(build_explorer_prompt(INSTR, obs0, format_scratchpad([(step1, obs1),
                                                                      (step2, obs2)])))
    assert parse_explorer_answer(step3) == ("not_found",)
    assert "Final Answer: Not found!" in step3


def test_explorer_finds_target_in_latest_observation() -> None:
    obs0 = format_explorer_observation("vp0", "a bedroom", ["bed"], nav(("vp1", 1.0)))
    step1 = ask(build_explorer_prompt(INSTR, obs0))
    obs1 = format_explorer_observation("vp1", "a wall", ["Mirrors", "door"], nav(("vp0", 1.0)))
    step2 = ask(build_explorer_prompt(INSTR, obs0, format_scratchpad([(step1, obs1)])))
    assert parse_explorer_answer(step2) == ("found",)
    assert "Final Answer: Found" in step2


def test_explorer_explicit_target_and_no_distances() -> None:
    instr = "Find the lamp in the den. Target object: lamp"
    obs = format_explorer_observation("a", "a den", ["table lamp"], nav(("b", None), ("c", None)))
    assert parse_explorer_answer(ask(build_explorer_prompt(instr, obs))) == ("move", "b")
    obs = format_explorer_observation("a", "a den", ["lamp"], nav(("b", None)))
    assert parse_explorer_answer(ask(build_explorer_prompt(instr, obs))) == ("found",)


def test_generic_answer_token_counts_stop_and_max_tokens() -> None:
    req = LLMRequest(backend="mock", model=MOCK.model,
                     messages=(Message.system("one two"), Message.user("three four five")))
    resp = MOCK.complete(req)
    assert resp.text.startswith("[mock-llm]") and resp.text == MOCK.complete(req).text
    assert resp.prompt_tokens == 5 and resp.completion_tokens == len(resp.text.split())
    assert resp.cost_usd == 0.0 and resp.cache == "off"
    obs = format_explorer_observation("vp0", "x", [], nav(("vp1", 1.0)))
    full = ask(build_explorer_prompt(INSTR, obs))
    assert "Action:" in full
    assert ask(build_explorer_prompt(INSTR, obs), stop=("\nAction:",)) == full.split("\nAction:")[0]
    short = ask(build_explorer_prompt(INSTR, obs), max_tokens=3)
    assert short.split() == full.split()[:3]


@pytest.mark.parametrize(("instruction", "target", "want"), [
    # A head-word match takes its modifiers with it (no "the big the mirror").
    ("roll the big ball", "ball", "roll the mirror"),
    ("bring me the hand towel", "towel", "take the mirror"),  # "bring me" is its verb
    ("walk to the kitchen and wipe the small stainless steel sink", "sink",
     "walk to the kitchen and take the mirror"),
    # A whole-phrase match keeps the rest of the sentence, landmark included.
    ("Go to the bedroom and turn on the lamp beside the bed", "lamp",
     "Go to the bedroom and take the mirror beside the bed"),
])
def test_rewrite_replaces_the_whole_noun_phrase(instruction: str, target: str,
                                                 want: str) -> None:
    from cache.llm.mock import _rewrite_instruction

    assert _rewrite_instruction(instruction, target, "mirror", "take") == want
