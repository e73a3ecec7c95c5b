"""ROAM's prompt pieces and parsers, values by hand: the extractor prompt and its answer
parser, the fallback, the vocabulary mapping, the explorer's observation text and both explorer
templates, the explorer answer parser, the shipped ablation configs."""

from __future__ import annotations

import pytest
from where import REPO

from agents.react import format_scratchpad
from agents.roam.config import ROAMConfig
from agents.roam.extractor import (
    ExtractionError,
    fallback_label,
    heuristic_extraction,
    parse_extraction,
)
from agents.roam.observation import target_label
from agents.roam.parser import AnswerError, Decision, parse_answer
from agents.roam.prompts import (
    EXPLORER_NO_FREE,
    FREE_PARAGRAPHS,
    ROAM_MARKER,
    ListedObject,
    ListedViewpoint,
    ObservationText,
    action_plan,
    build_explorer_prompt,
    build_extractor_prompt,
    explorer_version,
    format_observation,
)
from cache.llm.prompts import EXPLORER, EXPLORER_TEXT
from harness.runtime.agent_config import read_config_file, resolve_config

CONFIGS = REPO / "agents" / "roam" / "configs"


# ---- extractor ------------------------------------------------------------------------------


def test_extractor_prompt_ends_with_the_instruction() -> None:
    p = build_extractor_prompt("Go  to the kitchen\nand clean the sink")
    assert p.endswith("\n\nInstruction: Go to the kitchen and clean the sink\nAnswer:")
    assert p.count("Instruction:") == 2  # the example, then the one asked about


@pytest.mark.parametrize(("text", "room", "obj"), [
    ('{"room": "kitchen", "object": "sink"}', "kitchen", "sink"),
    (' Sure!\n```json\n{"room": "living room", "object": "the  Lamp."}\n```', "living room",
     "the Lamp"),
    ("{'room': 'bedroom', 'object': 'mirror',}", "bedroom", "mirror"),
    ('{"room": "unknown", "object": "vase"}', None, "vase"),
    ('{"room_type": "office", "target_object": "desk"}', "office", "desk"),
    ("Room: bathroom\nObject: towel", "bathroom", "towel"),
])
def test_extraction_parser_reads(text: str, room: str | None, obj: str) -> None:
    got = parse_extraction(text)
    assert (got.room, got.object, got.source) == (room, obj, "llm")


@pytest.mark.parametrize(("text", "reason"), [
    ("The robot goes to the kitchen.", 'no JSON object with "room" and "object"'),
    ('{"room": "kitchen"}', 'the JSON object has no non-empty "object"'),
    ('{"room": "kitchen", "object": "unknown"}', 'the JSON object has no non-empty "object"'),
])
def test_extraction_parser_refuses(text: str, reason: str) -> None:
    with pytest.raises(ExtractionError) as e:
        parse_extraction(text)
    assert e.value.reason == reason


def test_heuristic_fallback_reads_the_first_room() -> None:
    got = heuristic_extraction("Walk past the kitchen into the living room and dust the lamp")
    assert (got.room, got.object, got.source) == ("kitchen", None, "fallback")
    assert heuristic_extraction("dust the lamp").room is None


def test_fallback_label_skips_landmarks_and_rooms() -> None:
    labels = {"mirror", "stove", "bed", "kitchen", "window"}
    assert fallback_label("Head into the kitchen and wipe the mirror beside the stove",
                          labels) == "mirror"
    assert fallback_label("Open the windows next to the bed", labels) == "window"
    # Only landmarks named: the first one.
    assert fallback_label("Stand beside the stove", labels) == "stove"
    assert fallback_label("Play the piano", labels) is None


@pytest.mark.parametrize(("target", "label"), [
    ("the Mirrors", "mirror"), ("small wooden chair", "chair"), ("dining chair", "dining chair"),
    ("chair cushion", "chair"), ("picture frame", None), ("sofa", None), ("the", None)])
def test_target_label_on_the_vocabulary(target: str, label: str | None) -> None:
    vocab = {"mirror", "chair", "dining chair", "lamp"}
    assert target_label(target, vocab) == label


# ---- explorer templates and observation ---------------------------------------------------


def test_no_free_template_is_the_listing_without_its_free_paragraphs() -> None:
    assert FREE_PARAGRAPHS in EXPLORER_TEXT
    assert EXPLORER_NO_FREE.text == EXPLORER_TEXT.replace(FREE_PARAGRAPHS, "")
    assert "(A: 1m, B: 5m)" not in EXPLORER_NO_FREE.text
    assert EXPLORER_NO_FREE.version != EXPLORER.version
    assert explorer_version(True) == "roam-explorer-v1+roam-obs-v1"
    assert explorer_version(False) == "roam-explorer-v1-no-free+roam-obs-v1"


def test_explorer_prompt_fills_the_listing() -> None:
    plan = action_plan("Find  the lamp", "bedroom", "lamp", ["a", "b"])
    assert plan == ('Find the lamp\nTarget room: bedroom\nTarget object: lamp\nViewpoints '
                    'visited before the hand-off: "a", "b"')
    p = build_explorer_prompt(True, plan, "OBS", "PAD")
    assert p.startswith("As an intelligent embodied agent")
    assert ROAM_MARKER in p and "must be one of the tools [action_maker]" in p
    assert p.endswith(f"Begin!\nInstruction: {plan}\nInitial Observation: OBS\nThought: I "
                      "should start navigation according to the instruction, PAD")
    c = build_explorer_prompt(False, plan, "OBS", "", ("X", "Y"))
    assert c.endswith("according to the instruction, \n\nAnswer with exactly one of these "
                      "allowed answers and nothing else:\nX\n\nY")


def _obs(**kw: object) -> ObservationText:
    base: dict[str, object] = dict(
        viewpoint="vp0",
        captions=(("Front", ("a kitchen",)), ("Right", ("a stove", "a sink"))),
        objects=(ListedObject("stove", "Front Right", 1.523), ListedObject("mirror", "Left",
                                                                            None)),
        navigable=(ListedViewpoint("vp1", 30.0, 0.0, 2.1, 4.5),
                   ListedViewpoint("vp2", -120.04, 5.0, 3.0, None)),
        free_shown=True, tau=0.75, target="mirror", score=0.4213)
    base.update(kw)
    return ObservationText(**base)  # type: ignore[arg-type]


def test_observation_text_by_hand() -> None:
    assert format_observation(_obs()) == (
        "Current Viewpoint \"vp0\": Front: 'a kitchen'; Right: 'a stove' / 'a sink'\n"
        "Objects: stove (front right, 1.52 m), mirror (left, distance unknown)\n"
        "Navigable Viewpoints:\n"
        '"vp1": heading 30.0, elevation 0.0, distance 2.10 m, free space 4.50 m\n'
        '"vp2": heading -120.0, elevation 5.0, distance 3.00 m, free space unknown\n'
        'Target object "mirror": detector confidence 0.42 at this viewpoint (FOUND needs 0.75)')


def test_observation_text_says_what_is_unavailable() -> None:
    text = format_observation(_obs(captions=None, caption_note="no images", objects=None,
                                   object_note="no detector", navigable=(), free_shown=False,
                                   free_note="no depth", target=None, score=None,
                                   target_note="'piano' is not in the vocabulary"))
    assert text == ('Current Viewpoint "vp0": (scene descriptions unavailable: no images)\n'
                    "Objects: unavailable (no detector)\n"
                    "Navigable Viewpoints: none\n"
                    "Free space (FREE clearance) is unavailable: no depth.\n"
                    "Target object: 'piano' is not in the vocabulary")


def test_scratchpad_drops_the_oldest_steps_whole() -> None:
    entries = [("A1", "O1"), ("A2", "O2"), ("A3", "O3")]
    assert format_scratchpad(entries, 10_000) == ("A1\nObservation: O1\nThought: A2\n"
                                                  "Observation: O2\nThought: A3\nObservation: "
                                                  "O3\nThought: ")
    assert format_scratchpad(entries, 60) == ("A2\nObservation: O2\nThought: A3\nObservation: "
                                              "O3\nThought: ")
    assert format_scratchpad(entries, 1) == "A3\nObservation: O3\nThought: "


# ---- explorer answers -----------------------------------------------------------------------


@pytest.mark.parametrize(("text", "want"), [
    (' I go.\nAction: action_maker\nAction Input: "vp1"', Decision("move", "vp1")),
    ("Action: action_maker\nAction Input: vp2 because", Decision("move", "vp2")),
    ("Thought: done.\nFinal Answer: Not found!", Decision("not_found")),
    ("Final Answer: NOT-FOUND", Decision("not_found")),
    ("Final Answer: Found", Decision("found")),
    # The first decision counts.
    ('Action Input: "vp1"\nObservation: x\nFinal Answer: Not found', Decision("move", "vp1")),
    ('Final Answer: Not found\nAction Input: "vp1"', Decision("not_found")),
])
def test_explorer_parser_reads(text: str, want: Decision) -> None:
    assert parse_answer(text) == want


@pytest.mark.parametrize(("text", "reason"), [
    ("I am lost.", "Invalid Format: give either"),
    ("Action: action_maker\nAction Input: ", "Invalid Format: empty 'Action Input:'"),
    ("Final Answer: maybe", "the Final Answer must be 'Not found!', not 'maybe'"),
])
def test_explorer_parser_refuses(text: str, reason: str) -> None:
    with pytest.raises(AnswerError) as e:
        parse_answer(text)
    assert reason in e.value.reason


# ---- configs --------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "stages", "free"), [
    ("full", "two", True), ("ablation-no-free", "two", False),
    ("ablation-single", "single", False)])
def test_shipped_configs(name: str, stages: str, free: bool) -> None:
    cfg = resolve_config(ROAMConfig, read_config_file(CONFIGS / f"{name}.toml"))
    assert (cfg.stages, cfg.use_free) == (stages, free)
    assert cfg.tau == 0.75


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="tau"):
        ROAMConfig(tau=0.0)
    with pytest.raises(ValueError, match="explore_budget"):
        ROAMConfig(explore_budget=0)


def test_the_explorer_sees_navgpts_summaries_as_navgpt_does() -> None:
    """The explorer is NavGPT plus FREE: with observation=summaries (what auto settles to
    where they are cached) a direction shows NavGPT's summary of its nearest heading column,
    the same text NavGPT's own observation shows for it; nearest-caption keeps the caption.
    A ROAM replay settles auto by the cached kinds as NavGPT's does."""
    import dataclasses
    import math

    from agents.navgpt.observation import summarise
    from agents.roam.agent import _settle
    from agents.roam.observation import describe
    from cache.perception.types import ViewpointPerception
    from harness.runtime.agent_config import ConfigError
    from harness.runtime.env import Candidate, Observation

    def _obs(**kinds: object) -> Observation:
        p = ViewpointPerception(scan="s", viewpoint="vp0", backend="test",  # type: ignore[arg-type]
                                captions=tuple(f"view {v}" for v in range(36)), detections=None,
                                labels=frozenset(), masks=None, free=None, **kinds)
        return Observation(handle="e", instruction="find the lamp", scan="s", viewpoint="vp0",
                           heading=0.0, step=0, steps_left=40,
                           candidates=(Candidate("vp1", math.radians(91.0), 0.0, 2.5),),
                           perception=p)

    sums = tuple(f"summary of column {h}" for h in range(12))
    obs = _obs(summaries=sums)
    common = dict(free_shown=True, tau=0.75, target=None, score=None, target_note=None,
                  free_note=None, radius_m=3.0, min_score=0.5)
    roam = describe(obs, 1.5, scene="summaries", **common)  # type: ignore[arg-type]
    nav = summarise(obs, 1.5, use_free=True, scene="summaries")
    assert roam.captions is not None
    assert [c for _, c in roam.captions] == [d.captions for d in nav.directions]
    assert roam.captions[0] == ("Front", ("summary of column 0",))
    caps = describe(obs, 1.5, **common)  # type: ignore[arg-type]
    assert caps.captions is not None and caps.captions[0] == ("Front", ("view 12",))
    none = describe(_obs(), 1.5, scene="summaries", **common)  # type: ignore[arg-type]
    assert none.captions is None and none.caption_note == \
        "summaries are not in the perception cache"
    auto = ROAMConfig()
    assert auto.observation == "auto"
    assert _settle(auto, frozenset({"captions", "summaries"})).observation == "summaries"
    assert _settle(auto, frozenset({"captions"})).observation == "nearest-caption"
    with pytest.raises(ConfigError, match="roam: observation=summaries needs"):
        _settle(dataclasses.replace(auto, observation="summaries"), frozenset({"captions"}))
