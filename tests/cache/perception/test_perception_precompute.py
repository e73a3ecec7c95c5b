"""Precompute and lookup: resumable (SIGKILL mid-run, rerun, identical cache), nothing
recomputed or duplicated, a growing vocabulary, damaged shards and catalogue disagreements."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_perception_support import fixture_world, smallest_scans
from where import REPO

from cache.perception import (
    CacheMissError,
    CorruptShardError,
    PerceptionCache,
    PrecomputeConfig,
    cache_info,
    format_info,
    precompute,
)
from cache.perception.errors import PrecomputeLockedError
from cache.perception.precompute import _Lock
from cache.perception.store import CATALOG_NAME, LOCK_NAME, Catalog, perception_dir
from cache.perception.types import ALL_KINDS

SMALL = {"width": 32, "height": 24, "similarity": "fallback"}


def _cfg(scans, **kw) -> PrecomputeConfig:  # type: ignore[no-untyped-def]
    return PrecomputeConfig(options=dict(SMALL), scans=tuple(scans), progress=False, **kw)


def _hashes(cache: Path) -> set[tuple[str, str, str, str, int]]:
    return {(r.kind, r.scan, r.part, r.sha256, r.rows)
            for r in Catalog(perception_dir(cache) / CATALOG_NAME).records()}


@pytest.fixture(scope="module")
def filled(tmp_path_factory):  # type: ignore[no-untyped-def]
    """One scan, every kind, uninterrupted: (world, scan, cache root, report)."""
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    cache = tmp_path_factory.mktemp("perception-cache")
    rep = precompute(world, cache, _cfg([scan]))
    return world, scan, cache, rep


def test_fills_every_kind_and_serves_observations(filled) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, rep = filled
    s = world.scan(scan)
    n = s.graph.number_of_nodes()
    assert rep.computed == 6 and rep.views == n * 36
    pc = PerceptionCache.open(cache, world=world)
    for vp in sorted(s.graph.nodes):
        obs = pc(scan, vp)  # the environment's observer signature
        assert len(obs.captions) == 36 and len(obs.masks) == 36
        assert obs.features.shape == (36, 128) and not obs.features.flags.writeable
        assert set(obs.free) == set(s.graph.neighbors(vp))
        assert all(r.clearance == pytest.approx(r.steps * 0.1) for r in obs.free.values())
        assert obs.masks[0].floor_mask().shape == (24, 32)
    vp = sorted(s.graph.nodes)[0]
    assert pc.observation(scan, vp) is pc.observation(scan, vp)  # served from memory
    by_rows = {r.kind: r.rows for r in pc.records()}
    assert by_rows["captions"] == n * 36 and by_rows["masks"] == n * 36
    assert by_rows["free"] == 2 * s.graph.number_of_edges()


def test_rerun_computes_nothing(filled) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    before = _hashes(cache)
    rep = precompute(world, cache, _cfg([scan]))
    assert rep.computed == 0 and rep.skipped == 6 and rep.views == 0
    assert _hashes(cache) == before


def test_misses_name_scan_viewpoint_and_command(filled) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    pc = PerceptionCache.open(cache)
    vp = sorted(world.scan(scan).graph.nodes)[0]
    with pytest.raises(CacheMissError) as e:
        pc.observation(scan, "f" * 32)
    assert scan in str(e.value) and "f" * 32 in str(e.value)
    assert f"harness precompute --scans {scan} --backend sim" in str(e.value)
    other = next(s for s in world.scan_ids if s != scan)
    with pytest.raises(CacheMissError, match=f"scan {other}"):
        pc.observation(other, sorted(world.scan(other).graph.nodes)[0])
    obs = pc.observation(scan, vp)
    assert obs.score("chair") >= 0.0  # in the vocabulary
    with pytest.raises(CacheMissError) as e2:
        obs.score("spaceship")
    assert "spaceship" in str(e2.value) and "--labels" in str(e2.value)
    with pytest.raises(CacheMissError, match="not a neighbour"):
        obs.clearance(vp)


def test_vocabulary_grows_without_recomputing(tmp_path_factory, filled) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    before = _hashes(cache)
    rep = precompute(world, cache, _cfg([scan], labels=("spaceship", "chair")))
    after = _hashes(cache)
    assert rep.computed == 1 and before < after  # one new detection part; the rest untouched
    new = [r for r in Catalog(perception_dir(cache) / CATALOG_NAME).records()
           if (r.kind, r.scan, r.part, r.sha256, r.rows) in after - before]
    assert len(new) == 1 and new[0].labels == ("spaceship",)
    pc = PerceptionCache.open(cache)
    obs = pc.observation(scan, sorted(world.scan(scan).graph.nodes)[0])
    assert "spaceship" in obs.labels and obs.score("spaceship") < 0.4  # absent everywhere
    # ... and the grown cache equals one computed with the whole vocabulary at once
    fresh = tmp_path_factory.mktemp("grown-at-once")
    precompute(world, fresh, _cfg([scan], kinds=("detections",), labels=("spaceship",)))
    pc2 = PerceptionCache.open(fresh, kinds=("detections",))
    obs2 = pc2.observation(scan, obs.viewpoint)
    assert sorted(map(repr, obs.detections)) == sorted(map(repr, obs2.detections))
    assert obs.labels == obs2.labels


def test_corrupt_shard_is_an_error_and_is_recomputed(tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    cache = tmp_path_factory.mktemp("corrupt")
    precompute(world, cache, _cfg([scan], kinds=("captions", "features")))
    good = _hashes(cache)
    pdir = perception_dir(cache)
    rec = next(r for r in Catalog(pdir / CATALOG_NAME).records() if r.kind == "captions")
    path = pdir / rec.path
    path.write_bytes(path.read_bytes()[:-40])  # truncated
    vp = sorted(world.scan(scan).graph.nodes)[0]
    with pytest.raises(CorruptShardError, match="truncated"):
        PerceptionCache.open(cache, kinds=("captions",)).observation(scan, vp)
    info = cache_info(cache, verify=True)
    assert [p for p, _ in info.corrupt] == [rec.path]
    assert "CORRUPT" in format_info(info)
    rep = precompute(world, cache, _cfg([scan], kinds=("captions", "features")))
    assert rep.computed == 1 and rep.stale_removed == 1 and _hashes(cache) == good
    # a file the catalogue lists but that is gone: an error, then recomputed
    path.unlink()
    with pytest.raises(CorruptShardError, match="missing"):
        PerceptionCache.open(cache, kinds=("captions",)).observation(scan, vp)
    precompute(world, cache, _cfg([scan], kinds=("captions", "features")))
    assert _hashes(cache) == good
    # a file no catalogue row lists is ignored, and reported
    orphan = path.with_name("part-stray.parquet")
    orphan.write_bytes(b"not parquet")
    assert PerceptionCache.open(cache, kinds=("captions",)).observation(scan, vp).captions
    assert any("part-stray" in o for o in cache_info(cache).orphans)


def test_stale_world_is_reported(filled, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    vp = sorted(world.scan(scan).graph.nodes)[0]
    assert PerceptionCache.open(cache, world=world, kinds=("captions",)).observation(scan, vp)
    import cache.perception.inputs as inputs

    # the same scan id, other world files: the shards are stale and never served
    monkeypatch.setattr(inputs, "input_hash", lambda w, s: "0" * 16)
    with pytest.raises(CacheMissError, match="stale"):
        PerceptionCache.open(cache, world=world, kinds=("captions",)).observation(scan, vp)


def test_second_precompute_is_refused_while_one_runs(filled) -> None:  # type: ignore[no-untyped-def]
    world, scan, cache, _ = filled
    with _Lock(perception_dir(cache) / LOCK_NAME):
        with pytest.raises(PrecomputeLockedError, match="another precompute"):
            precompute(world, cache, _cfg([scan]))


def test_throughput_is_recorded_and_shown(filled) -> None:  # type: ignore[no-untyped-def]
    _, _, cache, rep = filled
    info = cache_info(cache)
    # Other tests of this module add labels to the same cache (a detections-only kind set).
    t = next(t for t in info.backends[0].throughput if t.kinds.count(",") == len(ALL_KINDS) - 1)
    assert t.views >= rep.views and t.views_per_s > 0
    assert "views/s" in format_info(info)


def test_throughput_is_kept_per_kind_set(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    # A partial recompute (one kind) must not inflate the full pass's rate: two rate lines.
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    precompute(world, tmp_path, _cfg([scan]))
    full = cache_info(tmp_path).backends[0].throughput
    (shard,) = [p for p in (tmp_path / "perception").rglob("*.parquet") if "captions" in str(p)]
    shard.write_bytes(shard.read_bytes()[:50])
    precompute(world, tmp_path, _cfg([scan]))
    rates = {t.kinds: t for t in cache_info(tmp_path).backends[0].throughput}
    assert len(rates) == 2 and rates[full[0].kinds] == full[0]


def _precompute_cmd(root: Path, cache: Path, scans: list[str], workers: int) -> list[str]:
    code = "from harness.cli.perception import precompute_command as c; c()"
    return [sys.executable, "-c", code, "--source", "fixture", "--root", str(root),
            "--cache-dir", str(cache), "--scans", ",".join(scans), "--image-size", "32x24",
            "--similarity", "fallback", "--workers", str(workers), "--no-progress"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scans = smallest_scans(world, 3)  # two workers, three scans: one is always still pending
    ref = tmp_path_factory.mktemp("uninterrupted")
    t0 = time.monotonic()
    precompute(world, ref, _cfg(scans))
    return world, scans, _hashes(ref), time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.parametrize("workers,trigger", [(2, "first-file"), (1, "timer")])
def test_sigkill_mid_run_then_rerun_equals_uninterrupted(tmp_path_factory, uninterrupted,
                                                         workers, trigger) -> None:  # type: ignore[no-untyped-def]
    world, scans, expected, seconds = uninterrupted
    assert len(expected) == 18
    cache = tmp_path_factory.mktemp(f"killed-{trigger}")
    data = perception_dir(cache) / "data"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(_precompute_cmd(world.root, cache, scans, workers), cwd=REPO,
                            env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    t0 = time.monotonic()
    deadline = t0 + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if trigger == "first-file":  # the first shard (or its temporary file) appears
            if data.is_dir() and any(data.rglob("*.parquet*")):
                break
        elif data.is_dir() and time.monotonic() - t0 > 0.5 * seconds:  # mid-run, anywhere
            break
        time.sleep(0.01)
    assert proc.poll() is None, "precompute finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # the parent and its workers, mid-shard
    proc.wait()
    partial = _hashes(cache)
    assert partial < expected  # something may be done, not everything
    rep = precompute(world, cache, _cfg(scans))
    assert _hashes(cache) == expected
    assert rep.computed == 18 - len(partial)
    # nothing duplicated: one row per key, and no file beyond those the catalogue lists
    info = cache_info(cache)
    assert not info.orphans and not info.temporary
    assert sum(k.parts for b in info.backends for k in b.kinds) == 18


def test_sql_views_over_catalogued_shards(filled) -> None:  # type: ignore[no-untyped-def]
    from cache.perception import sql_views

    world, scan, cache, _ = filled
    con = sql_views(cache)
    n = world.scan(scan).graph.number_of_nodes()
    assert con.execute("SELECT count(*) FROM captions").fetchone() == (36 * n,)
    got = con.execute("SELECT DISTINCT backend, kind, scan FROM free").fetchall()
    assert got == [("sim", "free", scan)]
    one = con.execute("SELECT count(*) FROM shards WHERE kind = 'detections'").fetchone()
    assert one is not None and one[0] >= 1
