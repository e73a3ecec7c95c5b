"""The NavGPT agent's observation geometry, prompt text and answer parser, with values worked
out by hand (camera 1.5 m above the floor, VFOV 60 degrees at 640x480: focal 240/tan 30 =
415.69 px)."""

from __future__ import annotations

import math

import detkit
import pytest
from detkit import row

from agents.grounding import ground, grounded_id, named_labels
from agents.navgpt.agent import NavGPTConfig
from agents.navgpt.observation import summarise
from agents.navgpt.parser import AnswerError, Decision, parse_answer
from agents.navgpt.prompts import (
    CONSTRAINED_MARKER,
    FOUND_ANSWER,
    NOT_FOUND_ANSWER,
    allowed_answers,
    explorer_user,
    format_observation,
    turn_description,
)
from agents.react import format_scratchpad
from agents.surroundings import (
    DIRECTIONS,
    direction_index,
    direction_range,
    floor_point,
    nearby_objects,
    nearest_level_views,
)
from cache.perception.types import FreeRay, ViewpointPerception
from harness.runtime.agent_config import ConfigError, resolve_config
from harness.runtime.env import Candidate, Observation

H = 1.5
SQRT3 = math.sqrt(3.0)


# ---- geometry ---------------------------------------------------------------------------------

def test_direction_sectors_follow_navgpt_names_clockwise() -> None:
    assert DIRECTIONS == ("Front", "Front Right", "Right", "Rear Right", "Rear", "Rear Left",
                          "Left", "Front Left")
    assert [direction_index(a) for a in (0, 22.4, 22.5, 90, 179, -179, -90, -22.5, -22.6)] \
        == [0, 0, 1, 2, 4, 4, 6, 0, 7]
    assert direction_range(0) == (-22.5, 22.5)
    assert direction_range(4) == (157.5, -157.5)  # Rear wraps around 180


def test_nearest_level_views() -> None:
    # Facing 0 deg: Front is view 12 (0 deg), Right view 15 (90), Front Right (45) is equally
    # near views 13 (30) and 14 (60).
    assert nearest_level_views(0, 0) == [12]
    assert nearest_level_views(90, 0) == [15]
    assert nearest_level_views(45, 0) == [13, 14]
    # Facing 100 deg: Front (100) -> view 15 (90); Left (100 - 90 = 10) -> view 12 (0).
    assert nearest_level_views(0, 100) == [15]
    assert nearest_level_views(270, 100) == [12]
    # Facing 350: Front -> view 12 (0 deg is 10 away, 330 is 20 away).
    assert nearest_level_views(0, 350) == [12]


def test_floor_point_by_hand() -> None:
    # Level view, bottom edge at the image bottom: 30 deg below the horizon -> 1.5 / tan 30.
    off, d = floor_point((300, 380, 40, 100), 12, H)
    assert off == pytest.approx(0.0) and d == pytest.approx(1.5 * SQRT3)
    # View looking down 30 deg (view 0), bottom edge at the image centre: the optical axis,
    # 30 deg down -> the same floor point.
    off, d = floor_point((300, 200, 40, 40), 0, H)
    assert off == pytest.approx(0.0) and d == pytest.approx(1.5 * SQRT3)
    # Level view, bottom-centre at the right edge, row 480: the ray (0.7698, -0.5774, 1) hits
    # the floor at t = 1.5 / 0.5774 = 2.598: horizontal hypot(1, 0.7698) * 2.598 = 3.279 m,
    # heading offset atan(0.7698) = 37.59 deg to the right.
    off, d = floor_point((600, 400, 80, 80), 12, H)
    assert off == pytest.approx(math.degrees(math.atan(320 / 415.6922)), abs=1e-6)
    assert d == pytest.approx(1.5 * SQRT3 * math.hypot(1.0, 320 / 415.6922), abs=1e-6)
    # Bottom edge on or above the horizon: no floor point, distance unknown.
    assert floor_point((300, 100, 40, 140), 12, H)[1] is None
    assert floor_point((300, 100, 40, 200), 24, H)[1] is None  # looking up, below centre


_det = row


def test_nearby_objects_best_label_dedup_radius_and_unknown_distance() -> None:
    rows = [
        _det(15, "lamp", 0.9, (300, 380, 40, 100), "2"),  # right 90, 2.598 m
        _det(15, "vase", 0.4, (300, 380, 40, 100), "2"),  # same box, lower label: dropped
        _det(14, "lamp", 0.7, (600, 380, 40, 100), "2"),  # the same object, lower score
        _det(12, "picture", 0.8, (300, 100, 40, 100), "5"),  # above the horizon: unknown
        _det(18, "sofa", 0.95, (300, 200, 40, 100), "6"),  # bottom row 300: 10.39 m, too far
        _det(21, "rug", 0.3, (520, 380, 40, 100), "7"),  # below min_score
        _det(21, "chair", 0.6, (300, 380, 40, 100), None),  # unmatched, left 90
        _det(21, "chair", 0.55, (310, 380, 40, 100), None),  # same chair, 1.4 deg away
    ]
    dets, proposals = detkit.dets(rows), detkit.props(rows)
    objs = nearby_objects(dets, 0.0, H, radius_m=3.0, min_score=0.5, proposals=proposals)
    assert [(o.label, o.obj_id, o.view) for o in objs] == [
        ("chair", None, 21), ("lamp", "2", 15), ("picture", "5", 12)]
    chair, lamp, picture = objs
    assert lamp.heading_deg == pytest.approx(90.0) and lamp.distance_m == pytest.approx(2.598, abs=1e-3)
    assert chair.heading_deg == pytest.approx(-90.0)
    assert picture.distance_m is None and picture.heading_deg == pytest.approx(0.0)
    # Facing 90 deg, the lamp is straight ahead and the chair behind.
    objs = nearby_objects(dets, 90.0, H, proposals=proposals)
    assert {o.label: round(o.heading_deg, 6) for o in objs} == {
        "lamp": 0.0, "chair": -180.0, "picture": -90.0}


def test_nearby_objects_of_a_cached_observation_are_the_same_at_every_visit() -> None:
    # A cached observation's detections (a tuple or a lookup's Deferred) are worked out once
    # per sequence; every later visit, under any heading, must give what a fresh list gives.
    from cache.perception.types import Deferred

    marked = [_det(15, "lamp", 0.9, (300, 380, 40, 100), "2"),
            _det(21, "chair", 0.6, (300, 380, 40, 100), None),
            _det(12, "picture", 0.8, (300, 100, 40, 100), "5"),
            _det(3, "bed", 0.7, (100, 300, 200, 150), None)]
    props = detkit.props(marked)
    rows = list(detkit.dets(marked))
    for seq in (tuple(rows), Deferred(lambda: rows)):
        for heading in (0.0, 90.0, -135.0, 0.0, 271.5):
            for radius in (3.0, 10.0):
                want = nearby_objects(list(rows), heading, H, radius_m=radius, proposals=props)
                assert nearby_objects(seq, heading, H, radius_m=radius,
                                      proposals=props) == want
    # another sequence at the same address after the first is gone is not served its entry
    first = tuple(rows[:1])
    assert [o.label for o in nearby_objects(first, 0.0, H)] == ["lamp"]
    del first
    second = tuple(rows[1:2])
    assert [o.label for o in nearby_objects(second, 0.0, H)] == ["chair"]


def _perception(**kw: object) -> ViewpointPerception:
    caps = tuple(f"view {v}" for v in range(36))
    rows = (_det(15, "lamp", 0.9, (300, 380, 40, 100), "2"),
            _det(12, "bed", 0.95, (300, 100, 40, 100), "1"),
            _det(13, "lamp", 0.4, (0, 0, 10, 10), "8"))
    base: dict[str, object] = dict(
        scan="s", viewpoint="vp0", backend="test", captions=caps,
        detections=detkit.dets(rows), proposals=detkit.props(rows),
        labels=frozenset({"lamp", "bed", "piano"}), masks=None,
        free={"vp1": FreeRay(4.25, 42, "floor", 15)})
    base.update(kw)
    return ViewpointPerception(**base)  # type: ignore[arg-type]


def _obs(perception: ViewpointPerception | None, heading: float = 0.0) -> Observation:
    return Observation(
        handle="e", instruction="go to the bedroom and find the lamp", scan="s",
        viewpoint="vp0", heading=heading, step=0, steps_left=40,
        candidates=(Candidate("vp1", math.radians(91.0), 0.0, 2.5),
                    Candidate("vp2", math.radians(-44.0), 0.05, 1.25)),
        perception=perception)


def test_format_observation_by_hand() -> None:
    text = format_observation(summarise(_obs(_perception()), H, use_free=True))
    lines = text.splitlines()
    assert lines[0] == 'Current Viewpoint "vp0":'
    assert lines[1:5] == [
        "Front, range (left 22.50 to right 22.50):",
        "'view 12'",
        "Front Objects in 3m: {'bed': 'right 0.00, distance unknown'}",
        "Front Navigable Viewpoints: None"]
    # Front Right (45 deg) is equally near views 13 and 14.
    assert lines[5:7] == ["Front Right, range (right 22.50 to right 67.50):",
                          "'view 13'; 'view 14'"]
    assert "Right Objects in 3m: {'lamp': 'right 90.00, 2.60m'}" in lines
    assert ("Right Navigable Viewpoints: {'vp1': 'right 91.00, 2.50m, free space 4.25m'}"
            in lines)
    # vp2 at -44 deg is Front Left; FREE has no ray towards it.
    assert ("Front Left Navigable Viewpoints: {'vp2': 'left 44.00, 1.25m, free space unknown'}"
            in lines)
    assert len(lines) == 1 + 8 * 4 and "unavailable" not in text


def test_format_observation_says_what_is_unavailable() -> None:
    reason = "real REVERIE data has no depth"
    p = _perception(free=None, unavailable={"free": reason, "masks": reason})
    text = format_observation(summarise(_obs(p), H, use_free=True))
    assert f"Free space (FREE clearance) is unavailable: {reason}." in text
    assert "{'vp1': 'right 91.00, 2.50m'}" in text and "free space" not in text.split(
        "Navigable")[1].split("\n")[0]
    text = format_observation(summarise(_obs(None), H, use_free=True))
    assert "(scene description unavailable)" in text
    assert "Front Objects in 3m: unavailable" in text
    assert "Scene descriptions are unavailable: no perception is attached" in text
    assert "Free space (FREE clearance) is unavailable: no perception is attached" in text


SUMS = tuple(f"summary of column {h}" for h in range(12))


def test_the_summaries_describe_each_direction_by_its_nearest_heading_column() -> None:
    """observation=summaries (NavGPT's): a direction shows the summary of its nearest level
    view's heading column (view 12 + h: column h), not a caption."""
    text = format_observation(summarise(_obs(_perception(summaries=SUMS)), H, use_free=True,
                                        scene="summaries"))
    lines = text.splitlines()
    # Facing 0 deg: Front is view 12 (column 0); Front Right (45) is equally near columns
    # 1 and 2 (30 and 60 deg); Right (90) is column 3, where the candidate vp1 (91 deg) is.
    assert lines[1:3] == ["Front, range (left 22.50 to right 22.50):",
                          "'summary of column 0'"]
    assert lines[5:7] == ["Front Right, range (right 22.50 to right 67.50):",
                          "'summary of column 1'; 'summary of column 2'"]
    right = lines.index("Right, range (right 67.50 to right 112.50):")
    assert lines[right + 1] == "'summary of column 3'"
    assert lines[right + 3].startswith("Right Navigable Viewpoints: {'vp1': ")
    # vp2 at -44 deg is in Front Left, centred on 315 deg: columns 10 and 11 (300, 330)
    left = lines.index("Front Left, range (left 67.50 to left 22.50):")
    assert lines[left + 1] == "'summary of column 10'; 'summary of column 11'"
    assert lines[left + 3].startswith("Front Left Navigable Viewpoints: {'vp2': ")
    assert "view " not in text and "unavailable" not in text
    # Facing 100 deg: Front (100) is column 3 (90 deg); Left (10) is column 0.
    turned = format_observation(summarise(_obs(_perception(summaries=SUMS), math.radians(100)),
                                          H, use_free=True, scene="summaries")).splitlines()
    assert turned[2] == "'summary of column 3'"
    left = turned.index("Left, range (left 112.50 to left 67.50):")
    assert turned[left + 1] == "'summary of column 0'"


def test_summaries_asked_for_and_not_there_are_said_to_be_unavailable() -> None:
    text = format_observation(summarise(_obs(_perception()), H, use_free=True, scene="summaries"))
    assert "'view" not in text and "(scene description unavailable)" in text
    assert "Scene descriptions are unavailable: summaries are not in the perception cache." \
        in text
    why = "made from the captions, which are unavailable: no images"
    text = format_observation(summarise(_obs(_perception(unavailable={"summaries": why})), H,
                                        use_free=True,
                                        scene="summaries"))
    assert f"Scene descriptions are unavailable: {why}." in text
    # nearest-caption (the former rule) ignores the summaries
    text = format_observation(summarise(_obs(_perception(summaries=SUMS)), H, use_free=True))
    assert "'view 12'" in text and "summary of column" not in text
    with pytest.raises(ValueError):
        summarise(_obs(_perception()), H, use_free=True, scene="both")


def test_observation_auto_is_settled_by_the_cached_kinds() -> None:
    from agents.navgpt.agent import _scene
    from harness.runtime.agent_api import agent_entry

    settle = agent_entry("navgpt").settle
    assert settle is not None and NavGPTConfig().observation == "auto"
    assert settle(NavGPTConfig(), frozenset({"captions", "summaries"})).observation == \
        "summaries"
    assert settle(NavGPTConfig(), frozenset({"captions", "detections"})).observation == \
        "nearest-caption"
    keep = NavGPTConfig(observation="nearest-caption")
    assert settle(keep, frozenset({"summaries"})) == keep
    with pytest.raises(ConfigError, match="precompute --kinds summaries"):
        settle(NavGPTConfig(observation="summaries"), frozenset({"captions"}))
    # outside a replay, auto takes the summaries an observation carries
    assert _scene(NavGPTConfig(), _obs(_perception(summaries=SUMS))) == "summaries"
    assert _scene(NavGPTConfig(), _obs(_perception())) == "nearest-caption"
    assert _scene(NavGPTConfig(), _obs(None)) == "nearest-caption"
    assert _scene(keep, _obs(_perception(summaries=SUMS))) == "nearest-caption"


def test_grounding_is_the_best_detection_of_a_named_label() -> None:
    p = _perception()
    # The instruction names bed and lamp (not "bedroom" as "bed"); the best of those is bed.
    assert named_labels("go to the bedroom and find the lamps", p.labels) == ["lamp"]
    assert named_labels("the lamp by the bed", p.labels) == ["bed", "lamp"]
    best = ground(p, "the lamp by the bed")
    assert best is not None and (best.label, p.object_of(best)) == ("bed", "1")
    assert grounded_id(p, "the lamp by the bed") == "1"
    best = ground(p, "go to the bedroom and find the lamp")
    assert best is not None and (best.label, p.object_of(best), best.score) == ("lamp", "2", 0.9)
    assert ground(p, "play the piano") is None
    assert ground(None, "find the lamp") is None


def test_turn_description() -> None:
    assert turn_description(350.0, 20.0, "vp3") == (
        'Turned heading direction 30.00 degrees from left 10.00 to right 20.00 and moved to '
        'viewpoint "vp3".')


# ---- prompt pieces ----------------------------------------------------------------------------

def test_allowed_answers_and_the_constrained_prompt() -> None:
    assert allowed_answers(["a", "b"]) == (
        'Action: action_maker\nAction Input: "a"', 'Action: action_maker\nAction Input: "b"',
        FOUND_ANSWER, NOT_FOUND_ANSWER)
    assert allowed_answers(["a"], can_move=False) == (FOUND_ANSWER, NOT_FOUND_ANSWER)
    user = explorer_user("find  the lamp", "1. Find the lamp.", "OBS", "",
                         choices=allowed_answers(["a"]))
    assert user.startswith("Begin!\nInstruction: find the lamp\nAction plan: 1. Find the lamp."
                           "\nInitial Observation: OBS\nThought: I should start navigation "
                           "according to the instruction, \n\n" + CONSTRAINED_MARKER)
    assert user.endswith('Action Input: "a"\n\nFinal Answer: Found\n\nFinal Answer: Not found')


def test_scratchpad_keeps_whole_latest_steps() -> None:
    entries = [("a1", "o1"), (" a2 ", "o2"), ("a3", "o3")]
    full = format_scratchpad(entries, 10_000)
    assert full == ("a1\nObservation: o1\nThought: a2\nObservation: o2\nThought: "
                    "a3\nObservation: o3\nThought: ")
    one = len("a3\nObservation: o3\nThought: ")
    assert format_scratchpad(entries, 2 * one) == full[one:]
    assert format_scratchpad(entries, 1) == full[2 * one:]  # the latest is always kept


# ---- parser -----------------------------------------------------------------------------------

@pytest.mark.parametrize("text, want", [
    (' I go right.\nAction: action_maker\nAction Input: "vp1"', Decision("move", "vp1")),
    ("Action: action_maker\nAction Input: 'vp1'\n", Decision("move", "vp1")),
    ("Action: `action_maker`\nAction Input: vp1 because", Decision("move", "vp1")),
    ("Action 1: action_maker\nAction 1 Input: \"vp1\"", Decision("move", "vp1")),
    ("Thought: done.\nFinal Answer: Not found!", Decision("not_found")),
    ("Final Answer: NOT-FOUND", Decision("not_found")),
    ("Final Answer: not_found", Decision("not_found")),
    ("Final Answer: Found", Decision("found")),
    ("final answer: found.", Decision("found")),
    ("Final Answer: 'Found' (the lamp)", Decision("found")),
])
def test_parse_answer(text: str, want: Decision) -> None:
    assert parse_answer(text, strict=False) == want


@pytest.mark.parametrize("text, reason", [
    ("I think I should look around.", "Missing 'Action:' after 'Thought:'"),
    ("Action: action_maker\n", "Missing 'Action Input:' after 'Action:'"),
    ('Action: back_tracer\nAction Input: "vp1"', "'back_tracer' is not a valid tool"),
    ('Action: action_maker\nAction Input: "vp1"\nFinal Answer: Found', "both a Final Answer"),
    ("Final Answer: Finished!", "must be 'Found' or 'Not found'"),
    ('Action: action_maker\nAction Input: ""', "empty 'Action Input:'"),
])
def test_parse_answer_errors(text: str, reason: str) -> None:
    with pytest.raises(AnswerError) as e:
        parse_answer(text, strict=False)
    assert reason in e.value.reason and e.value.text == text


# ---- config -----------------------------------------------------------------------------------

def test_config_defaults_and_validation() -> None:
    c = NavGPTConfig()
    assert (c.max_iterations, c.max_retries, c.temperature, c.constrained) == (10, None, 0.0,
                                                                               False)
    assert resolve_config(NavGPTConfig, sets={"constrained": "true", "max_iterations": "4"},
                          where="agent navgpt") == NavGPTConfig(constrained=True,
                                                                max_iterations=4)
    with pytest.raises(ValueError, match="max_iterations"):
        NavGPTConfig(max_iterations=0)
    with pytest.raises(ValueError, match="max_retries"):
        NavGPTConfig(max_retries=-1)
    with pytest.raises(ConfigError):
        resolve_config(NavGPTConfig, sets={"max_iteration": "4"}, where="agent navgpt")


VP = "0123456789abcdef0123456789ABCDEF"


@pytest.mark.parametrize(("text", "want"), [
    (f'Thought: go.\nAction: action_maker\nAction Input: "{VP}"', Decision("move", VP)),
    (f"Action: action_maker\nAction Input: {VP}\n", Decision("move", VP)),
    # NavGPT reads the final answer when the action beside it does not parse (no 32-hex id)
    ('Final Answer: Not found\nAction: action_maker\nAction Input: "vp1"',
     Decision("not_found")),
])
def test_the_strict_parser_reads_as_navgpts(text: str, want: Decision) -> None:
    assert parse_answer(text) == want


@pytest.mark.parametrize(("text", "reason"), [
    (f'Action: action_maker\nAction Input: "{VP}"\nFinal Answer: Found', "both a Final Answer"),
    ('Action: action_maker\nAction Input: "vp1"', "32-character hexadecimal"),
    ("I am thinking.", "Missing 'Action:'"),
    ("Action: action_maker\n", "Missing 'Action Input:'"),
    (f'Action: back_tracer\nAction Input: "{VP}"', "'back_tracer' is not a valid tool"),
])
def test_the_strict_parser_refuses_as_navgpts(text: str, reason: str) -> None:
    with pytest.raises(AnswerError) as e:
        parse_answer(text)
    assert reason in e.value.reason
