"""ROAM's stage 1 from the agent memo (``agents.roam.navigator_memo``, ``harness.core.agent_memo``):
a run that shares the navigator's checkpoint, episodes, world and perception with an earlier
one writes the same bytes as a run that computes everything, without running the DUET
model; damaged, altered or short entries are computed again; the memo's key changes with each
input the agent does not see."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from where import REPO

from harness.core.agent_memo import MemoStore
from harness.core.canonical import canonical_json
from harness.runtime.agent_config import read_config_file
from harness.runtime.records import read_records
from harness.runtime.replay import ReplayConfig, replay
from harness.world import World

LIMIT = 6
CONFIGS = REPO / "agents" / "roam" / "configs"
#: Enough episodes that the tiny navigator walks more than one step in at least two of them.
LONG_LIMIT = 24
RUN_FILES = ("manifest.json", "episodes.parquet")  # calls.parquet: the LLM cache statuses


@pytest.fixture(scope="module")
def cache(world: World, small_perception: Path, tmp_path_factory: pytest.TempPathFactory
          ) -> Path:
    """A cache root of its own (the memo is written under it) with the tiny navigator."""
    from agents.roam.train import tiny_navigator

    root = tmp_path_factory.mktemp("roam-memo")
    shutil.copytree(small_perception / "perception", root / "perception")
    tiny_navigator(world, root)
    return root


def _run(world: World, cache: Path, runs: Path, monkeypatch: pytest.MonkeyPatch,
         memo: bool = True, limit: int = LIMIT, **extra: Any) -> Path:
    monkeypatch.setenv("HARNESS_AGENT_MEMO", "on" if memo else "off")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=limit,
                       perception="sim", llm_backend="mock", llm_model="mock-llm-v1")
    args = {**read_config_file(CONFIGS / "full.toml"), **extra}
    return replay(world, cfg, "roam", args, runs, progress=False, cache_dir=str(cache))


def _entries(cache: Path) -> list[Path]:
    return sorted((cache / "memo" / "agents" / "roam-navigator").rglob("*.json"))


def _same_run(a: Path, b: Path) -> None:
    assert a.name == b.name
    for name in RUN_FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def _no_model(monkeypatch: pytest.MonkeyPatch) -> None:
    from agents.duet.agent import DuetAgent

    def refuse(*_: Any) -> Any:
        raise AssertionError("the DUET model ran: stage 1 was not read from the memo")

    monkeypatch.setattr(DuetAgent, "reset", refuse)
    monkeypatch.setattr(DuetAgent, "act", refuse)


def test_a_run_sharing_stage_one_reads_it_from_the_memo_with_the_same_bytes(
        world: World, cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.rmtree(cache / "memo" / "agents", ignore_errors=True)
    first = _run(world, cache, tmp_path / "first", monkeypatch)
    assert len(_entries(cache)) == LIMIT  # one per episode, all of them two-stage
    assert all(r.outcome != "ERROR" for r in read_records(first))
    computed = _run(world, cache, tmp_path / "computed", monkeypatch, memo=False, tau=0.6)
    with monkeypatch.context() as m:
        _no_model(m)
        # the tau sweep's next point: the explorer differs, stage 1 does not
        memoised = _run(world, cache, tmp_path / "memoised", m, tau=0.6)
        again = _run(world, cache, tmp_path / "again", m)
    _same_run(computed, memoised)
    _same_run(first, again)
    records = read_records(memoised)
    assert all(r.outcome != "ERROR" for r in records), [r.error for r in records]
    # what the memo replays is the navigator's own log: the hand-off is ROAM's
    assert any("decision 1: " in r.trace for r in records)


def test_the_same_checkpoint_under_another_name_is_another_entry(
        world: World, cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The navigator's first line names its checkpoint file: a copy elsewhere (same sha256)
    must not replay the original's line."""
    from agents.roam.navigator import find_selected

    _run(world, cache, tmp_path / "fill", monkeypatch)
    copy = tmp_path / "imported" / "navigator.pt"
    copy.parent.mkdir()
    shutil.copy(find_selected("small", cache), copy)
    computed = _run(world, cache, tmp_path / "computed", monkeypatch, memo=False,
                    navigator_checkpoint=str(copy))
    memoised = _run(world, cache, tmp_path / "memoised", monkeypatch,
                    navigator_checkpoint=str(copy))
    _same_run(computed, memoised)
    assert "imported/navigator.pt" in read_records(memoised)[0].trace


def _rewrite(path: Path, change: Any) -> None:
    data = json.loads(path.read_text())
    change(data["value"])
    text = canonical_json(data["value"])
    import hashlib

    data["sha256"] = hashlib.sha256(text.encode()).hexdigest()
    path.write_text(canonical_json(data))


def test_damaged_altered_or_short_entries_are_computed_again(
        world: World, cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.rmtree(cache / "memo" / "agents", ignore_errors=True)
    computed = _run(world, cache, tmp_path / "computed", monkeypatch, memo=False,
                    limit=LONG_LIMIT)
    _run(world, cache, tmp_path / "fill", monkeypatch, limit=LONG_LIMIT)
    entries = _entries(cache)
    good = {p: p.read_bytes() for p in entries}
    long = [p for p in entries if len(json.loads(p.read_text())["value"]["steps"]) >= 2]
    others = [p for p in entries if p not in long[:2]]
    assert len(long) >= 2 and len(others) >= 2
    _rewrite(long[0], lambda v: v["steps"][0].update(at="somewhere-else"))  # another walk
    _rewrite(long[1], lambda v: v.update(steps=v["steps"][:1]))  # a smaller budget's
    cut, tampered = others[:2]
    cut.write_bytes(good[cut][: len(good[cut]) // 2])  # cut by a crash
    data = json.loads(tampered.read_text())
    data["value"]["steps"][0]["detail"] = "edited"  # without its sha256
    tampered.write_text(canonical_json(data))
    again = _run(world, cache, tmp_path / "again", monkeypatch, limit=LONG_LIMIT)
    _same_run(computed, again)
    # each one was computed and written again
    assert {p: p.read_bytes() for p in _entries(cache)} == good


def test_the_key_holds_each_input_the_agent_does_not_see(tmp_path: Path) -> None:
    def memo(inputs: dict[str, Any], shards: str = "s1") -> MemoStore:
        return MemoStore(tmp_path, lambda: inputs, lambda scan: {"scan": scan, "sh": shards})

    base = {"code": "c1", "data": "d1", "max_steps": 40}
    key = {"checkpoint": "abc", "episode": {"instr_id": "e1"}}
    m = memo(base)
    assert m.get("nav", "scanA", key) is None
    m.put("nav", "scanA", key, {"steps": [1, 2]})
    assert m.get("nav", "scanA", key) == {"steps": [1, 2]}
    assert memo(dict(base)).get("nav", "scanA", key) == {"steps": [1, 2]}  # a new process
    paths = {m.path("nav", "scanA", key),
             memo({**base, "code": "c2"}).path("nav", "scanA", key),
             memo({**base, "data": "d2"}).path("nav", "scanA", key),
             memo({**base, "max_steps": 20}).path("nav", "scanA", key),
             memo(base, shards="s2").path("nav", "scanA", key),
             m.path("nav", "scanB", key),
             m.path("other", "scanA", key),
             m.path("nav", "scanA", {**key, "checkpoint": "abd"})}
    assert len(paths) == 8
    for other in ({**base, "code": "c2"}, {**base, "data": "d2"}):
        assert memo(other).get("nav", "scanA", key) is None
    # an entry moved under another key's name is foreign
    target = m.path("nav", "scanA", {"k": 2})
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(m.path("nav", "scanA", key), target)
    assert m.get("nav", "scanA", {"k": 2}) is None
    with pytest.raises(ValueError, match="plain folder name"):
        m.path("../up", "scanA", key)


def test_an_entry_that_is_not_a_regular_file_reads_as_absent(tmp_path: Path) -> None:
    import os

    m = MemoStore(tmp_path, lambda: {}, lambda scan: None)
    fifo, folder = m.path("nav", "s", {"k": 1}), m.path("nav", "s", {"k": 2})
    fifo.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(fifo)  # reading it would block the replay
    folder.mkdir(parents=True)
    assert m.get("nav", "s", {"k": 1}) is None and m.get("nav", "s", {"k": 2}) is None


def test_an_unwritable_memo_is_skipped(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    m = MemoStore(blocker / "agents", lambda: {}, lambda scan: None)
    m.put("nav", "s", {"k": 1}, [1])  # no error: a memo only saves time
    assert m.get("nav", "s", {"k": 1}) is None


def test_the_runtime_keys_entries_by_every_shard_the_lookup_serves(
        small_world: Path, small_perception: Path) -> None:
    """The harness's part of the key holds each perception shard of the scan that the
    lookup serves, the objects kind too (served whenever cached, whatever the kinds
    loaded): a changed or added shard of the scan is another entry, another scan's is not."""
    from dataclasses import replace
    from types import SimpleNamespace

    from cache.perception.types import OBJECTS
    from harness.runtime.replay import RunSpec, _Runtime

    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world),
                       perception="sim", llm_backend="mock", llm_model="mock-llm-v1")
    world = World(small_world, "fixture")
    scan = world.episodes("val_unseen")[0].scan

    def entry(change: Any = None) -> Path:
        rt = _Runtime(RunSpec("navgpt", {}, cfg, cache_dir=str(small_perception)), world)
        records = rt.observer.records  # type: ignore[union-attr]
        if change is not None:
            rt.observer.records = lambda s: change(records(s), s)  # type: ignore[union-attr]
        return rt.session.store.path("nav", scan, {"k": 1})  # type: ignore[union-attr]

    base = entry()
    assert entry() == base  # a new process, the same inputs
    objects = SimpleNamespace(kind=OBJECTS, scan=scan, part="all", status="ok", sha256="ab")
    assert entry(lambda rs, s: [*rs, objects] if s == scan else rs) != base
    assert entry(lambda rs, s: [replace(rs[0], sha256="0" * 64), *rs[1:]] if rs else rs) != base
    other = SimpleNamespace(kind=OBJECTS, scan="elsewhere", part="all", status="ok", sha256="ab")
    assert entry(lambda rs, s: [*rs, other]) == base


def test_a_run_read_from_the_memo_loads_no_model_nor_torch(
        world: World, cache: Path, tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    # two fresh processes replay the same episodes: the first records stage 1 in the memo,
    # the second replays it all, so it never loads the navigator (nor imports torch)
    code = ("import sys\n"
            "from harness.cli.main import main\n"
            "try:\n"
            "    main(sys.argv[1:])\n"
            "except SystemExit as e:\n"
            "    assert not e.code, e.code\n"
            "print('torch loaded' if 'torch' in sys.modules else 'no torch')\n")
    memo = tmp_path / "cache"
    shutil.copytree(cache, memo)
    shutil.rmtree(memo / "memo", ignore_errors=True)
    env = {**os.environ, "HARNESS_AGENT_MEMO": "on", "HARNESS_CACHE_DIR": str(memo)}
    out = []
    for name in ("first", "again"):
        argv = ["replay", "--agent", "roam", "--config", str(CONFIGS / "full.toml"),
                "--root", str(world.root), "--perception", "sim", "--llm-model",
                "mock-llm-v1", "--limit", str(LIMIT), "--cache-dir", str(memo),
                "--runs-dir", str(tmp_path / name)]
        got = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True,
                             text=True, env=env, cwd=CONFIGS.parents[2], timeout=600)
        assert got.returncode == 0, got.stderr[-2000:]
        out.append(got.stdout.strip().splitlines())
    assert [o[-1] for o in out] == ["torch loaded", "no torch"]
    _same_run(Path(out[0][-2]), Path(out[1][-2]))
