"""VLN-NF and REVERIE metrics on the hand-built HOUSE (sketch and objects in tests/worldkit.py).

Every expected number is worked out by hand in the comments. Reference paths of the episodes used
(preconditions, asserted in ``test_references_by_hand``):

* 1_2_0 (FOUND) / 1_2_0_nf (NF), target room B = {b0, b1, b2, b3}, objects O = {1, 2, 3, 4}:
  reach h0 h1 b0 (l_reach = 3 + 4 = 7), explore b0 b1 b2 (l = 2 + 4 = 6), coverage 1.
  REVERIE: goal b1, success set {b1} (only b1 sees 2), sp(h0 -> b1) = 9.
* 2_9_0 (localized), kitchen K = {k0, k1}, O = {9}: reach h0 k0 (4), explore k0 k1 (3).
  As a coverage episode: k0 already sees 9, explore (k0,), l = 0. REVERIE: sp 4, success {k0, k1}.
* 4_11_0, living room, O = {11..17}: reach h0 h1 L0 (6), explore L0 L1 (3), coverage 6/7.
Edge lengths: h0-h1 3, h1-b0 4, b0-b1 2, b1-b2 4, b2-b3 2, b3-b0 4, h0-k0 4, k0-b0 3,
k0-k1 3, h0-b4 3, h1-L0 3, L0-L1 3, L0-L2 3.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import pytest
import worldkit as wk

from harness.references.episodes import episode_reference
from harness.references.paths import Reference
from harness.scoring.metrics import (
    EpisodeScore,
    aggregate,
    decision_correct,
    first_entry,
    ratio,
    reach_success,
    rev_spl_term,
    reverie_scores,
    score_episode,
    spl_term,
)
from harness.world import Decision, Episode, Protocol, Scan, World

F, NF = Decision.FOUND, Decision.NOT_FOUND


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    return World(wk.write_house(tmp_path_factory.mktemp("house")))


@pytest.fixture(scope="module")
def scan(world: World) -> Scan:
    return world.scan(wk.HOUSE_SCAN)


@pytest.fixture(scope="module")
def eps(world: World) -> dict[str, Episode]:
    return {e.instr_id: e for e in world.episodes("val_unseen")}


def score(scan: Scan, ep: Episode, traj: Sequence[str], decision: Decision | None,
          pred: str | None = None, found_rule: str = "decision") -> EpisodeScore:
    return score_episode(ep, list(traj), decision, pred, scan, episode_reference(scan, ep),
                         found_rule)  # type: ignore[arg-type]


# ---- pure functions --------------------------------------------------------------------------

def test_ratio_and_spl_term() -> None:
    assert ratio(0.0, 0.0) == 1.0  # 0/0 := 1: the agent stayed, as the reference did
    assert ratio(3.0, 0.0) == 0.0  # l = 0 < p: 0 / 3
    assert ratio(2.0, 6.0) == 1.0  # shorter than the reference: 6 / max(2, 6)
    assert ratio(10.0, 6.0) == pytest.approx(0.6)
    assert spl_term(True, 13.0, 7.0) == pytest.approx(7 / 13)
    assert spl_term(False, 7.0, 7.0) == 0.0


@pytest.mark.parametrize(("reached", "correct", "cov", "p", "ref", "want"), [
    (True, True, 0.5, 2.0, 6.0, 0.5 * (6 / 6) * (2 / 6)),  # p < l: 1/6
    (True, True, 1.0, 10.0, 6.0, 6 / 10),  # p > l
    (True, True, 0.75, 6.0, 6.0, 0.75),  # p = l
    (True, True, 0.8, 0.0, 0.0, 0.8),  # l = 0, p = 0: C
    (True, True, 1.0, 3.0, 0.0, 0.0),  # l = 0 < p
    (True, True, 1.0, 0.0, 3.0, 0.0),  # p = 0 < l: min(1, 0/3) = 0
    (False, True, 1.0, 6.0, 6.0, 0.0),  # not reached
    (True, False, 1.0, 6.0, 6.0, 0.0),  # wrong decision
])
def test_rev_spl_term(reached: bool, correct: bool, cov: float, p: float, ref: float,
                      want: float) -> None:
    assert rev_spl_term(reached, correct, cov, p, ref) == pytest.approx(want)


@pytest.mark.parametrize(("p", "ref"), [(1.0, 4.0), (4.0, 1.0), (2.5, 2.5), (7.0, 0.5)])
def test_rev_spl_factors_are_min_over_max(p: float, ref: float) -> None:
    assert rev_spl_term(True, True, 1.0, p, ref) == pytest.approx(min(p, ref) / max(p, ref))


def test_first_entry_and_reach_success() -> None:
    room = frozenset({"b0", "b1"})
    assert first_entry(["h0", "h1", "b0", "h1", "b0"], room) == 2
    assert first_entry(["b1"], room) == 0
    assert first_entry(["h0", "b4"], room) is None
    assert reach_success(["h0", "b1"], room) and not reach_success(["h0"], room)


# ---- references (preconditions of everything below) -------------------------------------------

def test_references_by_hand(scan: Scan, eps: dict[str, Episode]) -> None:
    r = episode_reference(scan, eps["1_2_0"])
    assert (r.reach_path, r.reach_length) == (("h0", "h1", "b0"), 7.0)
    assert (r.explore_path, r.explore_length, r.coverage) == (("b0", "b1", "b2"), 6.0, 1.0)
    k = episode_reference(scan, eps["2_9_0"])
    assert (k.reach_length, k.explore_path, k.explore_length) == (4.0, ("k0", "k1"), 3.0)
    k0 = episode_reference(scan, dataclasses.replace(eps["2_9_0"], protocol=Protocol.COVERAGE))
    assert (k0.explore_path, k0.explore_length, k0.coverage) == (("k0",), 0.0, 1.0)
    li = episode_reference(scan, eps["4_11_0"])
    assert (li.reach_length, li.explore_length, li.coverage) == (6.0, 3.0, pytest.approx(6 / 7))


# ---- REV-SPL, Reach SPL, Coverage on episode 1_2_0 (l_reach 7, l 6, O = {1,2,3,4}) ------------

def test_p_equals_l(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 h1 b0 b1 b2: enters at b0 (p_reach 7 -> Reach SPL 7/7); suffix b0 b1 b2, p = 6 = l,
    # sees {1}, {2}, {3, 4} -> C = 1; REV-SPL = 1 * 6/6 * 1 = 1.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "b1", "b2"], F, "2")
    assert (s.reached, s.decision_correct, s.rd_success) == (1.0, 1.0, 1.0)
    assert (s.len_reach, s.len_explore, s.ref_reach, s.ref_explore) == (7.0, 6.0, 7.0, 6.0)
    assert s.reach_spl == pytest.approx(1.0)
    assert s.coverage == pytest.approx(1.0) and s.rev_spl == pytest.approx(1.0)
    assert s.ref_coverage == 1.0 and s.label == "FOUND" and s.instr_id == "1_2_0"


def test_p_less_than_l(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 h1 b0 b1: suffix b0 b1, p = 2 < l = 6; sees {1, 2} -> C = 2/4.
    # REV-SPL = 0.5 * 6/max(2, 6) * min(1, 2/6) = 0.5 * 1 * 1/3 = 1/6.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "b1"], F)
    assert s.len_explore == 2.0 and s.coverage == pytest.approx(0.5)
    assert s.rev_spl == pytest.approx(1 / 6)
    assert s.reach_spl == pytest.approx(1.0)


def test_p_greater_than_l(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 h1 b0 b3 b2 b1: suffix b0 b3 b2 b1, p = 4 + 2 + 4 = 10 > 6; sees {1},{4},{3,4},{2}:
    # C = 1; REV-SPL = 1 * 6/10 * min(1, 10/6) = 0.6.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "b3", "b2", "b1"], F)
    assert s.len_explore == 10.0 and s.coverage == pytest.approx(1.0)
    assert s.rev_spl == pytest.approx(0.6)


def test_reach_spl_with_a_detour_through_another_room_of_the_same_type(
        scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 b4 h0 h1 b0 b1 b2: b4 is a bedroom but another room instance, so the entry is b0.
    # p_reach = 3 + 3 + 3 + 4 = 13 -> Reach SPL = 7/13; suffix b0 b1 b2: p = 6, C = 1 -> 1.
    s = score(scan, eps["1_2_0"], ["h0", "b4", "h0", "h1", "b0", "b1", "b2"], F)
    assert s.len_reach == 13.0 and s.reach_spl == pytest.approx(7 / 13)
    assert s.len_explore == 6.0 and s.rev_spl == pytest.approx(1.0)


def test_leave_and_reenter_the_room(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 h1 b0 k0 b0 b1: entry b0 (index 2), p_reach 7. The suffix b0 k0 b0 b1 counts every move:
    # p = 3 + 3 + 2 = 8. In-room viewpoints b0, b0, b1 see {1, 2}; k0 (kitchen, sees 9) and h1
    # (before the entry, sees 3) do not count -> C = 2/4.
    # REV-SPL = 0.5 * 6/max(8, 6) * min(1, 8/6) = 0.5 * 0.75 = 0.375.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "k0", "b0", "b1"], F)
    assert s.len_reach == 7.0 and s.len_explore == 8.0
    assert s.coverage == pytest.approx(0.5)
    assert s.rev_spl == pytest.approx(0.375)


def test_coverage_ignores_out_of_room_viewpoints_after_entry(scan: Scan,
                                                            eps: dict[str, Episode]) -> None:
    # h0 h1 b0 h1 b0: h1 sees object 3, which IS a bedroom object (also seen from b2), but h1 is
    # in the hallway: only b0's {1} counts -> C = 1/4. p = 4 + 4 = 8.
    # REV-SPL = 0.25 * 6/8 * 1 = 0.1875.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "h1", "b0"], F)
    assert s.coverage == pytest.approx(0.25)
    assert s.len_explore == 8.0 and s.rev_spl == pytest.approx(0.1875)


def test_not_reached(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 b4 (the other bedroom): never enters B. The whole walk is p_reach = 3; p = 0, C = 0.
    # The decision FOUND is correct on a FOUND episode, but Reach&Decision needs both.
    s = score(scan, eps["1_2_0"], ["h0", "b4"], F)
    assert (s.reached, s.decision_correct, s.rd_success) == (0.0, 1.0, 0.0)
    assert (s.len_reach, s.len_explore, s.coverage) == (3.0, 0.0, 0.0)
    assert s.reach_spl == 0.0 and s.rev_spl == 0.0


def test_wrong_decision(scan: Scan, eps: dict[str, Episode]) -> None:
    # The p = l walk of test_p_equals_l, but NOT-FOUND on a FOUND episode: S_d = 0.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "b1", "b2"], NF)
    assert (s.reached, s.decision_correct, s.rd_success) == (1.0, 0.0, 0.0)
    assert s.reach_spl == pytest.approx(1.0) and s.coverage == pytest.approx(1.0)
    assert s.rev_spl == 0.0


def test_budget_means_no_decision(scan: Scan, eps: dict[str, Episode]) -> None:
    for ep in (eps["1_2_0"], eps["1_2_0_nf"]):
        s = score(scan, ep, ["h0", "h1", "b0", "b1", "b2"], None)
        assert (s.reached, s.decision_correct, s.rd_success, s.rev_spl) == (1.0, 0.0, 0.0, 0.0)


def test_not_found_episode(scan: Scan, eps: dict[str, Episode]) -> None:
    # Same room and reference as 1_2_0; NOT-FOUND is the right decision -> REV-SPL 1.
    s = score(scan, eps["1_2_0_nf"], ["h0", "h1", "b0", "b1", "b2"], NF)
    assert s.label == "NOT_FOUND"
    assert (s.decision_correct, s.rd_success, s.rev_spl) == (1.0, 1.0, pytest.approx(1.0))
    s = score(scan, eps["1_2_0_nf"], ["h0", "h1", "b0", "b1", "b2"], F, "2")
    assert (s.decision_correct, s.rev_spl) == (0.0, 0.0)


def test_start_inside_the_room(scan: Scan, eps: dict[str, Episode]) -> None:
    # Start at b0 with gt path b0 b1: reach path (b0,), l_reach = 0, and the agent's p_reach = 0
    # -> Reach SPL 0/0 := 1. Explore b0 b1 b2 (l = 6) is walked exactly -> REV-SPL 1.
    ep = dataclasses.replace(eps["1_2_0"], start="b0", gt_path=("b0", "b1"))
    s = score(scan, ep, ["b0", "b1", "b2"], F)
    assert (s.ref_reach, s.len_reach, s.reach_spl) == (0.0, 0.0, 1.0)
    assert s.rev_spl == pytest.approx(1.0)


# ---- zero-length reference (kitchen, coverage protocol: explore (k0,), l = 0) ------------------

def test_zero_reference_and_zero_exploration(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 k0: entry k0 (p_reach 4 = l_reach -> Reach SPL 1), p = 0 = l, C = 1 -> REV-SPL = C = 1.
    ep = dataclasses.replace(eps["2_9_0"], protocol=Protocol.COVERAGE)
    s = score(scan, ep, ["h0", "k0"], F)
    assert (s.ref_explore, s.len_explore, s.coverage) == (0.0, 0.0, 1.0)
    assert s.reach_spl == 1.0 and s.rev_spl == 1.0


def test_zero_reference_and_positive_exploration(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 k0 k1: p = 3 > l = 0 -> l / max(p, l) = 0 -> REV-SPL 0 although C = 1.
    ep = dataclasses.replace(eps["2_9_0"], protocol=Protocol.COVERAGE)
    s = score(scan, ep, ["h0", "k0", "k1"], F)
    assert (s.len_explore, s.coverage, s.rev_spl) == (3.0, 1.0, 0.0)


def test_localized_reference(scan: Scan, eps: dict[str, Episode]) -> None:
    # Localized: l = 3 (k0 -> k1). h0 k0 k1: p = 3 = l -> 1. h0 k0: p = 0 < 3 -> min(1, 0) = 0.
    assert score(scan, eps["2_9_0"], ["h0", "k0", "k1"], F).rev_spl == pytest.approx(1.0)
    assert score(scan, eps["2_9_0"], ["h0", "k0"], F).rev_spl == 0.0


def test_partial_reference_coverage(scan: Scan, eps: dict[str, Episode]) -> None:
    # Living room, O = {11..17}, l = 3. Walk h0 h1 L0 L2 L0 L1 (L1-L2 is no edge):
    # suffix L0 L2 L0 L1, p = 9 > l = 3, sees {17} + {11..16} -> C = 7/7;
    # REV-SPL = 1 * 3/9 = 1/3. The reference itself only reaches 6/7.
    s = score(scan, eps["4_11_0"], ["h0", "h1", "L0", "L2", "L0", "L1"], F)
    assert s.ref_coverage == pytest.approx(6 / 7)
    assert s.coverage == pytest.approx(1.0) and s.len_explore == 9.0
    assert s.rev_spl == pytest.approx(1 / 3)
    # Walking the reference itself: C = 6/7 and REV-SPL = 6/7.
    s = score(scan, eps["4_11_0"], ["h0", "h1", "L0", "L1"], F)
    assert s.coverage == pytest.approx(6 / 7) and s.rev_spl == pytest.approx(6 / 7)


# ---- found_rule ------------------------------------------------------------------------------

@pytest.mark.parametrize(("traj", "pred", "rule", "want"), [
    # Ends at b2, which does not see the lamp (2); names it.
    (["h0", "h1", "b0", "b1", "b2"], "2", "decision", 1.0),
    (["h0", "h1", "b0", "b1", "b2"], "2", "visible", 0.0),
    (["h0", "h1", "b0", "b1", "b2"], "2", "grounded", 1.0),
    # Ends at b1, which sees it; names nothing, or the wrong object.
    (["h0", "h1", "b0", "b1"], None, "decision", 1.0),
    (["h0", "h1", "b0", "b1"], None, "visible", 1.0),
    (["h0", "h1", "b0", "b1"], None, "grounded", 0.0),
    (["h0", "h1", "b0", "b1"], "3", "grounded", 0.0),
])
def test_found_rule(scan: Scan, eps: dict[str, Episode], traj: list[str], pred: str | None,
                    rule: str, want: float) -> None:
    s = score(scan, eps["1_2_0"], traj, F, pred, rule)
    assert s.decision_correct == want
    assert s.rd_success == want
    assert (s.rev_spl > 0) == bool(want)


@pytest.mark.parametrize("rule", ["decision", "visible", "grounded"])
def test_found_rule_never_tightens_not_found(scan: Scan, eps: dict[str, Episode],
                                             rule: str) -> None:
    # b2 does not see object 2 and no object is named; NOT-FOUND on NF is still right.
    ep = eps["1_2_0_nf"]
    assert decision_correct(ep, NF, ["h0", "h1", "b0", "b1", "b2"], None, scan, rule)  # type: ignore[arg-type]
    assert not decision_correct(ep, F, ["h0", "h1", "b0", "b1"], "2", scan, rule)  # type: ignore[arg-type]
    assert not decision_correct(ep, None, ["h0"], None, scan, rule)  # type: ignore[arg-type]


def test_unknown_found_rule(scan: Scan, eps: dict[str, Episode]) -> None:
    with pytest.raises(ValueError, match="found_rule"):
        decision_correct(eps["1_2_0"], F, ["h0"], None, scan, "strict")  # type: ignore[arg-type]


# ---- REVERIE metrics (goal b1, success set {b1}, sp 9) ----------------------------------------

def test_reverie_success_and_grounding(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 h1 b0 b1 + predObjId 2: length 9 = sp -> SR 1, OSR 1, SPL 1, RGS 1, RGSPL 1.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "b1"], F, "2")
    assert (s.sr, s.osr, s.spl, s.rgs, s.rgspl) == (1.0, 1.0, 1.0, 1.0, 1.0)
    assert (s.rgs_strict, s.rgspl_strict, s.trajectory_length) == (1.0, 1.0, 9.0)


def test_reverie_right_object_stopping_elsewhere(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 h1 b0 b1 b2 + predObjId 2: ends at b2 -> SR 0; passed b1 -> OSR 1; SPL 0.
    # Length 3 + 4 + 2 + 4 = 13: RGS 1 (id alone), RGSPL = 9/13; strict RGS/RGSPL 0.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "b1", "b2"], F, "2")
    assert (s.sr, s.osr, s.spl) == (0.0, 1.0, 0.0)
    assert s.trajectory_length == 13.0
    assert s.rgs == 1.0 and s.rgspl == pytest.approx(9 / 13)
    assert (s.rgs_strict, s.rgspl_strict) == (0.0, 0.0)


def test_reverie_success_with_wrong_object(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 h1 b0 b3 b2 b1 + predObjId 3: length 3+4+4+2+4 = 17, ends at b1 -> SR 1, SPL 9/17;
    # RGS 0, RGSPL 0, strict 0.
    s = score(scan, eps["1_2_0"], ["h0", "h1", "b0", "b3", "b2", "b1"], F, "3")
    assert (s.sr, s.osr) == (1.0, 1.0) and s.spl == pytest.approx(9 / 17)
    assert (s.rgs, s.rgspl, s.rgs_strict, s.rgspl_strict) == (0.0, 0.0, 0.0, 0.0)


def test_reverie_never_sees_the_goal(scan: Scan, eps: dict[str, Episode]) -> None:
    # h0 k0 b0 b3: passes neither b1 -> SR 0, OSR 0; no object named -> RGS 0.
    s = score(scan, eps["1_2_0"], ["h0", "k0", "b0", "b3"], F)
    assert (s.sr, s.osr, s.spl, s.rgs, s.rgspl) == (0.0,) * 5
    assert s.trajectory_length == 4 + 3 + 4


def test_reverie_success_set_has_two_viewpoints(scan: Scan, eps: dict[str, Episode]) -> None:
    # Kitchen: both k0 and k1 see 9. h0 k0 k1 (length 7, sp 4) -> SR 1, SPL 4/7; "9" -> RGS 1,
    # RGSPL 4/7, strict likewise.
    s = score(scan, eps["2_9_0"], ["h0", "k0", "k1"], F, "9")
    assert s.sr == 1.0 and s.spl == pytest.approx(4 / 7)
    assert s.rgs == 1.0 and s.rgspl == pytest.approx(4 / 7) and s.rgspl_strict == s.rgspl


def test_reverie_scores_direct(scan: Scan, eps: dict[str, Episode]) -> None:
    # Only distances[start] is the reference length; trajectory length is along the walk.
    r = reverie_scores(eps["1_2_0"], ["h0", "h1", "b0", "b1"], "2", scan, {"h0": 4.5})
    assert r["spl"] == pytest.approx(4.5 / 9) and r["rgspl"] == pytest.approx(4.5 / 9)


# ---- aggregate -------------------------------------------------------------------------------

def test_aggregate_reached_only_coverage_and_explore_length(scan: Scan,
                                                            eps: dict[str, Episode]) -> None:
    ep = eps["1_2_0"]
    scores = [
        score(scan, ep, ["h0", "h1", "b0", "b1"], F),  # reached, C 0.5, p 2, REV 1/6
        score(scan, ep, ["h0", "h1", "b0", "b3", "b2", "b1"], F),  # reached, C 1, p 10, REV .6
        score(scan, ep, ["h0", "b4"], F),  # not reached: C 0, p 0, p_reach 3, REV 0
    ]
    a = aggregate(scores)
    assert (a["episodes"], a["reached_episodes"]) == (3.0, 2.0)
    assert a["reached"] == pytest.approx(2 / 3)
    # Over the two that reached: (0.5 + 1)/2 and (2 + 10)/2 (over all three: 0.5 and 4).
    assert a["coverage"] == pytest.approx(0.75)
    assert a["len_explore"] == pytest.approx(6.0)
    # Everything else over all three.
    assert a["rev_spl"] == pytest.approx((1 / 6 + 0.6 + 0.0) / 3)
    assert a["len_reach"] == pytest.approx((7 + 7 + 3) / 3)
    assert a["reach_spl"] == pytest.approx(2 / 3)
    assert a["decision_correct"] == 1.0 and a["rd_success"] == pytest.approx(2 / 3)
    assert a["ref_explore"] == 6.0


def test_aggregate_nobody_reached(scan: Scan, eps: dict[str, Episode]) -> None:
    a = aggregate([score(scan, eps["1_2_0"], ["h0", "b4"], F)])
    assert math.isnan(a["coverage"]) and math.isnan(a["len_explore"])
    assert a["reached"] == 0.0 and a["len_reach"] == 3.0


def test_aggregate_empty() -> None:
    a = aggregate([])
    assert a["episodes"] == 0.0 and math.isnan(a["rev_spl"])


def test_score_episode_uses_the_given_reference(scan: Scan, eps: dict[str, Episode]) -> None:
    # A hand-made reference with l_reach 3.5 and l = 4: h0 h1 b0 b1 b2 has p_reach 7, p 6:
    # Reach SPL 3.5/7 = 0.5; REV-SPL = 1 * 4/6 * min(1, 6/4) = 2/3.
    ref = Reference(protocol="coverage", reach_path=("h0", "h1", "b0"), reach_length=3.5,
                    explore_path=("b0", "b1"), explore_length=4.0, coverage=0.9, candidates=())
    s = score_episode(eps["1_2_0"], ["h0", "h1", "b0", "b1", "b2"], F, None, scan, ref)
    assert s.reach_spl == pytest.approx(0.5) and s.rev_spl == pytest.approx(2 / 3)
    assert s.ref_coverage == 0.9


def test_trajectory_must_be_a_walk(scan: Scan, eps: dict[str, Episode]) -> None:
    with pytest.raises(ValueError, match="not a walk"):
        score(scan, eps["1_2_0"], ["h0", "b0"], F)


def _score(label: str, sr: float, rev: float) -> EpisodeScore:
    base = {f.name: 0.0 for f in dataclasses.fields(EpisodeScore)}
    return EpisodeScore(**{**base, "instr_id": f"x{label}", "label": label, "reached": 1.0,
                           "sr": sr, "rev_spl": rev})


def test_aggregate_reverie_metrics_over_found_episodes_only() -> None:
    # One FOUND episode with SR 1 and one NF episode whose (meaningless) SR is 0: REVERIE's SR
    # is a mean over FOUND episodes only -> 1.0; REV-SPL is a mean over both -> (0.5 + 0.1)/2.
    agg = aggregate([_score("FOUND", 1.0, 0.5), _score("NOT_FOUND", 0.0, 0.1)])
    assert agg["found_episodes"] == 1
    assert agg["sr"] == 1.0
    assert agg["rev_spl"] == pytest.approx(0.3)
