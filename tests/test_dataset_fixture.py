"""End to end on the small fixture world: mock LLM, sim detector, ``harness build-dataset``.

Three builds: ``a`` with empty caches (every LLM answer and every detection computed), ``b``
with other empty caches, ``c`` replay-only on ``a``'s caches. All three must be byte-identical.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from harness.cli.dataset import build_dataset_command
from harness.dataset import avoid_conflict, object_phrase
from harness.references.episodes import episode_reference
from harness.world import World, load_dataset


def _builder() -> Any:
    try:
        from fixtures import build_fixture_world
    except ImportError:
        try:  # where the generator lives until the package exports it
            from fixtures.generate import build_fixture_world
        except ImportError as exc:
            pytest.skip(f"fixtures.build_fixture_world is not importable yet: {exc}")
    return build_fixture_world


@pytest.fixture(scope="module")
def world_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fixture-world") / "small-s0"
    return Path(_builder()(root, "small", 0))


def _build(root: Path, out: Path, cache: Path, *extra: str) -> tuple[str, float]:
    t0 = time.perf_counter()
    res = CliRunner().invoke(build_dataset_command, [
        "--source", "fixture", "--root", str(root), "--out", str(out), "--cache-dir", str(cache),
        "--llm-backend", "mock", "--verifier", "perception", "--detector", "sim", *extra],
        catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.output, time.perf_counter() - t0


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def built(world_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("builds")
    out1, t1 = _build(world_root, tmp / "a", tmp / "cache-a")
    out2, _ = _build(world_root, tmp / "b", tmp / "cache-b")
    out3, _ = _build(world_root, tmp / "c", tmp / "cache-a", "--llm-cache")
    return {"root": world_root, "dirs": [tmp / "a", tmp / "b", tmp / "c"],
            "caches": [tmp / "cache-a", tmp / "cache-b"], "outputs": [out1, out2, out3],
            "seconds": t1}


def test_runs_in_seconds_and_is_byte_identical(built: dict[str, Any]) -> None:
    a, b, c = (_files(d) for d in built["dirs"])
    # Seconds when the machine is idle (about 5 s with empty caches); the bound only catches
    # a pathological slowdown on a loaded machine.
    assert built["seconds"] < 120
    assert "VLNNF_val_unseen.json" in a and "manifest.json" in a
    # A fresh cache (answers computed again) and a replay-only run give the same bytes.
    assert sorted(a) == sorted(b) == sorted(c)
    assert [n for n in a if a[n] != b[n]] == []
    assert [n for n in a if a[n] != c[n]] == []
    assert "misses 0" in built["outputs"][2]


def test_the_builders_answers_live_apart_from_the_agents(built: dict[str, Any]) -> None:
    """The rewriter's answers name the NOT-FOUND episodes and their target rooms' objects:
    they go to ``<cache>/llm-dataset``, and the agents' store ``<cache>/llm`` (what a replay
    opens for its model handles) holds none of them."""
    from cache.llm import open_llm
    from cache.llm.cache import cache_stats, default_cache_dir

    cache = built["caches"][0]
    assert default_cache_dir(cache, "dataset") == cache / "llm-dataset"
    assert cache_stats(cache / "llm-dataset").entries > 0
    assert not (cache / "llm").exists()
    with open_llm("mock", None, "read-write", cache) as agents_llm:
        assert agents_llm.cache_dir == cache / "llm"
    assert cache_stats(cache / "llm").entries == 0
    with pytest.raises(ValueError, match="unknown LLM store"):
        default_cache_dir(cache, "shared")


def test_pairs_share_context_and_nf_targets_are_absent(built: dict[str, Any]) -> None:
    out = built["dirs"][0]
    world = World(built["root"], "fixture", dataset=out)
    report = json.loads((out / "filtering_report.json").read_text())
    for split in world.splits():
        eps = load_dataset(out / f"VLNNF_{split}.json", split)
        assert eps, split
        assert eps == world.episodes(split)
        rows = {r["instr_id"]: r for r in json.loads((out / f"VLNNF_{split}.json").read_text())}
        found = {e.pair_id: e for e in eps if e.label.value == "FOUND"}
        nf = [e for e in eps if e.label.value == "NOT_FOUND"]
        assert len(found) == len(nf) == report[split]["kept_pairs"]
        rep = report[split]
        assert rep["kept_pairs"] + sum(rep["dropped"].values()) == rep["reverie_instructions"]
        for e in nf:
            f = found[e.pair_id]
            assert e.instr_id == f.instr_id + "_nf" and f.instr_id == f.pair_id
            assert (e.scan, e.start, e.heading, e.gt_path, e.obj_id, e.protocol) == \
                (f.scan, f.start, f.heading, f.gt_path, f.obj_id, f.protocol)
            scan = world.scan(e.scan)
            room = scan.room(e.goal)
            assert rows[e.instr_id]["target_room"] == room.id
            names = {object_phrase(s.name) for vp in room.viewpoints
                     for s in scan.sightings.get(vp, {}).values()}
            assert avoid_conflict(e.target, sorted(names)) is None, (e.instr_id, e.target)
            ref = episode_reference(scan, e)
            assert ref.explore_path == tuple(rows[e.instr_id]["explore_path"])
            assert ref.explore_length == pytest.approx(rows[e.instr_id]["explore_length"])
            assert ref.passes(0.85)


def test_tables_and_audit(built: dict[str, Any]) -> None:
    out = built["dirs"][0]
    stats = (out / "stats.csv").read_text().splitlines()
    assert stats[0] == "Split,#Scans,#Pairs,#Instr.,#FOUND,#NF"
    assert [line.split(",")[0] for line in stats[1:]] == ["Train", "Val-seen", "Val-unseen"]
    shift = json.loads((out / "distribution_shift.json").read_text())
    assert set(shift["all"]) == {"filtering_only", "final"}
    assert len(shift["all"]["final"]) == 7
    audit = json.loads((out / "audit_sample.json").read_text())
    pairs = {s: json.loads((out / "filtering_report.json").read_text())[s]["kept_pairs"]
             for s in ("train", "val_seen", "val_unseen")}
    import math

    assert len(audit) == sum(math.ceil(0.05 * n) for n in pairs.values())
    assert all(row["room_viewpoints"] and row["new_object"] for row in audit)


def test_verifier_labels_are_cached_for_replays(built: dict[str, Any]) -> None:
    from cache.perception.lookup import PerceptionCache
    from cache.perception.types import DETECTIONS
    from harness.dataset import PerceptionVerifier

    out, cache_root = built["dirs"][0], built["caches"][0]
    world = World(built["root"], "fixture")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["verifier"]["backend"] == "perception"
    assert manifest["verifier"]["detector"] == "sim"
    report = json.loads((out / "filtering_report.json").read_text())
    # The sim detector's confusions make the verifier reject some candidates.
    assert sum(r["rejected_attempts"]["verifier_detected"] for r in report.values()) > 0
    cache = PerceptionCache.open(cache_root, backend="sim", kinds=(DETECTIONS,), world=world)
    for split in world.splits():
        for row in json.loads((out / f"VLNNF_{split}.json").read_text()):
            if row["label"] != "NOT_FOUND":
                continue
            labels = set().union(*[set(r.labels) for r in cache.records(row["scan"])
                                   if r.kind == DETECTIONS])
            assert row["target"] in labels, (row["instr_id"], row["target"])
            for vp in row["provenance"]["blacklisted"]:
                assert vp in labels
    # A replay of one verification finds everything cached: no precompute run.
    nf = next(r for r in json.loads((out / "VLNNF_val_unseen.json").read_text())
              if r["label"] == "NOT_FOUND")
    ver = PerceptionVerifier(world, str(cache_root), "sim")
    room = world.scan(nf["scan"]).room(nf["path"][-1])
    score = ver.max_scores(nf["scan"], sorted(room.viewpoints), [nf["target"]])[nf["target"]]
    assert ver.precompute_runs == 0
    assert score == nf["provenance"]["verifier_max_score"]
