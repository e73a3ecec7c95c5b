"""Episodes played in lockstep (``harness.runtime.replay._play_lockstep``, the ``BatchAgent``
of ``harness.runtime.agent_api``): each round's ``prepare`` sees the episodes still going, in
order, and each then acts in its own step log; the records are those of episodes played one
at a time; errors of ``prepare`` end every episode of its round, an ``act`` error only its
own; and an isolated batch agent writes the same run as in the harness's process."""

from __future__ import annotations

from pathlib import Path

import isolate_agents  # noqa: F401 - registers the test agents
import pytest
from isolate_agents import LockstepConfig, make_lockstep

from harness.core.errors import HarnessError
from harness.runtime.agent_api import episode_handles
from harness.runtime.host import Session
from harness.runtime.records import read_records
from harness.runtime.replay import ReplayConfig, _play, _play_lockstep, replay
from harness.runtime.trace import StepRecord
from harness.world import World
from harness.world.types import Episode

SPLIT = "val_unseen"
MAX_STEPS = 40


@pytest.fixture(autouse=True)
def fixed_code_version(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("harness.runtime.replay.code_version", lambda: "c" * 16)


def _episodes(world: World, n: int = 7) -> list[Episode]:
    """The first ``n`` episodes of the split's first scan."""
    eps = world.episodes(SPLIT)
    return [e for e in eps if e.scan == eps[0].scan][:n]


def _lockstep(world: World, eps: list[Episode], mode: str, batch: int = 3):
    session = Session()
    handles = episode_handles(session.salt, [e.instr_id for e in eps])
    agent = make_lockstep(session.context(max_steps=MAX_STEPS,
                                          config=LockstepConfig(batch_size=batch, mode=mode)))
    out = []
    for k in range(0, len(eps), batch):
        out += _play_lockstep(world, agent, eps[k:k + batch], MAX_STEPS, None, session,
                              handles)
    return handles, out


def test_each_round_prepares_the_episodes_still_going_in_order(small_world: Path) -> None:
    world = World(small_world, "fixture")
    eps = _episodes(world)
    handles, out = _lockstep(world, eps, "ok")
    steps: dict[str, list[StepRecord]] = {e.instr_id: s for e, (_, s)
                                          in zip(eps, out, strict=True)}
    assert len({len(s) for s in steps.values()}) > 1  # episodes of a batch end apart
    for k in range(0, len(eps), 3):
        batch = [e.instr_id for e in eps[k:k + 3]]
        for i in batch:
            for r, step in enumerate(steps[i]):
                expect = " ".join(f"{handles[j]}@{r}" for j in batch if len(steps[j]) > r)
                assert step.observation == expect, (i, r)


def test_lockstep_records_are_those_of_episodes_played_alone(small_world: Path) -> None:
    world = World(small_world, "fixture")
    eps = _episodes(world)
    _, out = _lockstep(world, eps, "quiet")
    session = Session()
    agent = make_lockstep(session.context(max_steps=MAX_STEPS,
                                          config=LockstepConfig(batch_size=1, mode="quiet")))
    alone = [_play(world, agent, e, MAX_STEPS, None, session) for e in eps]
    assert out == alone
    assert {r.outcome for r, _ in out} == {"NOT_FOUND"}


def test_a_prepare_error_ends_every_episode_of_its_round(small_world: Path) -> None:
    world = World(small_world, "fixture")
    eps = _episodes(world, 4)
    _, out = _lockstep(world, eps, "prepare-raises")
    for rec, steps in out:
        assert rec.outcome == "ERROR"
        assert rec.error == "RuntimeError: the batched pass failed"
        assert [(s.index, s.kind, s.action) for s in steps] == [(0, "error", "-")]
    _, out = _lockstep(world, eps, "prepare-logs")
    for rec, _ in out:
        assert rec.outcome == "ERROR"
        assert rec.error is not None and "outside an episode (in the agent's prepare" in rec.error


def test_an_act_error_ends_only_its_own_episode(small_world: Path) -> None:
    world = World(small_world, "fixture")
    eps = _episodes(world)
    handles, out = _lockstep(world, eps, "act-raises")
    failing = {e.instr_id for e in eps if 1 + int(handles[e.instr_id][:2], 16) % 3 == 2}
    assert failing and failing != {e.instr_id for e in eps}
    for e, (rec, steps) in zip(eps, out, strict=True):
        if e.instr_id in failing:
            assert rec.outcome == "ERROR" and rec.error is not None
            assert rec.error.startswith("ValueError: bad thing at ")
            assert steps[-1].index == 1 and steps[-1].kind == "error"
        else:
            assert rec.outcome == "NOT_FOUND"


def _cfg(root: Path) -> ReplayConfig:
    return ReplayConfig(split=SPLIT, source="fixture", root=str(root), limit=10)


@pytest.mark.parametrize("mode", ["ok", "prepare-raises", "act-raises"])
def test_an_isolated_batch_agent_writes_the_same_run(mode: str, small_world: Path,
                                                     tmp_path: Path) -> None:
    w = World(small_world, "fixture")
    a = replay(w, _cfg(small_world), "test-lockstep", {"mode": mode}, tmp_path / "in",
               progress=False, cache_dir=str(tmp_path / "cache"))
    b = replay(w, _cfg(small_world), "test-lockstep", {"mode": mode}, tmp_path / "iso",
               progress=False, cache_dir=str(tmp_path / "cache"), isolate=True)
    assert a.name == b.name
    for n in ("episodes.parquet", "manifest.json"):
        assert (a / n).read_bytes() == (b / n).read_bytes()
    assert len(read_records(a)) == 10


def test_a_replay_plays_batches_and_a_bad_batch_size_is_refused(small_world: Path,
                                                                tmp_path: Path) -> None:
    w = World(small_world, "fixture")
    runs = {}
    for n in (1, 4):
        run = replay(w, _cfg(small_world), "test-lockstep", {"batch_size": n, "mode": "quiet"},
                     tmp_path / f"b{n}", progress=False, cache_dir=str(tmp_path / "cache"))
        runs[n] = [(r.instr_id, r.trajectory, r.outcome, r.trace) for r in read_records(run)]
    assert runs[1] == runs[4]
    with pytest.raises(HarnessError, match="its batch is 0, not a positive integer"):
        replay(w, _cfg(small_world), "test-lockstep", {"batch_size": 0}, tmp_path / "b0",
               progress=False, cache_dir=str(tmp_path / "cache"))
    # an agent that plays other batches than its registration says would get batches that
    # depend on the workers: refused
    with pytest.raises(HarnessError, match="plays 4 episodes at a time but its registration"):
        replay(w, _cfg(small_world), "test-lockstep", {"mode": "liar"}, tmp_path / "liar",
               progress=False, cache_dir=str(tmp_path / "cache"))


def _fake(sizes: dict[str, int]) -> list:  # type: ignore[type-arg]
    from types import SimpleNamespace

    return [SimpleNamespace(scan=s, instr_id=f"{s}_{k}") for k in range(max(sizes.values()))
            for s, n in sizes.items() if k < n]  # interleaved, as handles order them


def test_batches_are_formed_per_scan_and_a_resume_replays_them_whole() -> None:
    from harness.runtime.replay import _todo, lockstep_groups

    eps = _fake({"sA": 7, "sB": 3})
    groups = [[e.instr_id for e in g] for g in lockstep_groups(eps, 3)]
    assert groups == [["sA_0", "sA_1", "sA_2"], ["sA_3", "sA_4", "sA_5"], ["sA_6"],
                      ["sB_0", "sB_1", "sB_2"]]
    # sA_4 missing: its whole batch again (sA_3, sA_5 with it); sA_6's batch is done
    done = {e.instr_id for e in eps} - {"sA_4"}
    assert [e.instr_id for e in _todo(eps, done, 3)] == ["sA_3", "sA_4", "sA_5"]
    assert [e.instr_id for e in _todo(eps, done, 1)] == ["sA_4"]
    assert _todo(eps, {e.instr_id for e in eps}, 3) == []


def test_a_scan_cut_for_the_workers_is_cut_between_batches() -> None:
    from harness.runtime.replay import _chunks

    eps = _fake({"sA": 9, "sB": 8, "sC": 11, "sD": 10})
    for batch in (1, 3, 4):
        units = _chunks(eps, workers=2, batch=batch)  # type: ignore[arg-type]
        for scan in ("sA", "sB", "sC", "sD"):
            mine = [u for u in units if u[0].startswith(scan + "_")]
            flat = [i for u in mine for i in u]
            assert flat == [e.instr_id for e in eps if e.scan == scan]
            # every piece starts on a batch boundary of its scan
            starts = [flat.index(u[0]) for u in mine]
            assert all(k % batch == 0 for k in starts), (batch, scan, starts)
        assert len(units) > 4  # the last scans were cut


def test_batches_do_not_depend_on_the_workers(small_world: Path, tmp_path: Path) -> None:
    w = World(small_world, "fixture")
    # every train episode: four scans, so the last two are cut into pieces for the second
    # worker (22 episodes each: pieces of 8, two batches of 4, where 6 would cut a batch)
    cfg = ReplayConfig(split="train", source="fixture", root=str(small_world), threshold=None)
    assert len({e.scan for e in w.episodes("train")}) > 2
    runs = [replay(w, cfg, "test-lockstep", {"mode": "ok", "batch_size": 4},
                   tmp_path / f"w{n}", progress=False, cache_dir=str(tmp_path / "cache"),
                   workers=n)
            for n in (1, 2)]
    for n in ("episodes.parquet", "manifest.json"):
        assert (runs[0] / n).read_bytes() == (runs[1] / n).read_bytes()


def test_run_episodes_plays_batches_and_gives_run_episodes_records(small_world: Path) -> None:
    from harness.runtime.replay import run_episode, run_episodes

    world = World(small_world, "fixture")
    eps = world.episodes("train")[:10]  # two scans, interleaved or not
    rounds: list[int] = []
    records = {}
    for batch in (1, 3):
        session = Session()
        agent = make_lockstep(session.context(max_steps=MAX_STEPS, config=LockstepConfig(
            batch_size=batch, mode="quiet")))
        real = agent.prepare
        agent.prepare = lambda obs, real=real: (rounds.append(len(obs)), real(obs))[1]
        records[batch] = run_episodes(world, agent, eps, MAX_STEPS, None, session)
        if batch == 1:
            assert records[1] == [run_episode(world, agent, e, MAX_STEPS, None, session)
                                  for e in eps]
            assert not rounds  # one at a time: no prepare
    assert records[1] == records[3]
    assert [r.instr_id for r in records[3]] == [e.instr_id for e in eps]
    assert rounds and max(rounds) == 3
