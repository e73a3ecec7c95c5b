"""The paper's tables (and plots), computed from run records only (never by running an agent).

Every output is registered here as a spec, and ``write_outputs`` writes them all into one
folder: each table as ``<name>.md``, ``<name>.tex`` (booktabs) and ``<name>.csv``, each plot as
the files its builder writes (PNG).

How to add a table (one line, in any module listed in ``EXTENSION_MODULES``, or here)::

    register_table("ci", "95% bootstrap intervals of every metric", ci_table)

where ``ci_table(runs: Sequence[LoadedRun]) -> pl.DataFrame | Table``; return ``Table(frame,
notes)`` to print notes under the table (which episode set a number covers, what was
simulated). A plot is the same: ``register_plot("tau-sweep", plot_tau)`` with
``plot_tau(runs, out_dir) -> list[Path]`` (the files it wrote). A module that registers
outputs adds its dotted name to ``EXTENSION_MODULES``; it is imported the first time the
registry is read, so ``harness tables --table NAME`` finds its names.

Built-in tables:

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

import importlib
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from harness.errors import HarnessError
from harness.records import (
    EpisodeRecord,
    RunManifest,
    list_runs,
    read_manifest,
    read_records,
)
from harness.score import Scored, from_record, score_trajectories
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
    changed since the replay (its content hash differs from the manifest's data version).
    ``records``: the run's episode records, per-step traces included (for tables counted from
    the steps: error taxonomy, false NOT-FOUND decomposition)."""

    manifest: RunManifest
    world: World
    scored: Scored
    stale: bool = False
    records: tuple[EpisodeRecord, ...] = ()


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
        scored = score_trajectories(w, eps, [from_record(r) for r in records])
        out.append(LoadedRun(m, w, scored, stale=w.version != m.data_version,
                             records=tuple(records)))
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


# ---- the registry of outputs -----------------------------------------------------------------

@dataclass(frozen=True)
class Table:
    """A built table: its frame and the notes printed under it (episode sets, simulated
    inputs); the CSV holds the frame only."""

    frame: pl.DataFrame
    notes: tuple[str, ...] = ()


TableBuilder = Callable[[Sequence[LoadedRun]], "pl.DataFrame | Table"]
PlotBuilder = Callable[[Sequence[LoadedRun], Path], list[Path]]


@dataclass(frozen=True)
class TableSpec:
    """One registered table: file stem, LaTeX caption, and the builder over loaded runs."""

    name: str
    caption: str
    builder: TableBuilder


@dataclass(frozen=True)
class PlotSpec:
    """One registered plot: its name and the builder that writes its files into a folder."""

    name: str
    builder: PlotBuilder


@dataclass
class _Registry:
    tables: dict[str, TableSpec] = field(default_factory=dict)
    plots: dict[str, PlotSpec] = field(default_factory=dict)
    extensions_loaded: bool = False


_REGISTRY = _Registry()

#: Modules that register further tables or plots when imported (helpers' reports, ...).
EXTENSION_MODULES: tuple[str, ...] = ("harness.stats", "harness.breakdown", "harness.taxonomy",
                                     "harness.sweep", "harness.plots")


def register_table(name: str, caption: str, builder: TableBuilder) -> TableSpec:
    """Add a table to every ``harness tables`` output; a name registered twice is an error
    (two builders would silently overwrite each other's files)."""
    if name in _REGISTRY.tables:
        raise HarnessError(f"table {name!r} is registered twice")
    spec = TableSpec(name, caption, builder)
    _REGISTRY.tables[name] = spec
    return spec


def register_plot(name: str, builder: PlotBuilder) -> PlotSpec:
    """Add a plot (``builder(runs, out_dir) -> files written``) to every output folder."""
    if name in _REGISTRY.plots:
        raise HarnessError(f"plot {name!r} is registered twice")
    spec = PlotSpec(name, builder)
    _REGISTRY.plots[name] = spec
    return spec


def _load_extensions() -> None:
    if not _REGISTRY.extensions_loaded:
        _REGISTRY.extensions_loaded = True
        for mod in EXTENSION_MODULES:
            importlib.import_module(mod)


def table_specs() -> list[TableSpec]:
    """Every registered table, in registration order (the built-in ones first)."""
    _load_extensions()
    return list(_REGISTRY.tables.values())


def plot_specs() -> list[PlotSpec]:
    _load_extensions()
    return list(_REGISTRY.plots.values())


def build_table(spec: TableSpec, runs: Sequence[LoadedRun]) -> Table:
    out = spec.builder(runs)
    return out if isinstance(out, Table) else Table(out)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def render_markdown(t: Table) -> str:
    notes = "".join(f"\n{n}\n" for n in t.notes)
    return to_markdown(t.frame) + notes


def write_table(spec: TableSpec, t: Table, out_dir: Path) -> list[Path]:
    """``<name>.md`` (notes under the table), ``<name>.tex`` (notes in the caption) and
    ``<name>.csv`` (the frame), each written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    caption = " ".join([spec.caption, *t.notes]).strip()
    files = {out_dir / f"{spec.name}.md": render_markdown(t),
             out_dir / f"{spec.name}.tex": to_latex(t.frame, caption=caption),
             out_dir / f"{spec.name}.csv": to_csv(t.frame)}
    for path, text in files.items():
        _write_atomic(path, text)
    return list(files)


def write_outputs(runs: Sequence[LoadedRun], out_dir: Path,
                  names: Sequence[str] | None = None) -> dict[str, list[Path]]:
    """Build and write the named tables (default: every registered table and plot) into
    ``out_dir``; returns name -> the files written."""
    tables = {s.name: s for s in table_specs()}
    plots = {s.name: s for s in plot_specs()}
    wanted = list(names) if names else [*tables, *plots]
    unknown = [n for n in wanted if n not in tables and n not in plots]
    if unknown:
        raise HarnessError(f"unknown table or plot {unknown[0]!r}; known: "
                           f"{', '.join([*tables, *plots])}")
    written: dict[str, list[Path]] = {}
    for n in wanted:
        if n in tables:
            written[n] = write_table(tables[n], build_table(tables[n], runs), out_dir)
        else:
            out_dir.mkdir(parents=True, exist_ok=True)
            written[n] = plots[n].builder(runs, out_dir)
    return written


register_table("main", "Main comparison on VLN-NF.", main_table)
register_table("sensitivity", "Minimum reference-coverage sensitivity.", sensitivity_table)
register_table("reverie", "Transfer to feasible-only REVERIE.", reverie_table)
register_table("stats", "Dataset statistics.", stats_table)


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
