"""``--cache-dir`` is resolved once per command and every cache of the command lies under it:
the memos that the world's digests and references keep deep inside too, so a command run from
another folder leaves no ``.harness-cache`` there (before, only ``$HARNESS_CACHE_DIR`` moved
them)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.cli.main import main
from harness.core.paths import CACHE_DIR_ENV, cache_root, cache_scope


def _ok(args: list[str]) -> str:
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, (args, res.output)
    return res.output


@pytest.fixture
def elsewhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A working folder of its own, with no cache root named by the environment."""
    monkeypatch.delenv(CACHE_DIR_ENV, raising=False)
    here = tmp_path / "elsewhere"
    here.mkdir()
    monkeypatch.chdir(here)
    return here


def test_every_command_that_reads_a_world_keeps_its_memos_under_cache_dir(
        small_world: Path, tmp_path: Path, elsewhere: Path) -> None:
    here = elsewhere
    cache, runs = tmp_path / "cache", tmp_path / "runs"
    world = ["--source", "fixture", "--root", str(small_world), "--cache-dir", str(cache)]
    _ok(["world", "check", *world])
    out = _ok(["replay", "--agent", "oracle", *world, "--split", "val_unseen", "--limit", "3",
               "--runs-dir", str(runs)])
    run = Path(out.strip().splitlines()[-1])
    _ok(["score", "--run", str(run), *world])
    _ok(["tables", "--runs-dir", str(runs), "--table", "main", "--cache-dir", str(cache)])
    shown = _ok(["show", str(run), "--cache-dir", str(cache)])
    assert f"--cache-dir {cache.resolve()}" in shown  # the replay command it prints names it
    episode = json.loads(_ok(["sql", "SELECT instr_id FROM episodes LIMIT 1", "--runs-dir",
                              str(runs), "--format", "json", "--cache-dir", str(cache)]))
    _ok(["view", str(run), "--episode", episode[0]["instr_id"], "--out",
         str(tmp_path / "v.html"), "--cache-dir", str(cache)])
    _ok(["export", str(run), "--out", str(tmp_path / "p.json"), "--cache-dir", str(cache)])
    from harness.references import cache as references_memo

    references_memo.flush()  # (written at exit, as the process ends)
    assert sorted(os.listdir(here)) == []  # nothing of any cache where the command ran
    memos = sorted(p.name for p in (cache / "memo").iterdir())
    assert "file-digests.json" in memos and any(m.startswith("references-") for m in memos)
    assert CACHE_DIR_ENV not in os.environ  # each command's scope ended with it


def test_the_scope_resolves_once_and_restores_the_environment(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(CACHE_DIR_ENV, "outer")
    with cache_scope("inner") as root:
        assert root == (tmp_path / "inner").resolve() and root.is_absolute()
        assert cache_root() == root == cache_root(None)
        with cache_scope() as same:  # nested, without an override: the same root
            assert same == root
        assert os.environ[CACHE_DIR_ENV] == str(root)
    assert os.environ[CACHE_DIR_ENV] == "outer"
    (tmp_path / "file").write_text("x")
    from harness.core.errors import HarnessError

    with pytest.raises(HarnessError, match="is a file"), cache_scope("file"):
        pass
    assert os.environ[CACHE_DIR_ENV] == "outer"


def test_a_replay_called_as_a_function_keeps_its_memos_under_its_cache_dir(
        small_world: Path, tmp_path: Path, elsewhere: Path) -> None:
    from harness.references import cache as references_memo
    from harness.runtime.replay import ReplayConfig, replay
    from harness.world import World

    here = elsewhere
    references_memo.clear_process_memo()
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world), limit=2)
    for workers in (1, 2):  # this process, and a spawned helper
        replay(World(small_world, "fixture"), cfg, "oracle", {}, tmp_path / f"runs{workers}",
               progress=False, cache_dir=str(tmp_path / "cache"), workers=workers)
    references_memo.flush()
    assert sorted(os.listdir(here)) == [] and CACHE_DIR_ENV not in os.environ
    assert any(p.name.startswith("references-") for p in (tmp_path / "cache/memo").iterdir())
