"""SQL over every run of a runs folder (``harness sql``): DuckDB, through five views.

* ``runs``: one row per run: ``run_id``, ``agent``, ``split``, ``source``, ``world`` (the world
  folder's name), ``dataset`` (the dataset folder's name, or NULL), ``llm_model``,
  ``perception``, ``seed``, ``max_steps``, ``episodes``, ``data_version``, ``agent_config``
  and ``config`` (JSON text).
* ``episodes``: one row per episode of a run: ``run_id``, ``instr_id``, ``outcome``,
  ``decision``, ``pred_obj_id``, ``steps`` (moves), ``error``, ``prompt_tokens``,
  ``completion_tokens``, ``cost_usd``, ``trajectory`` (a list), and from the run's world the
  episode's ``label``, ``protocol``, ``scan`` and ``target``.
* ``steps``: one row per step, the run's ``steps.parquet``: ``run_id``, ``instr_id``, ``step``,
  ``viewpoint``, ``kind`` (the step's event kind), ``parsed``, ``action``, ``observation``,
  ``events`` (a list of ``{kind, detail}``), ``calls`` (how many), ``prompt_tokens``,
  ``completion_tokens``.
* ``calls``: one row per model call: ``run_id``, ``instr_id``, ``step``, ``call``, ``role``,
  ``backend``, ``model``, ``prompt_version``, ``key``, ``cache`` (``hit`` / ``miss`` / ``off``
  as this run obtained it, from ``calls.parquet``), ``prompt_tokens``, ``completion_tokens``,
  ``cost_usd``, ``error``, ``input``, ``output``.
* ``scores``: one row per scored episode (the tables' episode set: the 0.85 set on a VLN-NF
  dataset, every episode on REVERIE's own): ``run_id``, ``instr_id`` and every metric of
  ``harness.scoring.metrics.EpisodeScore`` (``rev_spl``, ``rd_success``, ``reached``, ...).

The views are built in memory from the run folders (their records are read and checked as
``harness show`` reads them), only those a query names (``views_named``); nothing is written
to the runs. Worked queries: ``docs/sql.md``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from harness.core.errors import HarnessError

#: The views ``harness sql`` defines, in the order the docs list them.
VIEWS = ("runs", "episodes", "steps", "calls", "scores")
FORMATS = ("table", "csv", "json", "parquet")


def views_named(query: str) -> tuple[str, ...]:
    """The views ``query`` reads (DuckDB's parser, else every view a word of it names), in
    ``VIEWS`` order: only those are built, so that a question about runs reads no prompt."""
    import re

    import duckdb

    try:
        named = {n.lower() for n in duckdb.get_table_names(query)}
    except duckdb.Error:  # a statement its parser does not resolve alone (``USING``, ...)
        named = {w.lower() for w in re.findall(r"[A-Za-z_]+", query)}
    return tuple(v for v in VIEWS if v in named)


def _tables(runs_dir: Path, names: Sequence[str] = VIEWS) -> dict[str, pa.Table]:
    """The views ``names`` over every run under ``runs_dir``: each reads only what it shows
    (``runs`` the manifests, ``steps`` the steps tables, ``episodes`` and ``calls`` the records,
    ``scores`` rescores), so a query over the runs of a whole real-data suite needs the memory
    of its own views only."""
    from harness.reports.tables import load_runs
    from harness.runtime.records import (
        list_runs,
        read_calls,
        read_manifest,
        read_records,
        read_steps,
    )
    from harness.runtime.trace import steps_from_json
    from harness.scoring.metrics import EpisodeScore
    from harness.world import World

    want = set(names)
    runs: list[dict[str, Any]] = []
    episodes: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    calls: list[dict[str, Any]] = []
    scores: list[dict[str, Any]] = []
    worlds: dict[tuple[str, str, str | None], Any] = {}
    for run_dir in list_runs(runs_dir):
        m = read_manifest(run_dir)
        c = m.config
        runs.append({"run_id": m.run_id, "agent": m.agent, "split": c["split"],
                     "source": c["source"], "world": Path(c["root"]).name,
                     "dataset": Path(c["dataset"]).name if c.get("dataset") else None,
                     "llm_model": c.get("llm_model"), "perception": c.get("perception"),
                     "seed": c.get("seed"), "max_steps": c.get("max_steps"),
                     "episodes": m.episodes, "data_version": m.data_version,
                     "agent_config": json.dumps(m.agent_config, sort_keys=True),
                     "config": json.dumps(c, sort_keys=True)})
        if "steps" in want:
            steps += ({"run_id": m.run_id, **row} for row in read_steps(run_dir))
        if not want & {"episodes", "calls"}:
            continue
        records = read_records(run_dir)
        if "episodes" in want:
            key = (c["source"], c["root"], c.get("dataset"))
            if key not in worlds:
                worlds[key] = World(c["root"], c["source"], dataset=c.get("dataset"))
            info = {e.instr_id: e for e in worlds[key].episodes(c["split"])}
            for rec in records:
                ep = info.get(rec.instr_id)
                episodes.append({
                    "run_id": m.run_id, "instr_id": rec.instr_id, "outcome": rec.outcome,
                    "decision": rec.decision, "pred_obj_id": rec.pred_obj_id,
                    "steps": rec.steps, "error": rec.error, "prompt_tokens": rec.prompt_tokens,
                    "completion_tokens": rec.completion_tokens, "cost_usd": rec.cost_usd,
                    "trajectory": list(rec.trajectory),
                    "label": str(ep.label) if ep else None,
                    "protocol": ep.protocol if ep else None, "scan": ep.scan if ep else None,
                    "target": ep.target if ep else None})
        if "calls" in want:
            status = read_calls(run_dir)
            for rec in records:
                for st in steps_from_json(rec.trace):
                    for k, x in enumerate(st.calls):
                        calls.append({
                            "run_id": m.run_id, "instr_id": rec.instr_id, "step": st.index,
                            "call": k, "role": x.role, "backend": x.backend,
                            "model": x.model, "prompt_version": x.prompt_version,
                            "key": x.key, "cache": status.get((rec.instr_id, st.index, k)),
                            "prompt_tokens": x.prompt_tokens,
                            "completion_tokens": x.completion_tokens, "cost_usd": x.cost_usd,
                            "error": x.error, "input": x.input, "output": x.output})
    if "scores" in want:
        for r in load_runs(runs_dir):  # the tables' scoring, with its checks of every walk
            scores += ({"run_id": r.manifest.run_id, **dataclasses.asdict(sc)}
                       for sc in r.scored.scores)
    schemas = {
        "runs": pa.schema([("run_id", pa.string()), ("agent", pa.string()),
                           ("split", pa.string()), ("source", pa.string()),
                           ("world", pa.string()), ("dataset", pa.string()),
                           ("llm_model", pa.string()), ("perception", pa.string()),
                           ("seed", pa.int64()), ("max_steps", pa.int64()),
                           ("episodes", pa.int64()), ("data_version", pa.string()),
                           ("agent_config", pa.string()), ("config", pa.string())]),
        "episodes": pa.schema([("run_id", pa.string()), ("instr_id", pa.string()),
                               ("outcome", pa.string()), ("decision", pa.string()),
                               ("pred_obj_id", pa.string()), ("steps", pa.int64()),
                               ("error", pa.string()), ("prompt_tokens", pa.int64()),
                               ("completion_tokens", pa.int64()), ("cost_usd", pa.float64()),
                               ("trajectory", pa.list_(pa.string())), ("label", pa.string()),
                               ("protocol", pa.string()), ("scan", pa.string()),
                               ("target", pa.string())]),
        "steps": pa.schema([("run_id", pa.string()), ("instr_id", pa.string()),
                            ("step", pa.int64()), ("viewpoint", pa.string()),
                            ("kind", pa.string()), ("parsed", pa.string()),
                            ("action", pa.string()), ("observation", pa.string()),
                            ("events", pa.list_(pa.struct([("kind", pa.string()),
                                                           ("detail", pa.string())]))),
                            ("calls", pa.int64()), ("prompt_tokens", pa.int64()),
                            ("completion_tokens", pa.int64())]),
        "calls": pa.schema([("run_id", pa.string()), ("instr_id", pa.string()),
                            ("step", pa.int64()), ("call", pa.int64()), ("role", pa.string()),
                            ("backend", pa.string()), ("model", pa.string()),
                            ("prompt_version", pa.string()), ("key", pa.string()),
                            ("cache", pa.string()), ("prompt_tokens", pa.int64()),
                            ("completion_tokens", pa.int64()), ("cost_usd", pa.float64()),
                            ("error", pa.string()), ("input", pa.string()),
                            ("output", pa.string())]),
        "scores": pa.schema([("run_id", pa.string()),
                             *((f.name, pa.string() if f.type in ("str", str) else pa.float64())
                               for f in dataclasses.fields(EpisodeScore))]),
    }
    rows = {"runs": runs, "episodes": episodes, "steps": steps, "calls": calls,
            "scores": scores}
    return {name: pa.Table.from_pylist(rows[name], schema=schemas[name])
            for name in VIEWS if name in want}


def connect(runs_dir: Path, names: Sequence[str] = VIEWS) -> Any:
    """An in-memory DuckDB connection with the views ``names`` over every run under
    ``runs_dir``."""
    import duckdb

    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise HarnessError(f"{runs_dir}: no such runs folder")
    con = duckdb.connect(":memory:")
    for name, table in _tables(runs_dir, names).items():
        con.register(f"_{name}", table)
        con.execute(f"CREATE VIEW {name} AS SELECT * FROM _{name}")
    return con


def run_query(runs_dir: Path, query: str) -> Any:
    """The query's result as a polars DataFrame; a bad query is a HarnessError with DuckDB's
    message (its first line)."""
    import duckdb

    con = connect(runs_dir, views_named(query))
    try:
        return con.sql(query).pl()
    except duckdb.Error as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise HarnessError(f"bad query: {first} (views: {', '.join(VIEWS)}; "
                           "see harness.reports.sql)") from None
    except AttributeError:  # a statement without a result (CREATE, SET, ...)
        raise HarnessError("the query returned no rows to print (use a SELECT)") from None
    finally:
        con.close()


def render(df: Any, fmt: str, out: Path | None = None) -> str:
    """The result as ``fmt`` (``FORMATS``): a table, CSV or JSON text (also written to
    ``out`` when given), or Parquet, which needs ``out``; returns what to print."""
    from harness.core.tempfiles import write_atomic

    if fmt not in FORMATS:
        raise HarnessError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if fmt == "parquet":
        if out is None:
            raise HarnessError("--format parquet needs --out FILE")
        import io

        buf = io.BytesIO()
        df.write_parquet(buf)
        write_atomic(out, buf.getvalue())
        return f"{out}: {df.height} rows"
    if fmt == "table":
        import polars as pl

        with pl.Config(tbl_rows=-1, tbl_cols=-1, fmt_str_lengths=60, tbl_width_chars=200):
            text = str(df)
    elif fmt == "csv":
        text = _csv(df)
    else:
        text = json.dumps(df.to_dicts(), default=str, sort_keys=False)
    if out is not None:
        write_atomic(out, (text.rstrip("\n") + "\n").encode("utf-8"))
        return f"{out}: {df.height} rows"
    return text.rstrip("\n")


def _csv(df: Any) -> str:
    import polars as pl

    nested = [c for c, t in df.schema.items() if isinstance(t, pl.List | pl.Struct)]
    if nested:  # CSV has no lists: nested columns as JSON text
        df = df.with_columns(pl.Series(c, [json.dumps(v, default=str) for v in df[c].to_list()])
                             for c in nested)
    text: str = df.write_csv()
    return text


__all__: Sequence[str] = ("VIEWS", "FORMATS", "connect", "run_query", "render")
