"""Uncertainty of the tables' metrics: bootstrap confidence intervals and paired tests between
runs (the ``ci``, ``ci-reverie`` and ``paired`` tables of ``harness tables``).

Both resample *episodes*, the unit the benchmark samples (Efron & Tibshirani's nonparametric
bootstrap; the paired permutation test of Fisher / Pitman):

* **Confidence interval** of a metric: draw ``n_resamples`` sets of N episodes with replacement
  (numpy ``Generator``, seeded), recompute the metric on each exactly as
  ``harness.scoring.metrics.aggregate`` does, take the 2.5% and 97.5% percentiles. A metric averaged
  over a subset (Coverage and Len (explore): the room-reaching episodes) resamples all episodes
  and recomputes the subset mean of each resample, so the interval also carries the randomness
  of how many episodes reached the room; a resample whose subset is empty is dropped (its mean
  is undefined) and the count of kept resamples is reported.
* **Paired test** of run A against run B over their shared episodes (same instr_id): the
  difference is metric(A) - metric(B). Its interval is a paired bootstrap (the same resampled
  episodes for both runs). Its two-sided p-value is a permutation test: under "A and B are
  exchangeable" each episode's two results may be swapped; the p-value is the share of swaps
  whose |difference| is at least the observed one. For a mean over all episodes a swap is a
  sign flip of that episode's difference. With 2^N <= ``n_permutations`` every swap pattern
  is enumerated (the exact p-value); otherwise ``n_permutations`` random patterns, with the
  (1 + hits) / (1 + draws) estimate that is never 0.

Everything is deterministic per seed: the same runs and seed give the same numbers.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl

from harness.reports.tables import (
    LoadedRun,
    Table,
    _changed_config,
    label_notes,
    register_table,
    run_labels,
    world_label,
)
from harness.scoring.metrics import REACHED_ONLY, REVERIE_FIELDS, EpisodeScore
from harness.world.types import Decision

#: The main table's metrics: EpisodeScore field -> column name (harness.reports.tables.main_table).
MAIN_METRICS: tuple[tuple[str, str], ...] = (
    ("coverage", "Coverage"), ("len_reach", "Len (reach)"), ("len_explore", "Len (explore)"),
    ("reached", "Reach SR"), ("rd_success", "Reach&Decision SR"), ("reach_spl", "Reach SPL"),
    ("rev_spl", "REV-SPL"))
#: The main table's length columns (metres); the others are rates shown as percentages.
LENGTH_METRICS = frozenset({"len_reach", "len_explore", "trajectory_length"})
#: REVERIE's metrics (harness.reports.tables.reverie_table), means over the FOUND episodes.
REVERIE_METRICS: tuple[tuple[str, str], ...] = (
    ("sr", "SR"), ("osr", "OSR"), ("spl", "SPL"), ("rgs", "RGS"), ("rgspl", "RGSPL"),
    ("trajectory_length", "Length"))

DEFAULT_RESAMPLES = 1000
DEFAULT_PERMUTATIONS = 10000
DEFAULT_SEED = 0
LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """A metric's point estimate and its bootstrap confidence interval.

    estimate: the metric on the episodes themselves. low, high: the interval's bounds (NaN
    when no resample had a defined value). episodes: the episodes in the metric's pool (all,
    or the room-reaching ones for a subset metric). resamples: resamples with a defined value.
    """

    estimate: float
    low: float
    high: float
    episodes: int
    resamples: int


@dataclass(frozen=True)
class PairedTest:
    """Run A minus run B on one metric over their shared episodes.

    difference: metric(A) - metric(B). low, high: its paired-bootstrap interval. p_value:
    two-sided permutation p-value. exact: whether every swap pattern was enumerated.
    shared: the number of shared episodes.
    """

    difference: float
    low: float
    high: float
    p_value: float
    exact: bool
    shared: int


def metric_arrays(scores: Sequence[EpisodeScore], name: str) -> tuple[np.ndarray, np.ndarray]:
    """(values, pool) of one metric: per-episode values and whether each episode is in the
    metric's pool, the same pools as ``harness.scoring.metrics.aggregate`` uses."""
    values = np.array([float(getattr(s, name)) for s in scores], dtype=np.float64)
    if name in REACHED_ONLY:
        pool = np.array([bool(s.reached) for s in scores])
    elif name in REVERIE_FIELDS:
        pool = np.array([s.label == str(Decision.FOUND) for s in scores])
    else:
        pool = np.ones(len(scores), dtype=bool)
    return values, pool


def _mean(values: np.ndarray, pool: np.ndarray) -> float:
    """The mean of ``values`` over ``pool``; NaN when the pool is empty."""
    den = int(pool.sum())
    return float(np.where(pool, values, 0.0).sum() / den) if den else float("nan")


def _bounds(stats: np.ndarray, level: float) -> tuple[float, float, int]:
    kept = stats[~np.isnan(stats)]
    if kept.size == 0:
        return float("nan"), float("nan"), 0
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(kept, [a, 1.0 - a])
    return float(lo), float(hi), int(kept.size)


def resample_indices(n: int, n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED
                     ) -> np.ndarray:
    """``n_resamples`` x ``n`` episode indices drawn with replacement (seeded; read-only)."""
    return _resample_indices(n, n_resamples, seed)


# Draws are a function of (size, count, seed) alone, and every test and interval of a report
# over one episode set asks for the same ones (98 paired tests on the paper fixture): they are
# drawn once per process and handed out read-only.
@functools.lru_cache(maxsize=16)
def _resample_indices(n: int, n_resamples: int, seed: int) -> np.ndarray:
    rng = np.random.Generator(np.random.PCG64(seed))
    out = rng.integers(0, n, size=(n_resamples, n)) if n else np.zeros((n_resamples, 0), int)
    out.flags.writeable = False
    return out


def _counts_of(indices: np.ndarray) -> np.ndarray:
    """(B, N) float multiplicities: how often each episode is drawn in each resample."""
    b, n = indices.shape
    flat = (np.arange(b)[:, None] * n + indices).ravel()
    return np.bincount(flat, minlength=b * n).reshape(b, n).astype(np.float64)


@functools.lru_cache(maxsize=16)
def _resample_counts(n: int, n_resamples: int, seed: int) -> np.ndarray:
    out = _counts_of(_resample_indices(n, n_resamples, seed))
    out.flags.writeable = False
    return out


def _resampled_means(values: np.ndarray, pools: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(B, K) means over each column's pool of ``values`` (N, K) in each resample whose
    multiplicities are ``counts`` (B, N): a resample's mean is sum(count * value) /
    sum(count) over the pool, two matrix products for every metric at once. NaN where a
    resample draws no pool episode, or draws a non-finite value of the pool."""
    finite = np.isfinite(values)
    num = counts @ np.where(pools & finite, values, 0.0)
    den = counts @ pools.astype(np.float64)
    out = np.full(num.shape, np.nan)
    np.divide(num, den, out=out, where=den > 0)
    bad = pools & ~finite
    if bad.any():
        out[(counts @ bad.astype(np.float64)) > 0] = np.nan
    return out


def _columns(arrays: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(values, pools), each (N, K), of K metrics' (values, pool) pairs."""
    return (np.stack([v for v, _ in arrays], axis=1).astype(np.float64),
            np.stack([p for _, p in arrays], axis=1).astype(bool))


def bootstrap_ci(values: Sequence[float] | np.ndarray, pool: Sequence[bool] | np.ndarray | None
                 = None, *, n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                 level: float = LEVEL, indices: np.ndarray | None = None) -> Interval:
    """Percentile bootstrap interval of the mean of ``values`` over ``pool`` (default: all).

    ``indices``: a (B, N) resample to use instead of drawing one (so that every metric of a
    run is computed on the same resampled episode sets).
    """
    v = np.asarray(values, dtype=np.float64)
    p = np.ones(v.shape, dtype=bool) if pool is None else np.asarray(pool, dtype=bool)
    counts = (_resample_counts(len(v), n_resamples, seed) if indices is None
              else _counts_of(np.asarray(indices)))
    return _intervals(v[:, None], p[:, None], counts, level)[0]


def _intervals(values: np.ndarray, pools: np.ndarray, counts: np.ndarray, level: float
               ) -> list[Interval]:
    """The interval of each of the K metrics of ``values``/``pools`` (N, K) on the resamples
    of ``counts`` (B, N)."""
    nan = float("nan")
    if values.shape[0] == 0:
        return [Interval(nan, nan, nan, 0, 0) for _ in range(values.shape[1])]
    stats = _resampled_means(values, pools, counts)
    out = []
    for k in range(values.shape[1]):
        lo, hi, kept = _bounds(stats[:, k], level)
        out.append(Interval(_mean(values[:, k], pools[:, k]), lo, hi, int(pools[:, k].sum()),
                            kept))
    return out


def metric_intervals(scores: Sequence[EpisodeScore], metrics: Sequence[str] | None = None, *,
                     n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                     level: float = LEVEL) -> dict[str, Interval]:
    """The interval of every main metric (or of ``metrics``) of one run's episode scores, all
    on the same resampled episode sets."""
    names = [m for m, _ in MAIN_METRICS] if metrics is None else list(metrics)
    values, pools = _columns([metric_arrays(scores, name) for name in names])
    counts = _resample_counts(len(scores), n_resamples, seed)
    return dict(zip(names, _intervals(values, pools, counts, level), strict=True))


#: Rows of swap patterns evaluated at once (bounds memory at paper scale: 1,400 episodes).
_CHUNK = 1000


@functools.lru_cache(maxsize=8)
def _swap_patterns(n: int, n_permutations: int, seed: int) -> tuple[list[np.ndarray], bool]:
    """(pattern chunks, exact): every one of the 2^n swap patterns when that is at most
    ``n_permutations``, else ``n_permutations`` random ones (seeded), in chunks of rows.
    Drawn once per process for each (n, count, seed), like ``resample_indices``; read-only."""
    if n < 63 and 2 ** n <= n_permutations:
        every = np.array(list(itertools.product((False, True), repeat=n)), dtype=bool)
        chunks, exact = [every.reshape(2 ** n, n)], True
    else:
        rng = np.random.Generator(np.random.PCG64(seed))
        sizes = [min(_CHUNK, n_permutations - k) for k in range(0, n_permutations, _CHUNK)]
        chunks, exact = [rng.random((m, n)) < 0.5 for m in sizes], False
    for c in chunks:
        c.flags.writeable = False
    return chunks, exact


def _swapped_differences(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
                         chunks: Sequence[np.ndarray]) -> np.ndarray:
    """(P, K): mean(A) - mean(B) of each of K metrics (values, pools (N, K)) under each swap
    pattern (rows of ``chunks``, (m, N) bool: True swaps that episode's two results).

    A swapped A's pool sum is sum(A) + sw . (B - A), over the pools, and its pool size
    |A| + sw . (pool B - pool A); B's are the mirror images: two matrix products per chunk
    for every metric at once."""
    (av, ap), (bv, bp) = a, b
    avp, bvp = np.where(ap, av, 0.0), np.where(bp, bv, 0.0)
    k = av.shape[1]
    step = np.concatenate([bvp - avp, bp.astype(np.float64) - ap], axis=1)
    sa, sb = avp.sum(axis=0), bvp.sum(axis=0)
    na, nb = ap.sum(axis=0).astype(np.float64), bp.sum(axis=0).astype(np.float64)
    out = []
    for sw in chunks:
        xy = sw.astype(np.float64) @ step
        x, y = xy[:, :k], xy[:, k:]
        mean_a = np.full(x.shape, np.nan)
        mean_b = np.full(x.shape, np.nan)
        np.divide(sa + x, na + y, out=mean_a, where=(na + y) > 0)
        np.divide(sb - x, nb - y, out=mean_b, where=(nb - y) > 0)
        out.append(mean_a - mean_b)
    return np.concatenate(out, axis=0)


def _paired_tests(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], *,
                  n_resamples: int, n_permutations: int, seed: int, level: float
                  ) -> list[PairedTest]:
    """``paired_test`` of K metrics at once: ``a`` and ``b`` are (values, pools), (N, K)."""
    (av, ap), (bv, bp) = a, b
    if av.shape != bv.shape:
        raise ValueError(f"paired_test: {av.shape[0]} values of A against {bv.shape[0]} of B")
    n, k = av.shape
    nan = float("nan")
    if n == 0:  # no shared episode: nothing to compare
        return [PairedTest(nan, nan, nan, nan, True, 0) for _ in range(k)]
    counts = _resample_counts(n, n_resamples, seed)
    boot = _resampled_means(av, ap, counts) - _resampled_means(bv, bp, counts)
    chunks, exact = _swap_patterns(n, n_permutations, seed + 1)
    perms = _swapped_differences(a, b, chunks)
    out = []
    for j in range(k):
        observed = _mean(av[:, j], ap[:, j]) - _mean(bv[:, j], bp[:, j])
        lo, hi, _ = _bounds(boot[:, j], level)
        perm = perms[:, j]
        perm = perm[~np.isnan(perm)]
        if not np.isfinite(observed) or perm.size == 0:
            p = nan
        else:
            # A tolerance, so a pattern equal to the observed one in exact arithmetic counts
            # although float sums in another order differ in the last bits.
            hits = int(np.count_nonzero(np.abs(perm) >= abs(observed) - 1e-12))
            p = hits / perm.size if exact else (1 + hits) / (1 + perm.size)
        out.append(PairedTest(observed, lo, hi, p, exact, n))
    return out


def paired_test(a_values: Sequence[float] | np.ndarray, b_values: Sequence[float] | np.ndarray,
                a_pool: Sequence[bool] | np.ndarray | None = None,
                b_pool: Sequence[bool] | np.ndarray | None = None, *,
                n_resamples: int = DEFAULT_RESAMPLES, n_permutations: int = DEFAULT_PERMUTATIONS,
                seed: int = DEFAULT_SEED, level: float = LEVEL) -> PairedTest:
    """Paired bootstrap interval and permutation p-value of mean(A) - mean(B); element i of
    each array is the same episode. Pools as in ``bootstrap_ci`` (default: all episodes)."""
    av, bv = np.asarray(a_values, dtype=np.float64), np.asarray(b_values, dtype=np.float64)
    ap = np.ones(av.shape, bool) if a_pool is None else np.asarray(a_pool, dtype=bool)
    bp = np.ones(bv.shape, bool) if b_pool is None else np.asarray(b_pool, dtype=bool)
    return _paired_tests((av[:, None], ap[:, None]), (bv[:, None], bp[:, None]),
                         n_resamples=n_resamples, n_permutations=n_permutations, seed=seed,
                         level=level)[0]


def paired_scores(a: Sequence[EpisodeScore], b: Sequence[EpisodeScore]
                  ) -> tuple[list[EpisodeScore], list[EpisodeScore]]:
    """The episodes two runs share, in instr_id order, as two aligned lists."""
    by_b = {s.instr_id: s for s in b}
    shared = sorted({s.instr_id for s in a} & set(by_b))
    by_a = {s.instr_id: s for s in a}
    return [by_a[i] for i in shared], [by_b[i] for i in shared]


def paired_metric_tests(a: Sequence[EpisodeScore], b: Sequence[EpisodeScore],
                        metrics: Sequence[str] | None = None, *,
                        n_resamples: int = DEFAULT_RESAMPLES,
                        n_permutations: int = DEFAULT_PERMUTATIONS, seed: int = DEFAULT_SEED
                        ) -> dict[str, PairedTest]:
    """``paired_test`` of every main metric (or of ``metrics``) over the shared episodes."""
    sa, sb = paired_scores(a, b)
    names = [m for m, _ in MAIN_METRICS] if metrics is None else list(metrics)
    tests = _paired_tests(_columns([metric_arrays(sa, m) for m in names]),
                          _columns([metric_arrays(sb, m) for m in names]),
                          n_resamples=n_resamples, n_permutations=n_permutations, seed=seed,
                          level=LEVEL)
    return dict(zip(names, tests, strict=True))


# ---- tables over loaded runs ------------------------------------------------------------------

def _fmt(name: str, x: float) -> str:
    if np.isnan(x):
        return "n/a"
    return f"{x:.1f}" if name in LENGTH_METRICS else f"{100.0 * x:.1f}"


def _fmt_signed(name: str, x: float) -> str:
    s = _fmt(name, x)
    return s if s == "n/a" or s.startswith("-") else f"+{s}"


def ci_table(runs: Sequence[LoadedRun],
             metrics: Sequence[tuple[str, str]] = MAIN_METRICS) -> pl.DataFrame:
    """The metrics (default: the main table's) per run as ``estimate [low, high]`` (95%
    bootstrap interval; rates in %, lengths in metres). Coverage and Len (explore) are over
    room-reaching episodes and REVERIE's metrics over FOUND ones, each resample recomputing
    that subset's mean; ``Episodes`` counts the metric's largest pool."""
    rows = []
    names = [m for m, _ in metrics]
    for r, label in zip(runs, run_labels(runs), strict=True):
        cis = metric_intervals(r.scored.scores, names)
        row: dict[str, object] = {"Method": label,
                                  "Episodes": max(ci.episodes for ci in cis.values())}
        for name, col in metrics:
            ci = cis[name]
            row[col] = f"{_fmt(name, ci.estimate)} [{_fmt(name, ci.low)}, {_fmt(name, ci.high)}]"
        rows.append(row)
    return pl.DataFrame(rows)


def _same_world(a: LoadedRun, b: LoadedRun) -> bool:
    return (world_label(a.manifest) == world_label(b.manifest)
            and a.manifest.config["split"] == b.manifest.config["split"])


#: Config keys that choose ROAM's model, not its method: a ROAM run that changes only these
#: is the full method.
_MODEL_KEYS = frozenset({"llm_backend", "llm_model"})


def _model_names(r: LoadedRun) -> frozenset[str]:
    """The models a run's agent called (every role but the trained artifacts)."""
    return frozenset(str(v.get("model")) for role, v in r.manifest.models.items()
                     if role != "artifacts" and isinstance(v, dict))


def compared_pairs(runs: Sequence[LoadedRun]) -> list[tuple[int, int]]:
    """(ROAM run, baseline run) index pairs: every ROAM run of the full method at its default
    configuration (ablations and the tau sweep have their own tables) against every other
    agent's run but the oracle's on the same world and split that called the same models
    (the paper's rows compare under one LLM) or none (random, DUET)."""
    roam = [i for i, r in enumerate(runs)
            if r.manifest.agent == "roam" and set(_changed_config(r.manifest)) <= _MODEL_KEYS]
    base = [i for i, r in enumerate(runs) if r.manifest.agent not in ("roam", "oracle")]
    return [(i, j) for i in roam for j in base
            if _same_world(runs[i], runs[j])
            and (not _model_names(runs[j]) or _model_names(runs[j]) == _model_names(runs[i]))]


def paired_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    """ROAM minus each baseline on every main metric over their shared episodes:
    ``difference [paired-bootstrap 95% interval] p=<permutation p-value>``."""
    labels = run_labels(runs)
    rows = []
    for i, j in compared_pairs(runs):
        tests = paired_metric_tests(runs[i].scored.scores, runs[j].scored.scores)
        row: dict[str, object] = {"ROAM": labels[i], "Baseline": labels[j],
                                  "Shared episodes": next(iter(tests.values())).shared}
        for name, col in MAIN_METRICS:
            t = tests[name]
            p = "n/a" if np.isnan(t.p_value) else f"{t.p_value:.3g}"
            row[col] = (f"{_fmt_signed(name, t.difference)} [{_fmt_signed(name, t.low)}, "
                        f"{_fmt_signed(name, t.high)}] p={p}")
        rows.append(row)
    return pl.DataFrame(rows)


def _ci_report(runs: Sequence[LoadedRun]) -> Table:
    return Table(ci_table(runs), (
        f"Estimate [95% interval]: percentile bootstrap over episodes ({DEFAULT_RESAMPLES} "
        f"resamples, seed {DEFAULT_SEED}); Coverage and Len (explore) are means over the "
        "room-reaching episodes, recomputed in every resample. Rates in %, lengths in metres.",
        *label_notes(runs)))


def _ci_reverie_report(runs: Sequence[LoadedRun]) -> Table:
    return Table(ci_table(runs, REVERIE_METRICS), (
        f"REVERIE's metrics over the FOUND episodes (Episodes: their count), estimate [95% "
        f"interval]: percentile bootstrap over all episodes ({DEFAULT_RESAMPLES} resamples, "
        f"seed {DEFAULT_SEED}), the FOUND subset recomputed in every resample. Rates in %, "
        "Length in metres.", *label_notes(runs)))


def _paired_report(runs: Sequence[LoadedRun]) -> Table:
    notes: tuple[str, ...] = (
        "ROAM minus the baseline over the episodes both runs hold: difference [paired-bootstrap "
        f"95% interval] and the two-sided permutation p-value (episode-wise swaps: exact when "
        f"2^N <= {DEFAULT_PERMUTATIONS}, else {DEFAULT_PERMUTATIONS} random swaps, seed "
        f"{DEFAULT_SEED}). Rates in points, lengths in metres. ROAM: the full method at its "
        "default config (ablations and the tau sweep have their own tables); baselines: runs "
        "under the same models, or none (random, DUET), on the same world and split.",)
    df = paired_table(runs)
    if df.is_empty():
        notes += ("No pair: the runs hold no ROAM run of the full method with a baseline "
                  "under its models (or none) on the same world and split.",)
    return Table(df, (*notes, *label_notes(runs)))


register_table("ci", "95% bootstrap confidence intervals of the main table's metrics.",
               _ci_report)
register_table("ci-reverie", "95% bootstrap confidence intervals of REVERIE's metrics.",
               _ci_reverie_report)
register_table("paired", "Paired tests: ROAM against each baseline.", _paired_report)
