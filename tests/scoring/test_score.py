"""Scoring foreign predictions (REVERIE submission format + decision) on the hand-built HOUSE.

``load_predictions`` and ``check_trajectories`` report every problem at once, by instr_id;
``harness score --predictions`` gives the numbers worked out by hand below (edge lengths and
reference paths: see tests/worldkit.py and the docstring of tests/scoring/test_metrics.py).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import worldkit as wk
from click.testing import CliRunner

from harness.cli.main import main
from harness.core.errors import PredictionError
from harness.scoring.score import (
    Trajectory,
    check_trajectories,
    load_predictions,
    score_trajectories,
)
from harness.world import Decision, World


def steps(*vps: str) -> list[list[Any]]:
    return [[v, 0.0, 0.0] for v in vps]


def write_preds(path: Path, preds: Any) -> Path:
    path.write_text(json.dumps(preds))
    return path


@pytest.fixture
def root(tmp_path: Path) -> Path:
    # REVERIE only: one FOUND episode per instruction, 1_2_0 1_2_1 2_9_0 3_5_0 4_11_0.
    return wk.write_house(tmp_path / "world", with_vlnnf=False)


# ---- load_predictions ------------------------------------------------------------------------

def test_repeats_collapse_and_fields(tmp_path: Path) -> None:
    # Turning in place repeats a viewpoint with other headings: h0 h0 h1 h1 h1 b0 -> h0 h1 b0.
    # A later return to h0 is a real move and stays.
    p = write_preds(tmp_path / "p.json", [
        {"instr_id": "a", "trajectory": [["h0", 0.0, 0.0], ["h0", 0.5, 0.0], ["h1", 1.5, 0.0],
                                         ["h1", 2.0, 0.1], ["h1", 2.0, 0.0], ["b0", 0.0, 0.0],
                                         ["h1", 0, 0], ["h0", 0, 0]],
         "predObjId": 2, "decision": "FOUND"},
        {"instr_id": "b", "trajectory": steps("h0"), "decision": "NOT-FOUND"},
        {"instr_id": "c", "trajectory": steps("h0"), "decision": "NOT_FOUND",
         "predObjId": None},
        {"instr_id": "d", "trajectory": steps("h0")},
    ])
    a, b, c, d = load_predictions(p)
    assert a == Trajectory("a", ("h0", "h1", "b0", "h1", "h0"), Decision.FOUND, "2")
    assert (b.decision, c.decision, d.decision) == (Decision.NOT_FOUND, Decision.NOT_FOUND, None)
    assert b.pred_obj_id is None and d.viewpoints == ("h0",)


def test_load_problems_reported_together(tmp_path: Path) -> None:
    p = write_preds(tmp_path / "p.json", [
        {"instr_id": "ok", "trajectory": steps("h0")},
        {"instr_id": "bad_dec", "trajectory": steps("h0"), "decision": "MAYBE"},
        {"instr_id": "bad_traj", "trajectory": []},
        {"instr_id": "bad_step", "trajectory": [[3, 0, 0]]},
        {"trajectory": steps("h0")},
        {"instr_id": "ok", "trajectory": steps("h0")},
    ])
    with pytest.raises(PredictionError) as e:
        load_predictions(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: 5 bad predictions")
    assert "bad_dec: decision must be FOUND or NOT-FOUND, got 'MAYBE'" in msg
    assert "bad_traj: trajectory" in msg and "bad_step: trajectory" in msg
    assert "entry 4: instr_id must be a string" in msg
    assert "ok: predicted twice" in msg


@pytest.mark.parametrize(("text", "what"), [("[", "bad JSON"), ('{"a": 1}', "JSON list")])
def test_load_bad_file(tmp_path: Path, text: str, what: str) -> None:
    p = tmp_path / "p.json"
    p.write_text(text)
    with pytest.raises(PredictionError, match=what):
        load_predictions(p)
    with pytest.raises(PredictionError, match="not found"):
        load_predictions(tmp_path / "missing.json")


# ---- check_trajectories ----------------------------------------------------------------------

def test_check_problems_reported_together_by_id(root: Path) -> None:
    w = World(root, "reverie")
    eps = w.episodes("val_unseen")
    trajs = [
        Trajectory("1_2_0", ("h0", "h1", "b0", "b1"), Decision.FOUND, "2"),  # fine
        Trajectory("1_2_1", ("h0", "h1", "b1"), Decision.FOUND, None),  # h1 -> b1 no edge
        Trajectory("2_9_0", ("k0", "k1"), Decision.FOUND, None),  # starts at k0, not h0
        Trajectory("3_5_0", ("h0", "x0"), Decision.FOUND, None),  # x0 is not in the graph
        Trajectory("9_9_9", ("h0",), Decision.FOUND, None),  # no such episode
    ]  # 4_11_0 missing
    with pytest.raises(PredictionError) as e:
        check_trajectories(w, eps, trajs, "preds.json")
    msg = str(e.value)
    assert msg.startswith("preds.json: 5 problems")
    lines = {ln.strip() for ln in msg.splitlines()[1:]}
    assert lines == {
        "1_2_1: move h1 -> b1 is not an edge of scan house1",
        "2_9_0: starts at k0, not the episode start h0",
        "3_5_0: move h0 -> x0 is not an edge of scan house1",
        "9_9_9: unknown episode",
        "4_11_0: missing episode",
    }


def test_check_accepts_valid_trajectories(root: Path) -> None:
    w = World(root, "reverie")
    eps = w.episodes("val_unseen")
    trajs = [Trajectory(e.instr_id, e.gt_path, Decision.FOUND, None) for e in eps]
    check_trajectories(w, eps, trajs, "x")  # no exception


# ---- scoring ---------------------------------------------------------------------------------

# Predictions for the five REVERIE instructions, and their scores worked out by hand:
#  1_2_0  h0 h0 h1 b0 b1 b1 -> h0 h1 b0 b1, FOUND, predObjId 2 (label FOUND).
#         reached, correct; p_reach 7 = l_reach -> Reach SPL 1; suffix b0 b1: p 2, C {1,2}/4 = .5;
#         REV-SPL .5 * 1 * 2/6 = 1/6. REVERIE: length 9 = sp, ends b1: SR 1 OSR 1 SPL 1 RGS 1
#         RGSPL 1, strict 1 / 1.
#  1_2_1  h0 h1 b0 b3 b2 b1, NOT-FOUND, predObjId 3: reached, wrong decision -> R&D 0, REV 0;
#         Reach SPL 1; p = 10, C 1. REVERIE: length 17, ends b1: SR 1, OSR 1, SPL 9/17, RGS 0.
#  2_9_0  h0 k0 k1, FOUND, 9. The REVERIE-only episode is a coverage one: l = 0 (k0 sees all),
#         p = 3 > 0 -> REV 0; C 1; Reach SPL 4/4. REVERIE: length 7, sp 4, k1 sees 9: SR 1,
#         SPL 4/7, RGS 1, RGSPL 4/7, strict 1 / 4/7.
#  3_5_0  excluded (room {b4} has no objects: no reference), whatever is predicted.
#  4_11_0 h0 b4, NOT-FOUND: never reaches the living room: Reach 0, p_reach 3, wrong decision;
#         C and p left out of the reached-only means. REVERIE: length 3, SR/OSR/SPL/RGS 0.
#         Reference: l_reach 6, l 3, coverage 6/7.
PREDICTIONS = [
    {"instr_id": "1_2_0", "trajectory": steps("h0", "h0", "h1", "b0", "b1", "b1"),
     "predObjId": 2, "decision": "FOUND"},
    {"instr_id": "1_2_1", "trajectory": steps("h0", "h1", "b0", "b3", "b2", "b1"),
     "predObjId": 3, "decision": "NOT-FOUND"},
    {"instr_id": "2_9_0", "trajectory": steps("h0", "k0", "k1"), "predObjId": 9,
     "decision": "FOUND"},
    {"instr_id": "3_5_0", "trajectory": steps("h0", "b4"), "decision": "FOUND"},
    {"instr_id": "4_11_0", "trajectory": steps("h0", "b4"), "decision": "NOT-FOUND"},
]
EXPECTED = {
    "episodes": 4, "reached_episodes": 3, "found_episodes": 4, "excluded": 1,
    "reached": 3 / 4, "decision_correct": 2 / 4, "rd_success": 2 / 4,
    "reach_spl": (1 + 1 + 1 + 0) / 4,
    "coverage": (0.5 + 1 + 1) / 3,  # reached only
    "rev_spl": (1 / 6 + 0 + 0 + 0) / 4,
    "len_reach": (7 + 7 + 4 + 3) / 4,
    "len_explore": (2 + 10 + 3) / 3,  # reached only
    "ref_reach": (7 + 7 + 4 + 6) / 4, "ref_explore": (6 + 6 + 0 + 3) / 4,
    "ref_coverage": (1 + 1 + 1 + 6 / 7) / 4,
    "sr": 3 / 4, "osr": 3 / 4, "spl": (1 + 9 / 17 + 4 / 7 + 0) / 4,
    "rgs": 2 / 4, "rgspl": (1 + 0 + 4 / 7 + 0) / 4,
    "rgs_strict": 2 / 4, "rgspl_strict": (1 + 0 + 4 / 7 + 0) / 4,
    "trajectory_length": (9 + 17 + 7 + 3) / 4,
}


def test_score_trajectories_by_hand(root: Path, tmp_path: Path) -> None:
    w = World(root, "reverie")
    trajs = load_predictions(write_preds(tmp_path / "p.json", PREDICTIONS))
    scored = score_trajectories(w, w.episodes("val_unseen"), trajs)
    assert list(scored.excluded) == ["3_5_0"]
    assert "no reference" in scored.excluded["3_5_0"]
    assert [s.instr_id for s in scored.scores] == ["1_2_0", "1_2_1", "2_9_0", "4_11_0"]
    assert scored.summary == pytest.approx(EXPECTED)


def test_cli_score_predictions_json(root: Path, tmp_path: Path) -> None:
    preds = write_preds(tmp_path / "preds.json", PREDICTIONS)
    res = CliRunner().invoke(main, ["score", "--predictions", str(preds), "--source", "reverie",
                                    "--root", str(root), "--json"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    # A world without a VLN-NF dataset: every REVERIE episode, as REVERIE's own evaluation.
    assert got.pop("episode_set") == "every episode (no reference-coverage filter)"
    assert (got.pop("threshold"), got.pop("filter_scope")) == (None, "both")
    assert got.pop("undefined") == {}
    assert got == pytest.approx(EXPECTED)


def test_cli_score_reverie_world_is_not_coverage_filtered(root: Path, tmp_path: Path) -> None:
    # 4_11_0's reference coverage is 6/7 = 0.857: kept by default (no filter on REVERIE's own
    # episodes) and by --no-filter, dropped by an explicit --threshold 0.86.
    preds = write_preds(tmp_path / "preds.json", PREDICTIONS)
    base = ["score", "--predictions", str(preds), "--source", "reverie", "--root", str(root),
            "--json"]
    counts = {}
    for extra in ([], ["--no-filter"], ["--threshold", "0.86"]):
        res = CliRunner().invoke(main, base + extra)
        assert res.exit_code == 0, res.output
        got = json.loads(res.output)
        counts[" ".join(extra)] = (got["episodes"], got["excluded"])
    assert counts == {"": (4, 1), "--no-filter": (4, 1), "--threshold 0.86": (3, 2)}
    res = CliRunner().invoke(main, base[:-1])
    assert "every episode (no reference-coverage filter)" in res.output


def test_cli_score_vlnnf_world_filters_at_085(tmp_path: Path) -> None:
    # On a VLN-NF dataset the default is the paper's 0.85 filter, and the output says so.
    root = wk.write_house(tmp_path / "world")
    res = CliRunner().invoke(main, ["score", "--predictions",
                                    str(write_preds(tmp_path / "p.json", [])),
                                    "--source", "reverie", "--root", str(root)])
    # No predictions: every evaluable episode is missing (3_5_0 has no reference).
    assert res.exit_code == 1 and "6 problems" in res.output


def test_filter_scope_coverage_keeps_landmark_cued_episodes(tmp_path: Path) -> None:
    from harness.references.episodes import References, evaluable_ids
    from harness.references.paths import Reference

    w = World(wk.write_house(tmp_path / "world"), "reverie")
    eps = [e for e in w.episodes("val_unseen") if e.instr_id in ("2_9_0", "1_2_0")]
    refs = References(w)
    # Hand-made references: the landmark-cued one covers 0.5, the coverage one 0.8.
    refs._memo["2_9_0"] = Reference("localized", ("h0", "k0"), 4.0, ("k0",), 0.0, 0.5,
                                    ("k0",))
    refs._memo["1_2_0"] = Reference("coverage", ("h0", "b0"), 4.0, ("b0",), 0.0, 0.8, ())
    assert evaluable_ids(refs, eps, 0.85) == []
    assert evaluable_ids(refs, eps, 0.85, "coverage") == ["2_9_0"]
    assert evaluable_ids(refs, eps, 0.5, "coverage") == ["1_2_0", "2_9_0"]
    assert evaluable_ids(refs, eps, None) == ["1_2_0", "2_9_0"]


def test_cli_score_threshold_excludes_partial_references(root: Path, tmp_path: Path) -> None:
    # At 0.9 the living-room episode (reference coverage 6/7 = 0.857) is excluded too; the
    # three left have all reached: rev_spl (1/6 + 0 + 0)/3, reached 1.
    preds = write_preds(tmp_path / "preds.json", PREDICTIONS)
    res = CliRunner().invoke(main, ["score", "--predictions", str(preds), "--source", "reverie",
                                    "--root", str(root), "--threshold", "0.9", "--json"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    assert (got["episodes"], got["excluded"], got["reached"]) == (3, 2, 1.0)
    assert got["rev_spl"] == pytest.approx(1 / 18)


@pytest.mark.parametrize(("key", "value", "rgs"), [
    # REVERIE's evaluation grounds 1_2_0 (target 2) when str(pred) == "2": rgs 2/4 as above;
    # any other object, -1 or null grounds nothing: 1_2_0's RGS is 0 -> rgs 1/4.
    ("predObjId", 2, 2 / 4), ("predObjId", "2", 2 / 4), ("pred_objid", 2, 2 / 4),
    ("pred_objid", "2", 2 / 4), ("predObjId", 0, 1 / 4), ("predObjId", "7", 1 / 4),
    ("predObjId", -1, 1 / 4), ("pred_objid", -1, 1 / 4), ("predObjId", None, 1 / 4),
    ("pred_objid", None, 1 / 4), (None, None, 1 / 4),
    # any other number is str(pred) there: "2.0", "3.5", "-2" equal no target id
    ("predObjId", 2.0, 1 / 4), ("pred_objid", 3.5, 1 / 4), ("predObjId", -2, 1 / 4)])
def test_each_object_id_form_scores_as_reveries_evaluation(
        root: Path, tmp_path: Path, key: str | None, value: object, rgs: float) -> None:
    preds = [dict(p) for p in PREDICTIONS]
    del preds[0]["predObjId"]
    if key is not None:
        preds[0][key] = value
    w = World(root, "reverie")
    scored = score_trajectories(w, w.episodes("val_unseen"),
                                load_predictions(write_preds(tmp_path / "p.json", preds)))
    assert scored.summary["rgs"] == pytest.approx(rgs)


@pytest.mark.parametrize("value", [True, False, [2], {"id": 2}, "-1", "2.0", "two", " 2",
                                   float("nan"), float("inf")])
def test_other_object_ids_are_errors_naming_the_episode(root: Path, tmp_path: Path,
                                                        value: object) -> None:
    preds = [dict(p) for p in PREDICTIONS]
    preds[1]["pred_objid"] = value
    del preds[1]["predObjId"]
    with pytest.raises(PredictionError, match=r"1_2_1: pred_objid must be an object id"):
        load_predictions(write_preds(tmp_path / "p.json", preds))


def test_vln_duets_trajectory_of_path_segments_scores_as_the_same_walk(root: Path,
                                                                       tmp_path: Path) -> None:
    """VLN-DUET writes a trajectory as one list of viewpoints per move (``[["h0"], ["h1",
    "b0"], ...]``) and joins them to score (``sum(path, [])``): every viewpoint of a segment
    is walked, not only its first."""
    def segments(*moves: tuple[str, ...]) -> list[list[str]]:
        return [list(m) for m in moves]

    duet = [dict(p) for p in PREDICTIONS]
    duet[0]["trajectory"] = segments(("h0",), ("h1", "b0"), ("b1",))
    duet[1]["trajectory"] = segments(("h0",), ("h1", "b0", "b3"), ("b2", "b1"))
    duet[2]["trajectory"] = segments(("h0",), ("k0", "k1"))
    for p in duet:
        p["pred_objid"] = p.pop("predObjId", None)
    a = load_predictions(write_preds(tmp_path / "a.json", PREDICTIONS))
    b = load_predictions(write_preds(tmp_path / "b.json", duet))
    assert [t.viewpoints for t in b[:3]] == [("h0", "h1", "b0", "b1"),
                                           ("h0", "h1", "b0", "b3", "b2", "b1"),
                                           ("h0", "k0", "k1")]
    assert a == b
    w = World(root, "reverie")
    scored = score_trajectories(w, w.episodes("val_unseen"), b)
    assert scored.summary == pytest.approx(EXPECTED)


def test_both_object_keys_must_agree(root: Path, tmp_path: Path) -> None:
    preds = [dict(p) for p in PREDICTIONS]
    preds[0]["pred_objid"] = "2"  # the same id as predObjId 2: accepted
    assert load_predictions(write_preds(tmp_path / "a.json", preds))[0].pred_obj_id == "2"
    preds[0]["pred_objid"] = None
    with pytest.raises(PredictionError, match=r"1_2_0: predObjId 2 and pred_objid None differ"):
        load_predictions(write_preds(tmp_path / "b.json", preds))


def test_cli_score_found_rule_grounded(root: Path, tmp_path: Path) -> None:
    # 1_2_0 (pred 2) and 2_9_0 (pred 9) name the target: still 2 of 4 correct. Drop 1_2_0's id:
    # grounded makes its FOUND wrong -> 1 of 4; the default rule keeps 2 of 4.
    preds = [dict(p) for p in PREDICTIONS]
    preds[0]["predObjId"] = None
    f = write_preds(tmp_path / "preds.json", preds)
    args = ["score", "--predictions", str(f), "--source", "reverie", "--root", str(root),
            "--json"]
    plain = json.loads(CliRunner().invoke(main, args).output)
    strict = json.loads(CliRunner().invoke(main, [*args, "--found-rule", "grounded"]).output)
    assert plain["decision_correct"] == 0.5 and strict["decision_correct"] == 0.25
    assert plain["rev_spl"] == pytest.approx(1 / 24) and strict["rev_spl"] == 0.0


def test_cli_score_reports_bad_predictions(root: Path, tmp_path: Path) -> None:
    preds = [dict(p) for p in PREDICTIONS[:4]]  # 4_11_0 missing
    preds[1]["trajectory"] = steps("h0", "b0")  # not an edge
    preds[2]["decision"] = "YES"
    f = write_preds(tmp_path / "preds.json", preds)
    args = ["score", "--predictions", str(f), "--source", "reverie", "--root", str(root)]
    res = CliRunner().invoke(main, args)
    # load_predictions reports the bad decision first (one problem) and stops there.
    assert res.exit_code == 1
    assert "2_9_0: decision must be FOUND or NOT-FOUND, got 'YES'" in res.output
    preds[2]["decision"] = "FOUND"
    write_preds(f, preds)
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1
    assert "1_2_1: move h0 -> b0 is not an edge of scan house1" in res.output
    assert "4_11_0: missing episode" in res.output


def test_cli_predictions_need_only_the_evaluable_episodes(root: Path, tmp_path: Path) -> None:
    # 3_5_0 has no reference (it is excluded from every mean), so a set without it is complete
    # and scores exactly as the set with it.
    without = [p for p in PREDICTIONS if p["instr_id"] != "3_5_0"]
    assert len(without) == len(PREDICTIONS) - 1
    preds = write_preds(tmp_path / "preds.json", without)
    res = CliRunner().invoke(main, ["score", "--predictions", str(preds), "--source", "reverie",
                                    "--root", str(root), "--json"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    # A world without a VLN-NF dataset: every REVERIE episode, as REVERIE's own evaluation.
    assert got.pop("episode_set") == "every episode (no reference-coverage filter)"
    assert (got.pop("threshold"), got.pop("filter_scope")) == (None, "both")
    assert got.pop("undefined") == {}
    assert got == pytest.approx(EXPECTED)


def test_long_problem_lists_are_cut(tmp_path: Path) -> None:
    from harness.scoring.score import _problem_report

    msg = _problem_report("f.json", [f"e{i}: missing episode" for i in range(25)])
    assert msg.startswith("f.json: 25 problems:")
    assert "e19: missing episode" in msg and "e20:" not in msg and "... and 5 more" in msg


def test_replay_and_score_default_to_the_same_set_on_reveries_episodes(root: Path,
                                                                         tmp_path: Path) -> None:
    """REVERIE's own episodes: replay replays every one (3_5_0, which has no reference,
    too), as score and REVERIE's evaluation score them, so the run scores without a gap."""
    runs = tmp_path / "runs"
    res = CliRunner().invoke(main, ["replay", "--agent", "random", "--source", "reverie",
                                    "--root", str(root), "--runs-dir", str(runs)])
    assert res.exit_code == 0, res.output
    run = Path(res.output.strip().splitlines()[-1])
    from harness.runtime.records import read_records

    assert sorted(r.instr_id for r in read_records(run)) == [
        "1_2_0", "1_2_1", "2_9_0", "3_5_0", "4_11_0"]
    got = CliRunner().invoke(main, ["score", "--run", str(run), "--source", "reverie",
                                    "--root", str(root), "--json"])
    assert got.exit_code == 0, got.output
    assert "warning" not in got.output and json.loads(got.output)["episodes"] == 4
    # the run names its world: no world option needed
    again = CliRunner().invoke(main, ["score", "--run", str(run), "--json"])
    assert again.exit_code == 0, again.output
    assert json.loads(again.output) == json.loads(got.output)


def test_undefined_metrics_say_why_instead_of_nan(root: Path, tmp_path: Path) -> None:
    """No episode reaches its target room (every walk stays at the start): Coverage and
    Len(explore), means over the episodes that reached it, have no value; score says so in
    words, and its JSON holds null (JSON has no NaN) with the reason."""
    preds = [{**p, "trajectory": steps("h0")} for p in PREDICTIONS]
    f = write_preds(tmp_path / "p.json", preds)
    args = ["score", "--predictions", str(f), "--source", "reverie", "--root", str(root)]
    text = CliRunner().invoke(main, args)
    assert text.exit_code == 0, text.output
    assert "nan" not in text.output.lower()
    assert "coverage: n/a (no episode reached the target room)" in text.output
    assert "len_explore: n/a (no episode reached the target room)" in text.output
    got = json.loads(CliRunner().invoke(main, [*args, "--json"]).output)
    assert got["coverage"] is None and got["len_explore"] is None
    assert got["undefined"] == {"coverage": "no episode reached the target room",
                                "len_explore": "no episode reached the target room"}
    assert got["reached"] == 0.0


def test_reveries_own_files_need_no_decision(root: Path, tmp_path: Path) -> None:
    """A REVERIE submission carries no decision; on REVERIE's own episodes it is scored
    (its REVERIE metrics as the official evaluation's), while VLN-NF episodes need one."""
    preds = [{k: v for k, v in p.items() if k != "decision"} for p in PREDICTIONS]
    f = write_preds(tmp_path / "p.json", preds)
    res = CliRunner().invoke(main, ["score", "--predictions", str(f), "--source", "reverie",
                                    "--root", str(root), "--json"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    assert (got["sr"], got["rgs"]) == (pytest.approx(EXPECTED["sr"]),
                                       pytest.approx(EXPECTED["rgs"]))
    with pytest.raises(PredictionError, match="1_2_0: no decision"):
        load_predictions(f, require_decision=True)
