"""Replay over the caches: observations carry cached perception only, LLM answers come from the
LLM cache, and a strict miss of either stops the run with what to fill."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from cache.perception import PerceptionCache, PrecomputeConfig, precompute
from cache.perception.types import CAPTIONS, DETECTIONS
from fixtures import build_fixture_world
from harness.agent_api import AgentContext, EpisodeSpec, agent
from harness.env import Action, Observation
from harness.errors import CacheMiss
from harness.records import list_runs, read_calls, read_records
from harness.replay import ReplayConfig, replay
from harness.world import World

SEEN: list[Any] = []


class Probe:
    """Records the perception of every observation, then says NOT-FOUND at once."""

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, observation: Observation) -> Action:
        SEEN.append(observation.perception)
        return Action.not_found()


@agent("perception-probe")
def _probe(context: AgentContext) -> Probe:
    return Probe()


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    root = build_fixture_world(tmp_path_factory.mktemp("w") / "world", "small", 0)
    return World(root, "fixture")


def _config(world: World, **kw: Any) -> ReplayConfig:
    return ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=3,
                        perception="sim", **kw)


@pytest.mark.slow
def test_replay_reads_observations_from_the_cache(world: World, tmp_path: Path) -> None:
    scan = world.episodes("val_unseen")[0].scan
    cache = tmp_path / "cache"
    precompute(world, cache, PrecomputeConfig(scans=(scan,), progress=False,
                                              options={"similarity": "fallback"}))
    SEEN.clear()
    run = replay(world, _config(world), "perception-probe", {}, tmp_path / "runs",
                 progress=False, cache_dir=str(cache))
    records = read_records(run)
    eps = {e.instr_id: e for e in world.episodes("val_unseen")}
    assert all(eps[r.instr_id].scan == scan for r in records)  # the first 3 share one scan
    want = PerceptionCache.open(cache, backend="sim", world=world)
    assert [p.viewpoint for p in SEEN] == [eps[r.instr_id].start for r in records]
    assert all(p == want.observation(scan, p.viewpoint) for p in SEEN)


def test_a_cache_miss_stops_the_run(world: World, tmp_path: Path) -> None:
    scan = world.episodes("val_unseen")[0].scan
    cache = tmp_path / "cache"
    # Only captions and detections: the lookup's masks / FREE / features are missing.
    precompute(world, cache, PrecomputeConfig(scans=(scan,), kinds=(CAPTIONS, DETECTIONS),
                                              progress=False,
                                              options={"similarity": "fallback"}))
    with pytest.raises(CacheMiss, match="harness precompute"):
        replay(world, _config(world), "perception-probe", {}, tmp_path / "runs",
               progress=False, cache_dir=str(cache))
    # No run is written; only the hidden partial run stays, to --resume after the fill.
    assert list_runs(tmp_path / "runs") == []
    assert [p.name.endswith(".partial") for p in (tmp_path / "runs").iterdir()] == [True]


def test_perception_backend_is_part_of_the_run_config(world: World) -> None:
    a, b = _config(world), dataclasses.replace(_config(world), perception=None)
    assert dataclasses.asdict(a) != dataclasses.asdict(b)


class Asker:
    """Asks the run's LLM one question per episode (through its model handle), then stops."""

    def __init__(self, context: AgentContext) -> None:
        self.context = context

    def reset(self, spec: EpisodeSpec) -> None:
        self.spec = spec

    def act(self, observation: Observation) -> Action:
        from cache.llm import Message

        self.context.model("llm").chat([Message.user(f"Where is {self.spec.instr_id}?")])
        return Action.not_found()


@agent("llm-asker", models=("llm",))
def _asker(context: AgentContext) -> Asker:
    return Asker(context)


def test_llm_replay_only_miss_stops_the_run_and_hits_are_recorded(world: World,
                                                                  tmp_path: Path) -> None:
    cfg = dataclasses.replace(_config(world), perception=None)
    cache = str(tmp_path / "cache")
    with pytest.raises(CacheMiss, match="replay-only"):
        replay(world, cfg, "llm-asker", {}, tmp_path / "runs", progress=False,
               llm_cache_mode="replay", cache_dir=cache)
    first = replay(world, cfg, "llm-asker", {}, tmp_path / "runs", progress=False,
                   llm_cache_mode="read-write", cache_dir=cache)
    again = replay(world, cfg, "llm-asker", {}, tmp_path / "runs2", progress=False,
                   llm_cache_mode="replay", cache_dir=cache)
    assert sorted(read_calls(first).values()) == ["miss"] * 3
    assert sorted(read_calls(again).values()) == ["hit"] * 3
    # How the answers were obtained is the only difference: the record itself is identical.
    for name in ("manifest.json", "episodes.parquet"):
        assert (first / name).read_bytes() == (again / name).read_bytes(), name
    steps = [json.loads(r.trace) for r in read_records(first)]
    assert [len(s[0]["calls"]) for s in steps] == [1, 1, 1]
    call = steps[0][0]["calls"][0]
    assert call["role"] == "llm" and call["backend"] == "mock" and "Where is" in call["input"]
    assert call["output"] and call["cache"] == ""
