"""No good run is lost: the run id follows the perception cache's content, a different run of
the same id is never written over it without ``overwrite``, a second replay of a run that is
being replayed stops, and the temporaries of killed writers are removed (only those)."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

from harness.core.errors import HarnessError
from harness.core.tempfiles import clean_stale, pid_alive, stale_temporaries
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation
from harness.runtime.records import RunExistsError, list_runs, read_manifest, read_records
from harness.runtime.replay import ReplayConfig, partial_dir, replay, resume_replay
from harness.world import World

# ---- agents whose answers depend on what the test changes -----------------------------------


class Parity:
    """FOUND when the start viewpoint's cached detections are odd in number, else NOT-FOUND:
    its records change whenever the detections do."""

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, observation: Observation) -> Action:
        dets = observation.perception.detections if observation.perception else None
        assert dets is not None
        return Action.found() if len(dets) % 2 else Action.not_found()


@agent("test-detection-parity", perception=True)
def _parity(context: AgentContext) -> Parity:
    return Parity()


#: What the flaky agent answers: a test changes it between two replays of one run id.
ANSWER = {"found": False}


class Flaky:
    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, observation: Observation) -> Action:
        return Action.found() if ANSWER["found"] else Action.not_found()


@agent("test-flaky")
def _flaky(context: AgentContext) -> Flaky:
    return Flaky()


def _config(world: World, **kw: Any) -> ReplayConfig:
    return ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=3,
                        **kw)


def _bytes(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run.iterdir())}


@pytest.fixture()
def world(small_world: Path) -> World:
    return World(small_world, "fixture")


# ---- the perception cache's content is part of the run id ----------------------------------


def _change_detections(cache: Path, scan: str) -> None:
    """Rewrite ``scan``'s detections shard without its first row and catalogue it, as a
    precompute with other results would: a consistent cache with other content."""
    import dataclasses

    from cache.perception.store import (
        CATALOG_NAME,
        Catalog,
        perception_dir,
        read_shard,
        shard_viewpoints,
        write_shard,
    )

    pdir = perception_dir(cache)
    cat = Catalog(pdir / CATALOG_NAME)
    rec = next(r for r in cat.records(backend="sim", scan=scan) if r.kind == "detections")
    table = read_shard(pdir, rec)
    w = write_shard(pdir, "sim", "detections", scan, rec.part,
                    table.slice(1).replace_schema_metadata(None), rec.spec_hash, rec.labels,
                    shard_viewpoints(table))
    cat.apply(upserts=[dataclasses.replace(rec, rows=w.rows, bytes=w.bytes, sha256=w.sha256)])


def test_a_changed_perception_cache_is_another_run(world: World, small_perception: Path,
                                                   tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    runs = tmp_path / "runs"
    cfg = _config(world, perception="sim")
    good = replay(world, cfg, "test-detection-parity", {}, runs, progress=False,
                  cache_dir=str(cache))
    before = _bytes(good)
    inputs = read_manifest(good).inputs
    assert inputs["perception"]["backend"] == "sim" and inputs["llm_answers"] is None
    _change_detections(cache, world.episodes("val_unseen")[0].scan)
    other = replay(world, cfg, "test-detection-parity", {}, runs, progress=False,
                   cache_dir=str(cache))
    assert other != good
    assert read_manifest(other).inputs["perception"] != inputs["perception"]
    assert _bytes(good) == before
    assert sorted(list_runs(runs)) == sorted([good, other])


def test_a_damaged_perception_cache_never_replaces_a_good_run(world: World,
                                                             small_perception: Path,
                                                             tmp_path: Path) -> None:
    from cache.perception.store import CATALOG_NAME, Catalog, perception_dir

    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    runs = tmp_path / "runs"
    cfg = _config(world, perception="sim")
    good = replay(world, cfg, "test-detection-parity", {}, runs, progress=False,
                  cache_dir=str(cache))
    before = _bytes(good)
    scan = world.episodes("val_unseen")[0].scan
    pdir = perception_dir(cache)
    rec = next(r for r in Catalog(pdir / CATALOG_NAME).records(backend="sim", scan=scan)
               if r.kind == "detections")
    path = pdir / rec.path
    path.write_bytes(path.read_bytes()[: rec.bytes // 2])  # truncated behind the catalogue
    # Whether the damage stops the run at once or ends its episodes in ERROR, the good run
    # stays as it was.
    with pytest.raises(HarnessError):
        replay(world, cfg, "test-detection-parity", {}, runs, progress=False,
               cache_dir=str(cache))
    assert list_runs(runs) == [good]
    assert _bytes(good) == before


# ---- a different run of the same id ----------------------------------------------------------


def test_a_different_run_of_the_same_id_needs_overwrite(world: World, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    ANSWER["found"] = False
    good = replay(world, _config(world), "test-flaky", {}, runs, progress=False)
    before = _bytes(good)
    # An identical rerun is fine without the flag, and writes the same bytes.
    assert replay(world, _config(world), "test-flaky", {}, runs, progress=False) == good
    assert _bytes(good) == before
    ANSWER["found"] = True
    try:
        with pytest.raises(RunExistsError, match="--overwrite") as err:
            replay(world, _config(world), "test-flaky", {}, runs, progress=False)
        assert "episodes" in str(err.value) or "outcomes" in str(err.value)
        assert _bytes(good) == before
        pdir = partial_dir(runs, good.name)
        assert (pdir / "episodes.jsonl").is_file()  # the new episodes are kept
        # Resuming with --overwrite writes them, without running them again.
        ANSWER["found"] = False
        assert resume_replay(runs, good.name, progress=False, overwrite=True) == good
    finally:
        ANSWER["found"] = False
    assert {r.decision for r in read_records(good)} == {"FOUND"}
    assert sorted(p.name for p in runs.iterdir()) == [good.name]


def test_the_same_rows_in_another_file_layout_are_the_same_run(world: World,
                                                              tmp_path: Path) -> None:
    """A run there whose episodes.parquet holds the same rows in other bytes (written by
    another pyarrow, in other row groups, with another codec) is this run: a rerun replaces
    it without --overwrite. A changed row in that layout is still another run."""
    import pyarrow.parquet as pq

    runs = tmp_path / "runs"
    ANSWER["found"] = False
    good = replay(world, _config(world), "test-flaky", {}, runs, progress=False)
    before = _bytes(good)
    path = good / "episodes.parquet"
    table = pq.read_table(path)
    pq.write_table(table, path, row_group_size=3, compression="snappy")
    assert path.read_bytes() != before["episodes.parquet"]
    assert replay(world, _config(world), "test-flaky", {}, runs, progress=False) == good
    assert _bytes(good) == before  # this writer's bytes again
    changed = table.set_column(table.schema.get_field_index("steps"), "steps",
                               pa.array([s + 1 for s in table.column("steps").to_pylist()],
                                        pa.int32()))
    pq.write_table(changed, path, row_group_size=3, compression="snappy")
    with pytest.raises(RunExistsError, match="its episode records differ"):
        replay(world, _config(world), "test-flaky", {}, runs, progress=False)
    assert pq.read_table(path).equals(changed)  # left as it was


def test_a_second_replay_of_a_run_being_replayed_stops(world: World, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    good = replay(world, _config(world), "test-flaky", {}, runs, progress=False)
    pdir = partial_dir(runs, good.name)
    pdir.mkdir()
    (pdir / "episodes.jsonl").write_text("")
    fd = os.open(pdir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # as the replay now running holds it
        with pytest.raises(HarnessError, match="being replayed by another process"):
            replay(world, _config(world), "test-flaky", {}, runs, progress=False)
        assert (pdir / "episodes.jsonl").exists()  # the running one's episodes are untouched
    finally:
        os.close(fd)
    replay(world, _config(world), "test-flaky", {}, runs, progress=False)
    assert not pdir.exists()


# ---- temporaries of killed writers -----------------------------------------------------------


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    assert not pid_alive(p.pid)
    return p.pid


def test_only_dead_writers_temporaries_of_the_asked_kind_go(tmp_path: Path) -> None:
    dead = _dead_pid()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        for name in (f".r1.tmp-{dead}", f".r1.tmp-{live.pid}", f".r2.tmp-{dead}-77",
                     ".r1.partial", f".r1.lock-{dead}", f"r1.tmp-{dead}"):
            (tmp_path / name).mkdir()
        (tmp_path / f".r3.old-{dead}").mkdir()  # a run moved aside by a writer killed mid-swap
        (tmp_path / f".r3.old-{dead}" / "manifest.json").write_text("{}")
        (tmp_path / "r4").mkdir()
        (tmp_path / f".r4.old-{dead}").mkdir()  # its new version made it into place
        assert [p.name for p in stale_temporaries(tmp_path, "r1")] == [f".r1.tmp-{dead}"]
        gone = clean_stale(tmp_path, None, kinds=("tmp", "old"), restore_old=True)
        assert sorted(p.name for p in gone) == sorted([f".r1.tmp-{dead}", f".r2.tmp-{dead}-77",
                                                       f".r4.old-{dead}"])
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted([
            f".r1.tmp-{live.pid}", ".r1.partial", f".r1.lock-{dead}", f"r1.tmp-{dead}", "r3",
            "r4"])
        assert (tmp_path / "r3" / "manifest.json").read_text() == "{}"
    finally:
        live.kill()
        live.wait()
