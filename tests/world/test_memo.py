"""World.version with the on-disk file-digest memo: the same value as hashing every file, and
a changed file (new content, same size; or replaced by another file) changes it."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest

import harness.core.memo as memo
from harness.world.world import World


def _plain_version(world: World) -> str:
    """World.version as it was computed before the memo (every file read)."""
    h = hashlib.sha256()
    for p in sorted(p for p in world.root.rglob("*") if p.is_file()):
        h.update(f"0:{p.relative_to(world.root)}".encode())
        h.update(b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:16]


@pytest.fixture()
def world_copy(small_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(tmp_path / "cache"))
    return Path(shutil.copytree(small_world, tmp_path / "world"))


def test_version_memo_matches_and_sees_changes(world_copy: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    v1 = World(world_copy, "fixture").version
    assert v1 == _plain_version(World(world_copy, "fixture"))
    assert memo.memo_path(memo.FILE_DIGESTS).is_file()

    # unchanged files are not read again: a second version reads no file's content
    def no_read(*a: object, **k: object) -> object:
        raise AssertionError("a file was hashed although the memo knew it")
    monkeypatch.setattr(memo.hashlib, "file_digest", no_read)
    assert World(world_copy, "fixture").version == v1
    monkeypatch.undo()
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(world_copy.parent / "cache"))

    # same size, other content (an edit in place moves mtime_ns)
    bbox = sorted((world_copy / "reverie" / "BBox").glob("*.json"))[0]
    data = bbox.read_bytes()
    st = bbox.stat()
    edited = data.replace(b'"', b"'", 1)
    assert len(edited) == len(data) and edited != data
    bbox.write_bytes(edited)
    os.utime(bbox, ns=(st.st_atime_ns, st.st_mtime_ns + 1000))
    v2 = World(world_copy, "fixture").version
    assert v2 != v1 and v2 == _plain_version(World(world_copy, "fixture"))

    # replaced by another file (new inode) with the very size and mtime of the memo's entry
    st = bbox.stat()
    tmp = bbox.with_name("x.tmp")
    tmp.write_bytes(data)
    os.utime(tmp, ns=(st.st_atime_ns, st.st_mtime_ns))
    os.replace(tmp, bbox)
    assert World(world_copy, "fixture").version == v1

    # a new file counts too
    (world_copy / "orist" / "extra.txt").write_text("x")
    assert World(world_copy, "fixture").version == _plain_version(World(world_copy, "fixture"))


def test_damaged_memo_is_ignored(world_copy: Path) -> None:
    v1 = World(world_copy, "fixture").version
    path = memo.memo_path(memo.FILE_DIGESTS)
    entries = memo.read_memo(path)
    # a memo claiming wrong digests for the right stamps would be trusted; a garbled file is not
    path.write_text("{not json")
    assert World(world_copy, "fixture").version == v1
    assert memo.read_memo(path).keys() == entries.keys()


def test_tree_files_order_is_pathlib_order(tmp_path: Path) -> None:
    for rel in ("a/b", "a-c", "a/a/z", "b", "a.b/c", "A"):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(rel)
    want = [str(p.relative_to(tmp_path)) for p in sorted(tmp_path.rglob("*")) if p.is_file()]
    assert [r for r, _ in memo.tree_files(tmp_path)] == want


def test_digests_memo_is_parsed_again_only_when_its_file_changed(
        world_copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    v1 = World(world_copy, "fixture").version  # writes the memo
    reads: list[Path] = []
    real = memo.read_memo

    def counted(path: Path) -> dict[str, object]:
        reads.append(path)
        return real(path)

    monkeypatch.setattr(memo, "read_memo", counted)
    for _ in range(3):  # a command opening the world again and again
        assert World(world_copy, "fixture").version == v1
    assert reads == []
    # another process rewrites the memo (here: with nothing in it): it is read again, and the
    # version is still what hashing the files gives
    path = memo.memo_path(memo.FILE_DIGESTS)
    memo.write_memo(path, {})
    os.utime(path, ns=(1, 1))
    assert World(world_copy, "fixture").version == v1
    assert reads == [path]


def test_clear_memo_removes_the_agents_memos_or_every_memo(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from harness.cli.main import main
    from harness.core.agent_memo import MemoStore

    cache = tmp_path / "cache"
    am = MemoStore(cache / "memo" / "agents", lambda: {"code": "c"}, lambda scan: None)
    for k in range(3):
        am.put("roam-navigator", "scanA", {"k": k}, {"steps": list(range(k))})
    memo.write_memo(memo.memo_path("file-digests", cache), {"/x": [[1, 2, 3], "ab"]})
    runner = CliRunner()
    out = runner.invoke(main, ["cache", "clear-memo", "--agents", "--cache-dir", str(cache)])
    assert out.exit_code == 0, out.output
    assert "removed 3 file(s)" in out.output
    assert not (cache / "memo" / "agents").exists()
    assert memo.read_memo(memo.memo_path("file-digests", cache)) == {"/x": [[1, 2, 3], "ab"]}
    assert am.get("roam-navigator", "scanA", {"k": 1}) is None  # gone: computed again
    out = runner.invoke(main, ["cache", "clear-memo", "--cache-dir", str(cache)])
    assert out.exit_code == 0 and "removed 1 file(s)" in out.output
    assert not (cache / "memo").exists()
    out = runner.invoke(main, ["cache", "clear-memo", "--cache-dir", str(cache)])
    assert out.exit_code == 0 and "no memo to remove" in out.output
