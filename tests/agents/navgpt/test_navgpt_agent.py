"""The NavGPT agent driven by a scripted LLM on the hand-built HOUSE (tests/worldkit.py) with a
hand-made perception observer: the plan call at reset, the history summary after each move and
how the scratchpad carries it, FOUND grounding, NOT-FOUND, every failure path (parse_error +
retry, invalid_viewpoint, retries exhausted, iteration_cap) and choice-constrained calls.

HOUSE from h0 facing 0 (+y): k0 straight ahead (4 m), h1 right 90 (3 m), b4 left 90 (3 m).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import pytest
import worldkit as wk
from detkit import dets, props, row

from agents.navgpt.agent import NavGPTConfig, make_navgpt
from agents.navgpt.prompts import FOUND_ANSWER, NOT_FOUND_ANSWER, move_answer
from cache.llm import CachedLLM
from cache.llm.mock import MockLLM, ScriptedLLM
from cache.perception.types import FreeRay, ViewpointPerception
from harness.runtime.host import Session
from harness.runtime.records import EpisodeRecord
from harness.runtime.replay import run_episode
from harness.runtime.trace import StepRecord, steps_from_json
from harness.world import World
from harness.world.types import Episode

INSTRUCTION = "go to the bedroom and find the lamp"
PLAN = "1. Go to the bedroom.\n2. Find the lamp."


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    return World(wk.write_house(tmp_path_factory.mktemp("house") / "world"))


@pytest.fixture(scope="module")
def episode(world: World) -> Episode:
    ep = next(e for e in world.episodes("val_unseen") if e.instr_id == "1_2_0")
    assert (ep.start, ep.heading) == ("h0", 0.0)
    return dataclasses.replace(ep, instruction=INSTRUCTION)


# h0 sees a lamp (right 90, 2.60 m; obj 2) and a bed (obj 1) whose box is above the horizon;
# under the lamp's box a "vase" scores lower. h1 sees a chair.
DETECTIONS = {
    "h0": (row(15, "lamp", 0.80, (300, 380, 40, 100), "2"),
           row(15, "vase", 0.30, (300, 380, 40, 100), "2"),
           row(12, "bed", 0.85, (300, 100, 40, 100), "1"),
           row(13, "lamp", 0.60, (0, 0, 20, 20), None)),
    "h1": (row(12, "chair", 0.70, (300, 380, 40, 100), "3"),),
}


def observer(scan: str, vp: str) -> ViewpointPerception:
    return ViewpointPerception(
        scan=scan, viewpoint=vp, backend="test",
        captions=tuple(f"{vp} view {i}" for i in range(36)),
        detections=dets(DETECTIONS.get(vp, ())), proposals=props(DETECTIONS.get(vp, ())),
        labels=frozenset({"lamp", "bed", "vase", "chair"}),
        masks=None, free={"h1": FreeRay(2.5, 25, "door", 15)} if vp == "h0" else {})


#: The settings these tests were written for (a planner call, LLM history, FREE shown, the
#: house's short ids read); NavGPT's own defaults are tested on their own below.
LEGACY = {"use_plan": True, "use_history": True, "use_free": True, "strict_ids": False}


def agent_for(world: World, answers: Sequence[str] | None = None, backend: Any = None,
              **config: Any) -> tuple[Any, Session, Any]:
    config = {**LEGACY, **config}
    llm = backend if backend is not None else ScriptedLLM(list(answers or ()))
    session = Session({"llm": CachedLLM(llm, mode="off")})
    ctx = session.context(max_steps=40, seed=0, config=NavGPTConfig(**config))
    return make_navgpt(ctx), session, llm


def run(world: World, episode: Episode, agent: Any, log: Session, max_steps: int = 40,
        obs: Any = observer) -> tuple[EpisodeRecord, tuple[StepRecord, ...]]:
    rec = run_episode(world, agent, episode, max_steps, obs, log)
    return rec, steps_from_json(rec.trace)


def kinds(step: StepRecord) -> list[str]:
    return [e.kind for e in step.events]


def move(vp: str, thought: str = "I go on.") -> str:
    return f" {thought}\n{move_answer(vp)}"


def test_plan_then_not_found(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [PLAN, "It is not here.\nFinal Answer: Not found!"])
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.decision, rec.trajectory) == ("NOT_FOUND", "NOT_FOUND", ("h0",))
    (step,) = steps
    assert [c.prompt_version for c in step.calls] == ["navgpt-plan-v1", "navgpt-explorer-v1"]
    assert "navigation instruction: " + INSTRUCTION in step.calls[0].input
    nav = step.calls[1].input
    assert nav.startswith("[system]\nYou are an embodied agent")
    assert f"[user]\nBegin!\nInstruction: {INSTRUCTION}\nAction plan: {PLAN}\n" in nav
    assert 'Initial Observation: Current Viewpoint "h0":' in nav
    assert nav.endswith("Thought: I should start navigation according to the instruction, ")
    # The hand-made perception, as NavGPT lists it: k0 ahead, h1 right (with FREE), b4 left.
    assert "Front Navigable Viewpoints: {'k0': 'right 0.00, 4.00m, free space unknown'}" in nav
    assert ("Right Navigable Viewpoints: {'h1': 'right 90.00, 3.00m, free space 2.50m'}"
            in nav)
    assert "Right Objects in 3m: {'lamp': 'right 90.00, 2.60m'}" in nav
    # The bed's box and the small lamp's are above the horizon: listed, distance unknown.
    assert ("Front Objects in 3m: {'bed': 'right 0.00, distance unknown', 'lamp': 'left 6.71, "
            "distance unknown'}") in nav
    assert "'h0 view 12'" in nav and "'h0 view 15'" in nav
    assert step.observation in nav and step.parsed == "not_found"
    assert kinds(step) == ["ok"] and llm.calls[1].stop == ("\nObservation:",)


def summaries_observer(scan: str, vp: str) -> ViewpointPerception:
    return dataclasses.replace(observer(scan, vp),
                               summaries=tuple(f"{vp} column {h}" for h in range(12)))


@pytest.mark.parametrize("observation", ["auto", "summaries"])
def test_the_navigator_reads_the_summary_of_a_candidates_direction(
        world: World, episode: Episode, observation: str) -> None:
    agent, log, _ = agent_for(world, ["Final Answer: Not found"], use_plan=False,
                              observation=observation)
    _, (step,) = run(world, episode, agent, log, obs=summaries_observer)
    nav = step.calls[0].input
    # h1 is right 90 of h0 facing 0: the Right direction, heading column 3 (90 deg)
    right = nav.split("Right, range (right 67.50 to right 112.50):\n", 1)[1].splitlines()
    assert right[0] == "'h0 column 3'"
    assert right[2].startswith("Right Navigable Viewpoints: {'h1': ")
    assert "'h0 column 0'" in nav and "view 12" not in nav and "view 15" not in nav


def test_nearest_caption_keeps_the_captions(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, ["Final Answer: Not found"], use_plan=False,
                              observation="nearest-caption")
    _, (step,) = run(world, episode, agent, log, obs=summaries_observer)
    nav = step.calls[0].input
    assert "'h0 view 15'" in nav and "column" not in nav


def test_history_summary_after_each_move_is_carried(world: World, episode: Episode) -> None:
    answers = [PLAN, move("h1"), "SUMMARY ONE", move("b0"), "SUMMARY TWO",
               "Thought: enough.\nFinal Answer: Not found"]
    agent, log, llm = agent_for(world, answers)
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "h1", "b0") and rec.outcome == "NOT_FOUND"
    assert [s.parsed for s in steps] == ['move "h1"', 'move "b0"', "not_found"]
    # Step 1: the history call first (its prompt: the first history, the turn, the new scene).
    hist = steps[1].calls[0]
    assert hist.prompt_version == "navgpt-history-v1"
    assert 'History: Navigation started at viewpoint "h0", no actions taken yet.' in hist.input
    assert ('Previous action: Turned heading direction 90.00 degrees from right 0.00 to right '
            '90.00 and moved to viewpoint "h1".') in hist.input
    assert 'Observation: Current viewpoint "h1": Scene from the viewpoint: Front: h1 view 15' \
        in hist.input
    nav1 = steps[1].calls[1].input
    # Once moved, the initial observation is the first history entry; the latest move shows
    # the full current observation.
    assert 'Initial Observation: Navigation started at viewpoint "h0"' in nav1
    assert (', I go on.\nAction: action_maker\nAction Input: "h1"\nObservation: Current '
            'Viewpoint "h1":\nFront, range') in nav1
    assert nav1.endswith("\nThought: ")
    # Step 2: the first move now shows the summary made after it, the latest move the full
    # observation (the summary made after it is kept for the next step).
    nav2 = steps[2].calls[1].input.split("[user]\n")[1]
    assert 'Action Input: "h1"\nObservation: SUMMARY ONE\nThought: I go on.' in nav2
    assert 'Action Input: "b0"\nObservation: Current Viewpoint "b0":' in nav2
    assert "SUMMARY TWO" not in nav2
    assert "History: SUMMARY ONE\n" in steps[2].calls[0].input


def test_found_grounds_the_best_named_detection(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [PLAN, f"I see the lamp.\n{FOUND_ANSWER}"])
    rec, steps = run(world, episode, agent, log)
    # Named labels: bedroom is not "bed", so only lamp: the 0.80 box (obj 2), not the 0.60 one.
    assert (rec.outcome, rec.pred_obj_id) == ("FOUND", "2")
    assert steps[0].parsed == "found 2"
    assert "grounded 'lamp' (score 0.80, view 15) as object 2" in steps[0].events[0].detail


def test_found_without_a_named_detection_grounds_nothing(world: World,
                                                         episode: Episode) -> None:
    ep = dataclasses.replace(episode, instruction="play the piano in the study")
    agent, log, _ = agent_for(world, [PLAN, FOUND_ANSWER])
    rec, steps = run(world, ep, agent, log)
    assert (rec.outcome, rec.pred_obj_id, steps[0].parsed) == ("FOUND", None, "found -")


def test_parse_error_is_retried_with_the_error_shown(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [PLAN, "I should look around.", move("k0"),
                                      "S1", NOT_FOUND_ANSWER], use_plan=True)
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "k0") and rec.outcome == "NOT_FOUND"
    assert kinds(steps[0]) == ["parse_error", "retry", "ok"] and steps[0].kind == "parse_error"
    assert "Missing 'Action:' after 'Thought:'" in steps[0].events[0].detail
    again = steps[0].calls[2].input
    assert again.endswith("instruction, I should look around.\nObservation: Invalid Format: "
                          "Missing 'Action:' after 'Thought:'\nThought: ")
    assert steps[1].kind == "ok"


def test_invented_viewpoint_is_refused_and_the_agent_stays(world: World,
                                                           episode: Episode) -> None:
    agent, log, _ = agent_for(world, [move("zz9"), move("b4"), NOT_FOUND_ANSWER],
                              use_plan=False, use_history=False)
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "b4")
    assert kinds(steps[0]) == ["invalid_viewpoint", "retry", "ok"]
    assert steps[0].kind == "invalid_viewpoint" and steps[0].action == "move b4"
    assert "'zz9' is not a navigable viewpoint here; the agent stays" in steps[0].events[0].detail
    assert ("Observation: ViewpointID 'zz9' is not valid, agent not moved. Do not invent "
            "viewpoint IDs. The navigable viewpoints you can choose from the current viewpoint "
            "are: ['b4', 'h1', 'k0'].") in steps[0].calls[1].input
    # Without a plan call the instruction is the plan; without the summariser no call is made
    # after the move, and the history is the template's.
    assert len(steps[1].calls) == 1 and f"Action plan: {INSTRUCTION}" in steps[0].calls[0].input


def test_retries_are_bounded_then_the_agent_gives_up(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, ["??", move("nowhere")], use_plan=False, max_retries=1)
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.decision, rec.trajectory) == ("GAVE_UP", None, ("h0",))
    (step,) = steps
    assert kinds(step) == ["parse_error", "retry", "invalid_viewpoint"]
    assert step.events[-1].detail.endswith("no re-ask left, the agent gives up")
    assert (step.parsed, step.action) == ("give_up", "give_up")


def test_by_default_only_the_iteration_cap_bounds_the_re_asks(world: World,
                                                              episode: Episode) -> None:
    """As NavGPT's AgentExecutor (``handle_parsing_errors=True``, ``max_iterations``): every
    unreadable answer is fed back and costs an iteration, with no per-step cap, so a model that
    never answers in form uses the episode's 10 calls in its first step and stops there."""
    agent, log, llm = agent_for(world, ["??"] * 10, use_plan=False, max_retries=None)
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.decision, rec.trajectory) == ("GAVE_UP", None, ("h0",))
    (step,) = steps
    assert kinds(step) == ["parse_error", "retry"] * 10 + ["iteration_cap"]
    assert step.events[1].detail == "asking again (1) with the error as the observation"
    assert len(llm.calls) == 10 and NavGPTConfig().max_retries is None


def test_iteration_cap_counts_every_navigator_call(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [PLAN, "hmm", move("h1"), "S1", move("b0")],
                                max_iterations=3)
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.trajectory) == ("GAVE_UP", ("h0", "h1", "b0"))
    assert steps[2].kind == "iteration_cap" and steps[2].action == "give_up"
    assert "3 navigator calls made, the cap is max_iterations=3" in steps[2].events[0].detail
    # The plan and history calls are outside the cap; at the cap no history call is made.
    assert [c.prompt_version.split("-")[1] for s in steps for c in s.calls] == [
        "plan", "explorer", "explorer", "history", "explorer"]
    assert len(llm.calls) == 5 and steps[2].calls == ()


def test_constrained_calls_list_the_allowed_answers(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [PLAN, move_answer("h1").strip(), "S1",
                                        NOT_FOUND_ANSWER], constrained=True)
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "h1") and rec.outcome == "NOT_FOUND"
    call = steps[0].calls[1]
    assert call.choices == (move_answer("b4"), move_answer("h1"), move_answer("k0"),
                            FOUND_ANSWER, NOT_FOUND_ANSWER)
    assert llm.calls[1].choices == call.choices and llm.calls[1].stop == ()
    assert "Answer with exactly one of these allowed answers and nothing else:" in call.input
    assert call.input.endswith('Action Input: "k0"\n\nFinal Answer: Found\n\n'
                               'Final Answer: Not found')
    assert steps[1].calls[1].choices == (move_answer("L0"), move_answer("b0"),
                                         move_answer("h0"), FOUND_ANSWER, NOT_FOUND_ANSWER)
    assert steps[0].calls[0].choices == () and steps[1].calls[0].choices == ()


def test_constrained_with_no_move_left_offers_only_the_final_answers(
        world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [NOT_FOUND_ANSWER], constrained=True, use_plan=False)
    rec, steps = run(world, episode, agent, log, max_steps=0)
    assert rec.outcome == "NOT_FOUND"
    call = steps[0].calls[0]
    assert call.choices == (FOUND_ANSWER, NOT_FOUND_ANSWER)
    assert "You have no moves left: give your Final Answer now." in call.input


@pytest.mark.parametrize("model", ["mock-llm-v1", "mock-noisy"])
def test_constrained_with_the_mock_always_gives_a_valid_action(
        world: World, episode: Episode, model: str) -> None:
    agent, log, _ = agent_for(world, backend=MockLLM(model), constrained=True)
    rec, steps = run(world, episode, agent, log)
    assert rec.error is None and rec.outcome in ("FOUND", "NOT_FOUND", "GAVE_UP")
    for s in steps:
        nav = [c for c in s.calls if c.prompt_version == "navgpt-explorer-v1"]
        assert all(c.output in c.choices for c in nav)
        assert not {"parse_error", "invalid_viewpoint"} & set(kinds(s))


def test_without_perception_the_prompt_says_so(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [NOT_FOUND_ANSWER], use_plan=False)
    rec, steps = run(world, episode, agent, log, obs=None)
    text = steps[0].observation
    assert "Scene descriptions are unavailable: no perception is attached to this replay." \
        in text
    assert "Front Navigable Viewpoints: {'k0': 'right 0.00, 4.00m'}" in text


def test_navgpts_own_defaults_no_planner_template_history_no_free(world: World,
                                                                  episode: Episode) -> None:
    """NavGPT as its code sets it (load_instruction, no history chain) and without FREE,
    ROAM's contribution: the instruction is the plan (no planner call), the history after a
    move is the template (no summariser call), and no "free space" anywhere in the prompt.
    (strict_ids off only because the hand-made house has short ids.)"""
    from agents.navgpt.agent import NavGPTConfig

    assert (NavGPTConfig().use_plan, NavGPTConfig().use_history, NavGPTConfig().use_free,
            NavGPTConfig().strict_ids) == (False, False, False, True)
    llm = ScriptedLLM([move("h1"), "It is not here.\nFinal Answer: Not found!"])
    session = Session({"llm": CachedLLM(llm, mode="off")})
    agent = make_navgpt(session.context(max_steps=40, seed=0,
                                        config=NavGPTConfig(strict_ids=False)))
    rec, steps = run(world, episode, agent, session)
    assert (rec.decision, rec.trajectory) == ("NOT_FOUND", ("h0", "h1"))
    versions = [c.prompt_version for s in steps for c in s.calls]
    assert versions == ["navgpt-explorer-v1", "navgpt-explorer-v1"]
    nav = steps[0].calls[0].input
    assert f"Action plan: {INSTRUCTION}\n" in nav
    assert "free space" not in nav.lower() and "FREE" not in nav
    assert "Right Navigable Viewpoints: {'h1': 'right 90.00, 3.00m'}" in nav
    second = steps[1].calls[0].input
    assert "free space" not in second.lower()
