"""How the mock LLM reads ROAM's prompts: only the prompt text decides the answer (same prompt,
same answer; a changed caption or clearance changes the choice), the extractor reading of
targets and landmarks, and each profile's failures."""

from __future__ import annotations

import json

import pytest

from agents.react import format_scratchpad
from agents.roam.mock import answer_extractor, read_target
from agents.roam.parser import parse_answer
from agents.roam.prompts import (
    ListedViewpoint,
    ObservationText,
    action_plan,
    allowed_answers,
    build_explorer_prompt,
    build_extractor_prompt,
    format_observation,
    move_answer,
)
from cache.llm.mock import MockLLM
from cache.llm.mock_kit import PROFILES, MockDraw


@pytest.mark.parametrize(("instruction", "room", "target"), [
    ("Head into the kitchen and wipe the mirror beside the stove", "kitchen", "mirror"),
    ("Turn on the tv in the bedroom", "bedroom", "tv"),
    ("Go into the kitchen on the first level and move the box near the dining chair",
     "kitchen", "box"),
    ("Walk to the living room and light the fireplace near the painting", "living room",
     "fireplace"),
    ("Light the fireplace by the sofa in the living room", "living room", "fireplace"),
    ("Go to the kitchen and open the dish washer", "kitchen", "dish washer"),
    ("Stand here", None, None),
])
def test_extractor_reading(instruction: str, room: str | None, target: str | None) -> None:
    assert read_target(instruction) == (room, target)


def test_extractor_answer_is_json() -> None:
    prompt = build_extractor_prompt("Turn on the tv in the bedroom")
    text = MockLLM("mock-llm-v1").answer(prompt)
    assert json.loads(text) == {"room": "bedroom", "object": "tv"}


def test_noisy_extractor_sometimes_fails_and_a_reask_changes_the_draw() -> None:
    noisy = PROFILES["mock-noisy"]
    bad = good = 0
    for i in range(60):
        prompt = build_extractor_prompt(f"Go to the kitchen and clean the sink ({i})")
        text = answer_extractor(prompt, noisy, MockDraw(prompt))
        ok = '"object"' in text
        good += ok
        bad += not ok
    assert bad > 5 and good > 30


def _observation(vp: str, captions: dict[str, str], nav: list[tuple[str, float, float | None]],
                 free: bool = True) -> str:
    return format_observation(ObservationText(
        viewpoint=vp, captions=tuple((d, (c,)) for d, c in captions.items()), objects=(),
        navigable=tuple(ListedViewpoint(v, h, 0.0, 2.0, f) for v, h, f in nav),
        free_shown=free, tau=0.75, target="lamp", score=0.1))


CAPTIONS = {"Front": "a hallway", "Right": "a bedroom with a bed and a lamp",
            "Left": "a bathroom", "Rear": "a wall"}
NAV = [("v1", 0.0, 5.0), ("v2", 90.0, 1.0), ("v3", -90.0, 2.0)]
PLAN = action_plan("go to the bedroom and find the lamp", "bedroom", "lamp")


def _ask(model: str, obs: str, pad: str = "", free: bool = True) -> str:
    return MockLLM(model).answer(build_explorer_prompt(free, PLAN, obs, pad))


def test_explorer_answer_depends_only_on_the_prompt() -> None:
    obs = _observation("v0", CAPTIONS, NAV)
    assert _ask("mock-careful", obs) == _ask("mock-careful", obs)
    # mock-careful (commonsense 0.9) goes where the captions name the bedroom and the lamp,
    # whichever side that is (the rear caption only varies the draw).
    for side, want in (("Right", "v2"), ("Left", "v3")):
        picks = []
        for i in range(20):
            caps = {"Front": "a hallway", "Right": "a wall", "Left": "a wall",
                    "Rear": f"a wall with {i} spots", side: "a bedroom with a bed and a lamp"}
            picks.append(parse_answer(_ask("mock-careful", _observation("v0", caps, NAV)))
                         .viewpoint)
        assert picks.count(want) >= 16, (side, picks)


def test_free_space_decides_without_a_matching_caption() -> None:
    plain = {"Front": "a wall", "Right": "a wall", "Left": "a wall"}
    with_free = _observation("v0", plain, NAV)
    assert parse_answer(_ask("mock-careful", with_free)).viewpoint == "v1"  # 5 m
    swapped = _observation("v0", plain, [("v1", 0.0, 1.0), ("v2", 90.0, 1.0),
                                         ("v3", -90.0, 6.0)])
    assert parse_answer(_ask("mock-careful", swapped)).viewpoint == "v3"
    no_free = _observation("v0", plain, NAV, free=False)
    assert parse_answer(_ask("mock-careful", no_free, free=False)).viewpoint == "v1"  # first


def test_explorer_stops_when_every_candidate_is_visited() -> None:
    obs0 = _observation("v0", CAPTIONS, [("v1", 0.0, 2.0)])
    obs1 = _observation("v1", CAPTIONS, [("v0", 180.0, 2.0)])
    pad = format_scratchpad([(f" go.\n{move_answer('v1')}", obs1)], 10_000)
    assert parse_answer(_ask("mock-careful", obs0, pad)).kind == "not_found"


def test_hasty_stops_sooner_than_careful() -> None:
    """After three moves with half the candidates left, hasty (thoroughness 0.2, min 2 moves)
    stops; careful (min 9 moves) goes on."""
    nav = [("a", 0.0, 2.0), ("b", 90.0, 2.0)]
    steps = []
    for vp in ("x1", "x2", "x3"):
        steps.append((f" go.\n{move_answer(vp)}", _observation(vp, CAPTIONS, nav)))
    steps[-1] = (steps[-1][0], _observation("x3", CAPTIONS, nav + [("x2", 180.0, 1.0)]))
    pad = format_scratchpad(steps, 10_000)
    obs0 = _observation("x0", CAPTIONS, nav)
    assert parse_answer(_ask("mock-hasty", obs0, pad)).kind == "not_found"
    assert parse_answer(_ask("mock-careful", obs0, pad)).kind == "move"


def test_constrained_answers_are_allowed_answers() -> None:
    obs = _observation("v0", CAPTIONS, NAV)
    choices = allowed_answers(["v1", "v2", "v3"])
    for model in ("mock-llm-v1", "mock-noisy"):
        text = MockLLM(model).answer(build_explorer_prompt(True, PLAN, obs, "", choices))
        assert text in choices


def test_noisy_profile_fails_sometimes() -> None:
    kinds = set()
    for i in range(40):
        obs = _observation(f"v{i}", CAPTIONS, NAV)
        try:
            d = parse_answer(_ask("mock-noisy", obs))
            kinds.add("invented" if d.viewpoint not in ("v1", "v2", "v3", None) else d.kind)
        except ValueError:
            kinds.add("malformed")
    assert {"malformed", "invented", "move"} <= kinds
