"""The Set-of-Marks agent: its parser, its failure paths, its images, and the mock's reading."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents.som.agent import SoMAgent, SoMConfig
from agents.som.mock import answer as mock_answer
from agents.som.parser import AnswerError, SoMAction, parse_answer
from cache.llm import CachedLLM
from cache.llm.mock import MockLLM, ScriptedLLM
from cache.llm.mock_kit import MockDraw, profile
from cache.perception import PerceptionCache
from cache.perception.types import ALL_KINDS
from harness.references.episodes import References
from harness.runtime.host import Session
from harness.runtime.records import read_records
from harness.runtime.replay import ReplayConfig, replay, run_episode, select_episodes
from harness.runtime.trace import steps_from_json
from harness.world import World


@pytest.mark.parametrize("text, want", [
    ("Thought: go\nAction: 2", SoMAction("mark", 2)),
    ("Thought: x\nAction: mark #3.", SoMAction("mark", 3)),
    ("Action: FOUND", SoMAction("found")),
    ("Thought: nothing\n**Action:** not-found", SoMAction("not_found")),
    ("Action: NOT FOUND", SoMAction("not_found")),
    ("Action: 1\nThought: no wait\nAction: 4", SoMAction("mark", 4)),  # the last one counts
])
def test_parse_answer(text: str, want: SoMAction) -> None:
    assert parse_answer(text) == want


@pytest.mark.parametrize("text, why", [
    ("I would go left.", "no line starting with 'Action:'"),
    ("Action: the door", "is not a mark number"),
])
def test_parse_answer_errors(text: str, why: str) -> None:
    with pytest.raises(AnswerError, match=why):
        parse_answer(text)


# ---- the agent on the fixture world, with a scripted VLM -------------------------------------

@pytest.fixture(scope="module")
def observer(small_perception: Path, world: World) -> PerceptionCache:
    return PerceptionCache.open(small_perception, backend="sim", kinds=ALL_KINDS, world=world)


def _run(world: World, observer: PerceptionCache, answers: list[str], max_steps: int = 40,
         **cfg: object) -> tuple[object, list]:
    log = Session({"vlm": CachedLLM(ScriptedLLM(answers), mode="off")})
    ctx = log.context(max_steps=max_steps, seed=0, config=SoMConfig(**cfg))  # type: ignore[arg-type]
    cfg_ = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=1)
    ep = select_episodes(world, cfg_, References(world))[0]
    rec = run_episode(world, SoMAgent(ctx), ep, max_steps, observer, log)
    return rec, list(steps_from_json(rec.trace))


def test_a_move_then_not_found_and_the_images_sent(world: World,
                                                   observer: PerceptionCache) -> None:
    rec, steps = _run(world, observer, ["Thought: go\nAction: 1", "Action: NOT-FOUND"])
    assert rec.outcome == "NOT_FOUND" and rec.steps == 1  # type: ignore[attr-defined]
    assert [s.kind for s in steps] == ["ok", "ok"]
    assert [s.parsed for s in steps] == ["mark 1", "not_found"]
    first = steps[0].calls[0]
    # Four context views (front/right/rear/left) cover every mark of the first viewpoint;
    # each image goes as a content part and is recorded by its hash.
    assert first.input.count("<image sha256=") == 4
    assert "Mark 1:" in steps[0].observation and first.role == "vlm"
    # The marked view is a new image: its hash is not the cached raw view's.
    p = observer.observation(world.scan(world.episodes("val_unseen")[0].scan).id,
                             steps[0].viewpoint)
    import hashlib

    raw = {hashlib.sha256(p.image(v)).hexdigest() for v in range(36)}
    marked = [line for line in first.input.splitlines() if ", marks " in line]
    assert marked and all(line.split("sha256=")[1].rstrip(">") not in raw for line in marked)
    unmarked = [line for line in first.input.splitlines()
                if "<image" in line and ", marks " not in line]
    assert all(line.split("sha256=")[1].rstrip(">") in raw for line in unmarked)


def test_parse_error_is_retried_with_the_error(world: World,
                                               observer: PerceptionCache) -> None:
    rec, steps = _run(world, observer, ["I like the left one.", "Action: FOUND"])
    assert rec.outcome == "FOUND"  # type: ignore[attr-defined]
    s = steps[0]
    assert s.kind == "parse_error" and [e.kind for e in s.events] == ["parse_error", "retry"]
    assert len(s.calls) == 2 and "could not be used: there is no line starting with " \
        "'Action:'" in s.calls[1].input


def test_an_invented_mark_is_refused_and_the_agent_stays(world: World,
                                                         observer: PerceptionCache) -> None:
    rec, steps = _run(world, observer, ["Action: 42", "Action: NOT-FOUND"])
    assert rec.outcome == "NOT_FOUND" and rec.steps == 0  # type: ignore[attr-defined]
    assert steps[0].kind == "invalid_viewpoint"
    assert "mark 42 is not on the views" in steps[0].events[0].detail


def test_too_many_bad_answers_give_up_without_a_decision(world: World,
                                                         observer: PerceptionCache) -> None:
    rec, steps = _run(world, observer, ["no", "no", "no"], max_retries=2)
    assert rec.outcome == "GAVE_UP" and rec.decision is None  # type: ignore[attr-defined]
    assert [e.kind for e in steps[0].events] == ["parse_error", "retry", "parse_error", "retry",
                                                 "parse_error", "iteration_cap"]


def test_the_iteration_cap_ends_the_episode(world: World, observer: PerceptionCache) -> None:
    rec, steps = _run(world, observer, ["Action: 1", "Action: 1"], max_iterations=2)
    assert rec.outcome == "GAVE_UP" and rec.steps == 2  # type: ignore[attr-defined]
    assert steps[-1].kind == "iteration_cap" and steps[-1].calls == ()


def test_no_moves_left_allows_only_a_decision(world: World, observer: PerceptionCache) -> None:
    rec, steps = _run(world, observer, ["Action: 1", "Action: FOUND"], max_steps=0)
    assert steps[0].kind == "invalid_viewpoint" and rec.outcome == "FOUND"  # type: ignore[attr-defined]
    assert "You have no moves left" in steps[0].observation


def test_constrained_calls_list_every_allowed_action(world: World,
                                                     observer: PerceptionCache) -> None:
    rec, steps = _run(world, observer, ["Action: NOT-FOUND"], constrained=True)
    n = steps[0].observation.count("\nMark ")
    assert steps[0].calls[0].choices == (*(f"Action: {k}" for k in range(1, n + 1)),
                                         "Action: FOUND", "Action: NOT-FOUND")


# ---- the mock reads the prompt ---------------------------------------------------------------

PROMPT = ("Red circles with white numbers mark the places you can move to next.\n"
          "Instruction: find the vase in the bedroom\nStep 2; moves left: 38.\n"
          "Your previous actions: moved to mark 1 (2.0 m); moved to mark 2 (1.5 m).\n"
          "Marked places:\nMark 1: 30 degrees left, 2.0 m away (visited)\n"
          "Mark 2: straight ahead, 1.5 m away\nMark 3: 90 degrees right, 4.2 m away\n")


def test_mock_answer_depends_only_on_the_prompt() -> None:
    p = profile("mock-careful")
    a = mock_answer(PROMPT, p, MockDraw(PROMPT))
    assert a == mock_answer(PROMPT, p, MockDraw(PROMPT))
    assert parse_answer(a) == SoMAction("mark", 3)  # commonsense: the farthest unvisited
    visited = PROMPT.replace("4.2 m away", "4.2 m away (visited)").replace(
        "1.5 m away", "1.5 m away (visited)")
    # mock-llm-v1 needs 6 moves before it may stop; mock-hasty 2: every mark visited -> stop.
    assert parse_answer(mock_answer(visited, profile("mock-hasty"), MockDraw(visited))) in (
        SoMAction("not_found"), SoMAction("found"))


def test_mock_profiles_inject_failures_at_their_rate() -> None:
    bad = 0
    for k in range(400):
        prompt = PROMPT.replace("Step 2", f"Step {k}")
        try:
            act = parse_answer(mock_answer(prompt, profile("mock-noisy"), MockDraw(prompt)))
            bad += act.kind == "mark" and act.mark not in (1, 2, 3)
        except AnswerError:
            bad += 1
    assert 80 <= bad <= 160  # error_rate 0.3 of 400 = 120
    assert MockLLM("mock-llm-v1").profile.error_rate == 0.0


def test_replay_som_with_mock_profiles(small_world: Path, small_perception: Path,
                                       tmp_path: Path) -> None:
    world = World(small_world, "fixture")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world), limit=8,
                       perception="sim", llm_model="mock-noisy")
    run = replay(world, cfg, "som", {}, tmp_path, progress=False,
                 cache_dir=str(small_perception))
    recs = read_records(run)
    assert len(recs) == 8 and not any(r.outcome == "ERROR" for r in recs)
    m = json.loads((run / "manifest.json").read_text())
    from cache.llm.mock_kit import mock_sources_hash

    assert m["models"] == {"vlm": {"backend": "mock", "model": "mock-noisy",
                                   "endpoint": f"mock-sources-{mock_sources_hash()}"}}
    assert m["agent_config"]["context_views"] == 4


def test_llm_cache_replay_and_two_workers_write_the_same_run(small_world: Path,
                                                             small_perception: Path,
                                                             tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    import shutil

    from harness.runtime.records import read_calls

    monkeypatch.setattr("harness.runtime.replay.code_version", lambda: "c" * 16)
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    shutil.rmtree(cache / "llm", ignore_errors=True)
    world = World(small_world, "fixture")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world), limit=20,
                       perception="sim", llm_model="mock-hasty")
    first = replay(world, cfg, "som", {}, tmp_path / "a", progress=False, cache_dir=str(cache))
    again = replay(world, cfg, "som", {}, tmp_path / "b", progress=False, cache_dir=str(cache),
                   llm_cache_mode="replay", workers=2)
    assert set(read_calls(first).values()) == {"miss"}
    # Replay-only: every answer from the cache (a miss would have stopped the run), no call.
    assert set(read_calls(again).values()) == {"hit"}
    for name in ("manifest.json", "episodes.parquet"):
        assert (first / name).read_bytes() == (again / name).read_bytes(), name
