"""``harness sql``: the views over every run, and the worked queries of docs/sql.md, each
checked against the same numbers counted from the run records directly."""

from __future__ import annotations

import json
import math
import re
import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from where import REPO

from harness.cli.main import main
from harness.runtime.records import read_calls, read_manifest, read_records
from harness.runtime.trace import steps_from_json

DOC = REPO / "docs" / "sql.md"


def _cli(*args: str) -> str:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.output


@pytest.fixture(scope="module")
def runs(small_world: Path, small_perception: Path,
         tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("sql")
    cache = tmp / "cache"
    shutil.copytree(small_perception, cache)
    # the session's perception cache may hold other tests' answers: this copy starts without
    # any, so that the first NavGPT replay computes (misses) every call
    shutil.rmtree(cache / "llm", ignore_errors=True)
    runs = tmp / "runs"
    base = ["replay", "--source", "fixture", "--root", str(small_world), "--cache-dir",
            str(cache), "--limit", "4"]
    _cli(*base, "--runs-dir", str(runs), "--agent", "random")
    _cli(*base, "--runs-dir", str(runs), "--agent", "navgpt", "--perception", "sim",
         "--llm-model", "mock-noisy")
    return runs


def queries() -> list[tuple[str, str]]:
    text = DOC.read_text()
    titles = re.findall(r"^## (.+)$", text, flags=re.M)
    blocks = re.findall(r"```sql\n(.*?)```", text, flags=re.S)
    assert len(titles) == len(blocks) == 5
    return list(zip(titles, blocks, strict=True))


def _rows(runs: Path, query: str) -> list[dict[str, Any]]:
    return json.loads(_cli("sql", query, "--runs-dir", str(runs), "--format", "json"))


def _by_run(runs: Path) -> dict[str, tuple[Any, list[Any]]]:
    out = {}
    for d in sorted(runs.iterdir()):
        out[d.name] = (read_manifest(d), read_records(d))
    return out


def test_the_five_worked_queries_give_what_the_records_say(runs: Path,
                                                           small_world: Path) -> None:
    (_, parse), (_, tokens), (_, protocol), (_, rev), (_, missed) = queries()
    recs = _by_run(runs)
    agent = {rid: m.agent for rid, (m, _) in recs.items()}

    steps: Counter[tuple[str, int]] = Counter()
    fails: Counter[tuple[str, int]] = Counter()
    for m, rr in recs.values():
        for r in rr:
            for s in steps_from_json(r.trace):
                steps[m.agent, s.index] += 1
                fails[m.agent, s.index] += s.kind == "parse_error"
    got = {(x["agent"], x["step"]): (x["parse_failure_rate"], x["steps"])
           for x in _rows(runs, parse)}
    assert got == {k: (pytest.approx(fails[k] / n), n) for k, n in steps.items()}
    assert any(rate > 0 for rate, _ in got.values())  # the noisy mock fails to parse sometimes

    got_t = [(x["agent"], x["instr_id"], x["tokens"]) for x in _rows(runs, tokens)]
    want_t = sorted(((agent[rid], r.instr_id, r.prompt_tokens + r.completion_tokens)
                     for rid, (_, rr) in recs.items() for r in rr),
                    key=lambda t: (-t[2], t[0], t[1]))
    assert got_t == want_t

    from harness.world import World

    eps = {e.instr_id: e for e in World(small_world, "fixture").episodes("val_unseen")}
    want_p = Counter((agent[rid], eps[r.instr_id].protocol, r.outcome)
                     for rid, (_, rr) in recs.items() for r in rr)
    got_p = {(x["agent"], x["protocol"], x["outcome"]): x["episodes"]
             for x in _rows(runs, protocol)}
    assert got_p == dict(want_p)

    from harness.reports.tables import load_runs

    want_r: Counter[tuple[str, float]] = Counter()
    for lr in load_runs(runs):
        for s in lr.scored.scores:
            want_r[lr.manifest.agent, min(math.floor(s.rev_spl * 10) / 10, 0.9)] += 1
    got_r = {(x["agent"], x["rev_spl_bin"]): x["episodes"] for x in _rows(runs, rev)}
    assert got_r == dict(want_r)

    want_m = sorted((rid, i, st, k) for rid in recs
                    for (i, st, k), status in read_calls(runs / rid).items() if status == "miss")
    got_m = [(x["run_id"], x["instr_id"], x["step"], x["call"]) for x in _rows(runs, missed)]
    assert got_m == want_m and got_m  # the first NavGPT replay computed every answer


def test_formats_and_errors(runs: Path, tmp_path: Path) -> None:
    q = "SELECT agent, episodes FROM runs ORDER BY agent"
    assert _cli("sql", q, "--runs-dir", str(runs), "--format", "csv").splitlines() == [
        "agent,episodes", "navgpt,4", "random,4"]
    assert "navgpt" in _cli("sql", q, "--runs-dir", str(runs))
    out = tmp_path / "r.parquet"
    _cli("sql", q, "--runs-dir", str(runs), "--format", "parquet", "--out", str(out))
    import polars as pl

    assert pl.read_parquet(out)["agent"].to_list() == ["navgpt", "random"]
    lists = _cli("sql", "SELECT trajectory FROM episodes LIMIT 1", "--runs-dir", str(runs),
                 "--format", "csv")
    assert lists.splitlines()[1].startswith('"[')  # a list as JSON text
    bad = CliRunner().invoke(main, ["sql", "SELECT nope FROM runs", "--runs-dir", str(runs)])
    assert bad.exit_code != 0 and "bad query" in bad.output and "nope" in bad.output
    res = CliRunner().invoke(main, ["sql", q, "--runs-dir", str(runs), "--format", "parquet"])
    assert res.exit_code != 0 and "--out" in res.output


def _traced_steps(run_dir: Path) -> list[dict[str, Any]]:
    """Each step of each trace as steps.parquet should hold it, counted from the traces."""
    out = []
    for rec in read_records(run_dir):
        for s in steps_from_json(rec.trace):
            out.append({"instr_id": rec.instr_id, "step": s.index, "viewpoint": s.viewpoint,
                        "kind": s.kind, "parsed": s.parsed, "action": s.action,
                        "events": [{"kind": e.kind, "detail": e.detail} for e in s.events],
                        "calls": len(s.calls),
                        "prompt_tokens": sum(c.prompt_tokens for c in s.calls),
                        "completion_tokens": sum(c.completion_tokens for c in s.calls),
                        "observation": s.observation})
    return out


def test_steps_parquet_holds_every_traced_step(runs: Path) -> None:
    import pyarrow.parquet as pq

    from harness.runtime.records import read_steps

    kinds: Counter[str] = Counter()
    for d in sorted(runs.iterdir()):
        want = _traced_steps(d)
        assert pq.read_table(d / "steps.parquet").to_pylist() == want, d.name
        assert read_steps(d) == want
        first = want[0]["instr_id"]
        assert read_steps(d, first) == [r for r in want if r["instr_id"] == first]
        kinds.update(r["kind"] for r in want)
    assert kinds["ok"] > 0 and set(kinds) - {"ok"}, kinds  # failure events are exercised
    # the SQL view is the same table
    got = _rows(runs, "SELECT instr_id, step, kind, calls FROM steps ORDER BY run_id, "
                      "instr_id, step")
    assert len(got) == sum(len(_traced_steps(d)) for d in runs.iterdir())


def test_show_prints_steps_parquet_and_refuses_one_that_disagrees(runs: Path,
                                                                  tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from harness.core.errors import RunRecordError
    from harness.reports.show import show_episode

    src = next(d for d in sorted(runs.iterdir()) if read_manifest(d).agent == "navgpt")
    d = tmp_path / src.name
    shutil.copytree(src, d)
    table = pq.read_table(d / "steps.parquet")
    rows = table.to_pylist()
    first = rows[0]["instr_id"]
    rows[0]["parsed"] = "READ FROM THE STEPS TABLE"
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), d / "steps.parquet")
    assert "parsed: READ FROM THE STEPS TABLE" in show_episode(d, first)
    # a step missing from the table: the episode is named, nothing is printed from half data
    pq.write_table(pa.Table.from_pylist(rows[1:], schema=table.schema), d / "steps.parquet")
    with pytest.raises(RunRecordError, match=f"episode {first}: its trace holds steps"):
        show_episode(d, first)
    (d / "steps.parquet").write_bytes(b"PAR1 cut short")
    with pytest.raises(RunRecordError, match="steps.parquet: cannot read the run's steps"):
        show_episode(d, first)
    # a run written before steps.parquet: the same rows, made from its traces
    (d / "steps.parquet").unlink()
    from harness.runtime.records import read_steps

    assert read_steps(d) == _traced_steps(src)


def test_a_query_builds_only_the_views_it_names(runs: Path, tmp_path: Path) -> None:
    """A question about runs reads the manifests alone: with every episodes.parquet damaged it
    still answers, while a query on episodes names the damaged file. The parser's names, or
    (where it does not resolve a statement alone, as with USING) every view a word names."""
    from harness.core.errors import HarnessError
    from harness.reports.sql import run_query, views_named

    assert views_named("SELECT count(*) FROM runs") == ("runs",)
    assert views_named("WITH x AS (SELECT * FROM steps) SELECT * FROM x") == ("steps",)
    assert views_named("SELECT * FROM runs JOIN episodes USING (run_id)") == ("runs",
                                                                              "episodes")
    assert views_named("SELECT 1") == ()
    damaged = tmp_path / "runs"
    shutil.copytree(runs, damaged)
    for d in damaged.iterdir():
        (d / "episodes.parquet").write_bytes(b"not parquet")
    assert run_query(damaged, "SELECT count(*) AS n FROM runs")["n"].to_list() == [2]
    with pytest.raises(HarnessError, match="episodes.parquet"):
        run_query(damaged, "SELECT count(*) FROM episodes")
