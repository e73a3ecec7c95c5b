"""The report's plots (PNG, matplotlib's Agg renderer), drawn from loaded runs only.

* ``coverage-vs-length.png``: per run, mean in-room Coverage against mean exploration length
  Len (explore), both over the room-reaching episodes, with 95% bootstrap intervals on both
  axes (``harness.reports.stats``), over that run's room-reaching episodes as faint dots. The
  legend lies below the axes and the figure grows with it, so that the suite's 25 runs on real
  data cover neither the points nor the title; past 10 runs the colours repeat with another
  marker.
* ``rev-spl.png``: REV-SPL per run with its 95% bootstrap interval: the agents as bars, the
  sanity runs (oracle, random) as reference lines, so that the oracle's near 100 does not
  squeeze the agents' bars.
* ``tau-sweep.png``: Reach&Decision SR and REV-SPL of ROAM against the detector threshold tau,
  one line pair per sweep (``harness.reports.sweep``), REV-SPL with its interval band; its
  legend below the axes too.

Deterministic: the same runs give byte-identical files. The figure is built without pyplot's
global state, under matplotlib's default style (a user's matplotlibrc cannot change it), at a
fixed size and DPI, and the PNG carries no metadata (no Software key, no timestamp). Each file
is written to a temporary name and renamed.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harness.core.tempfiles import write_atomic
from harness.reports.tables import LoadedRun, register_plot, run_labels

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

DPI = 100
WIDTH_IN = 7.0


#: Agents drawn as reference lines in ``rev-spl.png``, not bars (table settings reference and
#: sanity).
REFERENCE_AGENTS = ("oracle", "random")
#: Characters per line of a wrapped axis label.
LABEL_WIDTH = 34


def _figure(height_in: float) -> tuple[Figure, Axes]:
    from matplotlib.figure import Figure

    # constrained layout makes room for every label (tight_layout gives up on long ones)
    fig = Figure(figsize=(WIDTH_IN, height_in), dpi=DPI, layout="constrained")
    return fig, fig.add_subplot(1, 1, 1)


def _wrap(label: str) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(label, LABEL_WIDTH)) or label


def _render(path: Path, draw: Callable[[], Figure]) -> Path:
    """Draw under the default style and save ``path`` atomically, without metadata."""
    import matplotlib

    with matplotlib.rc_context(rc=matplotlib.rcParamsDefault):
        # Whatever the default's backend string, figures here are rendered by Agg alone.
        matplotlib.rcParams["backend"] = "agg"
        matplotlib.rcParams["svg.hashsalt"] = "vln-nf"
        fig = draw()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    write_atomic(path, buf.getvalue())
    return path


def _empty(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])


#: The coverage plot's legend: columns and font size (points).
LEGEND_COLUMNS = 2
LEGEND_FONT = 7
#: Marker shapes, one per cycle of the 10 default colours, so that runs 1 and 11 differ.
MARKERS = "osD^v<>"


def _colour(k: int) -> str:
    return f"C{k % 10}"


def _marker(k: int) -> str:
    return MARKERS[(k // 10) % len(MARKERS)]


def _legend_height(entries: Sequence[str], columns: int) -> float:
    """Inches a legend of ``entries`` (wrapped labels) in ``columns`` columns takes: each row
    as tall as its tallest entry, lines at 1.3x the font size, plus the rows' padding."""
    rows = [entries[i:i + columns] for i in range(0, len(entries), columns)]
    lines = sum(max(e.count("\n") + 1 for e in row) for row in rows)
    return (lines * 1.3 * LEGEND_FONT + len(rows) * 0.5 * LEGEND_FONT) / 72 + 0.2 * bool(rows)


def _pct(x: float) -> float:
    return 100.0 * x


def coverage_vs_length(runs: Sequence[LoadedRun], out_dir: Path) -> list[Path]:
    """``coverage-vs-length.png`` (module docstring)."""
    from harness.reports.stats import metric_intervals
    labels = run_labels(runs)
    # (run index, wrapped legend entry, coverage and length intervals) of each run placed: one
    # with no room-reaching episode has nothing to place
    placed = []
    for k, (r, label) in enumerate(zip(runs, labels, strict=True)):
        cis = metric_intervals(r.scored.scores, ["coverage", "len_explore"])
        if cis["coverage"].episodes:
            placed.append((k, f"{_wrap(label)} (n={cis['coverage'].episodes})",
                           cis["coverage"], cis["len_explore"]))

    def draw() -> Figure:
        fig, ax = _figure(4.8 + _legend_height([p[1] for p in placed], LEGEND_COLUMNS))
        for k, entry, cov, le in placed:
            reached = [e for e in runs[k].scored.scores if e.reached]
            ax.scatter([e.len_explore for e in reached], [_pct(e.coverage) for e in reached],
                       s=6, alpha=0.25, color=_colour(k), linewidths=0)
            ax.errorbar([le.estimate], [_pct(cov.estimate)],
                        xerr=[[le.estimate - le.low], [le.high - le.estimate]],
                        yerr=[[_pct(cov.estimate - cov.low)], [_pct(cov.high - cov.estimate)]],
                        fmt=_marker(k), capsize=3, color=_colour(k), label=entry)
        if placed:
            ax.set_xlabel("Len (explore), m (room-reaching episodes)")
            ax.set_ylabel("Coverage, % (room-reaching episodes)")
            ax.set_ylim(0, 105)
            ax.grid(True, alpha=0.3)
            # below the axes, outside them: a legend of many runs covers neither the points
            # nor the title
            fig.legend(fontsize=LEGEND_FONT, loc="outside lower center", ncols=LEGEND_COLUMNS)
        else:
            _empty(ax, "no run reached a target room")
        ax.set_title("Coverage vs exploration length (95% bootstrap intervals)")
        return fig

    return [_render(Path(out_dir) / "coverage-vs-length.png", draw)]


def rev_spl_intervals(runs: Sequence[LoadedRun], out_dir: Path) -> list[Path]:
    """``rev-spl.png`` (module docstring)."""
    from harness.reports.stats import metric_intervals
    labels = run_labels(runs)
    cis = [metric_intervals(r.scored.scores, ["rev_spl"])["rev_spl"] for r in runs]
    bars = [k for k, r in enumerate(runs) if r.manifest.agent not in REFERENCE_AGENTS]
    lines = [k for k, r in enumerate(runs) if r.manifest.agent in REFERENCE_AGENTS]

    def draw() -> Figure:
        fig, ax = _figure(1.4 + 0.42 * max(1, len(bars)))
        if not runs:
            _empty(ax, "no runs")
        else:
            ys = list(range(len(bars)))[::-1]
            est = [_pct(cis[k].estimate) for k in bars]
            err = [[_pct(cis[k].estimate - cis[k].low) for k in bars],
                   [_pct(cis[k].high - cis[k].estimate) for k in bars]]
            top = max([_pct(cis[k].high) for k in bars] or [0.0])
            xmax = min(100.0, max(5.0, 1.15 * top))
            if bars:
                ax.barh(ys, est, xerr=err, capsize=3, color="C0", alpha=0.8)
            ax.set_yticks(ys, [_wrap(labels[k]) for k in bars], fontsize=7)
            for j, k in enumerate(lines):
                v = _pct(cis[k].estimate)
                shown = min(v, xmax)
                where = "" if v <= xmax else " (off scale)"
                ax.axvline(shown, color=f"C{j + 1}", linestyle="--", linewidth=1,
                           label=f"{_wrap(labels[k])}: {v:.1f}%{where}")
            ax.set_xlabel("REV-SPL, %")
            ax.set_xlim(0, xmax)
            ax.grid(True, axis="x", alpha=0.3)
            if lines:
                ax.legend(fontsize=7, loc="lower right")
        ax.set_title("REV-SPL per run (95% bootstrap intervals)")
        return fig

    return [_render(Path(out_dir) / "rev-spl.png", draw)]


def tau_sweep(runs: Sequence[LoadedRun], out_dir: Path) -> list[Path]:
    """``tau-sweep.png`` (module docstring)."""
    from harness.reports.stats import metric_intervals
    from harness.reports.sweep import sweeps

    found = sweeps(runs, min_points=2)
    series: list[tuple[str, list[float], list[float], list[Any]]] = []
    for sw in found:
        taus = [t for t, _ in sw.points]
        rd = [_pct(r.scored.summary["rd_success"]) for _, r in sw.points]
        rev = [metric_intervals(r.scored.scores, ["rev_spl"])["rev_spl"] for _, r in sw.points]
        series.append((sw.name, taus, rd, rev))

    entries = [_wrap(f"{name}: {what}") for name, *_ in series
               for what in ("Reach&Decision SR", "REV-SPL")]

    def draw() -> Figure:
        fig, ax = _figure(4.2 + _legend_height(entries, LEGEND_COLUMNS))
        if not series:
            _empty(ax, "no ROAM runs at two tau values or more")
        for k, (_, taus, rd, rev) in enumerate(series):
            c = _colour(k)
            ax.plot(taus, rd, marker="s", linestyle="--", color=c, label=entries[2 * k])
            ax.plot(taus, [_pct(i.estimate) for i in rev], marker="o", color=c,
                    label=entries[2 * k + 1])
            ax.fill_between(taus, [_pct(i.low) for i in rev], [_pct(i.high) for i in rev],
                            color=c, alpha=0.15, linewidth=0)
        if series:
            ax.axvline(0.75, color="0.5", linewidth=0.8, linestyle=":")
            ax.set_xlabel("grounding threshold tau (paper: 0.75, dotted)")
            ax.set_ylabel("%")
            ax.set_ylim(0, 100)
            ax.grid(True, alpha=0.3)
            # below the axes, as the coverage plot's: many sweeps cover neither lines nor title
            fig.legend(fontsize=LEGEND_FONT, loc="outside lower center", ncols=LEGEND_COLUMNS)
        ax.set_title("ROAM's grounding-threshold sweep (REV-SPL band: 95% bootstrap)")
        return fig

    return [_render(Path(out_dir) / "tau-sweep.png", draw)]


register_plot("coverage-vs-length", coverage_vs_length)
register_plot("rev-spl", rev_spl_intervals)
register_plot("tau-sweep", tau_sweep)
