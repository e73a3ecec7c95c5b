"""Tests of harness.dataset.shift on small distributions worked out by hand."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from harness.dataset.shift import (
    cosine_similarity,
    instruction_words,
    jaccard_top_k,
    js_divergence,
    rank_average,
    shift_row,
    spearman_rho,
    spearman_top_k,
    top_k,
    total_variation,
)

# Over items a, b, c, d: P = (2, 1, 1, 0) / 4, Q = (1, 1, 0, 2) / 4.
P = {"a": 2, "b": 1, "c": 1}
Q = {"a": 1, "b": 1, "d": 2}


def test_total_variation_by_hand() -> None:
    # |.5-.25| + |.25-.25| + |.25-0| + |0-.5| = 1.0, halved.
    assert total_variation(P, Q) == pytest.approx(0.5)


def test_cosine_by_hand() -> None:
    # (2*1 + 1*1) / (sqrt(6) * sqrt(6))
    assert cosine_similarity(P, Q) == pytest.approx(0.5)


def test_js_by_hand_base_2() -> None:
    # M = (.375, .25, .125, .25)
    kl_p = 0.5 * math.log2(0.5 / 0.375) + 0.25 * math.log2(0.25 / 0.25) + 0.25 * math.log2(
        0.25 / 0.125)
    kl_q = 0.25 * math.log2(0.25 / 0.375) + 0.25 * math.log2(0.25 / 0.25) + 0.5 * math.log2(
        0.5 / 0.25)
    assert js_divergence(P, Q) == pytest.approx((kl_p + kl_q) / 2)
    assert js_divergence(P, Q) == pytest.approx(0.4056390, abs=1e-6)


def test_spearman_with_ties_by_hand() -> None:
    # Ranks (1 = most frequent, ties averaged): P -> a 1, b 2.5, c 2.5, d 4;
    # Q -> a 2.5, b 2.5, c 4, d 1. Deviations from 2.5: (-1.5, 0, 0, 1.5), (0, 0, 1.5, -1.5);
    # rho = -2.25 / sqrt(4.5 * 4.5) = -0.5.
    assert spearman_rho(P, Q) == pytest.approx(-0.5)
    assert list(rank_average(np.array([3.0, 1.0, 1.0]))) == [1.0, 2.5, 2.5]


def test_top_k_and_jaccard_tie_break_by_string() -> None:
    assert top_k(P, 2) == ["a", "b"]  # b and c tie at 1: b first
    assert top_k(Q, 2) == ["d", "a"]
    # {a, b} vs {d, a}: 1 shared of 3.
    assert jaccard_top_k(P, Q, 2) == pytest.approx(1 / 3)
    # Spearman@2 runs over the union {a, b, d}: P (2, 1, 0) -> ranks (1, 2, 3); Q (1, 1, 2) ->
    # (2.5, 2.5, 1). Deviations (-1, 0, 1) and (0.5, 0.5, -1): rho = -1.5 / sqrt(2 * 1.5).
    assert spearman_top_k(P, Q, 2) == pytest.approx(-1.5 / math.sqrt(3.0))


def test_identical_and_disjoint_extremes() -> None:
    assert js_divergence(P, P) == pytest.approx(0.0)
    assert total_variation(P, P) == pytest.approx(0.0)
    assert cosine_similarity(P, P) == pytest.approx(1.0)
    assert spearman_rho(P, P) == pytest.approx(1.0)
    assert jaccard_top_k(P, P) == 1.0
    assert js_divergence({"x": 1}, {"y": 3}) == pytest.approx(1.0)
    assert total_variation({"x": 1}, {"y": 3}) == pytest.approx(1.0)
    assert cosine_similarity({"x": 1}, {"y": 3}) == 0.0


def test_undefined_cases_are_nan() -> None:
    assert math.isnan(spearman_rho({"x": 1}, {"x": 2}))  # one item: no correlation
    assert math.isnan(js_divergence({}, {}))
    assert math.isnan(jaccard_top_k({}, {}))
    row = shift_row({}, {}, {}, {})
    assert all(v is None for v in row.to_dict().values())


def test_instruction_words() -> None:
    assert instruction_words(["Go to the bedroom's lamp.", "go 2 the"]) == Counter(
        {"go": 2, "the": 2, "to": 1, "bedroom": 1, "s": 1, "lamp": 1})
