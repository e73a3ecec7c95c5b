"""The tau sweep (harness.reports.sweep) and the report's plots (harness.reports.plots): deterministic PNGs,
registered with ``harness tables``; hand-built ROAM runs over the HOUSE (tests/worldkit.py)."""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest
import worldkit as wk
from reportkit import Ep, write_hand_run

from harness.core.errors import HarnessError
from harness.reports import plots
from harness.reports.sweep import sweeps, tau_table
from harness.reports.tables import LoadedRun, load_runs, plot_specs, table_specs, write_outputs

PlotFn = Callable[[Sequence[LoadedRun], Path], list[Path]]

# HOUSE walks from h0 (tests/worldkit.py): into the bedroom to the lamp (b1), the kitchen (k0),
# the living room to L1; the *_nf twins.
WALKS = {"1_2_0": ("h0", "h1", "b0", "b1"), "1_2_0_nf": ("h0", "h1", "b0", "b1"),
         "2_9_0": ("h0", "k0"), "2_9_0_nf": ("h0", "k0"),
         "4_11_0": ("h0", "h1", "L0", "L1"), "4_11_0_nf": ("h0", "h1", "L0", "L1")}


def _run(decisions: dict[str, str]) -> dict[str, Ep]:
    return {k: Ep(WALKS[k], decisions.get(k, "NOT_FOUND")) for k in WALKS}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[LoadedRun]:
    root = wk.write_house(tmp_path_factory.mktemp("house") / "world")
    d = tmp_path_factory.mktemp("runs")
    # A low tau says FOUND everywhere (right on the 3 FOUND episodes); the default says FOUND
    # on two FOUND episodes; a high tau never: right on the 3 NOT-FOUND episodes only.
    all_found = {k: "FOUND" for k in WALKS}
    write_hand_run(d, root, "roam", _run(all_found), agent_config={"tau": 0.5}, run_id="r05")
    write_hand_run(d, root, "roam", _run({"1_2_0": "FOUND", "2_9_0": "FOUND"}),
                   agent_config={"tau": 0.75}, run_id="r075")
    write_hand_run(d, root, "roam", _run({}), agent_config={"tau": 0.9}, run_id="r09")
    # Another model is another sweep (of one point: not in the table or the plot).
    write_hand_run(d, root, "roam", _run({}), agent_config={"tau": 0.6}, run_id="s06",
                   models={"llm": {"backend": "mock", "model": "mock-hasty"}})
    write_hand_run(d, root, "random", _run(all_found), run_id="random")
    return load_runs(d)


def test_sweeps_group_roam_runs_by_everything_but_tau(runs: list[LoadedRun]) -> None:
    found = sweeps(runs)
    assert [[t for t, _ in s.points] for s in found] == [[0.5, 0.75, 0.9], [0.6]]
    assert "mock-hasty" in found[1].name and "mock-hasty" not in found[0].name
    assert [len(s.points) for s in sweeps(runs, min_points=2)] == [3]


def test_tau_table_values(runs: list[LoadedRun]) -> None:
    df = tau_table(runs)
    assert df["tau"].to_list() == ["0.5", "0.75", "0.9"]
    # Every walk reaches its room: Reach SR 100. R&D SR: 3/6, 5/6 (2 FOUND + 3 NF right),
    # 3/6 (the NF ones).
    assert df["Reach SR"].to_list() == [100.0] * 3
    assert df["Reach&Decision SR"].to_list() == [50.0, 83.3, 50.0]
    assert df["Episodes"].to_list() == [6] * 3


def test_two_runs_at_one_tau_of_a_sweep_are_an_error(runs: list[LoadedRun]) -> None:
    with pytest.raises(HarnessError, match=r"tau=0\.5: r05, r05"):
        sweeps([runs[0], runs[0]])


def _png_chunks(data: bytes) -> list[bytes]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    out, i = [], 8
    while i < len(data):
        (n,) = struct.unpack(">I", data[i:i + 4])
        out.append(data[i + 4:i + 8])
        i += 12 + n
    return out


def _size(data: bytes) -> tuple[int, int]:
    w, h = struct.unpack(">II", data[16:24])
    return w, h


@pytest.mark.parametrize("builder", [plots.coverage_vs_length, plots.rev_spl_intervals,
                                     plots.tau_sweep])
def test_plots_are_byte_identical_pngs_without_metadata(runs: list[LoadedRun], tmp_path: Path,
                                                        builder: PlotFn) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (a,) = builder(runs, tmp_path / "a")
    (b,) = builder(runs, tmp_path / "b")
    assert a.name == b.name and a.parent != b.parent
    data = a.read_bytes()
    assert data == b.read_bytes()
    chunks = _png_chunks(data)
    assert chunks[0] == b"IHDR" and chunks[-1] == b"IEND"
    assert not {b"tEXt", b"iTXt", b"zTXt", b"tIME"} & set(chunks)
    assert _size(data)[0] == round(plots.WIDTH_IN * plots.DPI)
    # Nothing half-written is left beside it.
    assert [p.name for p in a.parent.iterdir()] == [a.name]


def test_plots_of_no_runs_still_render(tmp_path: Path) -> None:
    for builder in (plots.coverage_vs_length, plots.rev_spl_intervals, plots.tau_sweep):
        (p,) = builder([], tmp_path)
        assert p.read_bytes()[:4] == b"\x89PNG"


def test_the_report_is_registered_with_harness_tables(runs: list[LoadedRun],
                                                      tmp_path: Path) -> None:
    names = {s.name for s in table_specs()}
    assert {"ci", "paired", "breakdown", "taxonomy", "tau"} <= names
    assert {"coverage-vs-length", "rev-spl", "tau-sweep"} <= {s.name for s in plot_specs()}
    written = write_outputs(runs, tmp_path, ["tau", "tau-sweep"])
    assert [p.name for p in written["tau-sweep"]] == ["tau-sweep.png"]
    md = (tmp_path / "tau.md").read_text()
    assert [line.split(" | ")[1] for line in md.splitlines()[2:5]] == ["0.5", "0.75", "0.9"]


def test_every_text_fits_inside_its_figure_and_sanity_runs_are_lines(
        tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    """Each plot rendered over runs with long labels (configs, models): no text artist
    (tick labels, axis labels, title, legend) reaches outside the figure, and in rev-spl the
    oracle and the random walk are reference lines, not bars beside the agents'."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.text import Text

    root = wk.write_house(tmp_path_factory.mktemp("house-long") / "world")
    d = tmp_path_factory.mktemp("runs-long")
    found = {k: "FOUND" for k in WALKS}
    write_hand_run(d, root, "oracle", _run(found), run_id="oracle1")
    write_hand_run(d, root, "random", _run({}), run_id="random1")
    for i, model in enumerate(("mock-careful-" + "with-a-very-long-model-name-" * 4, "mock-hasty")):
        write_hand_run(d, root, "roam", _run({"1_2_0": "FOUND"}), run_id=f"roam{i}",
                       agent_config={"tau": 0.5 + i / 10, "max_iterations": 70 + i,
                                     "explore_budget": 30 + i},
                       models={"llm": {"backend": "mock", "model": model}})
    loaded = load_runs(d)
    figures = {}

    def capture(path: Path, draw: Callable[[], object]) -> Path:
        figures[path.name] = draw()
        return path

    monkeypatch.setattr(plots, "_render", capture)
    for spec in plot_specs():
        spec.builder(loaded, tmp_path)
    assert {"rev-spl.png", "coverage-vs-length.png", "tau-sweep.png"} <= set(figures)
    for name, fig in figures.items():
        canvas = FigureCanvasAgg(fig)  # type: ignore[arg-type]
        canvas.draw()
        renderer = canvas.get_renderer()
        box = fig.bbox  # type: ignore[attr-defined]
        # what is drawn: every visible artist, tick labels of the ticks in view only
        drawn = fig.get_tightbbox(renderer).transformed(  # type: ignore[attr-defined]
            fig.dpi_scale_trans)  # type: ignore[attr-defined]
        assert (drawn.x0 >= box.x0 - 1 and drawn.y0 >= box.y0 - 1 and drawn.x1 <= box.x1 + 1
                and drawn.y1 <= box.y1 + 1), (name, drawn, box)
        assert fig.findobj(Text)  # type: ignore[attr-defined]
    ax = figures["rev-spl.png"].axes[0]  # type: ignore[attr-defined]
    assert len(ax.patches) == 2  # the two ROAM runs' bars
    assert len(ax.get_lines()) >= 2 and any("Oracle" in t.get_text()
                                            for t in ax.get_legend().get_texts())


def test_a_legend_of_many_runs_covers_neither_the_points_nor_the_title(
        tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    """Real data's suite has about 25 runs in coverage-vs-length.png: the legend lies outside
    the axes, inside the figure, clear of the title, and run 11 is told from run 1 by its
    marker although the 10 colours repeat. The same for tau-sweep.png's legend of 6 sweeps."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    root = wk.write_house(tmp_path_factory.mktemp("house-many") / "world")
    d = tmp_path_factory.mktemp("runs-many")
    for i in range(6):  # 6 models, each a sweep of two taus: 12 runs
        for tau in (0.5, 0.8):
            write_hand_run(d, root, "roam", _run({"1_2_0": "FOUND"}), run_id=f"roam{i}-{tau}",
                           agent_config={"tau": tau},
                           models={"llm": {"backend": "mock", "model": f"mock-model-{i}"}})
    figures = {}

    def capture(path: Path, draw: Callable[[], object]) -> Path:
        figures[path.name] = draw()
        return path

    monkeypatch.setattr(plots, "_render", capture)
    loaded = load_runs(d)
    plots.coverage_vs_length(loaded, tmp_path)
    plots.tau_sweep(loaded, tmp_path)
    for name, entries in (("coverage-vs-length.png", 12), ("tau-sweep.png", 12)):
        fig = figures[name]
        canvas = FigureCanvasAgg(fig)  # type: ignore[arg-type]
        canvas.draw()
        renderer = canvas.get_renderer()
        (ax,) = fig.axes  # type: ignore[attr-defined]
        (legend,) = fig.legends  # type: ignore[attr-defined]
        assert len(legend.get_texts()) == entries, name
        leg = legend.get_window_extent(renderer)
        axes_box = ax.get_window_extent(renderer)
        title = ax.title.get_window_extent(renderer)
        box = fig.bbox  # type: ignore[attr-defined]
        assert box.x0 - 1 <= leg.x0 and leg.x1 <= box.x1 + 1, name
        assert box.y0 - 1 <= leg.y0 and leg.y1 <= box.y1 + 1, name
        assert not leg.overlaps(axes_box) and not leg.overlaps(title), name
        assert axes_box.height > 0.3 * box.height, name  # the legend did not squeeze the axes
    ax = figures["coverage-vs-length.png"].axes[0]  # type: ignore[attr-defined]
    markers = [c.lines[0].get_marker() for c in ax.containers]  # each run's errorbar point
    assert markers[0] != markers[10] and markers[0] == markers[9]
