"""Metric breakdowns by protocol, target room type and reference-length bucket (harness.reports.breakdown),
on hand-built results over the HOUSE (tests/worldkit.py).

HOUSE episodes, worked out by hand from its comments: 1_2_0(+_nf): coverage protocol, bedroom,
reference 7 + 6 = 13 m; 2_9_0(+_nf): landmark-cued (localized), kitchen, 4 + 3 = 7 m; 4_11_0(+_nf):
coverage protocol, living room, 6 + 3 = 9 m.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import worldkit as wk
from reportkit import Ep, write_hand_run

from harness.reports.breakdown import breakdown_table, length_bucket, length_buckets
from harness.reports.tables import load_runs


def test_length_buckets() -> None:
    assert length_buckets() == ["< 10 m", "10-20 m", ">= 20 m"]
    assert [length_bucket(x) for x in (0.0, 9.99, 10.0, 19.99, 20.0, 55.0)] == [
        "< 10 m", "< 10 m", "10-20 m", "10-20 m", ">= 20 m", ">= 20 m"]
    assert length_bucket(5.0, (4.0,)) == ">= 4 m"


@pytest.fixture(scope="module")
def run_table(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], dict]:
    root = wk.write_house(tmp_path_factory.mktemp("house") / "world")
    runs = tmp_path_factory.mktemp("runs")
    write_hand_run(runs, root, "random", {
        "1_2_0": Ep(("h0", "h1", "b0", "b1"), "FOUND"),     # reached, right
        "1_2_0_nf": Ep(("h0", "k0"), "NOT_FOUND"),          # never in the bedroom
        "2_9_0": Ep(("h0", "k0"), "FOUND"),                 # reached, right
        "2_9_0_nf": Ep(("h0", "k0"), "FOUND"),              # reached, wrong
        "4_11_0": Ep(("h0", "h1", "L0", "L1"), "FOUND"),    # reached, right
        "4_11_0_nf": Ep(("h0", "h1"), "NOT_FOUND"),         # never in the living room
    })
    df = breakdown_table(load_runs(runs))
    return {(r["Split by"], r["Group"]): r for r in df.iter_rows(named=True)}


def test_groups_and_their_episode_counts(run_table: dict[tuple[str, str], dict]) -> None:
    assert {k: v["Episodes"] for k, v in run_table.items()} == {
        ("protocol", "landmark-cued"): 2, ("protocol", "coverage"): 4,
        ("room type", "bedroom"): 2, ("room type", "kitchen"): 2,
        ("room type", "living room"): 2,
        ("reference length", "< 10 m"): 4, ("reference length", "10-20 m"): 2}
    # Groups in their stated order.
    assert list(run_table) == [
        ("protocol", "landmark-cued"), ("protocol", "coverage"), ("room type", "bedroom"),
        ("room type", "kitchen"), ("room type", "living room"),
        ("reference length", "< 10 m"), ("reference length", "10-20 m")]


@pytest.mark.parametrize(("key", "reach", "rd"), [
    (("protocol", "landmark-cued"), 100.0, 50.0),
    (("protocol", "coverage"), 50.0, 50.0),
    (("room type", "bedroom"), 50.0, 50.0),
    (("room type", "kitchen"), 100.0, 50.0),
    (("room type", "living room"), 50.0, 50.0),
    (("reference length", "< 10 m"), 75.0, 50.0),
    (("reference length", "10-20 m"), 50.0, 50.0),
])
def test_group_rates(run_table: dict[tuple[str, str], dict], key: tuple[str, str],
                     reach: float, rd: float) -> None:
    row = run_table[key]
    assert row["Reach SR"] == reach
    assert row["Reach&Decision SR"] == rd


def test_subset_metrics_are_over_the_groups_reaching_episodes(
        run_table: dict[tuple[str, str], dict]) -> None:
    # Kitchen: both episodes stop at k0, which sees the kitchen's only object: C = 1, p = 0.
    kitchen = run_table[("room type", "kitchen")]
    assert kitchen["Coverage"] == 100.0 and kitchen["Len (explore)"] == 0.0
    # Bedroom: only 1_2_0 reached; its in-room walk b0 b1 (2 m) sees {1, 2} of 4 objects.
    bedroom = run_table[("room type", "bedroom")]
    assert bedroom["Coverage"] == 50.0 and bedroom["Len (explore)"] == 2.0
    # Reach lengths: 1_2_0's h0 h1 b0 = 7 m; 1_2_0_nf's h0 k0 never enters: its whole 4 m.
    assert bedroom["Len (reach)"] == 5.5


def test_real_replays_through_harness_tables(small_world: Path, tmp_path: Path) -> None:
    """Oracle and random replays on the small fixture world, then ``harness tables --out``:
    every report table and plot is written; the oracle reaches every room in every group."""
    from click.testing import CliRunner

    from harness.cli.main import main

    runs = tmp_path / "runs"
    for agent in ("oracle", "random"):
        r = CliRunner().invoke(main, ["replay", "--agent", agent, "--root", str(small_world),
                                      "--runs-dir", str(runs)])
        assert r.exit_code == 0, r.output
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["tables", "--runs-dir", str(runs), "--out", str(out)])
    assert r.exit_code == 0, r.output
    for name in ("ci", "ci-reverie", "paired", "breakdown", "taxonomy", "tau"):
        assert (out / f"{name}.md").exists() and (out / f"{name}.csv").exists()
    for png in ("coverage-vs-length.png", "rev-spl.png", "tau-sweep.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    df = breakdown_table(load_runs(runs))
    oracle = df.filter(df["Method"] == "Oracle (reference paths)")
    assert oracle["Reach SR"].to_list() == [100.0] * oracle.height
    assert oracle["Reach&Decision SR"].to_list() == [100.0] * oracle.height
    # Each split partitions the same evaluable episodes.
    per_split = {d: sum(oracle.filter(oracle["Split by"] == d)["Episodes"].to_list())
                 for d in ("protocol", "room type", "reference length")}
    total = load_runs(runs)[0].scored.summary["episodes"]
    assert set(per_split.values()) == {total}
