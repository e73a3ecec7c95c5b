"""The table / plot registry of ``harness.tables``: how another module adds an output, and
what ``write_outputs`` writes."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import polars as pl
import pytest

from harness import tables as T
from harness.errors import HarnessError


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
    assert names[:4] == ["main", "sensitivity", "reverie", "stats"]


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
