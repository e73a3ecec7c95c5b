"""End to end: NavGPT's ``observation=auto`` settled by the replay from the cached kinds.

On the small fixture world's shared sim perception (tests/conftest.py) plus the summaries of
its scans (mock LLM), a NavGPT replay shows each direction's summary and its manifest records
``observation=summaries`` as the data's choice; on the cache without them it is the nearest
caption, and an explicit ``observation=summaries`` there is refused before the run.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from cache.perception import PerceptionCache, PrecomputeConfig, precompute
from fixtures.golden import golden_scans
from harness.runtime.agent_config import ConfigError
from harness.runtime.records import read_manifest, read_records
from harness.runtime.replay import ReplayConfig, replay, run_agent_config
from harness.runtime.trace import steps_from_json
from harness.world import World

LIMIT = 3


@pytest.fixture(scope="module")
def with_summaries(small_world: Path, small_perception: Path,
                   tmp_path_factory: pytest.TempPathFactory) -> Path:
    cache = tmp_path_factory.mktemp("navgpt-summaries") / "cache"
    shutil.copytree(small_perception, cache)
    precompute(World(small_world, "fixture"), cache,
               PrecomputeConfig(kinds=("summaries",), scans=golden_scans(small_world),
                                progress=False))
    return cache


def _cfg(world: World) -> ReplayConfig:
    return ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=LIMIT,
                        perception="sim", llm_backend="mock", llm_model="mock-llm-v1")


def test_auto_is_settled_by_the_cached_summaries(world: World, small_perception: Path,
                                                 with_summaries: Path) -> None:
    cfg = _cfg(world)
    assert run_agent_config("navgpt", None, cfg, world, str(with_summaries))[1] == {
        "observation": "summaries"}
    assert run_agent_config("navgpt", None, cfg, world, str(small_perception))[1] == {
        "observation": "nearest-caption"}
    given = {"observation": "nearest-caption"}
    assert run_agent_config("navgpt", given, cfg, world, str(with_summaries))[1] == {}
    with pytest.raises(ConfigError, match="observation=summaries needs the summaries kind"):
        run_agent_config("navgpt", {"observation": "summaries"}, cfg, world,
                         str(small_perception))


def test_a_replay_shows_the_summaries_and_records_the_choice(world: World, tmp_path: Path,
                                                             with_summaries: Path) -> None:
    from harness.reports.tables import _changed_config

    run = replay(world, _cfg(world), "navgpt", {}, tmp_path / "runs", progress=False,
                 cache_dir=str(with_summaries))
    m = read_manifest(run)
    assert m.agent_config["observation"] == "summaries"
    assert m.inputs["settled"] == {"observation": "summaries"}
    assert "observation" not in _changed_config(m)  # the default's own choice: no note
    lookup = PerceptionCache.open(with_summaries, world=world)
    scans = {e.instr_id: e.scan for e in world.episodes("val_unseen")}
    records = read_records(run)
    assert len(records) == LIMIT
    for r in records:
        assert r.outcome != "ERROR", r.error
        first = steps_from_json(r.trace)[0]
        p = lookup.observation(scans[r.instr_id], first.viewpoint)
        assert p.summaries is not None
        assert sum(repr(t) in first.observation for t in p.summaries) >= 6
    other = replay(world, _cfg(world), "navgpt", {"observation": "nearest-caption"},
                   tmp_path / "runs", progress=False, cache_dir=str(with_summaries))
    mo = read_manifest(other)
    assert mo.run_id != m.run_id and "settled" not in mo.inputs
    assert _changed_config(mo) == {"observation": "nearest-caption"}
