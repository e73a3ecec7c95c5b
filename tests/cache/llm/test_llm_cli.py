"""`harness llm export/import/info`: a cache moves between users as one Parquet file."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from cache.llm import CachedLLM, LLMRequest, Message, create_backend, default_cache_dir
from harness.cli.main import main


def _fill(root: Path, n: int) -> list[LLMRequest]:
    llm = CachedLLM(create_backend("mock"), default_cache_dir(root), mode="read-write")
    reqs = [LLMRequest(backend="mock", model=llm.backend.model, endpoint=llm.endpoint,
                       messages=(Message.user(f"question number {i}"),)) for i in range(n)]
    for r in reqs:
        llm.complete(r)
    return reqs


def test_export_import_then_replay_only(tmp_path: Path) -> None:
    reqs = _fill(tmp_path / "a", 3)
    out = tmp_path / "answers.parquet"
    r = CliRunner().invoke(main, ["llm", "export", str(out), "--cache-dir", str(tmp_path / "a")])
    assert r.exit_code == 0 and "3 answers" in r.output, r.output
    r = CliRunner().invoke(main, ["llm", "import", str(out), "--cache-dir", str(tmp_path / "b")])
    assert r.exit_code == 0 and "added 3" in r.output, r.output
    r = CliRunner().invoke(main, ["llm", "info", "--cache-dir", str(tmp_path / "b")])
    assert "3 answers" in r.output
    # The second user's replay-only cache now answers every request from disk.
    replay = CachedLLM(create_backend("mock"), default_cache_dir(tmp_path / "b"), mode="replay")
    assert [replay.complete(q).event.cache for q in reqs] == ["hit"] * 3


def test_export_only_the_answers_a_run_used(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from cache.llm import export_cache, request_key
    from harness.core.errors import HarnessError

    reqs = _fill(tmp_path / "a", 4)
    used = sorted(request_key(q) for q in reqs[1:3])
    run = tmp_path / "run"
    run.mkdir()
    pq.write_table(pa.table({"instr_id": ["e1", "e1", "e2"], "step": [0, 1, 0],
                             "call": [0, 0, 0], "key": [used[0], used[1], used[0]],
                             "cache": ["miss", "miss", "hit"]}), run / "calls.parquet")
    out = tmp_path / "used.parquet"
    r = CliRunner().invoke(main, ["llm", "export", str(out), "--run", str(run),
                                  "--cache-dir", str(tmp_path / "a")])
    assert r.exit_code == 0 and "2 answers" in r.output, r.output
    table = pq.read_table(out)
    assert table.column("key").to_pylist() == used
    assert pq.ParquetFile(out).metadata.row_group(0).column(0).compression == "ZSTD"
    # A run's answer missing from the cache is an error naming it, not a shorter file.
    try:
        export_cache(tmp_path / "x.parquet", default_cache_dir(tmp_path / "a"),
                     keys=[used[0], "f" * 64])
    except HarnessError as e:
        assert "f" * 64 in str(e)
    else:
        raise AssertionError("a missing key was exported silently")
    assert not (tmp_path / "x.parquet").exists()
