"""Tests of harness.dataset.target: the REVERIE target phrase, the avoid rule, the rewrite check."""

from __future__ import annotations

import pytest

from harness.dataset.target import (
    avoid_conflict,
    check_rewrite,
    find_target,
    head_word,
    normalize_candidate,
    object_phrase,
    singular,
    words,
)


@pytest.mark.parametrize(("name", "phrase"), [
    ("bath#cabinet", "bath cabinet"),
    ("Kitchen_Island", "kitchen island"),
    ("table w/ clutter", "table"),
    ("chair /w clutter", "chair"),
    ("picture (framed)", "picture"),
    ("#", ""),
])
def test_object_phrase(name: str, phrase: str) -> None:
    assert object_phrase(name) == phrase


def test_head_word_and_singular() -> None:
    assert head_word("bath cabinet") == "cabinet"
    assert head_word("ceiling inset for fan") == "inset"
    assert head_word("") == ""
    assert [singular(w) for w in ("towels", "boxes", "benches", "glass", "cushions", "bus",
                                  "plants", "ties", "berries")] == \
        ["towel", "box", "bench", "glass", "cushion", "bus", "plant", "tie", "berry"]


def test_find_target_full_phrase_with_determiner() -> None:
    text = "Go to the bathroom and wipe down the bath cabinet nearest the door"
    span = find_target(text, "bath#cabinet")
    assert span is not None
    assert words(text)[span.start:span.end] == ["the", "bath", "cabinet"]
    assert (span.phrase, span.how) == ("bath cabinet", "name")


def test_find_target_head_word_plural_and_compound() -> None:
    span = find_target("Fold the cabinets in the bathroom", "bath#cabinet")
    assert span is not None and (span.phrase, span.how) == ("cabinets", "head")
    span = find_target("Empty the trashcan in the kitchen", "trash#can")
    assert span is not None and span.phrase == "trashcan"


def test_find_target_includes_modifiers_up_to_the_determiner() -> None:
    text = "fill the small stainless steel sink with water"
    span = find_target(text, "sink")
    assert span is not None
    assert words(text)[span.start:span.end] == ["the", "small", "stainless", "steel", "sink"]
    assert span.noun_start == 5


def test_find_target_prefers_the_non_landmark_occurrence() -> None:
    text = "Go to the bathroom with the sink and clean the sink"
    span = find_target(text, "sink")
    assert span is not None and span.noun_start == 10


def test_find_target_absent() -> None:
    assert find_target("Go to the living room and vacuum the sofa", "couch") is None
    assert find_target("anything", "#") is None


def test_avoid_conflict_by_phrase_or_head() -> None:
    assert avoid_conflict("the exhaust fan", ["fan", "sink"]) == "fan"
    assert avoid_conflict("lamp", ["table#lamp"]) == "table#lamp"
    assert avoid_conflict("the Towels", ["towel"]) == "towel"
    assert avoid_conflict("table lamp", ["table", "bed"]) is None
    assert avoid_conflict("the mirror", ["window", "lamp", "picture", "bed"]) is None
    assert avoid_conflict("the", ["bed"]) == ""
    assert normalize_candidate("The mirror.") == "mirror"


PAPER = "Go to bedroom at the back left side of the house and turn on the lamp nearest the bedroom door"


def _span(text: str = PAPER, name: str = "lamp"):
    s = find_target(text, name)
    assert s is not None
    return s


def test_check_rewrite_accepts_the_papers_example() -> None:
    new = "Go to bedroom at the back left side of the house and take the mirror nearest the bedroom door"
    assert check_rewrite(PAPER, new, _span(), "the mirror") is None
    # Case and punctuation are not changes.
    assert check_rewrite(PAPER, new.upper() + ".", _span(), "the mirror") is None


def test_check_rewrite_rejections() -> None:
    span = _span()
    assert check_rewrite(PAPER, PAPER, span, "the lamp") == "rewrite_unchanged"
    moved = PAPER.replace("bedroom at the back left", "kitchen at the back left").replace(
        "the lamp", "the mirror")
    assert check_rewrite(PAPER, moved, span, "the mirror") == "rewrite_outside_target"
    landmark = PAPER.replace("the lamp nearest the bedroom door", "the mirror nearest the sink")
    assert check_rewrite(PAPER, landmark, span, "the mirror") == "rewrite_outside_target"
    # Words added around the old target, which stays.
    kept = PAPER.replace("the lamp", "the mirror and the lamp")
    assert check_rewrite(PAPER, kept, span, "the mirror") == "rewrite_kept_target"
    missing = PAPER.replace("the lamp", "the thing")
    assert check_rewrite(PAPER, missing, span, "the mirror") == "rewrite_new_target_missing"
    long = PAPER.replace("turn on the lamp", "carefully pick up and then gently take the mirror")
    assert check_rewrite(PAPER, long, span, "the mirror") == "rewrite_too_long"


def test_check_rewrite_verb_window() -> None:
    text = "Go to the kitchen and wipe down the stove"
    span = _span(text, "stove")
    # Up to three words before the determiner may change (the verb).
    assert check_rewrite(text, "Go to the kitchen and play the piano", span, "piano") is None
    # A fourth word is outside the window.
    assert check_rewrite(text, "Go to the bathroom and play the piano", span, "piano") \
        == "rewrite_outside_target"
    assert check_rewrite(text, "Go to the kitchen and play the piano", span, "piano",
                         max_verb_words=1) == "rewrite_outside_target"


def test_check_rewrite_rejects_a_determiner_after_kept_modifiers() -> None:
    from harness.dataset.target import check_rewrite, find_target

    span = find_target("roll the big ball", "ball")
    assert span is not None
    assert check_rewrite("roll the big ball", "roll the big the mirror", span,
                         "the mirror") == "rewrite_left_old_modifiers"
    assert check_rewrite("roll the big ball", "take the mirror", span, "the mirror") is None
