"""``harness cache info|path|clear`` and ``harness precompute``, standalone through CliRunner,
on the fixture world and on the real REVERIE data (where masks and FREE are unavailable)."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from test_perception_support import fixture_world, real_world, smallest_scans

from cache.perception import ALL_KINDS, PerceptionCache, UnavailableError
from cache.perception.images import NO_SKYBOX
from harness.cli.perception import cache_group, precompute_command


def _run(cmd, args):  # type: ignore[no-untyped-def]
    r = CliRunner().invoke(cmd, [str(a) for a in args], catch_exceptions=False)
    return r


def test_precompute_info_clear_on_the_fixture_world(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    args = ["--root", world.root, "--cache-dir", tmp_path, "--scans", scan, "--image-size",
            "32x24", "--similarity", "fallback", "--kinds", "captions,detections",
            "--labels", "spaceship"]
    r = _run(precompute_command, args)
    assert r.exit_code == 0, r.output
    assert "2 shard(s) computed" in r.output
    r = _run(precompute_command, args)
    assert "0 shard(s) computed, 2 already there and valid" in r.output
    info = _run(cache_group, ["info", "--cache-dir", tmp_path])
    assert info.exit_code == 0
    assert "backend sim: 1 scan(s)" in info.output and "captions" in info.output
    assert "trigram-hash-384" in info.output and "FALLBACK" in info.output
    assert "views/s" in info.output
    js = json.loads(_run(cache_group, ["info", "--cache-dir", tmp_path, "--json"]).output)
    assert js["backends"][0]["backend"] == "sim"
    assert _run(cache_group, ["path", "--cache-dir", tmp_path]).output.strip() == str(tmp_path)
    assert _run(cache_group, ["path", "perception", "--cache-dir", tmp_path]).output.strip() \
        == str(tmp_path / "perception")
    r = _run(cache_group, ["clear", "--cache-dir", tmp_path, "--kind", "captions", "--yes"])
    assert "removed 1 shard(s)" in r.output
    listing = _run(cache_group, ["info", "--cache-dir", tmp_path]).output.splitlines()
    assert not any(ln.strip().startswith("captions") for ln in listing)  # no captions row
    r = _run(cache_group, ["clear", "--cache-dir", tmp_path, "--yes"])
    assert "empty" in _run(cache_group, ["info", "--cache-dir", tmp_path]).output


def test_precompute_summaries_through_the_llm_options(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    args = ["--root", world.root, "--cache-dir", tmp_path, "--scans", scan, "--kinds",
            "summaries", "--llm-backend", "mock", "--llm-model", "mock-llm-v1"]
    r = _run(precompute_command, args)
    assert r.exit_code == 0, r.output
    assert "2 shard(s) computed" in r.output and "LLM calls" in r.output
    # its shard lost, it is made again from the LLM cache alone
    for f in (tmp_path / "perception").rglob("kind=summaries/*/*.parquet"):
        f.unlink()
    r = _run(precompute_command, [*args, "--llm-cache"])
    assert r.exit_code == 0, r.output
    calls = r.output.split("summaries: ")[1].split()[0]
    assert f"{calls} LLM calls, {calls} from the LLM cache" in r.output
    info = _run(cache_group, ["info", "--cache-dir", tmp_path]).output
    assert "summaries" in info and "scene_summary=scene-summary-v1" in info
    # another model: the summaries it did not write are stale, and made again
    r = _run(precompute_command, [*args[:-1], "mock-careful"])
    assert r.exit_code == 0, r.output
    assert "1 shard(s) computed, 1 already there and valid" in r.output
    assert "1 stale removed" in r.output


def test_bad_options_are_clear_errors(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    base = ["--root", world.root, "--cache-dir", tmp_path]
    r = CliRunner().invoke(precompute_command, [str(a) for a in base] + ["--kinds", "nope"])
    assert r.exit_code != 0 and "unknown kind" in r.output
    r = CliRunner().invoke(precompute_command, [str(a) for a in base] + ["--image-size", "64"])
    assert r.exit_code != 0 and "WIDTHxHEIGHT" in r.output
    r = CliRunner().invoke(precompute_command, [str(a) for a in base] + [
        "--backend", "hf", "--captioner", str(tmp_path / "missing-blip")])
    assert r.exit_code == 1 and "missing-blip does not exist" in r.output
    r = CliRunner().invoke(precompute_command, [str(a) for a in base] + ["--scans", "NOSUCHSCAN"])
    assert r.exit_code == 1 and "NOSUCHSCAN" in r.output


def test_precompute_on_real_reverie_data(tmp_path) -> None:  # type: ignore[no-untyped-def]
    world = real_world()
    scan = min(world.scan_ids, key=lambda s: (world.scan(s).graph.number_of_nodes(), s))
    r = _run(precompute_command, ["--source", "reverie", "--root", world.root, "--cache-dir",
                                  tmp_path, "--scans", scan, "--similarity", "fallback"])
    assert r.exit_code == 0, r.output
    assert "3 shard(s) computed" in r.output and "3 unavailable" in r.output
    info = _run(cache_group, ["info", "--cache-dir", tmp_path]).output
    lines = {ln.split()[0]: ln for ln in info.splitlines() if ln.startswith("  ")
             and not ln.startswith("   ") and
             ln.split() and ln.split()[0] in ("masks", "free", "captions", "images")}
    assert "UNAVAILABLE" in lines["free"] and "no depth" in lines["free"]
    assert "UNAVAILABLE" in lines["masks"] and "UNAVAILABLE" not in lines["captions"]
    assert "UNAVAILABLE" in lines["images"] and NO_SKYBOX in lines["images"]
    pc = PerceptionCache.open(tmp_path, world=world)
    s = world.scan(scan)
    with_objects = [v for v in sorted(s.graph.nodes) if s.sightings.get(v)]
    assert with_objects
    vp = with_objects[0]
    obs = pc.observation(scan, vp)
    assert obs.masks is None and obs.free is None and "free" in obs.unavailable
    assert "images" not in obs.unavailable  # the default kinds leave images alone
    with_images = PerceptionCache.open(tmp_path, world=world, kinds=ALL_KINDS)
    obs_i = with_images.observation(scan, vp)
    assert obs_i.images is None and obs_i.unavailable["images"] == NO_SKYBOX
    with pytest.raises(UnavailableError, match="pass --images DIR"):
        obs_i.image(12)
    try:
        obs.clearance(next(iter(s.graph.neighbors(vp))))
    except UnavailableError as e:
        assert "no depth" in str(e) and scan in str(e)
    else:
        raise AssertionError("FREE on real data must be unavailable, not invented")
    # detections derive from the BBox visibility files: only where an object is annotated
    # (every box on an object matches one of the viewpoint's proposals, in that view)
    assert obs.proposals and any(obs.object_of(d) is not None for d in obs.detections)
    for d in obs.detections:
        oid = obs.object_of(d)
        if oid is not None:
            assert d.view in s.sightings[vp][oid].views
    names = {o.name.replace("#", " ") for o in s.sightings[vp].values()}
    assert any(any(n in c for n in names) for c in obs.captions)
    r = CliRunner().invoke(precompute_command, ["--source", "reverie", "--root", str(world.root),
                                                "--cache-dir", str(tmp_path), "--backend", "hf"])
    assert r.exit_code != 0 and "needs images" in r.output


def test_info_marks_a_truncated_shard_without_verify(tmp_path, tmp_path_factory) -> None:  # type: ignore[no-untyped-def]
    world = fixture_world(tmp_path_factory)
    scan = smallest_scans(world, 1)[0]
    r = _run(precompute_command, ["--root", world.root, "--cache-dir", tmp_path, "--scans", scan,
                                  "--image-size", "32x24", "--similarity", "fallback",
                                  "--kinds", "captions"])
    assert r.exit_code == 0, r.output
    (shard,) = (tmp_path / "perception").rglob("*.parquet")
    shard.write_bytes(shard.read_bytes()[:100])
    info = _run(cache_group, ["info", "--cache-dir", tmp_path])
    assert info.exit_code == 1
    row = next(ln for ln in info.output.splitlines() if ln.strip().startswith("captions"))
    assert "CORRUPT 1 of 1 part(s)" in row and " ok" not in row
    assert "100 bytes, catalogue says" in info.output
