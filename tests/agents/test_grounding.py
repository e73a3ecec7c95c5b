"""Which detection labels an instruction names (agents.grounding.named_labels), against the
definition written as one regular expression per label (the reference it replaced)."""

from __future__ import annotations

import random
import re

from where import TESTS

from agents.grounding import named_labels


def _by_regex(instruction: str, labels: list[str]) -> list[str]:
    # The definition: the label's [a-z0-9] words, in order, separated by whitespace, as whole
    # words of the instruction's words joined by spaces, the last one plural ("s"/"es") too.
    text = " ".join(re.findall(r"[a-z0-9]+", instruction.lower()))
    out = []
    for lab in sorted(labels):
        words = re.findall(r"[a-z0-9]+", lab.lower())
        if words and re.search(r"\b" + r"\s+".join(map(re.escape, words)) + r"(?:e?s)?\b",
                               text):
            out.append(lab)
    return out


_WORDS = ["lamp", "lamps", "lampes", "bed", "bedroom", "beds", "tv", "stand", "stands", "glass",
          "glasses", "bus", "buses", "es", "s", "a", "the", "2", "x2", "chair", "armchair",
          "tv-stand", "Lamp", "BED", "café", "caf", "é"]
_GLUE = [" ", "  ", ", ", ". ", "-", "/", "\n", "'s ", "_"]


def _text(rng: random.Random, n: int) -> str:
    out = rng.choice(["", " ", "("])
    for _ in range(n):
        out += rng.choice(_WORDS) + rng.choice(_GLUE)
    return out


def test_named_labels_agree_with_the_regular_expression_on_random_text() -> None:
    rng = random.Random(7)
    named = 0
    for _ in range(3000):
        instruction = _text(rng, rng.randint(0, 12))
        labels = list({_text(rng, rng.randint(1, 3)).strip(" (") for _ in range(rng.randint(0, 8))}
                      | {"", "!!", "tv stand", "lamp", "es"})
        want = _by_regex(instruction, labels)
        assert named_labels(instruction, labels) == want, (instruction, labels)
        # a vocabulary (an observation's labels) takes the indexed path: the same answer
        assert named_labels(instruction, frozenset(labels)) == want, (instruction, labels)
        named += len(want)
    assert named > 3000  # the draws do name labels, not only the empty answer


def test_named_labels_by_hand() -> None:
    labels = ["lamp", "bed", "tv stand", "glass", "bus", "chair", "es", "Bed-Side table"]
    assert named_labels("Find the LAMPS near the tv-stands.", labels) == ["lamp", "tv stand"]
    # a word inside another word names nothing; "es" alone is a word only where it stands alone
    assert named_labels("the bedroom armchair, its glasses and buses", labels) == ["bus", "glass"]
    assert named_labels("es", labels) == ["es"]
    assert named_labels("the bed side table by the bed", labels) == ["Bed-Side table", "bed"]
    assert named_labels("", labels) == []
    vocabulary = frozenset(labels)
    assert named_labels("Find the LAMPS near the tv-stands.", vocabulary) == ["lamp", "tv stand"]
    assert named_labels("the bed side table by the bed", vocabulary) == ["Bed-Side table", "bed"]
    assert named_labels("es", vocabulary) == named_labels("", frozenset()) + ["es"]


def test_ground_takes_the_best_score_of_a_named_label_and_the_first_on_a_tie() -> None:
    """By hand: "the lamp near the vase" names lamp and vase, not bed. The best of them
    scores 0.8 twice (a lamp in view 3 and a vase in view 9): the first in the cache's
    (view, label) order, view 3's lamp, wins; its box matches proposal "5"."""
    import sys

    sys.path.insert(0, str(TESTS))
    from detkit import dets, props, row

    from agents.grounding import ground, object_id
    from cache.perception.types import ViewpointPerception

    rows = (row(1, "bed", 0.95, (0, 0, 50, 50), "1"),
            row(3, "lamp", 0.80, (100, 100, 40, 80), "5"),
            row(3, "vase", 0.40, (100, 100, 40, 80), "5"),
            row(9, "vase", 0.80, (300, 200, 30, 30), "6"),
            row(12, "lamp", 0.79, (10, 10, 20, 20), None))
    p = ViewpointPerception(scan="s", viewpoint="v", backend="test", captions=None,
                            detections=dets(rows), proposals=props(rows),
                            labels=frozenset({"bed", "lamp", "vase"}), masks=None, free=None)
    best = ground(p, "Find the lamp near the vase")
    assert best is not None and (best.view, best.label, best.score) == (3, "lamp", 0.80)
    assert object_id(p, best) == "5"
    assert ground(p, "Find the vase").view == 9  # type: ignore[union-attr]
    assert ground(p, "Find the piano") is None
    assert object_id(p, ground(p, "the lamp")) == "5"
    no_match = row(12, "lamp", 0.99, (10, 10, 20, 20), None)
    p2 = ViewpointPerception(scan="s", viewpoint="v", backend="test", captions=None,
                             detections=(*dets(rows), no_match.det), proposals=props(rows),
                             labels=frozenset({"bed", "lamp", "vase"}), masks=None, free=None)
    assert object_id(p2, ground(p2, "the lamp")) is None  # the best box lies on no proposal
