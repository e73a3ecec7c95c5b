"""How the mock LLM answers the NavGPT agent's prompts (reading only the prompt text), and
end-to-end replays of the agent on the small fixture world with every mock profile."""

from __future__ import annotations

import math
import re
from collections import Counter
from pathlib import Path

import pytest

from agents.navgpt.mock import answer_history, answer_navigator, answer_plan
from agents.navgpt.observation import summarise
from agents.navgpt.parser import AnswerError, parse_answer
from agents.navgpt.prompts import (
    FOUND_ANSWER,
    NOT_FOUND_ANSWER,
    allowed_answers,
    build_history_prompt,
    build_plan_prompt,
    explorer_system,
    explorer_user,
    format_observation,
    move_answer,
)
from cache.llm.mock import MockLLM
from cache.llm.mock_kit import PROFILES, MockDraw, MockProfile
from cache.perception.types import Detection, FreeRay, ViewpointPerception
from harness.runtime.env import Candidate, Observation
from harness.runtime.records import read_records
from harness.runtime.replay import ReplayConfig, replay
from harness.runtime.trace import steps_from_json
from harness.world import World

INSTRUCTION = "Go to the kitchen and open the oven"
SENSIBLE = MockProfile("t-sensible", thoroughness=0.0, commonsense=1.0, stop_bias=0.0,
                       error_rate=0.0)
BROKEN = MockProfile("t-broken", thoroughness=0.0, commonsense=1.0, stop_bias=0.0,
                     error_rate=1.0)


def perception(captions: dict[int, str], detections: tuple[Detection, ...] = ()
               ) -> ViewpointPerception:
    caps = tuple(captions.get(v, "a view of a wall") for v in range(36))
    return ViewpointPerception(
        scan="s", viewpoint="vp0", backend="test", captions=caps, detections=detections,
        labels=frozenset({"oven", "bed", "sofa"}), masks=None,
        free={"vp1": FreeRay(2.0, 20, "floor", 15), "vp2": FreeRay(1.0, 10, "floor", 21)})


def prompt_for(p: ViewpointPerception, scratchpad: str = "", constrained: bool = False,
               init: str | None = None) -> str:
    """The navigator prompt at vp0 facing 0: vp1 to the right (view 15), vp2 to the left
    (view 21), as the agent writes it (system and user text joined, as the mock reads it)."""
    obs = Observation("e", INSTRUCTION, "s", "vp0", 0.0, 0, 40, (
        Candidate("vp1", math.radians(90), 0.0, 2.0), Candidate("vp2", math.radians(-90), 0.0,
                                                                 2.0)), p)
    text = format_observation(summarise(obs, 1.5, use_free=True))
    choices = allowed_answers(["vp1", "vp2"]) if constrained else ()
    user = explorer_user(INSTRUCTION, "1. Go to the kitchen.", init or text, scratchpad,
                         choices=choices)
    return explorer_system(True) + "\n\n" + user


def read(prompt: str, profile: MockProfile = SENSIBLE) -> str:
    return answer_navigator(prompt, profile, MockDraw(prompt))


def test_plan_and_history_readers() -> None:
    plan = answer_plan(build_plan_prompt(INSTRUCTION + ", then close it"), SENSIBLE,
                       MockDraw(""))
    assert plan == " 1. Go to the kitchen.\n2. Open the oven.\n3. Close it."
    prompt = build_history_prompt(
        'Navigation started at viewpoint "a", no actions taken yet. Scene: walls',
        'Turned heading direction 10.00 degrees from right 0.00 to right 10.00 and moved to '
        'viewpoint "b".', 'Current viewpoint "b": Scene from the viewpoint: Front: a stove; '
                         'Right: a wall')
    assert answer_history(prompt, SENSIBLE, MockDraw(prompt)) == (
        ' Visited so far: viewpoint "a", viewpoint "b". Last action: Turned heading direction '
        '10.00 degrees from right 0.00 to right 10.00 and moved to viewpoint "b". In front: a '
        'stove.')


def test_the_answer_depends_only_on_the_prompt_and_a_caption_changes_it() -> None:
    kitchen_right = prompt_for(perception({15: "a kitchen with an oven door"}))
    kitchen_left = prompt_for(perception({21: "a kitchen with an oven door"}))
    llm = MockLLM("mock-careful")
    assert llm.answer(kitchen_right) == llm.answer(kitchen_right)
    assert parse_answer(read(kitchen_right), strict=False).viewpoint == "vp1"
    assert parse_answer(read(kitchen_left), strict=False).viewpoint == "vp2"
    # No caption names the instruction: the most free space (vp1, 2.0 m) wins.
    assert parse_answer(read(prompt_for(perception({}))), strict=False).viewpoint == "vp1"
    # The first call continues the template's open thought.
    assert read(kitchen_right).startswith("the target object is not in view.")


def test_found_when_the_target_is_listed_and_not_found_when_explored() -> None:
    oven = Detection(15, "oven", 0.9, (300, 380, 40, 100))
    assert read(prompt_for(perception({}, (oven,)))).endswith(FOUND_ANSWER)
    # A landmark is not the target: "the oven" named after "next to".
    sofa = Detection(15, "sofa", 0.9, (300, 380, 40, 100))
    p = prompt_for(perception({}, (sofa,)))
    assert parse_answer(read(p.replace(INSTRUCTION, "Find the bed next to the sofa")),
                        strict=False).kind \
        == "move"
    # Both candidates already visited (named in the history): thoroughness 0 -> Not found.
    seen = 'Navigation started at viewpoint "vp1". Then viewpoint "vp2".'
    assert read(prompt_for(perception({}), init=seen)).endswith(NOT_FOUND_ANSWER)


def test_failures_and_constrained_answers() -> None:
    kinds = Counter()
    for k in range(12):
        prompt = prompt_for(perception({15: f"a room {k}"}))
        answer = read(prompt, BROKEN)
        try:
            d = parse_answer(answer, strict=False)
            assert d.kind == "move" and d.viewpoint not in ("vp1", "vp2")
            kinds["invented"] += 1
        except AnswerError:
            kinds["malformed"] += 1
    assert kinds["invented"] and kinds["malformed"]
    allowed = allowed_answers(["vp1", "vp2"])
    prompt = prompt_for(perception({21: "a kitchen with an oven door"}), constrained=True)
    assert read(prompt) == move_answer("vp2")
    for k in range(8):
        noisy = prompt_for(perception({15: f"a room {k}"}), constrained=True)
        assert read(noisy, BROKEN) in allowed


# ---- end to end on the small fixture world ----------------------------------------------------

LIMIT = 10


@pytest.fixture(scope="module")
def fixture_world(small_world: Path, small_perception: Path) -> tuple[World, Path]:
    """The suite's shared small fixture world and its sim perception (tests/conftest.py)."""
    return World(small_world, "fixture"), small_perception


#: The settings these replays were written for (a planner call, LLM history, FREE); NavGPT's
#: own defaults are replayed in test_defaults_replay_without_planner_or_history_calls.
LEGACY = {"use_plan": True, "use_history": True, "use_free": True}


def _replay(fixture_world: tuple[World, Path], runs: Path, model: str,
            **agent_config: object) -> Path:
    world, cache = fixture_world
    agent_config = {**LEGACY, **agent_config}
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=LIMIT,
                       perception="sim", llm_backend="mock", llm_model=model)
    return replay(world, cfg, "navgpt", dict(agent_config), runs, progress=False,
                  cache_dir=str(cache))


@pytest.mark.parametrize("model", sorted(PROFILES))
def test_every_profile_replays_without_errors(fixture_world: tuple[World, Path],
                                              tmp_path: Path, model: str) -> None:
    run = _replay(fixture_world, tmp_path / "runs", model)
    records = read_records(run)
    assert len(records) == LIMIT
    assert all(r.outcome in ("FOUND", "NOT_FOUND", "GAVE_UP") for r in records), \
        Counter(r.outcome for r in records)
    events = Counter(e.kind for r in records for s in steps_from_json(r.trace)
                     for e in s.events)
    assert events["ok"] and not events["error"]
    for r in records:
        steps = steps_from_json(r.trace)
        # One plan call at reset, a history call after every move.
        assert steps[0].calls[0].prompt_version == "navgpt-plan-v1"
        assert all(s.calls[0].prompt_version == "navgpt-history-v1" for s in steps[1:]
                   if s.calls)
        nav = sum(c.prompt_version == "navgpt-explorer-v1" for s in steps for c in s.calls)
        assert nav <= 10  # NavGPT's max_iterations
    if model == "mock-noisy":
        assert events["parse_error"] and events["invalid_viewpoint"] and events["retry"]
    if model == "mock-llm-v1":
        assert not events["parse_error"] and not events["invalid_viewpoint"]


def test_defaults_replay_without_planner_or_history_calls(fixture_world: tuple[World, Path],
                                                          tmp_path: Path) -> None:
    """NavGPT's own defaults on the fixture world (its ids are 32-hex, as MP3D's): only
    navigator calls, no "free space" in any prompt, and NavGPT's strict parser reads the
    error-free mock's every answer."""
    world, cache = fixture_world
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=LIMIT,
                       perception="sim", llm_backend="mock", llm_model="mock-llm-v1")
    run = replay(world, cfg, "navgpt", {}, tmp_path / "runs", progress=False,
                 cache_dir=str(cache))
    records = read_records(run)
    assert len(records) == LIMIT and all(r.outcome != "ERROR" for r in records)
    calls = [c for r in records for s in steps_from_json(r.trace) for c in s.calls]
    assert calls and {c.prompt_version for c in calls} == {"navgpt-explorer-v1"}
    # no clearance in any observation, no FREE paragraph in the system prompt (the mock's own
    # thoughts may still speak of room to explore)
    from agents.navgpt.prompts import FREE_TEXT

    assert not any(re.search(r"free space (\d|unknown)", c.input) or FREE_TEXT.strip() in c.input
                   for c in calls)
    events = Counter(e.kind for r in records for s in steps_from_json(r.trace)
                     for e in s.events)
    assert not events["parse_error"] and not events["invalid_viewpoint"]


def test_replay_is_reproducible_and_constrained_mode_never_fails(
        fixture_world: tuple[World, Path], tmp_path: Path) -> None:
    a = _replay(fixture_world, tmp_path / "a", "mock-noisy", constrained=True)
    b = _replay(fixture_world, tmp_path / "b", "mock-noisy", constrained=True)
    assert (a / "episodes.parquet").read_bytes() == (b / "episodes.parquet").read_bytes()
    for r in read_records(a):
        for s in steps_from_json(r.trace):
            assert s.kind in ("ok", "iteration_cap")
            for c in s.calls:
                if c.prompt_version == "navgpt-explorer-v1":
                    assert c.choices and c.output in c.choices
