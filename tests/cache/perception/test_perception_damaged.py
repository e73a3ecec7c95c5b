"""A damaged perception shard stops ``harness replay`` like a cache miss: one error line naming
the shard and the command that repairs it, exit status 1, no run written, never per-episode
agent ERRORs. The command it names does repair the cache."""

from __future__ import annotations

import os
import shlex
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from click.testing import CliRunner

from cache.perception.store import CATALOG_NAME, Catalog, ShardRecord, perception_dir
from harness.cli.main import main
from harness.references.episodes import References
from harness.runtime.replay import ReplayConfig, select_episodes
from harness.world import World


def _truncate(p: Path) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _garble(p: Path) -> None:  # same size, other bytes
    data = bytearray(p.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 16] = bytes(255 - b for b in data[mid:mid + 16])
    p.write_bytes(bytes(data))


def _delete(p: Path) -> None:
    p.unlink()


def _unreadable(p: Path) -> None:
    if os.geteuid() == 0:  # root reads through any permission: something no one can read
        p.unlink()
        p.mkdir()
    else:
        p.chmod(0)


DAMAGES: dict[str, Callable[[Path], None]] = {
    "truncated": _truncate, "garbled": _garble, "deleted": _delete, "unreadable": _unreadable}
EXPECT = {"truncated": "bytes, the catalogue says", "garbled": "content hash",
          "deleted": "the file is missing", "unreadable": "unreadable"}


def _replay(world: Path, cache: Path, runs: Path) -> tuple[int, str]:
    r = CliRunner().invoke(main, ["replay", "--agent", "random", "--perception", "sim",
                                  "--source", "fixture", "--root", str(world), "--cache-dir",
                                  str(cache), "--runs-dir", str(runs), "--limit", "3"])
    return r.exit_code, r.output


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_damaged_shard_stops_the_replay_and_names_the_repair(
        damage: str, small_world: Path, small_perception: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    world = World(small_world, "fixture")
    first = select_episodes(world, ReplayConfig(split="val_unseen", source="fixture",
                                                root=str(small_world), limit=1),
                            References(world))[0]
    pdir = perception_dir(cache)
    recs = Catalog(pdir / CATALOG_NAME).records(backend="sim", scan=first.scan)
    shard: ShardRecord = next(r for r in recs if r.kind == "detections")
    DAMAGES[damage](pdir / shard.path)

    code, out = _replay(small_world, cache, tmp_path / "runs")
    assert code == 1, out
    lines = [x for x in out.splitlines() if x.startswith("error:")]
    assert len(lines) == 1, out
    line = lines[0]
    assert str(pdir / shard.path) in line and EXPECT[damage] in line, line
    assert "Traceback" not in out and "ERROR" not in out
    assert not any((tmp_path / "runs").glob("random-*/episodes.parquet"))  # no run written
    cmd = line.split("repair it with: ", 1)[1]
    assert cmd.startswith(f"harness precompute --scans {first.scan} --backend sim "
                          f"--source fixture --root ")
    assert f"--cache-dir {cache}" in cmd

    # the named command repairs it (only the damaged shard is recomputed), and replay runs
    r = CliRunner().invoke(main, shlex.split(cmd)[1:] + ["--no-progress"])
    assert r.exit_code == 0, r.output
    fixed = next(x for x in Catalog(pdir / CATALOG_NAME).records(backend="sim", scan=first.scan)
                 if x.kind == "detections")
    assert fixed.sha256 == shard.sha256 and (pdir / fixed.path).is_file()
    code, out = _replay(small_world, cache, tmp_path / "runs")
    assert code == 0, out
