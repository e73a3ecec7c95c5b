"""References are computed once per world: shared by every References of the world in a
process, and read back from disk by the next process, equal to a fresh computation."""

from __future__ import annotations

from pathlib import Path

import pytest

import harness.references.episodes as episodes_module
from harness.references import cache as reference_cache
from harness.references.episodes import References, episode_reference
from harness.world import World


@pytest.fixture()
def fresh(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    reference_cache.clear_process_memo()
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(tmp_path / "cache"))
    yield tmp_path / "cache"
    reference_cache.clear_process_memo()


def _count_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    real = episodes_module.episode_reference

    def counted(*a, **k):  # type: ignore[no-untyped-def]
        calls[0] += 1
        return real(*a, **k)
    monkeypatch.setattr(episodes_module, "episode_reference", counted)
    return calls


def test_references_computed_once_and_equal(small_world: Path, fresh: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    world = World(small_world, "fixture")
    eps = world.episodes("val_unseen")
    calls = _count_calls(monkeypatch)
    first = [References(world).get(e) for e in eps]
    assert calls[0] == len(eps)
    # another References of the same world (tables: one per run) computes nothing
    again = [References(World(small_world, "fixture")).get(e) for e in eps]
    assert calls[0] == len(eps) and again == first
    # a later process: from the file, equal to the computation, bit for bit
    reference_cache.clear_process_memo()
    files = list((fresh / "memo").glob("references-*.json"))
    assert len(files) == 1 and world.version in files[0].name
    read = [References(World(small_world, "fixture")).get(e) for e in eps]
    assert calls[0] == len(eps)
    monkeypatch.undo()
    for e, r in zip(eps, read, strict=True):
        try:
            want: object = episode_reference(world.scan(e.scan), e)
        except (ValueError, KeyError) as err:
            want = f"no reference: {err}"
        assert r == want, e.instr_id


def test_other_world_or_code_is_another_memo(small_world: Path, fresh: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    world = World(small_world, "fixture")
    ep = world.episodes("val_unseen")[0]
    References(world).get(ep)
    reference_cache.flush()
    reference_cache.clear_process_memo()
    monkeypatch.setattr(reference_cache, "code_hash", lambda: "othercode000")
    calls = _count_calls(monkeypatch)
    References(World(small_world, "fixture")).get(ep)
    assert calls[0] == 1  # the code changed: computed again
    reference_cache.flush()
    assert len(list((fresh / "memo").glob("references-*.json"))) == 2


def test_a_garbled_memo_is_recomputed(small_world: Path, fresh: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    world = World(small_world, "fixture")
    ep = world.episodes("val_unseen")[0]
    want = References(world).get(ep)
    reference_cache.clear_process_memo()
    path = next((fresh / "memo").glob("references-*.json"))
    text = path.read_text()
    path.write_text(text.replace('"coverage":', '"coverage_":'))  # entries this code did not write
    calls = _count_calls(monkeypatch)
    assert References(World(small_world, "fixture")).get(ep) == want
    assert calls[0] == 1
