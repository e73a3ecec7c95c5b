"""The benchmark runner (``bench/``, ``make bench``): the table's structure, the fit, the
bare-read baseline. No timing is asserted: only that the runner measures and writes what it
says it does."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from bench.bare_read import bare_read
from bench.runner import (
    Benchmark,
    Context,
    Figure,
    Skip,
    linear_fit,
    machine,
    run_all,
    run_cmd,
    write_tables,
)


def test_linear_fit_of_hand_worked_points() -> None:
    assert linear_fit([1, 2, 3], [3, 5, 7]) == pytest.approx((2.0, 1.0, 1.0))
    # xs 0..3, ys 0,1,1,3: slope 4.5/5, intercept 1.25 - 0.9 * 1.5, R^2 = 1 - 0.7 / 4.75
    slope, intercept, r2 = linear_fit([0, 1, 2, 3], [0, 1, 1, 3])
    assert (slope, intercept, r2) == pytest.approx((0.9, -0.1, 1 - 0.7 / 4.75))
    with pytest.raises(ValueError):
        linear_fit([1, 1], [2, 3])


def _ctx(tmp_path: Path) -> Context:
    import os

    return Context(work=tmp_path / "work", cache=tmp_path / "cache", repeat=2, quick=True,
                   env=dict(os.environ))


def test_the_table_has_every_figure_skip_and_failure(tmp_path: Path) -> None:
    def measured(ctx: Context) -> list[Figure]:
        t = [run_cmd([sys.executable, "-c", "pass"], ctx)[0] for _ in range(ctx.repeat)]
        return [Figure("python -c pass", "s", tuple(t), "python -c pass", goal="fast"),
                Figure("a ratio", "x", (1.0, 2.0, 10.0), note="made up")]

    def absent(ctx: Context) -> list[Figure]:
        raise Skip("no input; make it with: make input")

    def broken(ctx: Context) -> list[Figure]:
        run_cmd([sys.executable, "-c", "import sys; print('boom', file=sys.stderr); "
                 "sys.exit(3)"], ctx)
        return []

    benches = [Benchmark("m", "measured", measured), Benchmark("a", "absent", absent),
               Benchmark("b", "broken", broken)]
    logs: list[str] = []
    outcomes = run_all(benches, _ctx(tmp_path), log=logs.append)
    assert [len(o.figures) for o in outcomes] == [2, 0, 0]
    assert outcomes[1].skipped == "no input; make it with: make input"
    assert "exited 3: boom" in outcomes[2].failed
    info = {**machine(), "date": "today"}
    md, js = write_tables(outcomes, info, "python -m bench --quick", tmp_path / "out")
    doc = json.loads(js.read_text())
    assert doc["command"] == "python -m bench --quick" and doc["machine"]["cores"] >= 1
    ratio = doc["benchmarks"][0]["figures"][1]
    assert (ratio["median"], ratio["min"], ratio["max"]) == (2.0, 1.0, 10.0)
    assert ratio["samples"] == [1.0, 2.0, 10.0]
    assert len(doc["benchmarks"][0]["figures"][0]["samples"]) == 2
    lines = md.read_text().splitlines()
    header = "| benchmark | figure | median | min .. max | n | goal | command |"
    rows = lines[lines.index(header) + 2:]
    assert len(rows) == 4 and all(len(r.split("|")) == 9 for r in rows)
    assert rows[1] == "| m | a ratio (made up) | 2.00x | 1.00x .. 10.00x | 3 |  |  |"
    assert rows[2].startswith("| a | skipped |") and rows[3].startswith("| b | FAILED |")
    assert f"{info['cores']} cores" in md.read_text()


def test_quick_pass_of_one_benchmark_writes_the_table(tmp_path: Path) -> None:
    from bench.__main__ import main

    rc = main(["--quick", "--only", "help", "--dir", str(tmp_path / "b"), "--out",
               str(tmp_path / "out")])
    assert rc == 0
    doc = json.loads((tmp_path / "out" / "bench.json").read_text())
    (b,) = doc["benchmarks"]
    assert b["name"] == "help" and not b["skipped"] and not b["failed"]
    (f,) = b["figures"]
    assert f["command"] == "harness --help" and len(f["samples"]) == 1 and f["median"] > 0


def test_bare_read_reads_each_visit_once_per_view(small_world: Path, small_perception: Path,
                                                  tmp_path: Path) -> None:
    from bench.suite import visits_of
    from harness.runtime.replay import ReplayConfig, replay
    from harness.world import World

    w = World(small_world)
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world), limit=3,
                       perception="sim")
    run = replay(w, cfg, "oracle", {}, tmp_path / "runs", progress=False,
                 cache_dir=str(small_perception))
    vfile = tmp_path / "visits.json"
    n = visits_of(run, small_world, "fixture", vfile)
    visits = json.loads(vfile.read_text())
    assert len(visits) == 3 and n == sum(len(v) for _, v in visits) > 3
    got = bare_read([(s, v) for s, v in visits], small_perception / "perception", small_world,
                    kinds=("captions",))
    # a caption per view (36) of every visit, plus the visited viewpoint's graph neighbours
    neighbours = sum(w.scan(s).graph.degree(vp) for s, vps in visits for vp in vps)
    assert got == {"episodes": 3, "visits": n, "rows": 36 * n + neighbours,
                   "scans": len({s for s, _ in visits})}


def test_a_replays_timings_line_adds_up_and_the_bench_reads_it_back(
        small_world: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from bench.suite import parse_timings
    from harness.cli.main import main
    from harness.core.timings import TIMINGS

    got = CliRunner().invoke(main, ["replay", "--agent", "oracle", "--root", str(small_world),
                                    "--limit", "3", "--runs-dir", str(tmp_path / "runs"),
                                    "--cache-dir", str(tmp_path / "cache"), "--timings"])
    assert got.exit_code == 0, got.output
    line = next(ln for ln in got.output.splitlines() if ln.startswith("timings: "))
    parts = parse_timings(line)
    named = {k: v for k, v in parts.items() if k not in ("serial part", "total")}
    # in the order they ran (a part under 0.5 ms, an import already made, is left out)
    order = ["startup", "imports", "config", "world", "agent config", "runtime", "selection",
             "run id", "claim", "episodes", "write", "helpers"]
    assert [n for n in order if n in named] == list(named)
    assert {"startup", "episodes", "write"} <= set(named) and min(named.values()) >= 0
    # the parts are laps of one clock: they add up to the total (each printed to 1 ms)
    assert sum(named.values()) == pytest.approx(parts["total"], abs=0.0005 * len(TIMINGS.parts))
    assert parts["serial part"] == pytest.approx(parts["total"] - named["episodes"], abs=0.002)
    assert not TIMINGS.on  # off again once the command ended
