"""The ROAM agent driven by a scripted LLM (and a scripted room navigator) on the hand-built
HOUSE (tests/worldkit.py) with a hand-made perception observer: the extractor and its failure
path, the detector threshold, each NOT-FOUND cause, every explorer failure path, FREE on / off /
unavailable in the prompt, the hand-off and its causes.

HOUSE from h0 facing 0 (+y): k0 straight ahead (4 m), h1 right 90 (3 m), b4 left 90 (3 m);
b4 is a dead end (its only neighbour is h0). h1's neighbours: L0, b0, h0.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import pytest
import worldkit as wk
from detkit import dets, props, row

from agents.roam.agent import ROAMAgent
from agents.roam.config import ROAMConfig
from agents.roam.navigator import NavigatorStep
from agents.roam.prompts import FREE_PARAGRAPHS, NOT_FOUND_ANSWER, move_answer
from cache.llm import CachedLLM
from cache.llm.mock import ScriptedLLM
from cache.perception.types import FreeRay, ViewpointPerception
from harness.runtime.agent_api import EpisodeSpec
from harness.runtime.env import Observation
from harness.runtime.host import Session
from harness.runtime.records import EpisodeRecord
from harness.runtime.replay import run_episode
from harness.runtime.trace import StepRecord, steps_from_json
from harness.world import World
from harness.world.types import Episode

INSTRUCTION = "go to the bedroom and find the lamp"
EXTRACTED = '{"room": "bedroom", "object": "lamp"}'
LABELS = frozenset({"lamp", "bed", "chair"})


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    return World(wk.write_house(tmp_path_factory.mktemp("house") / "world"))


@pytest.fixture(scope="module")
def episode(world: World) -> Episode:
    ep = next(e for e in world.episodes("val_unseen") if e.instr_id == "1_2_0")
    assert (ep.start, ep.heading) == ("h0", 0.0)
    return dataclasses.replace(ep, instruction=INSTRUCTION)


def observer_for(lamp: Mapping[str, float] | None = None, *, free: bool = True,
                 unavailable: Mapping[str, str] | None = None) -> Any:
    """A perception observer: a lamp (obj 2, view 15) scoring ``lamp[vp]`` at each viewpoint,
    a bed everywhere (obj 1, score 0.9, above the horizon); FREE at h0 and h1."""
    scores = dict(lamp or {})
    rays = {"h0": {"h1": FreeRay(2.5, 25, "door", 15), "k0": FreeRay(1.0, 10, "floor", 12),
                   "b4": FreeRay(4.0, 40, "max", 18)},
            "h1": {"L0": FreeRay(3.5, 35, "floor", 15), "b0": FreeRay(0.5, 5, "floor", 12)}}

    def observe(scan: str, vp: str) -> ViewpointPerception:
        rows = [row(12, "bed", 0.9, (300, 100, 40, 100), "1")]
        if vp in scores:
            rows.append(row(15, "lamp", scores[vp], (300, 380, 40, 100), "2"))
            rows.append(row(20, "lamp", scores[vp] / 2, (10, 380, 40, 100), None))
        missing = dict(unavailable or {})
        return ViewpointPerception(
            scan=scan, viewpoint=vp, backend="test",
            captions=tuple(f"{vp} view {i}" for i in range(36)),
            detections=tuple(sorted(dets(rows), key=lambda d: (d.view, d.label))),
            proposals=props(rows), labels=LABELS,
            masks=None, free=(rays.get(vp, {}) if free and "free" not in missing else None),
            unavailable=missing)

    return observe


class ScriptedNavigator:
    """A room navigator that plays given steps (then stops)."""

    def __init__(self, steps: Sequence[str]) -> None:
        self.steps = list(steps)
        self.resets: list[EpisodeSpec] = []
        self.seen: list[str] = []

    def reset(self, spec: EpisodeSpec) -> None:
        self.resets.append(spec)

    def act(self, observation: Observation) -> NavigatorStep:
        self.seen.append(observation.viewpoint)
        if self.steps:
            return NavigatorStep("move", self.steps.pop(0), "scripted")
        return NavigatorStep("stop", detail="scripted STOP")

    def finish(self) -> None:
        pass


#: The settings these tests were written for (the detector's confidence in the prompt, the
#: hand-off on a spent navigator budget); the paper's defaults are tested on their own.
LEGACY = {"show_confidence": True, "navigator_budget_handoff": True}


def agent_for(world: World, answers: Sequence[str], navigator: Any = None,
              **config: Any) -> tuple[ROAMAgent, Session, ScriptedLLM]:
    config = {**LEGACY, **config}
    llm = ScriptedLLM(list(answers))
    session = Session({"llm": CachedLLM(llm, mode="off")})
    config.setdefault("stages", "single" if navigator is None else "two")
    ctx = session.context(max_steps=40, seed=0, config=ROAMConfig(**config))
    return ROAMAgent(ctx, navigator=navigator), session, llm


def run(world: World, episode: Episode, agent: Any, log: Session, obs: Any = None,
        max_steps: int = 40) -> tuple[EpisodeRecord, tuple[StepRecord, ...]]:
    rec = run_episode(world, agent, episode, max_steps, obs or observer_for(), log)
    assert rec.error is None, rec.error
    return rec, steps_from_json(rec.trace)


def kinds(step: StepRecord) -> list[str]:
    return [e.kind for e in step.events]


def details(step: StepRecord) -> list[str]:
    return [e.detail for e in step.events]


def move(vp: str) -> str:
    return f" I go on.\n{move_answer(vp)}"


# ---- the extractor --------------------------------------------------------------------------


def test_extractor_answer_goes_into_the_explorer_prompt(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER])
    rec, (step,) = run(world, episode, agent, log)
    assert rec.outcome == "NOT_FOUND"
    ext, nav = step.calls
    assert ext.prompt_version == "roam-extractor-v1"
    assert ext.input.endswith(f"Instruction: {INSTRUCTION}\nAnswer:")
    assert nav.prompt_version == "roam-explorer-v1+roam-obs-v1"
    assert f"Begin!\nInstruction: {INSTRUCTION}\nTarget room: bedroom\nTarget object: lamp\n" \
        in nav.input
    assert details(step)[0] == "room-object extractor: room=bedroom, object=lamp (llm)"
    assert "detector: target 'lamp' -> label 'lamp'" in details(step)
    assert llm.calls[0].max_tokens == 96 and llm.calls[1].stop == ("\nObservation:",)


def test_extractor_parse_error_is_retried_with_the_error(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, ["I think a bedroom.", EXTRACTED, NOT_FOUND_ANSWER])
    rec, (step,) = run(world, episode, agent, log)
    assert kinds(step)[:3] == ["parse_error", "retry", "ok"]
    assert 'no JSON object with "room" and "object"' in details(step)[0]
    again = llm.calls[1].messages
    assert [m.role for m in again] == ["user", "assistant", "user"]
    assert again[1].text == "I think a bedroom."
    assert again[2].text.startswith('Your answer could not be read: no JSON object with "room"')
    assert details(step)[2] == "room-object extractor: room=bedroom, object=lamp (llm)"


def test_extractor_fallback_is_bounded_and_recorded(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, ["?", '{"room": "bedroom"}', NOT_FOUND_ANSWER],
                                extractor_retries=1)
    rec, (step,) = run(world, episode, agent, log)
    assert kinds(step)[:4] == ["parse_error", "retry", "parse_error", "ok"]
    assert details(step)[2].endswith('the JSON object has no non-empty "object"; no re-ask left')
    assert details(step)[3].startswith("room-object extractor fallback after 2 unreadable "
                                       "answers: room=bedroom, object=unknown (fallback)")
    # The fallback's object: the vocabulary label the instruction names (lamp, not a room).
    assert ("detector: no extracted object; the instruction names label 'lamp': used as the "
            "target") in details(step)
    assert "Target object: lamp" in step.calls[-1].input and len(llm.calls) == 3


def test_object_outside_the_vocabulary_is_a_recorded_miss(world: World,
                                                          episode: Episode) -> None:
    ep = dataclasses.replace(episode, instruction="go to the bedroom and play the piano")
    agent, log, _ = agent_for(world, ['{"room": "bedroom", "object": "piano"}', NOT_FOUND_ANSWER])
    rec, (step,) = run(world, ep, agent, log, obs=observer_for({"h0": 0.99}))
    assert rec.outcome == "NOT_FOUND"  # a lamp at 0.99 is not the piano
    assert ("detector: extracted object 'piano' is not in the detection vocabulary (3 labels) "
            "and the instruction names no vocabulary label: D unavailable, so no FOUND by the "
            "detector") in details(step)
    assert "Target object: 'piano' is not in the detector's vocabulary: no confidence available" \
        in step.observation


# ---- the detector threshold -----------------------------------------------------------------


@pytest.mark.parametrize(("score", "tau", "found"), [
    (0.75, 0.75, True), (0.7499, 0.75, False), (0.80, 0.81, False), (0.81, 0.81, True)])
def test_found_exactly_when_d_reaches_tau(world: World, episode: Episode, score: float,
                                          tau: float, found: bool) -> None:
    agent, log, llm = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER], tau=tau)
    rec, (step,) = run(world, episode, agent, log, obs=observer_for({"h0": score}))
    if found:
        assert (rec.outcome, rec.pred_obj_id, step.parsed) == ("FOUND", "2", "found 2")
        assert len(step.calls) == 1  # the extractor only: the detector decides FOUND
        assert details(step)[-1] == (f"FOUND: D(h0, 'lamp') = {score:.3f} >= tau {tau:.2f} "
                                     "(view 15); grounded object 2")
    else:
        assert rec.outcome == "NOT_FOUND" and len(step.calls) == 2
        assert (f'Target object "lamp": detector confidence {score:.2f} at this viewpoint '
                f"(FOUND needs {tau:.2f})") in step.observation


def test_found_after_moves_grounds_the_best_detection(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, move("h1"), move("b0")])
    rec, steps = run(world, episode, agent, log, obs=observer_for({"h1": 0.5, "b0": 0.9}))
    assert rec.trajectory == ("h0", "h1", "b0") and (rec.outcome, rec.pred_obj_id) == ("FOUND",
                                                                                      "2")
    assert [s.parsed for s in steps] == ['move "h1"', 'move "b0"', "found 2"]
    assert steps[2].calls == ()


# ---- the NOT-FOUND causes -------------------------------------------------------------------


def test_evidence_backed_stop(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, move("h1"),
                                      "Thought: I checked that no objects are hidden, I can "
                                      "stop.\nFinal Answer: Not found!"])
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.trajectory) == ("NOT_FOUND", ("h0", "h1"))
    assert details(steps[1])[-1] == ("NOT-FOUND: the explorer's evidence-backed stop (Final "
                                     "Answer: Not found) after 1 explorer moves")


def test_frontier_exhaustion(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [EXTRACTED, move("b4")])
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.trajectory) == ("NOT_FOUND", ("h0", "b4"))
    assert steps[1].calls == () and steps[1].kind == "ok"
    assert details(steps[1]) == ["NOT-FOUND: frontier exhausted: every candidate of b4 (1) is "
                                 "visited"]


def test_exploration_budget(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, move("h1")], explore_budget=1)
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.trajectory) == ("NOT_FOUND", ("h0", "h1"))
    assert steps[1].kind == "budget" and steps[1].calls == ()
    assert details(steps[1]) == ["NOT-FOUND: exploration budget of 1 explorer moves spent"]


def test_the_episode_step_budget_ends_exploration_too(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, move("h1")])
    rec, steps = run(world, episode, agent, log, max_steps=1)
    assert rec.outcome == "NOT_FOUND" and steps[1].kind == "budget"
    assert details(steps[1]) == ["NOT-FOUND: the episode's step budget is spent (1 moves)"]


# ---- explorer failure paths -----------------------------------------------------------------


def test_parse_error_then_retry(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [EXTRACTED, "Let me look around.", move("k0"),
                                        NOT_FOUND_ANSWER])
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "k0")
    assert kinds(steps[0])[-3:] == ["parse_error", "retry", "ok"]
    assert steps[0].kind == "parse_error"
    assert steps[0].calls[2].input.endswith(
        "instruction, Let me look around.\nObservation: Invalid Format: give either 'Action: "
        "action_maker' with 'Action Input: \"<viewpoint id>\"', or 'Final Answer: Not found!'"
        "\nThought: ")


def test_invented_viewpoint_is_refused(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, move("zz9"), move("b4")])
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "b4")
    assert kinds(steps[0])[-3:] == ["invalid_viewpoint", "retry", "ok"]
    assert ("Observation: ViewpointID 'zz9' is not valid, agent not moved. Do not fabricate "
            "nonexistent viewpoint IDs. The navigable viewpoints you can choose from the "
            "current viewpoint are: ['b4', 'h1', 'k0'].") in steps[0].calls[2].input


def test_found_without_the_detector_is_refused(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, "I see it.\nFinal Answer: Found",
                                      NOT_FOUND_ANSWER], max_retries=1)
    rec, steps = run(world, episode, agent, log, obs=observer_for({"h0": 0.6}))
    assert rec.outcome == "NOT_FOUND"
    assert kinds(steps[0])[-3:] == ["parse_error", "retry", "ok"]
    assert details(steps[0])[-3] == ("Final Answer: Found without the detector's confirmation "
                                     "(D 0.60 < tau 0.75)")
    assert ("Observation: FOUND is the detector's decision and it does not confirm the target "
            "here (confidence 0.60, FOUND needs 0.75).") in steps[0].calls[2].input


def test_retries_are_bounded(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, "??", move("nowhere")], max_retries=1)
    rec, (step,) = run(world, episode, agent, log)
    assert (rec.outcome, rec.decision) == ("GAVE_UP", None)
    assert kinds(step)[-3:] == ["parse_error", "retry", "invalid_viewpoint"]
    assert details(step)[-1].endswith("no re-ask left, the agent gives up")


def test_iteration_cap(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [EXTRACTED, "hmm", move("h1"), move("L0")],
                                max_iterations=3)
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.trajectory) == ("GAVE_UP", ("h0", "h1", "L0"))
    assert steps[2].kind == "iteration_cap" and steps[2].calls == ()
    assert details(steps[2]) == ["3 explorer calls made, the cap is max_iterations=3"]
    assert len(llm.calls) == 4  # the extractor is outside the cap


def test_constrained_calls(world: World, episode: Episode) -> None:
    agent, log, llm = agent_for(world, [EXTRACTED, move_answer("h1"), NOT_FOUND_ANSWER],
                                constrained=True)
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "h1") and rec.outcome == "NOT_FOUND"
    call = steps[0].calls[1]
    assert call.choices == (move_answer("b4"), move_answer("h1"), move_answer("k0"),
                            NOT_FOUND_ANSWER)
    assert llm.calls[1].stop == () and llm.calls[1].choice_norm == "per_char"
    assert call.input.endswith('Action Input: "k0"\n\nFinal Answer: Not found!')
    assert llm.calls[0].choices == ()


# ---- FREE in the prompt ---------------------------------------------------------------------


def test_free_on_shows_the_paragraphs_and_the_clearances(world: World,
                                                         episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER], use_free=True)
    _, (step,) = run(world, episode, agent, log)
    nav = step.calls[1]
    assert FREE_PARAGRAPHS in nav.input and nav.prompt_version == "roam-explorer-v1+roam-obs-v1"
    assert ('"h1": heading 90.0, elevation 0.0, distance 3.00 m, free space 2.50 m'
            in step.observation)
    assert '"b4": heading -90.0, elevation 0.0, distance 3.00 m, free space 4.00 m' \
        in step.observation


def test_free_off_leaves_them_out(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER], use_free=False)
    _, (step,) = run(world, episode, agent, log)
    nav = step.calls[1]
    assert FREE_PARAGRAPHS not in nav.input and "free space" not in nav.input
    assert "how many meters extend" not in nav.input
    assert nav.prompt_version == "roam-explorer-v1-no-free+roam-obs-v1"
    assert '"h1": heading 90.0, elevation 0.0, distance 3.00 m\n' in step.observation
    assert not any("FREE" in d for d in details(step))


def test_free_unavailable_runs_as_the_no_free_ablation(world: World, episode: Episode) -> None:
    why = "real REVERIE data has no depth"
    agent, log, _ = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER], use_free=True)
    _, (step,) = run(world, episode, agent, log,
                     obs=observer_for(unavailable={"free": why, "masks": why}))
    nav = step.calls[1]
    assert FREE_PARAGRAPHS not in nav.input
    assert nav.prompt_version == "roam-explorer-v1-no-free+roam-obs-v1"
    assert f"Free space (FREE clearance) is unavailable: {why}." in step.observation
    assert (f"FREE unavailable ({why}): the explorer runs as the no-FREE ablation"
            in details(step))


def test_older_steps_are_summarised_in_the_scratchpad(world: World, episode: Episode) -> None:
    agent, log, _ = agent_for(world, [EXTRACTED, move("h1"), move("L0"), NOT_FOUND_ANSWER])
    _, steps = run(world, episode, agent, log)
    last = steps[2].calls[0].input
    assert ('Action Input: "h1"\nObservation: Current Viewpoint "h1" (visited; objects: bed)'
            in last)
    assert 'Action Input: "L0"\nObservation: Current Viewpoint "L0": Front:' in last
    assert 'Initial Observation: Current Viewpoint "h0": Front:' in last


# ---- two stages -----------------------------------------------------------------------------


def test_hand_off_when_the_navigator_stops(world: World, episode: Episode) -> None:
    nav = ScriptedNavigator(["h1", "b0"])
    agent, log, _ = agent_for(world, [EXTRACTED], navigator=nav)
    rec, steps = run(world, episode, agent, log, obs=observer_for({"h0": 0.9, "b0": 0.8}))
    # The lamp at h0 scores 0.9, but the detector is the explorer's: stage 1 does not stop.
    assert (rec.outcome, rec.trajectory, rec.pred_obj_id) == ("FOUND", ("h0", "h1", "b0"), "2")
    assert nav.resets[0].instruction == INSTRUCTION and nav.seen == ["h0", "h1", "b0"]
    assert [s.parsed for s in steps] == ['navigator: move "h1"', 'navigator: move "b0"',
                                         "found 2"]
    assert details(steps[0])[-1] == "room navigator: move to h1 (scripted)"
    assert details(steps[2])[0] == ("hand-off to the in-room explorer at step 2 (b0): the room "
                                    "navigator stopped (scripted STOP)")


def test_explorer_knows_the_navigators_viewpoints(world: World, episode: Episode) -> None:
    nav = ScriptedNavigator(["h1"])
    agent, log, _ = agent_for(world, [EXTRACTED, move("b0"), NOT_FOUND_ANSWER], navigator=nav)
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "h1", "b0")
    prompt = steps[1].calls[0].input
    assert ("Target object: lamp\nViewpoints visited before the hand-off: \"h0\"\nInitial "
            'Observation: Current Viewpoint "h1"') in prompt


def test_hand_off_when_the_navigator_budget_ends(world: World, episode: Episode) -> None:
    nav = ScriptedNavigator(["h1", "b0", "b1"])
    agent, log, _ = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER], navigator=nav,
                              navigator_steps=2)
    rec, steps = run(world, episode, agent, log)
    assert rec.trajectory == ("h0", "h1", "b0") and rec.outcome == "NOT_FOUND"
    assert details(steps[2])[0] == ("hand-off to the in-room explorer at step 2 (b0): the room "
                                    "navigator's budget of 2 moves ended before it stopped")


def test_navigator_budget_without_hand_off_ends_the_episode(world: World,
                                                            episode: Episode) -> None:
    nav = ScriptedNavigator(["h1", "b0"])
    agent, log, llm = agent_for(world, [EXTRACTED], navigator=nav, navigator_steps=1,
                                navigator_budget_handoff=False)
    rec, steps = run(world, episode, agent, log)
    assert (rec.outcome, rec.decision, rec.trajectory) == ("GAVE_UP", None, ("h0", "h1"))
    assert steps[1].kind == "budget" and len(llm.calls) == 1
    assert details(steps[1]) == ["the room navigator's budget of 1 moves ended before it "
                                 "stopped; navigator_budget_handoff=false: the episode ends "
                                 "without a decision"]


def test_the_episode_budget_during_navigation_hands_off(world: World, episode: Episode) -> None:
    nav = ScriptedNavigator(["h1", "b0"])
    agent, log, _ = agent_for(world, [EXTRACTED], navigator=nav)
    rec, steps = run(world, episode, agent, log, max_steps=1)
    assert rec.outcome == "NOT_FOUND" and rec.trajectory == ("h0", "h1")
    assert details(steps[1])[0] == ("hand-off to the in-room explorer at step 1 (h1): the "
                                    "episode's step budget ended during navigation (1 moves)")
    assert steps[1].kind == "budget"


def test_the_papers_defaults_show_no_confidence_and_end_on_a_spent_navigator(
        world: World, episode: Episode) -> None:
    """ROAM as the appendix states it: the explorer prompt shows neither D nor tau (the
    detector still decides FOUND at D >= tau), and a navigator that spends its budget ends
    the episode (no hand-off)."""
    from agents.roam.config import ROAMConfig

    assert (ROAMConfig().show_confidence, ROAMConfig().navigator_budget_handoff) == (False,
                                                                                    False)
    agent, log, _ = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER], show_confidence=False)
    rec, (step,) = run(world, episode, agent, log, obs=observer_for({"h0": 0.5}))
    assert rec.outcome == "NOT_FOUND" and len(step.calls) == 2
    assert "confidence" not in step.observation and "FOUND needs" not in step.observation
    prompt = step.calls[1].input
    assert "detector confidence" not in prompt and "FOUND needs" not in prompt
    agent, log, _ = agent_for(world, [EXTRACTED, NOT_FOUND_ANSWER], show_confidence=False)
    rec, (step,) = run(world, episode, agent, log, obs=observer_for({"h0": 0.8}))
    assert rec.outcome == "FOUND"  # D 0.8 >= tau 0.75, shown or not
