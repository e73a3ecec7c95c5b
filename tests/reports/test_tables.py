"""The table / plot registry of ``harness.reports.tables``: how another module adds an output, and
what ``write_outputs`` writes."""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

import polars as pl
import pytest
from where import REPO

from harness.core.errors import HarnessError
from harness.reports import tables as T


@pytest.fixture
def registry() -> Iterator[None]:
    """Registrations made by a test are undone after it."""
    tables, plots = dict(T._REGISTRY.tables), dict(T._REGISTRY.plots)
    yield
    T._REGISTRY.tables.clear()
    T._REGISTRY.tables.update(tables)
    T._REGISTRY.plots.clear()
    T._REGISTRY.plots.update(plots)


def test_builtin_tables_are_registered_in_order() -> None:
    names = [s.name for s in T.table_specs()]
    assert names[:6] == ["main", "ablation", "reverie", "sensitivity", "false-nf", "stats"]


def test_a_registered_table_and_plot_are_written(registry: None, tmp_path: Path) -> None:
    def count(runs: Sequence[T.LoadedRun]) -> T.Table:
        return T.Table(pl.DataFrame({"Runs": [len(runs)], "Name": ["a_b"]}),
                       notes=("Covers every episode.",))

    def plot(runs: Sequence[T.LoadedRun], out: Path) -> list[Path]:
        p = out / "count.png"
        p.write_bytes(b"png")
        return [p]

    T.register_table("count", "Run count.", count)
    T.register_plot("count-plot", plot)
    assert [s.name for s in T.table_specs()][-1] == "count"
    written = T.write_outputs([], tmp_path, ["count", "count-plot"])
    assert sorted(p.name for p in written["count"]) == ["count.csv", "count.md", "count.tex"]
    assert written["count-plot"] == [tmp_path / "count.png"]
    assert (tmp_path / "count.csv").read_text() == "Runs,Name\n0,a_b\n"
    md = (tmp_path / "count.md").read_text()
    assert md.startswith("| Runs | Name |\n|---|---|\n| 0 | a_b |\n")
    assert md.endswith("\nCovers every episode.\n")
    tex = (tmp_path / "count.tex").read_text()
    assert "\\toprule" in tex and "0 & a\\_b \\\\" in tex
    assert "\\caption{Run count. Covers every episode.}" in tex
    # No temporary file is left beside the outputs.
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "count.csv", "count.md", "count.png", "count.tex"]


def test_a_name_registered_twice_or_unknown_is_an_error(registry: None, tmp_path: Path) -> None:
    T.register_table("twice", "x", lambda runs: pl.DataFrame({"a": [1]}))
    with pytest.raises(HarnessError, match="'twice' is registered twice"):
        T.register_table("twice", "y", lambda runs: pl.DataFrame({"a": [2]}))
    with pytest.raises(HarnessError, match="unknown table or plot 'nope'"):
        T.write_outputs([], tmp_path, ["nope"])


# ---- tables over hand-made runs on the HOUSE world (tests/worldkit.py) -----------------------


import worldkit as wk  # noqa: E402

from harness.runtime.records import EpisodeRecord, read_manifest, read_records, write_run  # noqa: E402
from harness.runtime.replay import ReplayConfig, replay  # noqa: E402
from harness.runtime.trace import StepRecord, steps_to_json  # noqa: E402
from harness.world import World  # noqa: E402


def _trace(*vps: str, last: str) -> str:
    """A per-step record: one step per viewpoint, moves between them, ``last`` at the end."""
    steps = [StepRecord(i, v, f"move {vps[i + 1]}" if i + 1 < len(vps) else last)
             for i, v in enumerate(vps)]
    return steps_to_json(steps)


def _rec(iid: str, vps: tuple[str, ...], decision: str | None, trace: bool = True
         ) -> EpisodeRecord:
    last = {"FOUND": "found -", "NOT_FOUND": "not_found", None: "-"}[decision]
    return EpisodeRecord(iid, vps, decision or "BUDGET", decision, None, len(vps) - 1,
                         trace=_trace(*vps, last=last) if trace else "[]")


@pytest.fixture
def house(tmp_path: Path) -> tuple[Path, Path]:
    root = wk.write_house(tmp_path / "world")
    runs = tmp_path / "runs"
    replay(World(root, "reverie"), ReplayConfig(split="val_unseen", source="reverie",
                                                root=str(root)), "oracle", {}, runs,
           progress=False)
    return root, runs


def _retag(runs: Path, run_id: str, records: list[EpisodeRecord], **manifest: object) -> None:
    """A copy of the oracle's run under ``run_id`` with other records / manifest fields."""
    src = next(p for p in runs.iterdir() if p.name.startswith("oracle-"))
    m = dataclasses.replace(read_manifest(src), run_id=run_id, **manifest)  # type: ignore
    write_run(runs / run_id, m, records)


def test_false_nf_attribution_by_hand(house: tuple[Path, Path]) -> None:
    root, _ = house
    w = World(root, "reverie")
    eps = {e.instr_id: e for e in w.episodes("val_unseen")}
    scan = w.scan("house1")
    # 1_2_0: FOUND, target 2 (lamp) in the bedroom {b0, b1, b2, b3}, visible only from b1.
    ep = eps["1_2_0"]
    src = T.false_nf_source
    assert src(ep, _rec("1_2_0", ("h0", "h1"), "NOT_FOUND"), scan) == "Room-reaching failure"
    assert src(ep, _rec("1_2_0", ("h0", "h1", "b0", "b1"), "NOT_FOUND"), scan) == \
        "Perception/grounding uncertainty"
    assert src(ep, _rec("1_2_0", ("h0", "h1", "b0", "b3"), "NOT_FOUND"), scan) == \
        "Exploration-control failure"
    # Without per-step records the trajectory is what the agent observed.
    assert src(ep, _rec("1_2_0", ("h0", "h1", "b0", "b1"), "NOT_FOUND", trace=False),
               scan) == "Perception/grounding uncertainty"
    # Not a false NOT-FOUND: a FOUND decision, no decision, or the NF twin's correct NOT-FOUND.
    assert src(ep, _rec("1_2_0", ("h0", "h1", "b0", "b1"), "FOUND"), scan) is None
    assert src(ep, _rec("1_2_0", ("h0", "h1"), None), scan) is None
    assert src(eps["1_2_0_nf"], _rec("1_2_0_nf", ("h0", "h1"), "NOT_FOUND"), scan) is None


def test_false_nf_table_counts_from_the_records(house: tuple[Path, Path]) -> None:
    _, runs = house
    oracle = {r.instr_id: r for r in read_records(next(runs.iterdir()))}
    mine = dict(oracle)
    # Three false NOT-FOUNDs, one per source: 1_2_0 stops in the hallway; 2_9_0 stands at k0,
    # which sees the fridge (9); 4_11_0 enters the lounge at L0 and goes to L2, never L1 (11).
    mine["1_2_0"] = _rec("1_2_0", ("h0", "h1"), "NOT_FOUND")
    mine["2_9_0"] = _rec("2_9_0", ("h0", "k0"), "NOT_FOUND")
    mine["4_11_0"] = _rec("4_11_0", ("h0", "h1", "L0", "L2"), "NOT_FOUND")
    _retag(runs, "random-val_unseen-0000000000", list(mine.values()), agent="random",
           agent_config={})
    runs_loaded = T.load_runs(runs)
    t = T.false_nf_table(runs_loaded)
    # The oracle is left out (it never errs); one column for the edited run.
    assert t.frame.columns == ["Error source", "Random walk"]
    assert t.frame.rows() == [("Room-reaching failure", "33.3"),
                              ("Perception/grounding uncertainty", "33.3"),
                              ("Exploration-control failure", "33.3"),
                              ("False NOT-FOUND episodes", "3")]
    md = T.render_markdown(t)
    assert "| Exploration-control failure | 33.3 |" in md and "| False NOT-FOUND episodes | 3 |" in md


def test_roam_variants_go_to_the_ablation_table_not_main(house: tuple[Path, Path]) -> None:
    from harness.runtime.replay import resolved_agent_config

    _, runs = house
    recs = read_records(next(runs.iterdir()))
    models = {"llm": {"backend": "mock", "model": "mock-llm-v1"}}
    for i, (values, _tag) in enumerate([({}, "full"), ({"stages": "single", "use_free": False,
                                                      "explore_budget": 30,
                                                      "max_iterations": 60}, "single"),
                                       ({"use_free": False}, "no-free"),
                                       ({"tau": 0.5}, "tau")]):
        _retag(runs, f"roam-val_unseen-{i:010d}", recs, agent="roam", models=models,
               agent_config=resolved_agent_config("roam", values))
    loaded = T.load_runs(runs)
    main = T.main_table(loaded)
    # Main: the oracle and ROAM's full method only (the variants have their own tables).
    assert main.frame["Method"].to_list() == ["Oracle (reference paths)", "ROAM (mock-llm-v1)"]
    assert main.notes[0] == ("Episodes: episodes with reference coverage >= 0.85 (filter on "
                             "both protocols) of each run's split.")
    abl = T.ablation_table(loaded)
    # Paper order (1) single, (2) no FREE, (3) full; the tau point is in none of them.
    assert abl.frame.select("#", "2 Stage", "FREE", "LLM").rows() == [
        ("(1)", "no", "no", "mock-llm-v1"), ("(2)", "yes", "no", "mock-llm-v1"),
        ("(3)", "yes", "yes", "mock-llm-v1")]
    # The same (oracle) trajectories under each config: the oracle's REV-SPL 20/21 = 95.2.
    assert abl.frame["REV-SPL"].to_list() == [95.2, 95.2, 95.2]
    # each row number's config is a note of its own; no "[n]" note that no row names
    assert [n for n in abl.notes if n.startswith(("(", "["))] == [
        "(1) explore_budget=30, max_iterations=60, stages=single, use_free=False.",
        "(2) use_free=False.", "(3) defaults."]
    note = T.inputs_note(loaded)
    assert "LLM: mock-llm-v1 (mock LLMs: deterministic stand-ins, not real models)." in note
    assert "VLN-NF dataset: pairs from vlnnf (no build manifest)." in note


def test_reverie_table_scores_every_reverie_episode(tmp_path: Path) -> None:
    # A world without a VLN-NF dataset: the transfer table covers REVERIE's own episodes, and
    # says it applies no coverage filter (every HOUSE episode with a reference passes 0.85
    # anyway; that the default applies none is tested in test_score).
    root = wk.write_house(tmp_path / "world", with_vlnnf=False)
    runs = tmp_path / "runs"
    replay(World(root, "reverie"), ReplayConfig(split="val_unseen", source="reverie",
                                                root=str(root), threshold=None), "oracle", {},
           runs, progress=False)
    loaded = T.load_runs(runs)
    assert T.main_table(loaded).frame.is_empty()
    t = T.reverie_table(loaded)
    # Five instructions; 3_5_0 has no reference (its room has no objects).
    assert t.frame.select("Episodes", "Without reference", "Reach SR").rows() == [(4, 1, 100.0)]
    assert t.notes[0].startswith("Episodes: every episode (no reference-coverage filter)")


def test_stats_of_a_dataset_folder_with_one_split(tmp_path: Path) -> None:
    # A --dataset folder with val_unseen only: its statistics, no error for the other splits.
    root = wk.write_house(tmp_path / "world", with_vlnnf=False)
    ds = tmp_path / "ds"
    wk.write_json(ds / "VLNNF_val_unseen.json", wk.HOUSE_VLNNF)
    runs = tmp_path / "runs"
    replay(World(root, "reverie", dataset=ds),
           ReplayConfig(split="val_unseen", source="reverie", root=str(root), dataset=str(ds)),
           "oracle", {}, runs, progress=False)
    t = T.stats_table(T.load_runs(runs))
    assert t["Split"].to_list() == ["Val-unseen"]
    assert t["#Instr."].to_list() == [len(wk.HOUSE_VLNNF)]


def test_every_cell_is_a_number_or_says_n_a_and_configs_are_notes(
        house: tuple[Path, Path]) -> None:
    """Runs of several configs and one whose walks never reach a target room (its Coverage
    is undefined): every registered table's cells are numbers or text without None / nan,
    method names are short, and each config is a numbered note."""
    from harness.runtime.replay import resolved_agent_config

    _, runs = house
    recs = read_records(next(runs.iterdir()))
    stay = [dataclasses.replace(r, trajectory=r.trajectory[:1], steps=0, decision="NOT_FOUND",
                                outcome="NOT_FOUND", trace=_trace(r.trajectory[0],
                                                                  last="not_found"))
            for r in recs]
    models = {"llm": {"backend": "mock", "model": "mock-llm-v1"}}
    for i, (values, records) in enumerate([({}, recs), ({"tau": 0.5}, stay),
                                           ({"use_free": False}, recs)]):
        _retag(runs, f"roam-val_unseen-{i:010d}", records, agent="roam", models=models,
               agent_config=resolved_agent_config("roam", values))
    _retag(runs, "navgpt-val_unseen-0000000001", stay, agent="navgpt", models=models,
           agent_config=resolved_agent_config("navgpt", {"max_iterations": 7}))
    loaded = T.load_runs(runs)
    for spec in T.table_specs():
        t = T.build_table(spec, loaded)
        for row in t.frame.iter_rows():
            for cell in row:
                assert cell is not None, spec.name  # NaN (a float) is an undefined number
        tex = T.to_latex(t.frame)
        cells = [T.to_markdown(t.frame), T.to_csv(t.frame),
                 tex[tex.find("\\midrule"):tex.find("\\bottomrule")]]  # no notes: cells
        for text in cells:
            words = set(re.findall(r"[a-z]+", text.lower()))
            assert not words & {"none", "nan", "null"}, (spec.name, text)
    main = T.main_table(loaded)
    assert "World" not in main.frame.columns and "Split" not in main.frame.columns
    assert main.frame["Method"].to_list() == [
        "Oracle (reference paths)", "NavGPT (mock-llm-v1) [1]", "ROAM (mock-llm-v1)"]
    assert "[1] max_iterations=7." in main.notes
    assert any(n.startswith("Runs on reverie:world, split val_unseen.") for n in main.notes)
    nav = main.frame.row(1, named=True)
    assert math.isnan(nav["Coverage"])  # undefined, printed as n/a
    assert "| n/a |" in T.to_markdown(main.frame)
    # and the table says why a cell is n/a; a table without one does not
    built = {spec.name: T.build_table(spec, loaded) for spec in T.table_specs()}
    assert T.NA_NOTE in built["main"].notes
    for name, t in built.items():
        assert (T.NA_NOTE in t.notes) == ("n/a" in T.to_markdown(t.frame)), name
    sens = T.sensitivity_table(loaded)
    assert sens.frame.null_count().sum_horizontal().item() == 0


@pytest.mark.skipif(shutil.which("pdflatex") is None,
                    reason="pdflatex is not installed (.ci/run installs it where it can)")
def test_every_latex_table_compiles_without_an_overfull_box(house: tuple[Path, Path],
                                                            tmp_path: Path) -> None:
    """Each .tex, \\input into a one-column article with booktabs and graphicx, compiles
    with pdflatex without an error or an overfull box (a wide table is scaled to fit), and
    its caption's ">=" is math, not OT1's inverted question mark."""
    import subprocess

    from harness.runtime.replay import resolved_agent_config

    _, runs = house
    recs = read_records(next(runs.iterdir()))
    models = {"llm": {"backend": "mock", "model": "mock-llm-v1"}}
    _retag(runs, "roam-val_unseen-0000000001", recs, agent="roam", models=models,
           agent_config=resolved_agent_config("roam", {"use_free": False}))
    out = tmp_path / "tables"
    T.write_outputs(T.load_runs(runs), out, [s.name for s in T.table_specs()])
    for tex in sorted(out.glob("*.tex")):
        assert ">=" not in tex.read_text()
        doc = tmp_path / f"doc-{tex.stem}.tex"
        doc.write_text("\\documentclass{article}\\usepackage{booktabs}\\usepackage{graphicx}"
                       "\\usepackage{longtable}"
                       f"\\begin{{document}}\\input{{{tex}}}\\end{{document}}\n")
        res = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error",
                              doc.name], cwd=tmp_path, capture_output=True, text=True,
                             timeout=120)
        log = (tmp_path / f"doc-{tex.stem}.log").read_text(errors="replace")
        assert res.returncode == 0, (tex.name, res.stdout[-2000:])
        assert "Overfull" not in log, (tex.name, [ln for ln in log.splitlines()
                                                  if "Overfull" in ln])
        assert "Float too large" not in log, tex.name


@pytest.mark.skipif(shutil.which("pdflatex") is None,
                    reason="pdflatex is not installed (.ci/run installs it where it can)")
def test_a_long_latex_table_breaks_across_pages_and_headers_stack(tmp_path: Path) -> None:
    """A table of more rows than a page holds (the breakdown on real data has 600) is a
    longtable, which pdflatex breaks across pages, where a float that tall would not be
    placed; a multi-word header is stacked at spaces, never inside a word."""
    import subprocess

    df = pl.DataFrame({"Method": [f"run {k}" for k in range(T.LONG_ROWS * 3)],
                       "Split by": ["room type"] * (T.LONG_ROWS * 3),
                       "Reach&Decision SR": [float(k) for k in range(T.LONG_ROWS * 3)]})
    tex = T.to_latex(df, caption="A long one: Reach SR >= 0.85.")
    assert "\\begin{longtable}" in tex and "\\resizebox" not in tex
    assert "\\shortstack[r]{Reach\\&Decision\\\\SR}" in tex
    short = T.to_latex(df.head(3))
    assert "\\begin{table}" in short and "longtable" not in short
    doc = tmp_path / "doc.tex"
    doc.write_text("\\documentclass{article}\\usepackage{booktabs}\\usepackage{graphicx}"
                   "\\usepackage{longtable}\\begin{document}" + tex + "\\end{document}\n")
    res = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", doc.name],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    log = (tmp_path / "doc.log").read_text(errors="replace")
    assert res.returncode == 0, res.stdout[-2000:]
    assert "Overfull" not in log and "Float too large" not in log
    assert re.search(r"Output written on doc\.pdf \(([2-9]|\d\d+) pages", log), log[-500:]


PAPER = REPO.parent / "shared" / "paper" / "vln-nf.tex"


@pytest.mark.skipif(not PAPER.is_file(), reason="the paper's source (../shared/paper) is absent")
def test_the_papers_rows_are_its_table_as_written() -> None:
    """harness.reports.paper's figures against the paper's LaTeX, read here apart: each row of
    table:baseline, \\% and \\textbf stripped."""
    from harness.reports.paper import MAIN

    tex = PAPER.read_text()
    table = tex[:tex.index("\\label{table:baseline}")]
    table = table[table.rindex("\\begin{tabular}"):table.rindex("\\end{tabular}")]
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.rstrip("\\ ").split("&")]
        if len(cells) != 9 or cells[0] == "Setting":
            continue
        nums = [float(re.sub(r"\\textbf\{|\}|\\%|%", "", c)) for c in cells[2:]]
        name = re.sub(r"\\OurModel\{\} \(Ours\)", "ROAM", cells[1])
        rows[name] = tuple(nums)
    want = {name: tuple(values) for agent in MAIN.values() for name, *values in agent}
    assert rows == want


def test_paper_rows_sit_beside_their_methods(house: tuple[Path, Path]) -> None:
    from click.testing import CliRunner

    from harness.cli.main import main as cli

    _, runs = house
    res = CliRunner().invoke(cli, ["tables", "--runs-dir", str(runs), "--table", "main",
                                   "--paper"])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("| ")]
    assert [ln.split("|")[2].strip() for ln in lines[1:]] == ["Oracle (reference paths)"]
    recs = read_records(next(runs.iterdir()))
    models = {"llm": {"backend": "mock", "model": "mock-llm-v1"}}
    from harness.runtime.replay import resolved_agent_config

    _retag(runs, "roam-val_unseen-0000000001", recs, agent="roam", models=models,
           agent_config=resolved_agent_config("roam", {}))
    res = CliRunner().invoke(cli, ["tables", "--runs-dir", str(runs), "--table", "main",
                                   "--paper"])
    lines = [ln for ln in res.output.splitlines() if ln.startswith("| ")]
    methods = [ln.split("|")[2].strip() for ln in lines[1:]]
    assert methods == ["Oracle (reference paths)", "ROAM (mock-llm-v1)",
                       "ROAM-GPT-3.5 (paper, Table 2)", "ROAM-GPT-4o (paper, Table 2)"]
    gpt35 = [c.strip() for c in lines[3].split("|")[1:-1]]
    assert gpt35[2:] == ["n/a", "n/a", "82.1", "11.2", "9.9", "58.6", "37.6", "44.1", "6.1"]
    assert "not computed here" in res.output


def test_each_main_column_holds_its_own_metric(house: tuple[Path, Path]) -> None:
    """A run whose metrics all differ (the oracle's walks on some episodes, staying at the
    start on others): each column of its main-table row is the metric it names, worked out
    from the run's scores, so two swapped columns fail."""
    _, runs = house
    recs = read_records(next(runs.iterdir()))
    def vary(k: int, r: EpisodeRecord) -> EpisodeRecord:
        t = r.trajectory
        if k % 3 == 1 or len(t) < 2:  # stays at the start
            return dataclasses.replace(r, trajectory=t[:1], steps=0, decision="NOT_FOUND",
                                       outcome="NOT_FOUND", trace=_trace(t[0], last="not_found"))
        if k % 3 == 0:  # a detour first: longer than the reference
            walk = (t[0], t[1], t[0], *t[1:])
            return dataclasses.replace(r, trajectory=walk, steps=len(walk) - 1,
                                       trace=_trace(*walk, last="found -"))
        flip = "NOT_FOUND" if r.decision == "FOUND" else "FOUND"  # the wrong decision
        return dataclasses.replace(r, decision=flip, outcome=flip)

    mixed = [vary(k, r) for k, r in enumerate(recs)]
    _retag(runs, "random-val_unseen-0000000001", mixed, agent="random")
    loaded = T.load_runs(runs)
    run = next(r for r in loaded if r.manifest.agent == "random")
    scores = run.scored.scores

    def mean(name: str, pool: object = None) -> float:
        got = [getattr(s, name) for s in (pool if pool is not None else scores)]
        return sum(got) / len(got)

    reached = [s for s in scores if s.reached]
    want = {"Coverage": round(100 * mean("coverage", reached), 1),
            "Len (reach)": round(mean("len_reach"), 1),
            "Len (explore)": round(mean("len_explore", reached), 1),
            "Reach SR": round(100 * mean("reached"), 1),
            "Reach&Decision SR": round(100 * mean("rd_success"), 1),
            "Reach SPL": round(100 * mean("reach_spl"), 1),
            "REV-SPL": round(100 * mean("rev_spl"), 1)}
    rates = ["Coverage", "Reach SR", "Reach&Decision SR", "Reach SPL", "REV-SPL"]
    assert len({want[c] for c in rates}) == len(rates)  # distinct: a swap would show
    assert want["Len (reach)"] != want["Len (explore)"]
    row = next(x for x in T.main_table(loaded).frame.iter_rows(named=True)
               if x["Method"] == "Random walk")
    assert {c: row[c] for c in want} == want


@pytest.mark.parametrize(("agent", "key", "preferred", "fallback"), [
    ("mapgpt", "mode", "image", "text"),
    ("navgpt", "observation", "summaries", "nearest-caption")])
def test_an_option_the_data_settled_to_a_fallback_is_a_note(
        agent: str, key: str, preferred: str, fallback: str) -> None:
    """The paper's MapGPT reads images and its NavGPT the per-direction summaries; where the
    data lacks them the default falls back, and the row says which option it ran with. The
    preferred choice is no note, and a user's explicit choice is a note as before."""
    from harness.runtime.records import FORMAT_VERSION, RunManifest

    def manifest(value: str, settled: bool) -> RunManifest:
        return RunManifest(format_version=FORMAT_VERSION, run_id="r", agent=agent,
                           agent_config={key: value}, config={"split": "val_unseen"},
                           config_hash="h", data_version="d", code_version="c", episodes=0,
                           outcomes={}, models={},
                           inputs={"settled": {key: value}} if settled else {})

    assert T._changed_config(manifest(preferred, True)) == {}
    assert T._changed_config(manifest(fallback, True)) == {
        key: f"{fallback} (fallback: what the default needs is not cached)"}
    assert T._changed_config(manifest(fallback, False)) == {key: fallback}
