"""Right after the suite (``make tables``), the mission's own command replays a suite row:
``harness replay --agent roam --llm-cache`` with no other flag than the suite's episode limit
finds the suite's world, dataset (every episode, as the suite replays it), perception and
navigator and writes the row's episodes and manifest byte for byte under its run id, from the
cached answers alone; so do the other agents' short commands."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from harness.cli.main import main as cli
from harness.runtime.records import read_manifest

#: Episodes a suite row replays here (the suite's own episode limit).
LIMIT = 2
#: Both tests read one suite build, so they run in one pytest process (``--dist loadgroup``).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("suite-build")]


@dataclass(frozen=True)
class Built:
    cache: Path
    runs: Path
    rows: tuple[Any, ...]
    run_dirs: tuple[Path, ...]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Built:
    """Every row the suite builds with the mock LLMs, at ``LIMIT`` episodes, from an empty
    cache (the world, perception, dataset and checkpoints included)."""
    from harness import suite as S

    tmp = tmp_path_factory.mktemp("suite-build")
    cache, runs = tmp / "cache", tmp / "runs"
    with pytest.MonkeyPatch.context() as m:
        m.setenv("HARNESS_CACHE_DIR", str(cache))
        cfg = S.SuiteConfig(cache_dir=str(cache), runs_dir=str(runs), limit=LIMIT)
        rows = S.suite_runs(cfg.profiles, real_llm=False)
        res = S.build_suite(cfg, progress=False, runs=rows)
    assert not res.skipped, res.skipped
    return Built(cache, runs, tuple(rows), tuple(res.run_dirs))


def test_short_replay_commands_rebuild_the_suite_rows(built: Built, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    again = tmp_path / "again"
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(built.cache))
    dirs = {row.name: d for row, d in zip(built.rows, built.run_dirs, strict=True)}
    rows = {row.name: row for row in built.rows}
    for name in ("main/oracle", "main/navgpt-mock-llm-v1", "main/roam-full-mock-llm-v1"):
        row, run_dir = rows[name], dirs[name]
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


def test_every_suite_rows_printed_command_rebuilds_it(built: Built, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Every row the suite builds with the mock LLMs, its command from ``harness tables
    --commands`` run as printed: the same run id and the same episodes and manifest bytes,
    the LLM rows from the cached answers alone. (The shipped SmolLM2 rows replay their own
    answers at their own episode counts: tests/fixtures/test_real_llm.py.)"""
    import shlex

    again = tmp_path / "again"
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(built.cache))
    listing = CliRunner().invoke(cli, ["tables", "--runs-dir", str(built.runs), "--commands"])
    assert listing.exit_code == 0, listing.output
    commands = [ln.strip() for ln in listing.output.splitlines() if ln.startswith("  harness")]
    assert len(commands) == len(built.run_dirs) == len(built.rows)
    by_id = {d.name: d for d in built.run_dirs}
    for command in commands:
        out = CliRunner().invoke(cli, [*shlex.split(command)[1:], "--runs-dir", str(again)])
        assert out.exit_code == 0, (command, out.output)
        made = Path(out.output.strip().splitlines()[-1])
        assert made.name in by_id, (command, made.name)
        for f in ("episodes.parquet", "manifest.json"):
            assert (made / f).read_bytes() == (by_id[made.name] / f).read_bytes(), (command, f)
