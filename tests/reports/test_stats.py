"""Bootstrap intervals and the paired permutation test (harness.reports.stats)."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from harness.reports.stats import (
    MAIN_METRICS,
    bootstrap_ci,
    metric_intervals,
    paired_metric_tests,
    paired_test,
)
from harness.reports.tables import LoadedRun, load_runs
from harness.scoring.metrics import EpisodeScore, aggregate


def _score(i: int, **kw: float) -> EpisodeScore:
    base = dict(reached=1.0, decision_correct=1.0, rd_success=1.0, reach_spl=1.0, coverage=1.0,
                rev_spl=1.0, len_reach=1.0, len_explore=1.0, ref_reach=1.0, ref_explore=1.0,
                ref_coverage=1.0, sr=0.0, osr=0.0, spl=0.0, rgs=0.0, rgspl=0.0, rgs_strict=0.0,
                rgspl_strict=0.0, trajectory_length=2.0)
    base.update(kw)
    return EpisodeScore(instr_id=f"ep{i:03d}", label="FOUND", **base)  # type: ignore[arg-type]


def test_interval_of_a_constant_is_a_point() -> None:
    ci = bootstrap_ci([0.25] * 40, seed=3)
    assert ci.estimate == ci.low == ci.high == 0.25
    assert ci.episodes == 40 and ci.resamples == 1000


def test_interval_brackets_the_mean_and_is_deterministic() -> None:
    values = [0.0, 1.0] * 20 + [1.0] * 10  # mean 0.6
    a, b = bootstrap_ci(values, seed=7), bootstrap_ci(values, seed=7)
    assert a == b
    assert a.estimate == pytest.approx(0.6)
    assert a.low < 0.6 < a.high
    # The binomial standard error is sqrt(0.6*0.4/50) = 0.069: a 95% interval about +-0.136.
    assert 0.2 < a.high - a.low < 0.35
    assert bootstrap_ci(values, seed=8) != a


def test_interval_covers_a_known_mean_about_95_percent() -> None:
    # 300 samples of 60 draws from an exponential of mean 2 (skewed, as lengths are).
    rng = np.random.default_rng(11)
    hits = 0
    trials = 300
    for t in range(trials):
        ci = bootstrap_ci(rng.exponential(2.0, size=60), n_resamples=400, seed=t)
        hits += ci.low <= 2.0 <= ci.high
    # Percentile intervals under-cover a little at n = 60 on a skewed law (about 93%);
    # 300 trials give a standard error of 1.4 points.
    assert 0.89 <= hits / trials <= 0.98


def test_subset_metric_resamples_episodes_and_recomputes_the_subset_mean() -> None:
    # Coverage is a mean over room-reaching episodes only (harness.scoring.metrics.aggregate).
    scores = ([_score(i, reached=1.0, coverage=0.5) for i in range(10)]
              + [_score(10 + i, reached=0.0, coverage=0.0) for i in range(30)])
    cis = metric_intervals(scores, seed=0)
    cov = cis["coverage"]
    assert cov.estimate == aggregate(scores)["coverage"] == 0.5
    assert cov.episodes == 10
    # Every resample with a reaching episode has coverage 0.5 exactly (the non-reaching
    # zeros never enter the mean); a mean over all episodes would spread around 0.125.
    assert cov.low == cov.high == 0.5
    reach = cis["reached"]
    assert reach.estimate == pytest.approx(0.25) and reach.low < 0.25 < reach.high


def test_metric_intervals_match_the_main_table_estimates() -> None:
    rng = np.random.default_rng(0)
    scores = [_score(i, reached=float(r), coverage=float(c) * r, rev_spl=float(v) * r,
                     len_explore=float(le) * r)
              for i, (r, c, v, le) in enumerate(zip(rng.random(30) < 0.6, rng.random(30),
                                                    rng.random(30), rng.random(30) * 9,
                                                    strict=True))]
    agg = aggregate(scores)
    cis = metric_intervals(scores)
    assert set(cis) == {m for m, _ in MAIN_METRICS}
    for name, ci in cis.items():
        assert ci.estimate == pytest.approx(agg[name], abs=1e-12)
        assert ci.low <= ci.estimate <= ci.high


def _exact_p(d: list[float]) -> float:
    """Two-sided sign-flip p-value by enumerating the 2^n patterns, written independently."""
    obs = abs(sum(d))
    hits = sum(abs(sum(s * x for s, x in zip(signs, d, strict=True))) >= obs - 1e-12
               for signs in itertools.product((1, -1), repeat=len(d)))
    return hits / 2 ** len(d)


def test_permutation_p_value_matches_exact_enumeration_by_hand() -> None:
    # A - B = [1, 2, 3, -1]: |sum| = 5. Of the 16 sign patterns, |7 - 2 S| >= 5 where S is the
    # flipped magnitude: S in {0, 1, 1} or S in {6, 6, 7}: 6 patterns, p = 6/16.
    a, b = [1.0, 2.0, 3.0, 0.0], [0.0, 0.0, 0.0, 1.0]
    t = paired_test(a, b)
    assert t.exact and t.shared == 4
    assert t.difference == pytest.approx(5 / 4)
    assert t.p_value == pytest.approx(6 / 16) == _exact_p([1, 2, 3, -1])


def test_permutation_p_value_on_random_differences_matches_enumeration() -> None:
    rng = np.random.default_rng(5)
    a, b = rng.random(10), rng.random(10)
    exact = paired_test(a, b)
    assert exact.exact
    assert exact.p_value == pytest.approx(_exact_p(list(a - b)))
    # The Monte Carlo estimate (fewer draws than patterns) is near it.
    mc = paired_test(a, b, n_permutations=600, seed=1)
    assert not mc.exact
    assert mc.p_value == pytest.approx(exact.p_value, abs=0.06)


def test_paired_test_of_identical_runs_and_of_a_clear_difference() -> None:
    same = paired_test([0.3, 0.7, 0.1], [0.3, 0.7, 0.1])
    assert same.difference == 0.0 and same.low == same.high == 0.0 and same.p_value == 1.0
    rng = np.random.default_rng(2)
    b = rng.random(80)
    clear = paired_test(b + 0.2, b)
    assert clear.difference == pytest.approx(0.2)
    assert clear.low == pytest.approx(0.2) and clear.high == pytest.approx(0.2)
    assert clear.p_value == pytest.approx(1 / 10001)


def test_paired_test_without_shared_episodes_is_undefined() -> None:
    t = paired_test([], [])
    assert t.shared == 0 and all(np.isnan(x) for x in (t.difference, t.low, t.high, t.p_value))
    # A subset metric whose subset is empty in one run: undefined difference, no p-value.
    t = paired_test([0.5, 0.5], [0.0, 0.0], [True, True], [False, False])
    assert np.isnan(t.difference) and np.isnan(t.p_value)


def _subset_mean(values: list[float], pool: list[bool]) -> float:
    kept = [v for v, p in zip(values, pool, strict=True) if p]
    return sum(kept) / len(kept) if kept else float("nan")


def test_subset_metric_permutation_p_value_matches_brute_force_swaps() -> None:
    # Coverage-like metric: each run's mean over its own reaching episodes. Every one of the
    # 2^9 swap patterns is applied by hand (swap both the value and the pool membership).
    rng = np.random.default_rng(3)
    n = 9
    av, bv = list(rng.random(n)), list(rng.random(n) * 0.5)
    ap, bp = list(rng.random(n) < 0.6), list(rng.random(n) < 0.7)
    obs = _subset_mean(av, ap) - _subset_mean(bv, bp)
    diffs = []
    for sw in itertools.product((False, True), repeat=n):
        xa = [b if s else a for a, b, s in zip(av, bv, sw, strict=True)]
        xb = [a if s else b for a, b, s in zip(av, bv, sw, strict=True)]
        pa = [q if s else p for p, q, s in zip(ap, bp, sw, strict=True)]
        pb = [p if s else q for p, q, s in zip(ap, bp, sw, strict=True)]
        d = _subset_mean(xa, pa) - _subset_mean(xb, pb)
        if d == d:  # a pattern that empties a pool has no mean: left out
            diffs.append(d)
    want = sum(abs(d) >= abs(obs) - 1e-12 for d in diffs) / len(diffs)
    t = paired_test(av, bv, ap, bp)
    assert t.exact and t.difference == pytest.approx(obs, abs=1e-12)
    assert t.p_value == pytest.approx(want, abs=1e-12)


def test_bootstrap_bounds_match_per_resample_means_computed_by_hand() -> None:
    from harness.reports.stats import resample_indices

    rng = np.random.default_rng(4)
    values, pool = list(rng.random(25) * 7), list(rng.random(25) < 0.5)
    idx = resample_indices(25, 300, 9)
    means = [_subset_mean([values[i] for i in row], [pool[i] for i in row]) for row in idx]
    kept = [m for m in means if m == m]
    lo, hi = np.quantile(kept, [0.025, 0.975])
    ci = bootstrap_ci(values, pool, n_resamples=300, seed=9)
    assert ci.resamples == len(kept)
    assert ci.low == pytest.approx(lo, abs=1e-12) and ci.high == pytest.approx(hi, abs=1e-12)
    assert ci.estimate == pytest.approx(_subset_mean(values, pool), abs=1e-12)
    # The same draws handed in explicitly give the same interval.
    assert bootstrap_ci(values, pool, indices=idx) == ci


def test_paired_metric_tests_align_shared_episodes_by_id() -> None:
    a = [_score(i, rev_spl=0.5) for i in range(6)]
    # B holds four of A's episodes (in another order) and one of its own.
    b = [replace(_score(i, rev_spl=0.25), instr_id=f"ep{i:03d}") for i in (3, 1, 0, 2)]
    b.append(_score(99, rev_spl=0.0))
    t = paired_metric_tests(a, b, ["rev_spl"])["rev_spl"]
    assert t.shared == 4
    assert t.difference == pytest.approx(0.25)
    # Four equal differences: only the two all-same-sign patterns reach |0.25|: p = 2/16.
    assert t.exact and t.p_value == pytest.approx(2 / 16)


# ---- the tables over runs ----------------------------------------------------------------------

HAND = {  # HOUSE episodes (tests/worldkit.py): walks from h0 and their decisions
    "1_2_0": ("h0", "h1", "b0", "b1"), "1_2_0_nf": ("h0", "k0"), "2_9_0": ("h0", "k0"),
    "2_9_0_nf": ("h0", "k0"), "4_11_0": ("h0", "h1", "L0", "L1"), "4_11_0_nf": ("h0", "h1")}


def _hand_runs(tmp_path: Path) -> list[LoadedRun]:
    import worldkit as wk
    from reportkit import Ep, write_hand_run

    root = wk.write_house(tmp_path / "world")
    runs = tmp_path / "runs"
    right = {k: Ep(v, "NOT_FOUND" if k.endswith("_nf") else "FOUND") for k, v in HAND.items()}
    wrong = {k: Ep(v, "FOUND") for k, v in HAND.items()}
    m1 = {"llm": {"backend": "mock", "model": "m1"}}
    m2 = {"llm": {"backend": "mock", "model": "m2"}}
    write_hand_run(runs, root, "roam", right, models=m1, run_id="roam-a")
    write_hand_run(runs, root, "roam", right, agent_config={"tau": 0.6}, models=m1,
                   run_id="roam-tau")
    write_hand_run(runs, root, "roam", right, agent_config={"stages": "single"}, models=m1,
                   run_id="roam-single")
    write_hand_run(runs, root, "random", wrong, run_id="random-b")
    write_hand_run(runs, root, "oracle", right, run_id="oracle-c")
    write_hand_run(runs, root, "navgpt", wrong, models=m1, run_id="navgpt-m1")
    write_hand_run(runs, root, "navgpt", wrong, models=m2, run_id="navgpt-m2")
    return load_runs(runs)


def test_ci_table_shows_every_main_metric_with_its_interval(tmp_path: Path) -> None:
    from harness.reports.stats import ci_table

    df = ci_table(_hand_runs(tmp_path))
    assert df.columns == ["Method", "Episodes", *[c for _, c in MAIN_METRICS]]
    roam = next(r for r in df.iter_rows(named=True) if r["Method"] == "ROAM (m1)")
    assert roam["Episodes"] == 6
    # ROAM reached 4 of 6 rooms; Reach SR 66.7% with a bootstrap interval inside [0, 100].
    est, rest = roam["Reach SR"].split(" [")
    lo, hi = (float(x) for x in rest.rstrip("]").split(", "))
    assert est == "66.7" and 0.0 <= lo < 66.7 < hi <= 100.0


def test_paired_table_pairs_full_roam_with_each_baseline_under_its_model(tmp_path: Path
                                                                        ) -> None:
    from harness.reports.stats import paired_table

    df = paired_table(_hand_runs(tmp_path))
    # The tau=0.6 run belongs to the sweep, the single-stage one to the ablation, the oracle
    # is no baseline, NavGPT under m2 ran another model: ROAM-m1 against NavGPT-m1 and random.
    assert [(r["ROAM"], r["Baseline"]) for r in df.iter_rows(named=True)] == [
        ("ROAM (m1)", "NavGPT (m1)"), ("ROAM (m1)", "Random walk")]
    row = df.row(1, named=True)
    assert row["Shared episodes"] == 6
    # R&D SR: ROAM right on the 4 reached episodes, the baseline's all-FOUND right on the 3
    # reached FOUND ones: differences 0,0,0,+1 (2_9_0_nf) and 0,0 -> +1/6 = +16.7 points;
    # exact sign-flip p-value over 2^6 patterns: |sum| >= 1 always: p = 1.
    assert row["Reach&Decision SR"] == "+16.7 [+0.0, +50.0] p=1"
    assert row["Reach SR"] == "+0.0 [+0.0, +0.0] p=1"


def test_ci_of_reverie_metrics_is_over_found_episodes(tmp_path: Path) -> None:
    from harness.reports.stats import REVERIE_METRICS, ci_table

    df = ci_table(_hand_runs(tmp_path), REVERIE_METRICS)
    roam = next(r for r in df.iter_rows(named=True) if r["Method"] == "ROAM (m1)")
    # The 3 FOUND episodes end at b1 (sees 2), k0 (sees 9), L1 (sees 11): SR 100% on each,
    # whatever the resample; their walks are 9, 4 and 9 m: mean Length 7.3 m.
    assert roam["Episodes"] == 3
    assert roam["SR"] == "100.0 [100.0, 100.0]"
    assert roam["Length"].startswith("7.3 [")
