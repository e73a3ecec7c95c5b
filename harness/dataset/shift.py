"""Distribution-shift measures of the appendix table "Filtering, Distribution Shift" (numpy only).

The paper compares full REVERIE with (i) the retained REVERIE subset ("filtering only") and
(ii) the final VLN-NF dataset ("final"), over instruction words and target-object names. This
module owns the seven measures and their exact definitions; ``shift_table`` applies them.

Conventions shared by every measure:

* A distribution is a ``Counter`` of items (words or object names) -> counts; proportions are
  counts divided by their total. Two distributions are compared over the union of their items;
  an item missing from one has count 0 there.
* Ranks are 1 for the most frequent item; tied counts share the average of their ranks (the
  usual Spearman convention), so no arbitrary tie-break enters a correlation.
* "Top-k" sets order items by count, descending, ties by the item's string (ascending), and
  keep the first k: the tie-break is only needed where a set is cut.
* Logarithms are base 2, so the Jensen-Shannon divergence lies in [0, 1].
* A correlation of a constant rank vector (fewer than two distinct counts) is undefined and
  returned as ``nan``; every measure of two empty distributions is ``nan``.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SHIFT_MEASURES",
    "ShiftRow",
    "cosine_similarity",
    "instruction_words",
    "jaccard_top_k",
    "js_divergence",
    "rank_average",
    "shift_row",
    "spearman_rho",
    "spearman_top_k",
    "top_k",
    "total_variation",
]

_WORD_RE = re.compile(r"[a-z]+")


def instruction_words(texts: Iterable[str]) -> Counter[str]:
    """Word counts of instructions: lower-cased runs of ASCII letters (``[a-z]+``).

    No stop words are removed (the paper's top-50 words are then mostly function words, as in
    any corpus), digits and punctuation are not words, and no stemming is applied.
    """
    c: Counter[str] = Counter()
    for t in texts:
        c.update(_WORD_RE.findall(t.lower()))
    return c


def _aligned(p: Mapping[str, float], q: Mapping[str, float],
             items: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    keys = sorted(set(p) | set(q)) if items is None else list(items)
    return (np.array([float(p.get(k, 0)) for k in keys], dtype=float),
            np.array([float(q.get(k, 0)) for k in keys], dtype=float))


def top_k(counts: Mapping[str, float], k: int = 50) -> list[str]:
    """The ``k`` most frequent items: count descending, then item ascending."""
    return [item for item, _ in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:k]]


def jaccard_top_k(p: Mapping[str, float], q: Mapping[str, float], k: int = 50) -> float:
    """Jaccard@k: ``|T_k(p) & T_k(q)| / |T_k(p) | T_k(q)|`` with ``T_k`` = ``top_k(., k)``."""
    a, b = set(top_k(p, k)), set(top_k(q, k))
    if not a and not b:
        return math.nan
    return len(a & b) / len(a | b)


def rank_average(values: np.ndarray) -> np.ndarray:
    """Ranks of ``values`` in descending order (1 = largest); ties get their average rank."""
    v = np.asarray(values, dtype=float)
    order = np.argsort(-v, kind="stable")
    ranks = np.empty(len(v), dtype=float)
    sorted_v = v[order]
    i = 0
    while i < len(v):
        j = i
        while j + 1 < len(v) and sorted_v[j + 1] == sorted_v[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return ranks


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 2:
        return math.nan
    xc, yc = x - x.mean(), y - y.mean()
    den = math.sqrt(float(xc @ xc) * float(yc @ yc))
    if den == 0.0:
        return math.nan
    return float(xc @ yc) / den


def spearman_rho(p: Mapping[str, float], q: Mapping[str, float],
                 items: Sequence[str] | None = None) -> float:
    """Spearman's rho between the counts of ``p`` and ``q`` over ``items``.

    ``items`` defaults to the union of both supports. Each side's counts over ``items`` are
    ranked with ``rank_average`` (missing = 0, so all absent items tie at the bottom) and rho is
    the Pearson correlation of the two rank vectors (exact with ties, unlike the
    ``1 - 6 sum d^2 / (n (n^2 - 1))`` shortcut).
    """
    x, y = _aligned(p, q, items)
    return _pearson(rank_average(x), rank_average(y))


def spearman_top_k(p: Mapping[str, float], q: Mapping[str, float], k: int = 50) -> float:
    """Spearman rho@k: ``spearman_rho`` over ``T_k(p) | T_k(q)`` (the union of both top-k
    sets, so a word that enters or leaves the top k counts against the agreement)."""
    items = sorted(set(top_k(p, k)) | set(top_k(q, k)))
    return spearman_rho(p, q, items)


def _proportions(p: Mapping[str, float], q: Mapping[str, float]
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    x, y = _aligned(p, q)
    if x.sum() <= 0 or y.sum() <= 0:
        return None
    return x / x.sum(), y / y.sum()


def js_divergence(p: Mapping[str, float], q: Mapping[str, float]) -> float:
    """Jensen-Shannon divergence, base 2: ``(KL(P||M) + KL(Q||M)) / 2`` with ``M = (P+Q)/2``.

    P and Q are the proportions over the union of items; ``0 log 0 = 0``. In [0, 1]: 0 for
    identical distributions, 1 for disjoint supports. (The divergence, not its square root,
    the JS distance.)
    """
    pq = _proportions(p, q)
    if pq is None:
        return math.nan
    x, y = pq
    m = (x + y) / 2.0

    def kl(a: np.ndarray) -> float:
        mask = a > 0
        return float(np.sum(a[mask] * np.log2(a[mask] / m[mask])))

    return max(0.0, (kl(x) + kl(y)) / 2.0)


def total_variation(p: Mapping[str, float], q: Mapping[str, float]) -> float:
    """Total variation distance: ``sum_i |P_i - Q_i| / 2`` over the union of items, in [0, 1]."""
    pq = _proportions(p, q)
    if pq is None:
        return math.nan
    x, y = pq
    return float(np.abs(x - y).sum() / 2.0)


def cosine_similarity(p: Mapping[str, float], q: Mapping[str, float]) -> float:
    """Cosine similarity of the two count vectors over the union of items, in [0, 1]."""
    x, y = _aligned(p, q)
    den = math.sqrt(float(x @ x) * float(y @ y))
    if den == 0.0:
        return math.nan
    return float(x @ y) / den


#: The rows of the appendix table: key, label as the paper prints it, higher-is-better.
SHIFT_MEASURES: tuple[tuple[str, str, bool], ...] = (
    ("words_jaccard50", "Words: Jaccard@50", True),
    ("words_spearman50", "Words: Spearman rho@50", True),
    ("words_js", "Words: JS", False),
    ("objects_spearman", "Objects: Spearman rho", True),
    ("objects_cosine", "Objects: Cosine sim.", True),
    ("objects_js", "Objects: JS", False),
    ("objects_tv", "Objects: TV", False),
)


@dataclass(frozen=True)
class ShiftRow:
    """The seven measures between a reference corpus and one compared corpus.

    words_*: over ``instruction_words`` of the instructions; ``*50`` use the top-50 words.
    objects_*: over target-object names (one count per instruction); Spearman over the union of
        all names (not a top-k), cosine over count vectors, JS (base 2) and TV over proportions.
    """

    words_jaccard50: float
    words_spearman50: float
    words_js: float
    objects_spearman: float
    objects_cosine: float
    objects_js: float
    objects_tv: float

    def to_dict(self) -> dict[str, float | None]:
        """Measures by key; ``nan`` becomes ``None`` (JSON has no NaN)."""
        return {k: (None if math.isnan(v) else v)
                for k, v in ((key, getattr(self, key)) for key, _, _ in SHIFT_MEASURES)}


def shift_row(ref_words: Mapping[str, float], words: Mapping[str, float],
              ref_objects: Mapping[str, float], objects: Mapping[str, float],
              k: int = 50) -> ShiftRow:
    """All seven measures of a compared corpus against the reference (full REVERIE)."""
    return ShiftRow(
        words_jaccard50=jaccard_top_k(ref_words, words, k),
        words_spearman50=spearman_top_k(ref_words, words, k),
        words_js=js_divergence(ref_words, words),
        objects_spearman=spearman_rho(ref_objects, objects),
        objects_cosine=cosine_similarity(ref_objects, objects),
        objects_js=js_divergence(ref_objects, objects),
        objects_tv=total_variation(ref_objects, objects),
    )
