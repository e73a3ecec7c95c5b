"""The paper's tables, computed from run records only (never by running an agent).

* ``main``: the main comparison (paper, Table "baseline"): Setting, Method, Coverage,
  Len (reach), Len (explore), Reach SR, Reach&Decision SR, Reach SPL, REV-SPL.
* ``sensitivity``: Reach&Decision SR / REV-SPL per method at minimum reference coverage
  0.85 / 0.90 / 0.95, with the retained share relative to 0.85 (paper, appendix table).
* ``stats``: the dataset statistics of the worlds the runs used (paper, Table 1).
* ``reverie``: feasible-only transfer (paper, REVERIE table) on FOUND episodes: Reach SR, Reach
  SPL, SR, SPL, plus OSR, RGS, RGSPL and the strict RGS/RGSPL.

Each table is a polars DataFrame, rendered as Markdown, LaTeX (booktabs) or CSV.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from harness.errors import HarnessError
from harness.records import RunManifest, list_runs, read_manifest, read_records
from harness.score import Scored, check_trajectories, from_record, score_trajectories
from harness.world.types import Decision
from harness.world.world import World

# Agent name -> (setting, method label) as the paper's first two columns name them.
SETTINGS: dict[str, tuple[str, str]] = {
    "oracle": ("reference", "Oracle (reference paths)"),
    "random": ("sanity", "Random walk"),
    "duet": ("supervised", "DUET"),
    "navgpt": ("unsupervised", "NavGPT"),
    "mapgpt": ("unsupervised", "MapGPT"),
    "som": ("unsupervised", "SoM"),
    "roam": ("hybrid", "ROAM"),
}
THRESHOLDS = (0.85, 0.90, 0.95)


@dataclass(frozen=True)
class LoadedRun:
    """One run, its world and its scores at the 0.85 threshold. ``stale``: the world's files
    changed since the replay (its content hash differs from the manifest's data version)."""

    manifest: RunManifest
    world: World
    scored: Scored
    stale: bool = False


def load_runs(runs_dir: Path, split: str | None = None, root: str | Path | None = None
              ) -> list[LoadedRun]:
    """Read and score every run under ``runs_dir`` (optionally of one split).

    ``root``: the world folder to rescore on instead of the one each manifest names (the world
    was moved, or the runs were made on another machine); its content hash must still match
    the run's data version, else the run is marked stale.
    """
    worlds: dict[tuple[str, str, str | None], World] = {}
    out = []
    for d in list_runs(runs_dir):
        m = read_manifest(d)
        if split is not None and m.config.get("split") != split:
            continue
        where = str(root) if root is not None else m.config["root"]
        dataset = m.config.get("dataset") if root is None else None
        key = (m.config["source"], where, dataset)
        if key not in worlds:
            worlds[key] = World(where, m.config["source"], dataset=dataset)
        w = worlds[key]
        records = read_records(d)
        have = {r.instr_id for r in records}
        eps = [e for e in w.episodes(m.config["split"]) if e.instr_id in have]
        trajs = [from_record(r) for r in records]
        # The same walk check as `score --run`: a non-edge move or an unknown episode is an
        # error naming the run's records, not a number.
        check_trajectories(w, eps, trajs, str(d / "episodes.parquet"), required=())
        scored = score_trajectories(w, eps, trajs)
        out.append(LoadedRun(m, w, scored, stale=w.version != m.data_version))
    return out


def _changed_config(m: RunManifest) -> dict[str, object]:
    """The run's config entries that differ from the agent's defaults (all when the agent is
    not registered here)."""
    try:
        from harness.agent_api import agent_entry
        from harness.agent_config import config_dict, resolve_config

        defaults = config_dict(resolve_config(agent_entry(m.agent).config))
    except HarnessError:
        defaults = {}
    return {k: v for k, v in m.agent_config.items() if defaults.get(k, object()) != v}


def _label(m: RunManifest) -> tuple[str, str]:
    setting, method = SETTINGS.get(m.agent, ("other", m.agent))
    models = sorted({str(v.get("model")) for role, v in m.models.items()
                     if role != "artifacts" and isinstance(v, dict)})
    if models:
        method = f"{method}-{'+'.join(models)}"
    changed = _changed_config(m)
    if changed:
        args = ", ".join(f"{k}={v}" for k, v in sorted(changed.items()))
        method = f"{method} ({args})"
    return setting, method


def world_label(m: RunManifest) -> str:
    """Which world a run was replayed on: source, world folder and dataset folder names."""
    c = m.config
    label = f"{c['source']}:{Path(c['root']).name}"
    if c.get("dataset"):
        label += f"+{Path(c['dataset']).name}"
    return label


def run_labels(runs: Sequence[LoadedRun]) -> list[str]:
    """One unique label per run: the method, plus the world when runs come from several
    worlds or splits, plus the run id when that still leaves two runs alike."""
    methods = [_label(r.manifest)[1] for r in runs]
    worlds = [f"{world_label(r.manifest)} {r.manifest.config['split']}" for r in runs]
    labels = ([f"{m} [{w}]" for m, w in zip(methods, worlds, strict=True)]
              if len(set(worlds)) > 1 else methods)
    return [f"{lab} ({r.manifest.run_id})" if labels.count(lab) > 1 else lab
            for lab, r in zip(labels, runs, strict=True)]


def _pct(x: float) -> float:
    return round(100.0 * x, 1) if not math.isnan(x) else float("nan")


def main_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    rows = []
    for r, method in zip(runs, run_labels(runs), strict=True):
        s = r.scored.summary
        setting, _ = _label(r.manifest)
        rows.append({"Setting": setting, "Method": method, "World": world_label(r.manifest),
                     "Split": r.manifest.config["split"], "Episodes": int(s["episodes"]),
                     "Errors": int(r.manifest.outcomes.get("ERROR", 0)),
                     "Coverage": _pct(s["coverage"]),
                     "Len (reach)": round(s["len_reach"], 1),
                     "Len (explore)": round(s["len_explore"], 1),
                     "Reach SR": _pct(s["reached"]), "Reach&Decision SR": _pct(s["rd_success"]),
                     "Reach SPL": _pct(s["reach_spl"]), "REV-SPL": _pct(s["rev_spl"])})
    return pl.DataFrame(rows)


def sensitivity_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    """R&D SR / REV-SPL on the subsets retained at stricter minimum reference coverage.

    The retained share is relative to each run's 0.85 set; one column when every run retains
    the same share (the same episodes), else one column per run.
    """
    labels = run_labels(runs)
    rows = []
    for th in THRESHOLDS:
        row: dict[str, object] = {"th": f"{round(th * 100)}%"}
        shares: list[str] = []
        for r, label in zip(runs, labels, strict=True):
            sub = [s for s in r.scored.scores if s.ref_coverage >= th]
            base = len(r.scored.scores)
            rd = sum(s.rd_success for s in sub) / len(sub) if sub else float("nan")
            rev = sum(s.rev_spl for s in sub) / len(sub) if sub else float("nan")
            row[f"{label} R&D / REV"] = f"{_cell(_pct(rd))} / {_cell(_pct(rev))}"
            shares.append(f"{_cell(_pct(len(sub) / base))}%" if base else "n/a")
        if len(set(shares)) <= 1:
            row["Retained episodes"] = shares[0] if shares else "n/a"
        else:
            for label, share in zip(labels, shares, strict=True):
                row[f"{label} retained"] = share
        rows.append(row)
    return pl.DataFrame(rows)


def reverie_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    rows = []
    for r, method in zip(runs, run_labels(runs), strict=True):
        found = [s for s in r.scored.scores if s.label == str(Decision.FOUND)]
        if not found:
            continue

        def mean(name: str, pool: Sequence = found) -> float:
            return _pct(sum(getattr(s, name) for s in pool) / len(pool))

        rows.append({"Method": method, "World": world_label(r.manifest),
                     "Episodes": len(found), "Reach SR": mean("reached"),
                     "Reach SPL": mean("reach_spl"), "SR": mean("sr"), "SPL": mean("spl"),
                     "OSR": mean("osr"), "RGS": mean("rgs"), "RGSPL": mean("rgspl"),
                     "RGS (strict)": mean("rgs_strict"), "RGSPL (strict)": mean("rgspl_strict")})
    return pl.DataFrame(rows)


def stats_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    """The dataset statistics (paper, Table "dataset_stats") of every world the runs used:
    #Scans, #Pairs, #Instr., #FOUND, #NF per split, over the world's VLN-NF episodes."""
    from harness.dataset.output import STATS_COLUMNS, split_stats

    rows = []
    seen: set[str] = set()
    for r in runs:
        label = world_label(r.manifest)
        if label in seen:
            continue
        seen.add(label)
        for split in r.world.splits():
            row = split_stats(split, r.world.episodes(split))
            rows.append({"World": label, **dict(zip(STATS_COLUMNS, row, strict=True))})
    return pl.DataFrame(rows)


TABLES = {"main": main_table, "sensitivity": sensitivity_table, "reverie": reverie_table,
          "stats": stats_table}


def _cell(v: object) -> str:
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.1f}"
    return str(v)


def to_markdown(df: pl.DataFrame) -> str:
    if df.is_empty():
        return "(no runs)\n"
    head = "| " + " | ".join(df.columns) + " |"
    sep = "|" + "|".join("---" for _ in df.columns) + "|"
    body = ["| " + " | ".join(_cell(v) for v in row) + " |" for row in df.iter_rows()]
    return "\n".join([head, sep, *body]) + "\n"


def _tex(s: str) -> str:
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("_", "\\_"),
                 ("#", "\\#")):
        s = s.replace(a, b)
    return s


def to_latex(df: pl.DataFrame, caption: str = "") -> str:
    cols = "l" * 2 + "r" * max(0, len(df.columns) - 2)
    lines = ["\\begin{table}[t]", "\\centering", "\\small", f"\\begin{{tabular}}{{@{{}}{cols}@{{}}}}",
             "\\toprule", " & ".join(_tex(c) for c in df.columns) + " \\\\", "\\midrule"]
    lines += [" & ".join(_tex(_cell(v)) for v in row) + " \\\\" for row in df.iter_rows()]
    lines += ["\\bottomrule", "\\end{tabular}"]
    if caption:
        lines.append(f"\\caption{{{_tex(caption)}}}")
    lines.append("\\end{table}")
    return "\n".join(lines) + "\n"


def to_csv(df: pl.DataFrame) -> str:
    return df.write_csv()
