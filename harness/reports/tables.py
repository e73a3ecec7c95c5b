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
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from harness.core.errors import HarnessError
from harness.core.tempfiles import write_atomic
from harness.references.episodes import FILTER_SCOPES, default_threshold, episode_set
from harness.runtime.records import (
    EpisodeRecord,
    RunManifest,
    list_runs,
    read_manifest,
    read_records,
)
from harness.scoring.score import (
    Scored,
    check_trajectories,
    from_record,
    references_of,
    score_trajectories,
)
from harness.world.types import Decision, Episode, Scan
from harness.world.world import World


# Agent name -> (setting, method label) as the paper's first two columns name them.
def setting_of(agent: str) -> tuple[str, str]:
    """(setting, method name) of an agent, from its card (``agents/<name>/card.py``);
    ``("other", agent)`` for an agent without one."""
    from harness.runtime.agent_api import agent_cards

    card = agent_cards().get(agent)
    return (card.setting, card.method) if card is not None else ("other", agent)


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


def load_runs(runs_dir: Path, split: str | None = None, root: str | Path | None = None,
              only: Collection[str] | None = None) -> list[LoadedRun]:
    """Read and score every run under ``runs_dir`` (optionally of one split; ``only``: just
    the run ids named).

    ``root``: the world folder to rescore on instead of the one each manifest names (the world
    was moved, or the runs were made on another machine); its content hash must still match
    the run's data version, else the run is marked stale. Runs on a VLN-NF dataset are scored
    on the 0.85 set; runs on REVERIE's own episodes on every episode
    (``harness.references.episodes.default_threshold``).
    """
    worlds: dict[tuple[str, str, str | None], World] = {}
    out = []
    for d in list_runs(runs_dir):
        if only is not None and d.name not in only:
            continue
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
        scored = score_trajectories(w, eps, trajs,
                                    threshold=default_threshold(w, m.config["split"]))
        out.append(LoadedRun(m, w, scored, stale=w.version != m.data_version,
                             records=tuple(records)))
    return out


#: How a note shows an option the data settled to a fallback (``_fallbacks``).
FALLBACK_NOTE = "{value} (fallback: what the default needs is not cached)"


def _changed_config(m: RunManifest) -> dict[str, object]:
    """The run's config entries that differ from the agent's defaults (all when the agent is
    not registered here). An option the cached perception settled (``inputs.settled``) is the
    default's own choice, and shown only where the data settled it to a fallback
    (``_fallbacks``): MapGPT in text mode where no images are cached is not the paper's
    image-based MapGPT, and its row says so."""
    try:
        from harness.runtime.agent_api import agent_entry
        from harness.runtime.agent_config import config_dict, resolve_config

        defaults = config_dict(resolve_config(agent_entry(m.agent).config))
    except HarnessError:
        defaults = {}
    settled = (m.inputs or {}).get("settled") or {}  # the data's choice, not the user's
    changed: dict[str, object] = {k: v for k, v in m.agent_config.items()
                                  if k not in settled and defaults.get(k, object()) != v}
    changed.update({k: FALLBACK_NOTE.format(value=v) for k, v in _fallbacks(m).items()})
    return changed


def _fallbacks(m: RunManifest) -> dict[str, object]:
    """The options the data settled to another value than it settles them to where every
    perception kind is cached (the agent's preferred choice, ``AgentEntry.settle``)."""
    settled = (m.inputs or {}).get("settled") or {}
    if not settled:
        return {}
    try:
        from cache.perception.types import EVERY_KIND
        from harness.runtime.agent_api import agent_entry
        from harness.runtime.agent_config import config_dict, resolve_config

        entry = agent_entry(m.agent)
        if entry.settle is None:
            return {}
        given = {k: v for k, v in m.agent_config.items() if k not in settled}
        preferred = config_dict(entry.settle(resolve_config(entry.config, given),
                                             frozenset(EVERY_KIND)))
    except HarnessError:
        return {}
    return {k: v for k, v in sorted(settled.items()) if preferred.get(k) != v}


#: Config keys that only fit the LLM calls to a model (a weak local one answers choice-
#: constrained, with short free-text answers): a ROAM run that changes only these is still the
#: full method, in the main table.
LLM_MODE_KEYS = frozenset({"constrained", "choice_norm", "max_tokens", "extractor_max_tokens",
                           "plan_max_tokens", "history_max_tokens"})


def _label(m: RunManifest) -> tuple[str, str]:
    """(setting, short method name): the method and its model, as "NavGPT (mock-llm-v1)" or
    "ROAM (SmolLM2-135M, replayed)"; its config is a numbered note (``run_labels``)."""
    from fixtures.shipped import SHORT_LABEL, shipped_label

    setting, method = setting_of(m.agent)
    models = sorted({str(v.get("model")) for role, v in m.models.items()
                     if role != "artifacts" and isinstance(v, dict)})
    if shipped_label(m):
        method = f"{method} ({SHORT_LABEL})"
    elif models:
        method = f"{method} ({'+'.join(models)})"
    return setting, method


def world_label(m: RunManifest) -> str:
    """Which world a run was replayed on: source, world folder and dataset folder names."""
    c = m.config
    label = f"{c['source']}:{Path(c['root']).name}"
    if c.get("dataset"):
        label += f"+{Path(c['dataset']).name}"
    return label


def _config_text(m: RunManifest) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(_changed_config(m).items()))


def _config_numbers(runs: Sequence[LoadedRun]) -> dict[str, int]:
    """Each distinct non-default config of these runs -> its note number (1, 2, ... in the
    order the runs first show it)."""
    out: dict[str, int] = {}
    for r in runs:
        text = _config_text(r.manifest)
        if text and text not in out:
            out[text] = len(out) + 1
    return out


def _world_of(r: LoadedRun) -> str:
    return f"{world_label(r.manifest)}, split {r.manifest.config['split']}"


def _world_tags(runs: Sequence[LoadedRun]) -> dict[str, str]:
    """Each world and split of these runs -> its tag "W1", "W2", ... (in the order the runs
    first show it), when there are several; {} when they share one."""
    worlds = list(dict.fromkeys(_world_of(r) for r in runs))
    return {w: f"W{k}" for k, w in enumerate(worlds, 1)} if len(worlds) > 1 else {}


def run_labels(runs: Sequence[LoadedRun]) -> list[str]:
    """One short, unique label per run: the method and its model, "[n]" when its config
    differs from the agent's defaults (note n says how: ``label_notes``), "[Wk]" naming its
    world and split (note Wk) when the runs come from several, and the run id when that still
    leaves two alike."""
    numbers = _config_numbers(runs)
    tags = _world_tags(runs)
    labels = []
    for r in runs:
        text = _config_text(r.manifest)
        label = _label(r.manifest)[1]
        if text:
            label += f" [{numbers[text]}]"
        if tags:
            label += f" [{tags[_world_of(r)]}]"
        labels.append(label)
    return [f"{lab} ({r.manifest.run_id})" if labels.count(lab) > 1 else lab
            for lab, r in zip(labels, runs, strict=True)]


def label_notes(runs: Sequence[LoadedRun], configs: bool = True) -> list[str]:
    """The notes of ``run_labels``: "[n] key=value, ..." (the config entries that differ from
    the agent's defaults; ``configs=False``: a table whose rows say their configs otherwise
    has none), and the runs' world and split: in words when they share one, else
    "[Wk] world, split s" for each tag."""
    out = [f"[{n}] {text}." for text, n in _config_numbers(runs).items()] if configs else []
    tags = _world_tags(runs)
    if tags:
        out += [f"[{tag}] Runs on {world}." for world, tag in tags.items()]
    elif runs:
        out.insert(0, f"Runs on {_world_of(runs[0])}.")
    return out


def _pct(x: float) -> float:
    return round(100.0 * x, 1) if not math.isnan(x) else float("nan")


# ---- which runs each table reads, and what their numbers cover -----------------------------

def on_vlnnf(r: LoadedRun) -> bool:
    """The run replayed VLN-NF episodes (a paired dataset), not REVERIE's own."""
    return r.world.has_dataset(r.manifest.config["split"])


#: ROAM options that keep a departure from the paper as a labelled switch (off by default):
#: a run that sets one is still the method's row in the main table, its note says which.
DEVIATION_KEYS = frozenset({"navigator_budget_handoff", "show_confidence", "navigator_exact_pose"})


def is_roam_variant(r: LoadedRun) -> bool:
    """A ROAM run with a config other than the full method's defaults (an ablation row or a
    tau-sweep point): it belongs to those tables, not to the main comparison."""
    return r.manifest.agent == "roam" and bool(set(_changed_config(r.manifest)) - LLM_MODE_KEYS
                                               - DEVIATION_KEYS)


def ordered(runs: Sequence[LoadedRun]) -> list[LoadedRun]:
    """Runs in the paper's row order: by setting (reference, sanity, supervised, unsupervised,
    hybrid), then method label, then run id."""
    from harness.runtime.agent_api import SETTINGS_ORDER

    order = list(SETTINGS_ORDER)

    def key(r: LoadedRun) -> tuple[int, str, str]:
        setting, method = _label(r.manifest)
        return (order.index(setting) if setting in order else len(order), method,
                r.manifest.run_id)

    return sorted(runs, key=key)


def main_runs(runs: Sequence[LoadedRun]) -> list[LoadedRun]:
    return ordered([r for r in runs if on_vlnnf(r) and not is_roam_variant(r)])


def inputs_note(runs: Sequence[LoadedRun]) -> str:
    """Which inputs of these runs were simulated: the world, the perception, the LLM."""
    if not runs:
        return ""
    sources = sorted({r.manifest.config["source"] for r in runs})
    world = {"fixture": "the generated fixture world (simulated scans and episodes)",
             "reverie": "real Matterport3D graphs and REVERIE annotations"}
    parts = [f"World: {' and '.join(world.get(s, s) for s in sources)}."]
    if "reverie" in sources:
        parts.append("FREE: unavailable on these files (no depth): runs asking for it run "
                     "without clearances.")
    built = sorted({d for r in runs if (d := _dataset_note(r))})
    if built:
        parts.append(f"VLN-NF dataset: {'; '.join(built)}.")
    perc = sorted({str(r.manifest.config.get("perception")) for r in runs
                   if r.manifest.config.get("perception")})
    if perc:
        sim = " (simulated: detections and captions from the world's ground truth with seeded "\
              "errors)" if perc == ["sim"] else ""
        parts.append(f"Perception: {', '.join(perc)}{sim}.")
    llms = sorted({f"{v.get('backend')}:{v.get('model')}" for r in runs
                   for role, v in r.manifest.models.items()
                   if role != "artifacts" and isinstance(v, dict)})
    if llms:
        mock = all(m.startswith("mock:") for m in llms)
        some = any(m.startswith("mock:") for m in llms)
        parts.append(f"LLM: {', '.join(m.split(':', 1)[1] if mock else m for m in llms)}"
                     + (" (mock LLMs: deterministic stand-ins, not real models)." if mock
                        else " (mock:*: deterministic stand-ins; the others real models)."
                        if some else "."))
    return " ".join(parts)


def _dataset_note(r: LoadedRun) -> str:
    """How the run's VLN-NF episodes were made: by ``harness build-dataset`` (its manifest
    names the rewriter LLM and the verifier) or the fixture generator's own pairs."""
    split = r.manifest.config["split"]
    if not r.world.has_dataset(split):
        return ""
    import json

    try:
        m = json.loads((r.world.dataset_dir / "manifest.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return ("the fixture generator's own pairs" if r.manifest.config["source"] == "fixture"
                else f"pairs from {r.world.dataset_dir.name} (no build manifest)")
    llm, ver = m.get("llm", {}), m.get("verifier", {})
    mock = " (a mock LLM)" if llm.get("backend") == "mock" else ""
    return (f"rewritten by {llm.get('backend')}:{llm.get('model')}{mock}, verified by the "
            f"{ver.get('backend')} verifier ({ver.get('detector', '-')} detector)")


def _notes(runs: Sequence[LoadedRun], *lines: str, configs: bool = True) -> tuple[str, ...]:
    """A table's notes: ``lines``, then the runs' world and the numbered configs of their
    labels (``label_notes``), what was simulated, and the shipped real-LLM runs."""
    from fixtures.shipped import shipped_note

    return tuple(x for x in (*lines, *label_notes(runs, configs), inputs_note(runs),
                             shipped_note([r.manifest for r in runs])) if x)


# ---- the paper's tables ----------------------------------------------------------------------

def main_table(runs: Sequence[LoadedRun]) -> Table:
    """The main comparison (paper, Table "baseline") over the VLN-NF runs (ROAM's ablation
    and tau-sweep variants are left to their own tables)."""
    chosen = main_runs(runs)
    rows = []
    for r, method in zip(chosen, run_labels(chosen), strict=True):
        s = r.scored.summary
        setting, _ = _label(r.manifest)
        rows.append({"Setting": setting, "Method": method, "Episodes": int(s["episodes"]),
                     "Errors": int(r.manifest.outcomes.get("ERROR", 0)),
                     "Coverage": _pct(s["coverage"]),
                     "Len (reach)": round(s["len_reach"], 1),
                     "Len (explore)": round(s["len_explore"], 1),
                     "Reach SR": _pct(s["reached"]), "Reach&Decision SR": _pct(s["rd_success"]),
                     "Reach SPL": _pct(s["reach_spl"]), "REV-SPL": _pct(s["rev_spl"])})
    return Table(pl.DataFrame(rows), _notes(
        chosen, f"Episodes: {episode_set(0.85)} of each run's split."))


#: ROAM's ablation rows (paper, Table "ablation"): (row, 2 stage, FREE) by (stages, use_free).
ABLATION_ROWS = {("single", False): ("(1)", "no", "no"), ("two", False): ("(2)", "yes", "no"),
                 ("two", True): ("(3)", "yes", "yes")}


def _ablation_key(r: LoadedRun) -> tuple[str, bool] | None:
    """(stages, use_free) of a ROAM ablation run; None for a tau-sweep point or another
    variant (anything changed besides the ablation's own settings)."""
    if r.manifest.agent != "roam":
        return None
    cfg = r.manifest.agent_config
    other = set(_changed_config(r.manifest)) - {"stages", "use_free", "explore_budget",
                                                 "max_iterations"}
    key = (str(cfg.get("stages")), bool(cfg.get("use_free")))
    return key if key in ABLATION_ROWS and not other else None


def _llm_of(m: RunManifest) -> str:
    models = sorted({str(v.get("model")) for role, v in m.models.items()
                     if role != "artifacts" and isinstance(v, dict)})
    return "+".join(models) or "-"


def ablation_table(runs: Sequence[LoadedRun]) -> Table:
    """ROAM's ablation (paper, Table "ablation"): single stage / two stages without FREE /
    full, per LLM, on VLN-NF: Coverage, Reach SR, R&D SR, Reach SPL, REV-SPL."""
    chosen = sorted(((k, r) for r in runs if on_vlnnf(r) and (k := _ablation_key(r))),
                    key=lambda kr: (_llm_of(kr[1].manifest), ABLATION_ROWS[kr[0]][0]))
    rows = []
    for key, r in chosen:
        s = r.scored.summary
        n, two, free = ABLATION_ROWS[key]
        rows.append({"#": n, "2 Stage": two, "FREE": free, "LLM": _llm_of(r.manifest),
                     "Episodes": int(s["episodes"]), "Coverage": _pct(s["coverage"]),
                     "Reach SR": _pct(s["reached"]), "R&D SR": _pct(s["rd_success"]),
                     "Reach SPL": _pct(s["reach_spl"]), "REV-SPL": _pct(s["rev_spl"])})
    # the rows are numbered by the paper's variants: each number's config, as a note of its own
    variants = dict.fromkeys(f"{ABLATION_ROWS[k][0]} {_config_text(r.manifest) or 'defaults'}."
                             for k, r in chosen)
    return Table(pl.DataFrame(rows), _notes(
        [r for _, r in chosen], f"Episodes: {episode_set(0.85)}.", *variants, configs=False))


def sensitivity_table(runs: Sequence[LoadedRun]) -> Table:
    """R&D SR / REV-SPL on the subsets retained at stricter minimum reference coverage
    (paper, appendix table), from the same trajectories, for ROAM and MapGPT (every method
    when neither is there), under both scopes of the filter (``harness.scoring.score``).

    The retained share is relative to each run's 0.85 set of the same scope; one column when
    every run retains the same share (the same episodes), else one column per run.
    """
    pool = main_runs(runs)
    chosen = [r for r in pool if r.manifest.agent in ("roam", "mapgpt")] or pool
    labels = run_labels(chosen)
    rows = []
    filtered_at_replay = [r.manifest.run_id for r in chosen
                          if r.manifest.config.get("threshold") is not None]
    # An episode's scores do not depend on the filter: every run is scored once, unfiltered,
    # and each (scope, threshold) keeps the episodes its filter retains, in episode order.
    unfiltered = {}
    for r in chosen:
        have = {x.instr_id for x in r.records}
        eps = [e for e in r.world.episodes(r.manifest.config["split"]) if e.instr_id in have]
        every = score_trajectories(r.world, eps, [from_record(x) for x in r.records],
                                   threshold=None).scores
        unfiltered[r.manifest.run_id] = (eps, {x.instr_id: x for x in every})
    cells: list[tuple[dict[str, object], list[str]]] = []  # (row, each run's share)
    for scope in FILTER_SCOPES:
        scored = {}
        for r in chosen:
            eps, by_id = unfiltered[r.manifest.run_id]
            refs = references_of(r.world)
            scored[r.manifest.run_id] = {
                th: tuple(by_id[e.instr_id] for e in eps if e.instr_id in by_id
                          and refs.excluded_reason(e, th, scope) is None)
                for th in THRESHOLDS}
        for th in THRESHOLDS:
            row: dict[str, object] = {"Filter on": "both protocols" if scope == "both"
                                      else "coverage protocol", "th": f"{round(th * 100)}%"}
            shares: list[str] = []
            for r, label in zip(chosen, labels, strict=True):
                sub = scored[r.manifest.run_id][th]
                base = len(scored[r.manifest.run_id][THRESHOLDS[0]])
                rd = sum(x.rd_success for x in sub) / len(sub) if sub else float("nan")
                rev = sum(x.rev_spl for x in sub) / len(sub) if sub else float("nan")
                row[f"{label} R&D / REV"] = f"{_cell(_pct(rd))} / {_cell(_pct(rev))}"
                shares.append(f"{_cell(_pct(len(sub) / base))}%" if base else "n/a")
            cells.append((row, shares))
    # One layout for every row: one "Retained" column when every run retains the same share
    # on every row (the same episodes), else one per run.
    shared = all(len(set(shares)) <= 1 for _, shares in cells)
    for row, shares in cells:
        if shared:
            row["Retained"] = shares[0] if shares else "n/a"
        else:
            for label, share in zip(labels, shares, strict=True):
                row[f"{label} retained"] = share
        rows.append(row)
    notes = ["Filter on both protocols: the harness's default (and the 0.85 set of every "
             "other table); coverage protocol: Alg. 3's statement, landmark-cued episodes kept "
             "whatever their coverage. Retained share relative to the 0.85 set of the same "
             "scope."]
    if filtered_at_replay:
        notes.append(f"Runs replayed on the 0.85 set only ({', '.join(filtered_at_replay)}): "
                     "their coverage-protocol rows miss the landmark-cued episodes below 0.85.")
    return Table(pl.DataFrame(rows), _notes(chosen, *notes))


def reverie_table(runs: Sequence[LoadedRun]) -> Table:
    """Transfer to feasible-only REVERIE (paper, Table "ablationREVERIE"): runs on REVERIE's
    own FOUND-only episodes, every episode scored (no coverage filter, as REVERIE's official
    evaluation): Reach SR, Reach SPL, SR, SPL, plus OSR, RGS, RGSPL and the strict RGS/RGSPL."""
    chosen = ordered([r for r in runs if not on_vlnnf(r)])
    rows = []
    for r, method in zip(chosen, run_labels(chosen), strict=True):
        found = [s for s in r.scored.scores if s.label == str(Decision.FOUND)]
        if not found:
            continue

        def mean(name: str, pool: Sequence = found) -> float:
            return _pct(sum(getattr(s, name) for s in pool) / len(pool))

        rows.append({"Method": method, "Episodes": len(found), "Without reference": len(r.scored.excluded),
                     "Reach SR": mean("reached"),
                     "Reach SPL": mean("reach_spl"), "SR": mean("sr"), "SPL": mean("spl"),
                     "OSR": mean("osr"), "RGS": mean("rgs"), "RGSPL": mean("rgspl"),
                     "RGS (strict)": mean("rgs_strict"), "RGSPL (strict)": mean("rgspl_strict")})
    return Table(pl.DataFrame(rows), _notes(
        chosen, f"Episodes: {episode_set(None)} of REVERIE's split, as REVERIE's official "
                "evaluation (an episode whose target room has no reference path, column "
                "'Without reference', cannot be scored and is left out)."))


# ---- false NOT-FOUND decomposition -----------------------------------------------------------

FALSE_NF_SOURCES = ("Room-reaching failure", "Perception/grounding uncertainty",
                    "Exploration-control failure")


def false_nf_source(episode: Episode, record: EpisodeRecord, scan: Scan) -> str | None:
    """The error source of a false NOT-FOUND (a FOUND episode the agent called NOT-FOUND);
    None for any other episode. The rule (the paper names the three sources, not the rule):

    * the viewpoints the agent observed are those of its per-step records
      (``StepRecord.viewpoint``: where it stood when it decided; the trajectory when a record
      has no steps);
    * **room-reaching failure**: its trajectory never entered the target room;
    * **perception/grounding uncertainty**: it entered the room, and the target object was
      visible (the world's visibility) from a viewpoint it observed: the evidence was in view
      and the detector / model did not ground it;
    * **exploration-control failure**: it entered the room but never observed a viewpoint
      from which the target is visible: it stopped exploring before the evidence.
    """
    if episode.label != Decision.FOUND or record.decision != str(Decision.NOT_FOUND):
        return None
    from harness.runtime.trace import steps_from_json
    from harness.scoring.metrics import reach_success

    room = scan.room(episode.goal).viewpoints
    if not reach_success(record.trajectory, room):
        return FALSE_NF_SOURCES[0]
    observed = [s.viewpoint for s in steps_from_json(record.trace)] or list(record.trajectory)
    seen = scan.visibility
    if any(episode.obj_id in seen.get(v, frozenset()) for v in observed):
        return FALSE_NF_SOURCES[1]
    return FALSE_NF_SOURCES[2]


def false_nf_counts(r: LoadedRun) -> dict[str, int]:
    """Source -> count over the run's scored (0.85-set) FOUND episodes."""
    scored = {s.instr_id for s in r.scored.scores}
    by_id = {e.instr_id: e for e in r.world.episodes(r.manifest.config["split"])}
    counts = dict.fromkeys(FALSE_NF_SOURCES, 0)
    for rec in r.records:
        ep = by_id.get(rec.instr_id)
        if ep is None or rec.instr_id not in scored:
            continue
        src = false_nf_source(ep, rec, r.world.scan(ep.scan))
        if src is not None:
            counts[src] += 1
    return counts


def false_nf_table(runs: Sequence[LoadedRun]) -> Table:
    """Error sources of false NOT-FOUND on FOUND episodes (paper, Table "false_nf_found"):
    one row per source, one share column per method (rule: ``false_nf_source``)."""
    chosen = [r for r in main_runs(runs) if r.manifest.agent != "oracle"]
    labels = run_labels(chosen)
    counts = [false_nf_counts(r) for r in chosen]
    rows: list[dict[str, object]] = []
    for src in FALSE_NF_SOURCES:
        row: dict[str, object] = {"Error source": src}
        for label, c in zip(labels, counts, strict=True):
            total = sum(c.values())
            row[label] = _cell(_pct(c[src] / total) if total else float("nan"))
        rows.append(row)
    rows.append({"Error source": "False NOT-FOUND episodes",
                 **{label: str(sum(c.values())) for label, c in zip(labels, counts,
                                                                    strict=True)}})
    return Table(pl.DataFrame(rows) if chosen else pl.DataFrame(), _notes(
        chosen, "Shares (%) of each method's decision-level false NOT-FOUND on FOUND "
                f"episodes ({episode_set(0.85)}). Rule: never entered the target room -> "
                "room reaching; entered and observed a viewpoint that sees the target -> "
                "perception/grounding; entered, never saw it -> exploration control."))


def stats_table(runs: Sequence[LoadedRun]) -> pl.DataFrame:
    """The dataset statistics (paper, Table "dataset_stats") of every VLN-NF world the runs
    used (every world when none has a VLN-NF dataset): #Scans, #Pairs, #Instr., #FOUND, #NF
    per split, over the world's VLN-NF episodes (the splits its dataset folder holds)."""
    from harness.dataset.output import STATS_COLUMNS, split_stats

    rows = []
    seen: set[str] = set()
    vlnnf = [r for r in runs if on_vlnnf(r)]
    for r in vlnnf or list(runs):
        label = world_label(r.manifest)
        if label in seen:
            continue
        seen.add(label)
        for split in r.world.splits():
            if vlnnf and not r.world.has_dataset(split):
                continue  # a dataset folder of some splits only: those are its statistics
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
EXTENSION_MODULES: tuple[str, ...] = ("harness.reports.stats", "harness.reports.breakdown", "harness.reports.taxonomy",
                                     "harness.reports.sweep", "harness.reports.plots")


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


#: The note of a table that prints "n/a" in some cell.
NA_NOTE = ("n/a: undefined for that row (Coverage and Len (explore): no episode reached the "
           "target room; REVERIE's metrics: no FOUND episode; a share: nothing to share out).")


def _has_na(df: pl.DataFrame) -> bool:
    return any(_cell(v).startswith("n/a") for row in df.iter_rows() for v in row)


def build_table(spec: TableSpec, runs: Sequence[LoadedRun]) -> Table:
    """The table ``spec`` builds over ``runs``, with ``NA_NOTE`` where a cell is "n/a"."""
    out = spec.builder(runs)
    t = out if isinstance(out, Table) else Table(out)
    if _has_na(t.frame) and NA_NOTE not in t.notes:
        t = Table(t.frame, (*t.notes, NA_NOTE))
    return t


def with_paper(t: Table, runs: Sequence[LoadedRun]) -> Table:
    """The main table with the paper's reported rows beside each method's
    (``harness.reports.paper``), and the note that says what they are."""
    from harness.reports.paper import NOTE, with_paper_rows

    agents = [r.manifest.agent for r in main_runs(runs)]
    return Table(with_paper_rows(t.frame, agents), (*t.notes, NOTE))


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
        write_atomic(path, text.encode("utf-8"))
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


register_table("main", "Comparison with baselines on VLN-NF.", main_table)
register_table("ablation", "Ablation study of ROAM.", ablation_table)
register_table("reverie", "Transfer to feasible-only REVERIE.", reverie_table)
register_table("sensitivity", "Sensitivity to the minimum reference-coverage threshold; each "
               "cell is Reach&Decision SR / REV-SPL (%).", sensitivity_table)
register_table("false-nf", "Error-source decomposition of false NOT-FOUND on FOUND episodes.",
               false_nf_table)
register_table("stats", "Dataset statistics.", stats_table)


def _cell(v: object) -> str:
    if v is None:
        return "n/a"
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


#: LaTeX for the characters that text mode would print wrong or choke on (OT1 prints ">" as
#: an inverted question mark; "--" is an en dash).
_TEX_CHARS = {"\\": "\\textbackslash{}", "&": "\\&", "%": "\\%", "_": "\\_", "#": "\\#",
              "$": "\\$", "{": "\\{", "}": "\\}", "~": "\\textasciitilde{}",
              "^": "\\textasciicircum{}", "<": "$<$", ">": "$>$", "|": "$|$",
              "-": "-{}"}


def _tex(s: str) -> str:
    """Text escaped for LaTeX: ">=" as $\\geq$, "<=" as $\\leq$, every dash kept a hyphen
    ("--llm-cache" stays two hyphens), the special characters escaped."""
    out = []
    i = 0
    while i < len(s):
        two = s[i:i + 2]
        if two in (">=", "<="):
            out.append("$\\geq$" if two == ">=" else "$\\leq$")
            i += 2
            continue
        c = s[i]
        out.append("-" if c == "-" and s[i + 1:i + 2] != "-" else _TEX_CHARS.get(c, c))
        i += 1
    return "".join(out)


#: A table of more columns than this is set across the text width (``table*``) and scaled
#: down to fit it.
WIDE_COLUMNS = 6
#: Characters per line of a stacked LaTeX header (``_tex_stack``).
TEX_HEADER_WIDTH = 7
#: More rows than this make a LaTeX table a ``longtable``, which breaks across pages (a float
#: that tall cannot be placed).
LONG_ROWS = 40


def _tex_stack(lines: Sequence[str], align: str) -> str:
    """``lines`` (escaped) one above the other in one cell (``\\shortstack``, plain LaTeX); a
    line opening with "[" gets ``{}`` first, so the line break does not read it as a skip."""
    if len(lines) == 1:
        return lines[0]
    body = "\\\\".join(("{}" + x) if x.startswith("[") else x for x in lines)
    return f"\\shortstack[{align}]{{{body}}}"


def _tex_header(name: str, align: str) -> str:
    """A column name wrapped at spaces into lines of about ``TEX_HEADER_WIDTH`` characters,
    stacked: the width of a column of short numbers is then the numbers'."""
    import textwrap

    lines = textwrap.wrap(name, TEX_HEADER_WIDTH, break_long_words=False, break_on_hyphens=False)
    return _tex_stack([_tex(x) for x in lines] or [""], align)


def to_latex(df: pl.DataFrame, caption: str = "") -> str:
    """The frame as a booktabs table for a paper (needs ``booktabs``, ``graphicx`` and, for a
    table of more than ``LONG_ROWS`` rows, ``longtable``). Headers are wrapped at spaces and
    stacked, so that a column of short numbers is about as wide as its numbers; a table still
    wider than the text is scaled down to the text width (never up), so it never runs off the
    page. A wide one is a ``table*`` (both columns of a two-column paper); a long one a
    ``longtable`` that breaks across pages, in a smaller font (not scaled: a table of as many
    rows and a long first column, such as the breakdown, can still be wider than one narrow
    column). The caption holds the notes (world, configs, episode set)."""
    aligns = ["l"] * min(2, len(df.columns)) + ["r"] * max(0, len(df.columns) - 2)
    cols = "".join(aligns) or "ll"  # a table of no columns (no runs) still compiles
    head = " & ".join(_tex_header(c, a) for c, a in zip(df.columns, aligns, strict=True))
    rows = [" & ".join(_tex(_cell(v)) for v in row) + " \\\\" for row in df.iter_rows()]
    text = f"\\caption{{{_tex(caption)}}}" if caption else ""
    if len(rows) > LONG_ROWS:
        lines = ["\\begingroup\\scriptsize\\setlength{\\tabcolsep}{2pt}",
                 f"\\begin{{longtable}}{{@{{}}{cols}@{{}}}}"]
        if text:
            lines.append(text + " \\\\")
        lines += ["\\toprule", head + " \\\\", "\\midrule", "\\endhead", "\\bottomrule",
                  "\\endfoot", *rows, "\\end{longtable}", "\\endgroup"]
        return "\n".join(lines) + "\n"
    env = "table*" if len(df.columns) > WIDE_COLUMNS else "table"
    body = ["\\resizebox{\\ifdim\\width>\\textwidth\\textwidth\\else\\width\\fi}{!}{%",
            f"\\begin{{tabular}}{{@{{}}{cols}@{{}}}}", "\\toprule", head + " \\\\",
            "\\midrule", *rows, "\\bottomrule", "\\end{tabular}}"]
    lines = [f"\\begin{{{env}}}[t]", "\\centering", "\\small", "\\setlength{\\tabcolsep}{3pt}",
             *body]
    if text:
        lines.append(text)
    lines.append(f"\\end{{{env}}}")
    return "\n".join(lines) + "\n"


def to_csv(df: pl.DataFrame) -> str:
    """The frame as CSV; an undefined number (NaN) is written "n/a", as in the other
    formats."""
    floats = [c for c, t in df.schema.items() if t.is_float()]
    out = df.with_columns(pl.col(c).fill_nan(None) for c in floats) if floats else df
    return out.write_csv(null_value="n/a")
