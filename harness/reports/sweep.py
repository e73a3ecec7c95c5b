"""The grounding-threshold sweep (the paper's own stated limitation): ROAM with its detector
threshold ``tau`` (FOUND as soon as D(v_t, o') >= tau; the paper fixes 0.75) at several values.

A sweep is read from the runs present, never run here: the ROAM runs that agree on everything
but ``agent_config["tau"]`` (same world, replay config, models and other agent config) form
one sweep, whose points are ordered by tau. ``SWEEP_TAUS`` are the values a sweep is meant to
replay (0.5 to 0.9, the paper's 0.75 among them).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import polars as pl

from harness.core.errors import HarnessError
from harness.reports.tables import LoadedRun, Table, _label, _pct, register_table, world_label
from harness.runtime.records import MACHINE_FIELDS

#: The tau values a sweep replays (``--set tau=...``), the paper's 0.75 among them.
SWEEP_TAUS: tuple[float, ...] = (0.5, 0.6, 0.7, 0.75, 0.8, 0.9)
#: ROAM's default threshold when a run's config does not record one.
DEFAULT_TAU = 0.75


@dataclass(frozen=True)
class Sweep:
    """One sweep: a name for what its runs share, and (tau, run) points in tau order."""

    name: str
    points: tuple[tuple[float, LoadedRun], ...]


def run_tau(run: LoadedRun) -> float:
    return float(run.manifest.agent_config.get("tau", DEFAULT_TAU))


def sweeps(runs: Sequence[LoadedRun], min_points: int = 1) -> list[Sweep]:
    """The ROAM runs grouped into sweeps (module docstring), in order of first appearance;
    only those of at least ``min_points`` tau values (the table and the plot take 2: one ROAM
    run alone, an ablation say, is no sweep)."""
    groups: dict[str, list[tuple[float, LoadedRun]]] = {}
    names: dict[str, str] = {}
    for r in runs:
        m = r.manifest
        if m.agent != "roam":
            continue
        rest = {k: v for k, v in m.agent_config.items() if k != "tau"}
        replay = {k: v for k, v in m.config.items() if k not in MACHINE_FIELDS}
        key = json.dumps([world_label(m), replay, m.models, rest], sort_keys=True)
        groups.setdefault(key, []).append((run_tau(r), r))
        # The method and its model (its config, tau the sweep's axis, is not in the label).
        names.setdefault(key, f"{_label(m)[1]} [{world_label(m)} {m.config['split']}]")
    out = []
    for key, pts in groups.items():
        taus = [t for t, _ in pts]
        if len(set(taus)) != len(taus):
            dup = sorted({t for t in taus if taus.count(t) > 1})
            raise HarnessError(f"two ROAM runs of sweep {names[key]} have tau={dup[0]}: "
                             + ", ".join(r.manifest.run_id for t, r in pts if t == dup[0]))
        if len(pts) >= min_points:
            out.append(Sweep(names[key], tuple(sorted(pts, key=lambda p: p[0]))))
    return out


def tau_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    """One row per (sweep, tau): Episodes and the main table's metrics (rates in %, lengths in
    metres), REV-SPL also with its 95% bootstrap interval."""
    from harness.reports.stats import LENGTH_METRICS, MAIN_METRICS, metric_intervals
    rows = []
    for sw in sweeps(runs, min_points=2):
        for tau, r in sw.points:
            s = r.scored.summary
            row: dict[str, object] = {"Sweep": sw.name, "tau": f"{tau:g}",
                                      "Episodes": len(r.scored.scores)}
            for name, col in MAIN_METRICS:
                row[col] = round(s[name], 1) if name in LENGTH_METRICS else _pct(s[name])
            ci = metric_intervals(r.scored.scores, ["rev_spl"])["rev_spl"]
            row["REV-SPL 95% CI"] = f"[{_pct(ci.low):.1f}, {_pct(ci.high):.1f}]"
            rows.append(row)
    return pl.DataFrame(rows)


def _tau_report(runs: Sequence[LoadedRun]) -> Table:
    df = tau_table(runs)
    notes: tuple[str, ...] = ("ROAM runs that differ only in the detector threshold tau, two "
                              "values or more (FOUND once "
             "D(v_t, o') >= tau; the paper uses 0.75). Rates in %, lengths in metres; REV-SPL's "
             "interval is the 95% episode bootstrap.",)
    if df.is_empty():
        notes += ("No sweep: replay ROAM with `harness replay --agent roam --set tau=T` for "
                  f"T in {', '.join(f'{t:g}' for t in SWEEP_TAUS)}.",)
    return Table(df, notes)


register_table("tau", "ROAM's grounding-threshold (tau) sweep.", _tau_report)
