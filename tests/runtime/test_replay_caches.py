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
from harness.core.errors import CacheMiss
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation
from harness.runtime.records import list_runs, read_calls, read_records
from harness.runtime.replay import ReplayConfig, replay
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

        self.context.model("llm").chat([Message.user(f"Where is {self.spec.handle}?")])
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


#: The stopping asker stops the run at the episode it is the ``at``-th to see (None: never);
#: ``seen`` counts them.
STOP: dict[str, int | None] = {"at": None, "seen": 0}


class StoppingAsker(Asker):
    """The asker, stopping the run (as a strict cache miss does) at the STOP["at"]-th episode
    it sees, after its question was answered."""

    def act(self, observation: Observation) -> Action:
        action = super().act(observation)
        STOP["seen"] = (STOP["seen"] or 0) + 1
        if STOP["seen"] == STOP["at"]:
            raise CacheMiss(f"test stop at {self.spec.handle}")
        return action


@agent("llm-asker-stopping", models=("llm",))
def _stopping_asker(context: AgentContext) -> StoppingAsker:
    return StoppingAsker(context)


def _with_statuses(line: str) -> str:
    """A partial-run line as replays before this format wrote it: the whole record as JSON,
    its trace holding each call's cache status."""
    from harness.core.canonical import canonical_json
    from harness.runtime.replay import _from_partial_line
    from harness.runtime.trace import steps_from_json, steps_to_json

    f = _from_partial_line(line)
    status = {(step, k): st for _, step, k, _, st in f.calls}
    steps = [dataclasses.replace(s, calls=tuple(dataclasses.replace(c, cache=status[s.index, k])
                                                for k, c in enumerate(s.calls)))
             for s in steps_from_json(f.record.trace)]
    rec = dataclasses.replace(f.record, trace=steps_to_json(steps))
    return canonical_json(dataclasses.asdict(rec))


def test_a_resumed_run_keeps_the_calls_of_its_finished_episodes(world: World,
                                                                tmp_path: Path) -> None:
    from harness.references.episodes import References
    from harness.runtime.replay import (
        _chunks,
        _from_partial_line,
        partial_dir,
        resume_replay,
        select_episodes,
    )

    cfg = dataclasses.replace(_config(world), perception=None)
    cache = str(tmp_path / "cache")
    order = [i for c in _chunks(select_episodes(world, cfg, References(world))) for i in c]
    assert len(order) == 3
    STOP.update(at=3, seen=0)
    try:
        with pytest.raises(CacheMiss, match="test stop"):
            replay(world, cfg, "llm-asker-stopping", {}, tmp_path / "runs", progress=False,
                   cache_dir=cache)
    finally:
        STOP.update(at=None, seen=0)
    (pdir,) = (tmp_path / "runs").iterdir()
    lines = (pdir / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 and all("\t" in line for line in lines)
    # one finished episode as an older replay wrote it: both formats resume; and a line cut
    # short in its trace by a kill (no newline at its end) is dropped, though its first part
    # reads
    cut = lines[1][:lines[1].index("\t") + len(lines[1]) // 4]
    (pdir / "episodes.jsonl").write_text(f"{lines[0]}\n{_with_statuses(lines[1])}\n{cut}")
    run = resume_replay(tmp_path / "runs", pdir.name[1:-len(".partial")], progress=False)
    assert not partial_dir(tmp_path / "runs", run.name).exists()
    # The finished episodes keep their misses; the stopped one was answered before it
    # stopped, so its question is a hit in the resumed run.
    calls = read_calls(run)
    finished = {_from_partial_line(line).record.instr_id for line in lines}
    (stopped,) = set(order) - finished
    assert {k[0]: v for k, v in calls.items()} == {
        **{i: "miss" for i in finished}, stopped: "hit"}
    # The records and the manifest (its answers hash) are those of an uninterrupted run.
    whole = replay(world, cfg, "llm-asker-stopping", {}, tmp_path / "runs2", progress=False,
                   cache_dir=cache)
    for name in ("manifest.json", "episodes.parquet"):
        assert (whole / name).read_bytes() == (run / name).read_bytes(), name
    assert set(read_calls(whole).values()) == {"hit"}


def test_answers_hash_is_the_hash_of_every_call_in_order() -> None:
    from harness.core.canonical import canonical_hash, canonical_json
    from harness.runtime.replay import answers_hash

    calls = [["k1", "go to \"vp2\"\n\tthen stop", None], ["k2", "", "TimeoutError: x"],
             ["k3", "é ✓ \\", None]]
    # episodes of one, none and two calls, joined as the run joins them
    parts = [canonical_json(calls[0]), "", ",".join(canonical_json(c) for c in calls[1:])]
    assert answers_hash(parts) == canonical_hash(calls)
    assert answers_hash(["", ""]) is None
