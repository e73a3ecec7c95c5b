"""The error taxonomy (harness.reports.taxonomy), rule by rule, on hand-built episodes of the HOUSE.

HOUSE (tests/worldkit.py): the bedroom is {b0, b1, b2, b3} with objects {1, 2, 3, 4}; b0 sees
1, b1 sees 2 (the lamp, target of 1_2_0), b2 sees 3 and 4, b3 sees 4, the hallway's h1 sees 3.
The reference of 1_2_0 / 1_2_0_nf covers all four (coverage 1). Every walk starts at h0.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import worldkit as wk
from reportkit import Ep, write_hand_run

from harness.reports.tables import load_runs
from harness.reports.taxonomy import COLUMNS, EpisodeErrors, counts, run_taxonomy, taxonomy_table


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return wk.write_house(tmp_path_factory.mktemp("house") / "world")


def classify_one(root: Path, tmp_path: Path, instr_id: str, ep: Ep) -> EpisodeErrors:
    write_hand_run(tmp_path / "runs", root, "random", {instr_id: ep})
    (run,) = load_runs(tmp_path / "runs")
    (errors,) = run_taxonomy(run)
    assert errors.instr_id == instr_id
    return errors


BED = ("h0", "h1", "b0")  # the walk into the bedroom


@pytest.mark.parametrize(("instr_id", "ep", "expected"), [
    # Rule 1: decided without entering the bedroom (kitchen instead), either decision.
    ("1_2_0", Ep(("h0", "k0"), "NOT_FOUND"), "wrong_room"),
    ("1_2_0_nf", Ep(("h0", "k0", "k1"), "FOUND"), "wrong_room"),
    # Rule 2: FOUND on the NOT-FOUND episode, even where the REVERIE object was in view ...
    ("1_2_0_nf", Ep((*BED, "b1"), "FOUND"), "hallucinated_found"),
    # ... and FOUND on the FOUND episode with the lamp (seen only from b1) never in view.
    ("1_2_0", Ep((*BED, "b3"), "FOUND"), "hallucinated_found"),
    # A FOUND that saw the lamp is no error.
    ("1_2_0", Ep((*BED, "b1"), "FOUND"), None),
    # Rule 3: the lamp was in view from b1 and the agent said NOT-FOUND.
    ("1_2_0", Ep((*BED, "b1", "b2"), "NOT_FOUND"), "missed_detection"),
    # Rule 4: NOT-FOUND after seeing {1, 4} of 4 objects (C = 0.5 < 1), lamp never in view.
    ("1_2_0", Ep((*BED, "b3"), "NOT_FOUND"), "premature_not_found"),
    # ... and on the NOT-FOUND episode too (right decision, C = 1/4 < 1).
    ("1_2_0_nf", Ep(BED, "NOT_FOUND"), "premature_not_found"),
    # NOT-FOUND after covering all four objects: no error.
    ("1_2_0_nf", Ep((*BED, "b1", "b2"), "NOT_FOUND"), None),
    # No decision: no decision error (the step failures say why).
    ("1_2_0", Ep(BED, None), None),
])
def test_decision_error_rules(root: Path, tmp_path: Path, instr_id: str, ep: Ep,
                              expected: str | None) -> None:
    assert classify_one(root, tmp_path, instr_id, ep).decision_error == expected


def test_step_failures_are_counted_from_the_events(root: Path, tmp_path: Path) -> None:
    ep = Ep(BED, None, "GAVE_UP", events=(
        ("parse_error", "retry", "parse_error", "retry", "ok"),
        ("invalid_viewpoint", "retry", "ok"),
        ("parse_error", "iteration_cap")))
    e = classify_one(root, tmp_path, "1_2_0", ep)
    assert (e.unparseable, e.invented_viewpoint) == (3, 1)
    assert e.iteration_cap and not e.gave_up and not e.step_budget and not e.agent_error


@pytest.mark.parametrize(("outcome", "events", "flag"), [
    ("GAVE_UP", (("parse_error", "retry", "parse_error"),), "gave_up"),
    ("BUDGET", (("ok",), ("budget",)), "step_budget"),
    ("ERROR", (("error",),), "agent_error"),
])
def test_episode_endings(root: Path, tmp_path: Path, outcome: str,
                         events: tuple[tuple[str, ...], ...], flag: str) -> None:
    e = classify_one(root, tmp_path, "1_2_0", Ep(BED, None, outcome, events))
    flags = {f: getattr(e, f) for f in ("iteration_cap", "gave_up", "step_budget",
                                        "agent_error")}
    assert flags == {f: f == flag for f in flags}


def test_a_budget_event_with_a_decision_is_not_a_step_budget_ending(root: Path,
                                                                   tmp_path: Path) -> None:
    # ROAM's explore budget ends in NOT-FOUND with a `budget` event: a decision was made.
    e = classify_one(root, tmp_path, "1_2_0_nf",
                     Ep((*BED, "b1", "b2"), "NOT_FOUND", events=(("ok",), ("budget",))))
    assert not e.step_budget and e.decision_error is None


def test_table_counts_per_run(root: Path, tmp_path: Path) -> None:
    write_hand_run(tmp_path / "runs", root, "random", {
        "1_2_0": Ep(("h0", "k0"), "NOT_FOUND", events=(("parse_error", "retry", "ok"),)),
        "1_2_0_nf": Ep((*BED, "b1"), "FOUND"),
        "2_9_0": Ep(("h0", "k0"), "FOUND"),
        "2_9_0_nf": Ep(("h0", "k0"), "NOT_FOUND"),
        "4_11_0": Ep(("h0", "h1", "L0"), None, "GAVE_UP", events=(("ok",), ("iteration_cap",))),
        "4_11_0_nf": Ep(("h0",), None, "BUDGET"),
    })
    (run,) = load_runs(tmp_path / "runs")
    c = counts(run_taxonomy(run))
    # 2_9_0: FOUND from k0, which sees the fridge: right. 2_9_0_nf: NOT-FOUND at k0, which
    # already sees all of the kitchen's objects ({9}): right and supported.
    assert c == {"unparseable": 1, "invented_viewpoint": 0, "iteration_cap": 1, "gave_up": 0,
                 "step_budget": 1, "agent_error": 0, "wrong_room": 1,
                 "hallucinated_found": 1, "missed_detection": 0, "premature_not_found": 0}
    df = taxonomy_table([run])
    assert df.columns == ["Method", "Episodes", *[col for _, col in COLUMNS]]
    assert df.row(0)[1:] == (6, 1, 0, 1, 0, 1, 0, 1, 1, 0, 0)
