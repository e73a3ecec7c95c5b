"""`harness llm export/import/info`: a cache moves between users as one Parquet file."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from cache.llm import CachedLLM, LLMRequest, Message, create_backend, default_cache_dir
from harness.cli import main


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
