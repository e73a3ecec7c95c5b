"""The mock LLM's reader of MapGPT's prompt: it depends on the prompt text only, follows the
profile (commonsense, thoroughness, stop bias, errors), backtracks on the map, answers the
canonical form in choice-constrained mode, and its bad answers hit the agent's parser."""

from __future__ import annotations

from collections.abc import Sequence

import pytest

from agents.mapgpt.mock import answer_mapgpt, read_prompt
from agents.mapgpt.parser import AnswerError, parse_answer
from agents.mapgpt.prompts import (
    PlaceView,
    StepPrompt,
    build_options,
    canonical_answer,
    render_user,
    system_prompt,
)
from cache.llm import CachedLLM, Message
from cache.llm.mock import MockLLM
from cache.llm.mock_kit import PROFILES, MockDraw, MockProfile

INSTR = "Go to the bedroom and turn on the lamp beside the bed"
CLEAN = MockProfile("test-clean", thoroughness=0.9, commonsense=1.0, stop_bias=0.0,
                    error_rate=0.0)
NAIVE = MockProfile("test-naive", thoroughness=0.9, commonsense=0.0, stop_bias=0.0,
                    error_rate=0.0)


def prompt(moves: Sequence[PlaceView], *, step: int = 4, trajectory: str = "Place 0 1",
           map_lines: Sequence[str] = ("Place 0 is connected with Places 1, 2",
                                       "Place 1 is connected with Places 0, 3, 4"),
           ghosts: Sequence[str] = ("Place 2, which shows: a hallway",),
           objects: str = "sofa, rug", decide: bool = True, constrained: bool = False,
           instruction: str = INSTR) -> tuple[str, list]:
    options = build_options(moves, decide=decide, mode="text")
    user = render_user(StepPrompt(instruction, "step 0: go forward to Place 1", trajectory,
                                  tuple(map_lines), tuple(ghosts),
                                  f"Place 1. Objects detected around you: {objects}.", "plan",
                                  step, tuple(options), constrained=constrained))
    return system_prompt("text") + "\n\n" + user, options


MOVES = [PlaceView(3, "vp3", "turn left", "a view of a wall"),
         PlaceView(4, "vp4", "turn right", "a bed with a lamp"),
         PlaceView(0, "vp0", "turn around", "a hallway")]


def ask(p: str, options: list, profile: MockProfile) -> tuple[str, str]:
    a = parse_answer(answer_mapgpt(p, profile, MockDraw(p)), options)
    return a.option.kind, a.option.text


def test_reads_the_prompt() -> None:
    p, _ = prompt(MOVES)
    r = read_prompt(p)
    assert r is not None
    assert (r.instruction, r.trajectory, r.step, r.constrained) == (INSTR, (0, 1), 4, False)
    assert r.edges == {0: (1, 2), 1: (0, 3, 4)}
    assert r.ghosts == (2,)
    assert r.objects == ("sofa", "rug")
    assert [(o.letter, o.kind, o.place, o.caption) for o in r.options] == [
        ("A", "found", None, ""), ("B", "not_found", None, ""),
        ("C", "move", 3, "a view of a wall"), ("D", "move", 4, "a bed with a lamp"),
        ("E", "move", 0, "a hallway")]
    assert read_prompt("no options here") is None


def test_reads_an_image_mode_prompt() -> None:
    # Image mode: the images' "Image k:" labels come first and join the prompt's first line
    # in the text the mock reads (the images themselves are left out of it).
    moves = [PlaceView(3, "vp3", "turn left", None, image=True),
             PlaceView(4, "vp4", "turn right", None, image=True)]
    options = build_options(moves, decide=True, mode="image")
    user = render_user(StepPrompt(INSTR, "step 0: go forward to Place 1", "Place 0 1",
                                  ("Place 0 is connected with Places 1, 3, 4",), (),
                                  "Place 1. Objects detected around you: sofa.", "plan", 4,
                                  tuple(options)))
    p = system_prompt("image") + "\n\n" + "Image 3:Image 4:" + user
    r = read_prompt(p)
    assert r is not None
    assert (r.instruction, r.trajectory, r.step) == (INSTR, (0, 1), 4)
    assert [(o.letter, o.kind, o.place, o.caption) for o in r.options] == [
        ("A", "found", None, ""), ("B", "not_found", None, ""),
        ("C", "move", 3, ""), ("D", "move", 4, "")]
    assert ask(p, options, NAIVE) == ("move", "turn left to Place 3")


def test_same_prompt_same_answer_and_a_caption_changes_the_choice() -> None:
    p, options = prompt(MOVES)
    for profile in PROFILES.values():
        assert answer_mapgpt(p, profile, MockDraw(p)) == answer_mapgpt(p, profile, MockDraw(p))
    # Commonsense goes to the unvisited place whose caption names the instruction's words...
    assert ask(p, options, CLEAN) == ("move", "turn right to Place 4")
    # ... and a changed caption moves it.
    swapped = [PlaceView(3, "vp3", "turn left", "a lamp beside a bed in a bedroom"),
               PlaceView(4, "vp4", "turn right", "a view of a wall"), MOVES[2]]
    p2, options2 = prompt(swapped)
    assert ask(p2, options2, CLEAN) == ("move", "turn left to Place 3")
    # Without commonsense: the first unvisited option, whatever the captions.
    assert ask(p, options, NAIVE) == ask(p2, options2, NAIVE) == ("move", "turn left to Place 3")
    # The registered reader answers the same through the mock backend.
    llm = CachedLLM(MockLLM("mock-careful"), mode="off")
    via = llm.chat([Message.system(p.split("\n\n", 1)[0]), Message.user(p.split("\n\n", 1)[1])])
    assert parse_answer(via.response.text, options).option.kind in ("move", "not_found")


def test_found_tells_the_target_from_a_landmark() -> None:
    p, options = prompt(MOVES, objects="lamp, sofa")
    assert ask(p, options, CLEAN)[0] == "found"
    p, options = prompt(MOVES, objects="bed, sofa")  # the bed is the lamp's landmark
    assert ask(p, options, CLEAN)[0] == "move"
    assert ask(p, options, NAIVE)[0] == "found"  # no commonsense: any named object will do


def test_not_found_backtracking_and_thoroughness() -> None:
    visited = [PlaceView(0, "vp0", "turn around", "a hallway")]
    # Every option visited, a ghost (Place 2) reachable through Place 0: backtrack to it.
    p, options = prompt(visited, trajectory="Place 0 1", map_lines=(
        "Place 0 is connected with Places 1, 2", "Place 1 is connected with Places 0"))
    assert ask(p, options, CLEAN) == ("move", "turn around to Place 0")
    # Nothing left to explore: NOT-FOUND.
    p, options = prompt(visited, ghosts=(), map_lines=("Place 0 is connected with Places 1",
                                                      "Place 1 is connected with Places 0"))
    assert ask(p, options, CLEAN)[0] == "not_found"
    # Before stop_after there is no decision option: it moves.
    p, options = prompt(visited, ghosts=(), decide=False, step=1)
    assert ask(p, options, CLEAN)[0] == "move"
    # A thoroughness of 0.2 is met with one of three options visited (after 2 moves).
    hasty = MockProfile("test-hasty", thoroughness=0.2, commonsense=0.0, stop_bias=0.0,
                        error_rate=0.0)
    p, options = prompt(MOVES, step=2)
    assert ask(p, options, hasty)[0] == "not_found"
    p, options = prompt(MOVES, step=1)  # fewer moves than min_moves (2)
    assert ask(p, options, hasty)[0] == "move"


def test_constrained_answers_are_canonical_and_never_fail() -> None:
    broken = MockProfile("test-broken", thoroughness=0.5, commonsense=1.0, stop_bias=0.0,
                         error_rate=1.0)
    p, options = prompt(MOVES, constrained=True)
    out = answer_mapgpt(p, broken, MockDraw(p))
    assert out == canonical_answer("D")  # commonsense: Place 4, the bed with a lamp
    # Through the backend's choice mode the canonical answer is returned as it is.
    llm = CachedLLM(MockLLM("mock-noisy"), mode="off")
    choices = tuple(canonical_answer(o.letter) for o in options)
    res = llm.chat([Message.user(p)], choices=choices)
    assert res.response.text in choices


@pytest.mark.parametrize("seed", range(12))
def test_failures_hit_the_parser(seed: int) -> None:
    broken = MockProfile("test-broken", thoroughness=0.5, commonsense=0.5, stop_bias=0.1,
                         error_rate=1.0)
    p, options = prompt(MOVES, instruction=f"{INSTR} {seed}")
    with pytest.raises(AnswerError):
        parse_answer(answer_mapgpt(p, broken, MockDraw(p)), options)


def test_error_rates_follow_the_profiles() -> None:
    bad = {}
    for name in ("mock-llm-v1", "mock-noisy"):
        n = 0
        for i in range(200):
            p, options = prompt(MOVES, instruction=f"{INSTR} variant {i}")
            try:
                parse_answer(answer_mapgpt(p, PROFILES[name], MockDraw(p)), options)
            except AnswerError:
                n += 1
        bad[name] = n
    assert bad["mock-llm-v1"] == 0
    assert 35 <= bad["mock-noisy"] <= 85  # error_rate 0.3 of 200
