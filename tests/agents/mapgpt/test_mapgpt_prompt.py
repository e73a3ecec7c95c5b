"""MapGPT's prompt pieces, with values worked out by hand: directions, option letters, the
topological map's sections, the rendered step prompt, the canonical answers, and what the
agent reads from a perception object (named labels, grounding, objects, unavailable kinds)."""

from __future__ import annotations

import json
import math
from types import MappingProxyType

import pytest

from agents.mapgpt.agent import objects_here, perception_notes
from agents.mapgpt.prompts import (
    CANONICAL_MARKER,
    FOUND_TEXT,
    MARKER,
    NOT_FOUND_TEXT,
    PlaceView,
    StepPrompt,
    build_options,
    canonical_answer,
    direction,
    option_letter,
    render_user,
    system_prompt,
    view_direction,
)
from agents.mapgpt.topomap import TopoMap
from cache.llm.types import ImagePart
from cache.perception.types import Detection, ViewpointPerception

D = math.radians


@pytest.mark.parametrize("view, facing, want", [
    # MapGPT: up / down by the view's row alone; else the view's heading less the agent's
    # (both multiples of 30 degrees), unwrapped: [-90, 0) left, (0, 90] right, 0 forward,
    # (90, 270) and (-270, -90) around, 270 and more left, -270 and less right.
    (12, 0, "go forward"), (18, 6, "go forward"),
    (13, 0, "turn right"), (15, 0, "turn right"),      # 30, 90
    (16, 0, "turn around"), (20, 0, "turn around"),    # 120, 240
    (21, 0, "turn left"), (23, 0, "turn left"),        # 270, 330
    (12, 3, "turn left"), (12, 1, "turn left"),        # -90, -30
    (12, 4, "turn around"), (12, 8, "turn around"),    # -120, -240
    (12, 9, "turn right"), (12, 11, "turn right"),     # -270, -330
    (24, 0, "go up"), (30, 5, "go up"), (0, 0, "go down"), (6, 0, "go down"),
])
def test_view_direction(view: int, facing: int, want: str) -> None:
    assert view_direction(view, facing) == want


def test_view_direction_range() -> None:
    with pytest.raises(ValueError):
        view_direction(36, 0)
    with pytest.raises(ValueError):
        view_direction(12, 12)


@pytest.mark.parametrize("heading, elevation, facing, want", [
    # The neighbour's absolute heading (facing + heading) to the nearest 30 degrees is its
    # view's column, the agent's heading to the nearest 30 degrees its own.
    (D(14), 0.0, 0.0, "go forward"),
    (D(100), 0.0, 0.0, "turn right"),     # column 3 (90), where the angles say around
    (D(110), 0.0, 0.0, "turn around"),    # column 4 (120)
    (D(-100), 0.0, 0.0, "turn left"),     # 260: column 9, -90 from the agent's 0
    (D(10), 0.0, D(10), "turn right"),    # 20: column 1; the agent faces column 0
    (D(-10), 0.0, D(20), "turn left"),    # 10: column 0; the agent faces column 1
    (D(20), 0.0, D(350), "go forward"),   # 10 and 350 are both column 0
    (0.0, D(16), 0.0, "go up"), (0.0, D(15), 0.0, "go forward"), (D(90), D(-20), 0.0, "go down"),
])
def test_direction_by_views(heading: float, elevation: float, facing: float,
                            want: str) -> None:
    assert direction(heading, elevation, facing) == want


@pytest.mark.parametrize("heading, elevation, want", [
    (0.0, 0.0, "go forward"), (D(14), 0.0, "go forward"), (D(-14), 0.0, "go forward"),
    (D(15), 0.0, "turn right"), (D(90), 0.0, "turn right"), (D(91), 0.0, "turn around"),
    (D(-30), 0.0, "turn left"), (D(-90), 0.0, "turn left"), (D(-91), 0.0, "turn around"),
    (D(180), 0.0, "turn around"), (D(-180), 0.0, "turn around"),
    (D(270), 0.0, "turn left"),  # wrapped to -90
    (D(90), D(20), "go up"), (0.0, D(-16), "go down"), (0.0, D(15), "go forward"),
])
def test_direction_by_angles(heading: float, elevation: float, want: str) -> None:
    # The former rule (direction_words="angles"): the agent's own heading does not enter.
    assert direction(heading, elevation, D(77), "angles") == want


def test_option_letters() -> None:
    assert [option_letter(i) for i in (0, 1, 25, 26, 27, 51, 52)] == \
        ["A", "B", "Z", "AA", "AB", "AZ", "BA"]
    with pytest.raises(ValueError):
        option_letter(-1)


def test_options_text_and_image() -> None:
    moves = [PlaceView(3, "vp3", "turn left", "a kitchen  with a stove", image=True),
             PlaceView(1, "vp1", "go forward", None, image=False)]
    text = build_options(moves, decide=True, mode="text")
    assert [o.line() for o in text] == [
        f"A. {FOUND_TEXT}", f"B. {NOT_FOUND_TEXT}",
        "C. turn left to Place 3, which shows: a kitchen with a stove",
        "D. go forward to Place 1, whose view has no caption"]
    assert [(o.kind, o.place, o.viewpoint) for o in text] == [
        ("found", None, None), ("not_found", None, None), ("move", 3, "vp3"),
        ("move", 1, "vp1")]
    image = build_options(moves, decide=False, mode="image")
    # Before stop_after only the moves, lettered from A; a place without an image falls back
    # to its caption.
    assert [o.line() for o in image] == [
        "A. turn left to Place 3 which is corresponding to Image 3",
        "B. go forward to Place 1, whose view has no caption"]


def _image(b: bytes) -> ImagePart:
    return ImagePart(b"\x89PNG" + b)


def test_topological_map_sections() -> None:
    m = TopoMap()
    # Start at s (Place 0) seeing a, b; go to a (Place 1) seeing s, c; back to s; then b.
    m.visit("s", ["a", "b"])
    m.saw("a", 0, "cap a", _image(b"a"))
    m.saw("b", 0, "cap b", None)
    assert m.trajectory_text() == "Place 0"
    assert m.map_lines() == ["Place 0 is connected with Places 1, 2"]
    assert m.ghosts() == []  # both are options now
    m.visit("a", ["s", "c"])
    m.saw("s", 1, "cap s", _image(b"s"))
    m.saw("c", 1, "cap c", _image(b"c"))
    assert [m.place(v) for v in ("s", "a", "b", "c")] == [0, 1, 2, 3]
    assert m.map_lines() == ["Place 0 is connected with Places 1, 2",
                             "Place 1 is connected with Places 0, 3"]
    assert m.ghosts() == ["b"]  # seen from s, not visited, not a neighbour of a
    assert m.supplementary_lines("text") == ["Place 2, which shows: cap b"]
    m.visit("s", ["a", "b"])  # a revisit keeps the first neighbour list, adds to trajectory
    assert m.trajectory_text() == "Place 0 1 0"
    assert len(m.map_lines()) == 2
    assert m.ghosts() == ["c"]
    assert m.supplementary_lines("image", {"c"}) == [
        "Place 3 which is corresponding to Image 3"]
    assert m.supplementary_lines("image", set()) == ["Place 3, which shows: cap c"]
    # Images: every place with one, in place order; capped keeping the options, then the
    # most recently seen.
    assert m.images(10) == ["s", "a", "c"]
    assert m.images(2, keep=["a"]) == ["s", "a"]  # s and c seen at step 1: tie -> lower place
    m.saw("c", 2, "cap c", _image(b"c2"))
    assert m.images(2, keep=["a"]) == ["a", "c"]
    assert m.images(1, keep=["s", "a"]) == ["s"]


def test_rendered_step_prompt() -> None:
    options = build_options([PlaceView(2, "vp2", "turn right", "a bed")], decide=True,
                            mode="text")
    text = render_user(StepPrompt(
        instruction="Go to the  bedroom and find the lamp", history="step 0: go forward to Place 1",
        trajectory="Place 0 1", map_lines=("Place 0 is connected with Places 1",
                                           "Place 1 is connected with Places 0, 2"),
        supplementary=(), current="Place 1. Objects detected around you: bed.",
        planning="Find the lamp.", step=3, options=tuple(options),
        notes=("not available here: view images (no camera)",)))
    assert text == "\n".join([
        "Instruction: Go to the bedroom and find the lamp",
        "History: step 0: go forward to Place 1",
        "Trajectory: Place 0 1",
        "Map:",
        "Place 0 is connected with Places 1",
        "Place 1 is connected with Places 0, 2",
        "Supplementary Info:",
        "Nothing yet.",
        "Current Place: Place 1. Objects detected around you: bed.",
        "Note: not available here: view images (no camera)",
        "Previous Planning:",
        "Find the lamp.",
        "Action options (step 3):",
        f"A. {FOUND_TEXT}",
        f"B. {NOT_FOUND_TEXT}",
        "C. turn right to Place 2, which shows: a bed",
        "Answer with one JSON object; 'Action' is one of: A, B, C."])
    constrained = render_user(StepPrompt("i", "h", "Place 0", (), (), "c", "p", 0,
                                         tuple(options), constrained=True))
    assert constrained.endswith(f"{CANONICAL_MARKER} {canonical_answer('X')}")
    for mode in ("text", "image"):
        assert MARKER in system_prompt(mode)  # type: ignore[arg-type]
    assert "images" in system_prompt("image") and "caption" in system_prompt("text")


def test_canonical_answers_differ_only_by_letter() -> None:
    c, d = canonical_answer("C"), canonical_answer("D")
    assert json.loads(c) == {"Thought": "I will take option C.",
                             "New Planning": "Take option C, then follow the plan.",
                             "Action": "C"}
    assert c.replace("C", "D") == d and len(c) == len(d)


def _perception(detections: tuple[Detection, ...] | None,
                unavailable: dict[str, str] | None = None) -> ViewpointPerception:
    return ViewpointPerception(
        scan="s", viewpoint="v", backend="test", captions=("x",) * 36, detections=detections,
        labels=frozenset({"lamp", "table", "coffee table", "bed", "glass"}), masks=None,
        free=None, unavailable=MappingProxyType(unavailable or {}))


def test_objects_here() -> None:
    dets = (Detection(0, "lamp", 0.95, (0, 0, 1, 1)),
            Detection(1, "lamp", 0.80, (0, 0, 1, 1)),
            Detection(2, "table", 0.85, (0, 0, 1, 1)),
            Detection(3, "bed", 0.99, (0, 0, 1, 1)))
    p = _perception(dets)
    assert objects_here(p, 0.85) == ["bed", "lamp", "table"]  # best first
    assert objects_here(p, 0.9) == ["bed", "lamp"]
    assert objects_here(_perception(None, {"detections": "none"}), 0.5) is None


def test_perception_notes_name_what_is_missing() -> None:
    why = "real REVERIE data has no depth"
    p = _perception((), {"masks": why, "free": why, "images": "no skyboxes"})
    assert perception_notes(p) == [
        f"not available here: free-space clearance (FREE), floor and door-frame masks ({why})",
        "not available here: view images (no skyboxes)"]
    assert perception_notes(_perception(())) == []
    assert perception_notes(None)[0].startswith("no perception is attached")
