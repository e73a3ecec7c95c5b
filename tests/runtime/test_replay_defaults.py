"""Right after the suite (``make tables``), the mission's own command replays a suite row:
``harness replay --agent roam --llm-cache`` with no other flag than the suite's episode limit
finds the suite's world, dataset (every episode, as the suite replays it), perception and
navigator and writes the row's episodes and manifest byte for byte under its run id, from the
cached answers alone; so do the other agents' short commands."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from harness.cli.main import main as cli
from harness.runtime.records import read_manifest

LIMIT = 3


@pytest.mark.slow
def test_short_replay_commands_rebuild_the_suite_rows(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from harness import suite as S

    cache, runs, again = tmp_path / "cache", tmp_path / "runs", tmp_path / "again"
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(cache))
    rows = {r.name: r for r in S.suite_runs()}
    chosen = [rows[n] for n in ("main/oracle", "main/navgpt-mock-llm-v1",
                                "main/roam-full-mock-llm-v1")]
    cfg = S.SuiteConfig(cache_dir=str(cache), runs_dir=str(runs), limit=LIMIT)
    res = S.build_suite(cfg, progress=False, runs=chosen)
    assert not res.skipped, res.skipped
    for run_dir, row in zip(res.run_dirs, chosen, strict=True):
        args = ["replay", "--agent", row.agent, "--limit", str(LIMIT), "--runs-dir", str(again)]
        if row.model is not None:
            args.append("--llm-cache")  # every answer from the suite's cache, or an error
        out = CliRunner().invoke(cli, args)
        assert out.exit_code == 0, (row.name, out.output)
        made = Path(out.output.strip().splitlines()[-1])
        assert made.name == run_dir.name, (row.name, made.name, run_dir.name)
        for f in ("episodes.parquet", "manifest.json"):
            assert (made / f).read_bytes() == (run_dir / f).read_bytes(), (row.name, f)
        # the same calls and keys; only how each was answered differs (the suite's first
        # run asked the mock, the replay found every answer cached)
        calls = [pq.read_table(d / "calls.parquet") for d in (made, run_dir)]
        assert calls[0].drop_columns(["cache"]).equals(calls[1].drop_columns(["cache"]))
        if row.model is not None:
            assert set(calls[0].column("cache").to_pylist()) == {"hit"}, row.name
        assert read_manifest(made).run_id == read_manifest(run_dir).run_id
