"""The MapGPT agent driven by a scripted LLM on the hand-built HOUSE (tests/worldkit.py) with a
hand-made perception observer: the prompt of a step worked out by hand (map, history,
planning carried over), FOUND grounding, every failure path (parse_error + retry,
invalid_viewpoint, retries exhausted, iteration_cap), choice-constrained calls, and image mode
with view images carrying PNG bytes."""

from __future__ import annotations

import dataclasses
import hashlib
import struct
import zlib
from collections.abc import Sequence
from types import MappingProxyType
from typing import Any

import pytest
import worldkit as wk
from detkit import dets, props, row

from agents.mapgpt.agent import MapGPTConfig, make_mapgpt
from agents.mapgpt.prompts import (
    CANONICAL_MARKER,
    FOUND_TEXT,
    NOT_FOUND_TEXT,
    RETRY_MARKER,
    canonical_answer,
)
from cache.llm import CachedLLM
from cache.llm.mock import ScriptedLLM
from cache.llm.types import ImagePart, TextPart
from cache.perception.types import ViewImage, ViewImages, ViewpointPerception
from harness.runtime.host import Session
from harness.runtime.records import EpisodeRecord
from harness.runtime.replay import run_episode
from harness.runtime.trace import StepRecord, steps_from_json
from harness.world import World
from harness.world.types import Episode

INSTRUCTION = "go to the bedroom and find the lamp"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    return World(wk.write_house(tmp_path_factory.mktemp("house") / "world"))


@pytest.fixture(scope="module")
def episode(world: World) -> Episode:
    ep = next(e for e in world.episodes("val_unseen") if e.instr_id == "1_2_0")
    assert (ep.start, ep.heading) == ("h0", 0.0)
    return dataclasses.replace(ep, instruction=INSTRUCTION)


def png(tag: str) -> bytes:
    """A valid 1x1 PNG whose pixel depends on ``tag`` (so every view has its own bytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))
    rgb = hashlib.sha256(tag.encode()).digest()[:3]
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 1, 1, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" + rgb)) + chunk(b"IEND", b""))


# b0 sees the lamp twice and a bed (which the instruction names as a room, not an object).
DETECTIONS = {
    "b0": (row(4, "bed", 0.99, (0, 0, 9, 9), "1"),
           row(5, "lamp", 0.40, (0, 0, 9, 9), "5"),
           row(6, "lamp", 0.70, (0, 0, 9, 9), "2")),
    "h1": (row(0, "chair", 0.60, (0, 0, 9, 9), "3"),),
}


def observer(images: str = "none", unavailable: dict[str, str] | None = None
             ) -> Any:
    """(scan, viewpoint) -> perception: caption ``"<vp> view <i>"`` per view; images
    ``"png"`` (PNG bytes per view), ``"none"`` (not loaded) or unavailable by ``unavailable``."""
    def read(scan: str, vp: str) -> tuple[ViewImage, ...]:
        return tuple(ViewImage(i, "png", 1, 1, png(f"{vp}/{i}")) for i in range(36))

    def observe(scan: str, vp: str) -> ViewpointPerception:
        return ViewpointPerception(
            scan=scan, viewpoint=vp, backend="test",
            captions=tuple(f"{vp} view {i}" for i in range(36)),
            detections=dets(DETECTIONS.get(vp, ())), proposals=props(DETECTIONS.get(vp, ())),
            labels=frozenset({"bed", "lamp", "chair"}),
            masks=None, free=None, unavailable=MappingProxyType(dict(unavailable or {})),
            images=ViewImages(scan, vp, read) if images == "png" else None)
    return observe


def run(world: World, episode: Episode, answers: Sequence[str], obs: Any = None,
        max_steps: int = 10, **cfg: Any) -> tuple[EpisodeRecord, tuple[StepRecord, ...],
                                                  ScriptedLLM]:
    scripted = ScriptedLLM(answers)
    log = Session({"llm": CachedLLM(scripted, mode="off")})
    # text mode unless a test says otherwise: the hand-worked prompts describe places by
    # their captions
    ctx = log.context(max_steps=max_steps, seed=0,
                      config=MapGPTConfig(**{"mode": "text", **cfg}))
    record = run_episode(world, make_mapgpt(ctx), episode, max_steps,
                         obs if obs is not None else observer(), log)
    assert record.error is None, record.error
    return record, steps_from_json(record.trace), scripted


def answer(letter: str, plan: str = "p") -> str:
    return f'{{"Thought": "t", "New Planning": "{plan}", "Action": "{letter}"}}'


def events(step: StepRecord) -> list[str]:
    return [e.kind for e in step.events]


# HOUSE from h0 facing +y (heading 0): neighbours b4 (west, -90 deg, view 21), h1 (east,
# +90 deg, view 15), k0 (north, ahead, view 12) -> Places 1, 2, 3 in candidate (id) order.
STEP0_OPTIONS = ["A. turn left to Place 1, which shows: h0 view 21",
                 "B. turn right to Place 2, which shows: h0 view 15",
                 "C. go forward to Place 3, which shows: h0 view 12"]


def test_a_walk_with_map_history_planning_and_grounding(world: World,
                                                        episode: Episode) -> None:
    record, steps, scripted = run(
        world, episode, [answer("B", "Go right to the hallway, then the bedroom."),
                         answer("D", "Enter the bedroom at Place 5."), answer("A")],
        stop_after=1)
    assert record.trajectory == ("h0", "h1", "b0")
    # FOUND grounds the best-scoring lamp ("bedroom" does not name the bed).
    assert (record.outcome, record.pred_obj_id) == ("FOUND", "2")
    assert [s.action for s in steps] == ["move h1", "move b0", "found 2"]
    assert [events(s) for s in steps] == [["ok"], ["ok"], ["ok"]]
    assert steps[0].parsed == 'move "h1" (option B, Place 2)'
    assert steps[2].parsed == 'found "2" (option A)'
    first = steps[0].observation.split("\n")
    assert first[first.index("Action options (step 0):") + 1:-1] == STEP0_OPTIONS
    assert "Note:" not in steps[0].observation
    # Step 1 at h1, arrived heading east (90 deg): L0 ahead (view 15), b0 to the left (north,
    # view 12), h0 behind (west, view 21) -> Places 4, 5, 0. b4 and k0 are seen, not visited,
    # not neighbours of h1: Supplementary Info. The plan of step 0 is carried.
    assert steps[1].observation == "\n".join([
        f"Instruction: {INSTRUCTION}",
        "History: step 0: turn right to Place 2, which shows: h0 view 15",
        "Trajectory: Place 0 2",
        "Map:",
        "Place 0 is connected with Places 1, 2, 3",
        "Place 2 is connected with Places 4, 5, 0",
        "Supplementary Info:",
        "Place 1, which shows: h0 view 21",
        "Place 3, which shows: h0 view 12",
        "Current Place: Place 2. Objects detected around you: chair.",
        "Previous Planning:",
        "Go right to the hallway, then the bedroom.",
        "Action options (step 1):",
        f"A. {FOUND_TEXT}",
        f"B. {NOT_FOUND_TEXT}",
        "C. go forward to Place 4, which shows: h1 view 15",
        "D. turn left to Place 5, which shows: h1 view 12",
        "E. turn around to Place 0, which shows: h1 view 21",
        "Answer with one JSON object; 'Action' is one of: A, B, C, D, E."])
    third = steps[2].observation
    assert "Trajectory: Place 0 2 5" in third and "Enter the bedroom at Place 5." in third
    assert "Objects detected around you: bed, lamp." in third  # best first, >= 0.5 only
    # The model saw exactly the observation (system message, then it).
    req = scripted.calls[1]
    assert [m.role for m in req.messages] == ["system", "user"]
    assert req.messages[1].text == steps[1].observation
    assert req.prompt_version == "mapgpt-nf-v1" and req.max_tokens == 1000
    assert req.temperature == 0.0 and req.choices == ()


def test_decisions_only_from_stop_after(world: World, episode: Episode) -> None:
    # stop_after=3 (MapGPT's default): steps 0-2 offer moves only.
    record, steps, _ = run(world, episode, [answer("B"), answer("A"), answer("B"),
                                            answer("B")])
    assert [s.observation.count(FOUND_TEXT) for s in steps] == [0, 0, 0, 1]
    assert record.outcome == "NOT_FOUND" and record.steps == 3


def test_an_unusable_answer_is_option_0_as_mapgpts_parser_reads_it(world: World,
                                                                   episode: Episode) -> None:
    """MapGPT's parse_json_action: an answer without a usable Action is option 0, asked
    nothing more; its New Planning is still carried (parse_json_planning)."""
    # step 0 (before stop_after): option A is the first move, to Place 1 (b4); "C." is not
    # exactly a letter, so MapGPT's parser cannot use it
    record, steps, scripted = run(world, episode, [
        '{"Thought": "t", "New Planning": "look left", "Action": "C."}', "no JSON here"],
        stop_after=1)
    assert events(steps[0]) == ["parse_error"] and len(steps[0].calls) == 1
    assert "must be exactly one option letter" in steps[0].events[0].detail
    assert steps[0].action == "move b4"
    assert "option A: the unusable answer read as MapGPT's parser reads it" in steps[0].parsed
    assert "Previous Planning:\nlook left\n" in scripted.calls[1].messages[1].text
    # from stop_after on option A is STOP, here FOUND where the agent stands (b4)
    assert events(steps[1]) == ["parse_error"] and steps[1].action.startswith("found")
    assert record.outcome == "FOUND" and len(scripted.calls) == 2 and record.steps == 1


def test_parse_error_is_re_asked_with_the_reason(world: World, episode: Episode) -> None:
    record, steps, scripted = run(world, episode, ["I would go right.", answer("B")],
                                  stop_after=0, on_unusable="retry")
    assert record.outcome == "NOT_FOUND"
    assert events(steps[0]) == ["parse_error", "retry", "ok"]
    assert steps[0].kind == "parse_error"
    assert steps[0].events[0].detail == "no JSON object in the answer"
    assert len(steps[0].calls) == 2
    retry = scripted.calls[1].messages
    assert [m.role for m in retry] == ["system", "user", "assistant", "user"]
    assert retry[2].text == "I would go right."
    assert retry[3].text.startswith(f"{RETRY_MARKER} no JSON object in the answer. You are "
                                    "still at Place 0.")
    assert "option letters A, B, C, D, E" in retry[3].text


def test_made_up_move_is_refused_and_the_agent_stays(world: World, episode: Episode) -> None:
    record, steps, _ = run(world, episode, ['{"Action": "Place 9"}', answer("C"), answer("B")],
                           stop_after=0, on_unusable="retry", strict_letters=False)
    assert events(steps[0]) == ["invalid_viewpoint", "retry", "ok"]
    assert "Place 9 is not one of this step's options" in steps[0].events[0].detail
    # Nothing moved on the refused answer: the step's one action is the re-asked one.
    assert steps[0].action == "move b4" and steps[0].viewpoint == "h0"
    assert record.trajectory == ("h0", "b4") and record.outcome == "NOT_FOUND"


def test_retries_run_out_then_give_up(world: World, episode: Episode) -> None:
    record, steps, scripted = run(world, episode, ["x", '{"Action": "Z"}'], max_retries=1,
                                  on_unusable="retry")
    assert events(steps[0]) == ["parse_error", "retry", "parse_error"]
    assert "must be exactly one option letter (A, B, C), got 'Z'" in steps[0].events[2].detail
    assert record.outcome == "GAVE_UP" and record.decision is None
    assert steps[0].action == "give_up" and "no usable answer" in steps[0].parsed
    assert len(scripted.calls) == 2


def test_iteration_cap(world: World, episode: Episode) -> None:
    # Two calls per episode: two moves (h0 -> b4 -> h0), then the cap.
    record, steps, _ = run(world, episode, [answer("A"), answer("A")], max_iterations=2)
    assert record.trajectory == ("h0", "b4", "h0")
    assert events(steps[2]) == ["iteration_cap"] and steps[2].calls == ()
    assert record.outcome == "GAVE_UP"
    # Re-asks count too: the cap ends a step's retries.
    record, steps, _ = run(world, episode, ["x", "y"], max_iterations=2, max_retries=5,
                           on_unusable="retry")
    assert events(steps[0]) == ["parse_error", "retry", "parse_error", "iteration_cap"]
    assert record.outcome == "GAVE_UP"


def test_no_moves_left_offers_only_decisions(world: World, episode: Episode) -> None:
    record, steps, _ = run(world, episode, [answer("B"), answer("A")], max_steps=1)
    last = steps[1].observation
    assert "Note: no moves are left in the step budget: decide now" in last
    assert "to Place" not in last.split("Action options")[1]
    assert record.outcome == "FOUND" and record.pred_obj_id is None  # h1 sees no lamp


def test_constrained_mode(world: World, episode: Episode) -> None:
    record, steps, scripted = run(world, episode, [canonical_answer("B")], stop_after=0,
                                  constrained=True)
    assert record.outcome == "NOT_FOUND"
    want = tuple(canonical_answer(letter) for letter in "ABCDE")
    assert scripted.calls[0].choices == want
    assert steps[0].calls[0].choices == want  # recorded with the call
    assert f"{CANONICAL_MARKER} {canonical_answer('X')}" in steps[0].observation


def test_image_mode_sends_the_views(world: World, episode: Episode) -> None:
    record, steps, scripted = run(world, episode, [answer("B"), answer("B")], mode="image",
                                  stop_after=1, obs=observer("png"))
    content = scripted.calls[0].messages[1].content
    # MapGPT's layout: "Image k:" then the image, for each place with one, then the text.
    assert [p.text if isinstance(p, TextPart) else p.sha256 for p in content[:-1]] == [
        "Image 1:", hashlib.sha256(png("h0/21")).hexdigest(),
        "Image 2:", hashlib.sha256(png("h0/15")).hexdigest(),
        "Image 3:", hashlib.sha256(png("h0/12")).hexdigest()]
    assert all(p.mime_type == "image/png" for p in content if isinstance(p, ImagePart))
    text = scripted.calls[0].messages[1].text  # the text parts: "Image k:" labels, then the prompt
    assert "A. turn left to Place 1 which is corresponding to Image 1" in text
    assert "which shows" not in text.split("Action options")[1]
    assert steps[0].observation.startswith(
        f"Image 1: <image sha256={hashlib.sha256(png('h0/21')).hexdigest()}>")
    assert "<image sha256=" in steps[0].calls[0].input  # the runtime's record
    # Step 1 (at h1): every place seen so far has an image (MapGPT keeps the current place's
    # too); the ghosts keep the view they were seen in, the options get this step's views.
    later = scripted.calls[1].messages[1].content
    labels = [p.text for p in later if isinstance(p, TextPart)][:-1]
    assert labels == [f"Image {k}:" for k in range(6)]
    shas = [p.sha256 for p in later if isinstance(p, ImagePart)]
    assert shas[1] == hashlib.sha256(png("h0/21")).hexdigest()  # Place 1 = b4, seen from h0
    assert shas[0] == hashlib.sha256(png("h1/21")).hexdigest()  # Place 0 = h0, seen from h1
    assert "Place 1 which is corresponding to Image 1" in scripted.calls[1].messages[1].text
    assert record.outcome == "NOT_FOUND"


@pytest.mark.parametrize("obs, note", [
    (observer("none"), "(the images were not loaded (open the perception lookup with the "
                       "images kind))"),
    (observer("none", {"images": "no skyboxes"}), "Note: not available here: view images "
                                                  "(no skyboxes)"),
])
def test_image_mode_without_images_says_so(world: World, episode: Episode, obs: Any,
                                           note: str) -> None:
    _, steps, scripted = run(world, episode, [answer("B"), answer("B")], mode="image",
                             stop_after=1, obs=obs)
    text = steps[0].observation
    assert note in text
    assert "places are described by their captions instead of images" in text
    assert "A. turn left to Place 1, which shows: h0 view 21" in text
    assert scripted.calls[0].messages[1].images == ()


def test_agent_is_registered_with_its_config() -> None:
    from harness.runtime.agent_api import agent_entry
    from harness.runtime.agent_config import ConfigError, resolve_config

    entry = agent_entry("mapgpt")
    assert entry.models == ("llm",) and entry.config is MapGPTConfig and entry.perception
    # Image mode asks the replay to load the view images; text mode does not. The default,
    # auto, is settled by what the run's perception caches: images where they are.
    assert MapGPTConfig().mode == "auto"
    assert entry.images(MapGPTConfig(mode="image")) and not entry.images(MapGPTConfig(mode="text"))
    assert entry.settle(MapGPTConfig(), frozenset({"captions", "images"})).mode == "image"
    assert entry.settle(MapGPTConfig(), frozenset({"captions", "detections"})).mode == "text"
    # an explicit mode is the user's, whatever is cached
    assert entry.settle(MapGPTConfig(mode="text"), frozenset({"images"})).mode == "text"
    cfg = resolve_config(MapGPTConfig, sets={"mode": "text", "constrained": "true"})
    assert (cfg.mode, cfg.constrained) == ("text", True)
    with pytest.raises(ConfigError):
        resolve_config(MapGPTConfig, {"mode": "video"})
    # MapGPT's direction words by default; the former rule by name.
    assert MapGPTConfig().direction_words == "views"
    assert resolve_config(MapGPTConfig, sets={"direction_words": "angles"}).direction_words \
        == "angles"
    with pytest.raises(ConfigError):
        resolve_config(MapGPTConfig, {"direction_words": "compass"})
    with pytest.raises(ValueError):
        MapGPTConfig(max_iterations=0)



def test_the_action_cap_ends_the_episode_without_a_decision(world: World,
                                                            episode: Episode) -> None:
    """MapGPT's max_action_len: after max_actions decisions the rollout is over; the agent
    makes no further call and ends without a decision (here 2 moves, then the cap)."""
    rec, steps, scripted = run(world, episode, [answer("A"), answer("A"), answer("A")],
                               max_steps=10, max_actions=2)
    assert rec.outcome != "ERROR" and rec.decision is None and rec.steps == 2
    assert steps[-1].kind == "budget" and "action cap" in steps[-1].events[0].detail
    assert len(scripted.calls) == 2 and steps[-1].calls == ()


def test_image_limit_stop_is_mapgpts_stop_without_a_query(world: World,
                                                          episode: Episode) -> None:
    # step 0 maps 4 places, the start and 3 with images (MapGPT's image list: one entry a
    # place, the start's None; not over 4); at h1 the map holds 6: MapGPT's GPT-4o run asks
    # nothing then and stops (option 0), here a STOP, i.e. FOUND where it stands
    assert MapGPTConfig().image_limit == "stop"
    record, steps, scripted = run(world, episode, [answer("B"), answer("B")], mode="image",
                                  stop_after=1, obs=observer("png"), max_images=4)
    assert len(scripted.calls) == 1
    assert [s.viewpoint for s in steps] == ["h0", "h1"]
    assert "budget" in events(steps[1]) and steps[1].calls == ()
    assert any("image limit: 6 places on the map, over 4" in e.detail for e in steps[1].events)
    # with 3, the start's empty entry already makes 4: stopped before the first query
    _, at_once, none_asked = run(world, episode, [answer("B")], mode="image", stop_after=1,
                                 obs=observer("png"), max_images=3)
    assert none_asked.calls == [] and at_once[0].action.startswith("found")
    assert steps[1].parsed.startswith("found")
    # image_limit=drop (a departure) keeps querying with the 3 images it may send
    _, steps, scripted = run(world, episode, [answer("B"), answer("B")], mode="image",
                             stop_after=1, obs=observer("png"), max_images=3,
                             image_limit="drop")
    assert len(scripted.calls) == 2
    assert sum(isinstance(p, ImagePart) for p in scripted.calls[1].messages[1].content) == 3
