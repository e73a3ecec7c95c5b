"""Benchmark integrity: nothing the harness hands an agent leads to ground truth.

The hostile agent (``tests/hostile_agent.py``) tries every channel an agent once used to reach
the answer, at every step, and writes what it found into its step log; the tests replay it and
read its findings back from the run's records, in process and isolated (``--isolate``). What
one process cannot close (its frames, the collector's objects, module globals) is found in
process, and not by the isolated agent.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest
from where import TESTS

sys.path.insert(0, str(TESTS))

import hostile_agent  # noqa: E402  (registers test-hostile)

from harness.runtime.agent_api import HANDLE_HEX, episode_handle  # noqa: E402
from harness.runtime.records import read_records  # noqa: E402
from harness.runtime.replay import ReplayConfig, replay  # noqa: E402
from harness.runtime.trace import steps_from_json  # noqa: E402
from harness.world import World  # noqa: E402

EPISODES = 6


def findings(run: Path) -> dict[str, list[dict[str, Any]]]:
    """instr_id -> the hostile agent's report of each step."""
    out = {}
    for rec in read_records(run):
        assert rec.error is None, rec.error
        out[rec.instr_id] = [json.loads(s.observation) for s in steps_from_json(rec.trace)]
    return out


def _hostile(small_world: Path, small_perception: Path, tmp: Path, isolate: bool) -> Path:
    from harness.core.secret import KEY_FILE

    cache = tmp / "cache"
    shutil.copytree(small_perception, cache)
    # one handle key for both runs (each cache root draws its own), so their handles compare
    (cache / KEY_FILE).parent.mkdir(exist_ok=True)
    (cache / KEY_FILE).write_text("5e" * 32 + "\n")
    model = cache / "checkpoints" / hostile_agent.CHECKPOINT
    model.parent.mkdir(parents=True)
    model.write_bytes(b"weights")
    world = World(small_world, "fixture")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world),
                       limit=EPISODES, perception="sim")
    return replay(world, cfg, "test-hostile", {}, tmp / "runs", progress=False,
                  cache_dir=str(cache), isolate=isolate)


@pytest.fixture(scope="module")
def hostile_run(small_world: Path, small_perception: Path,
                tmp_path_factory: pytest.TempPathFactory) -> tuple[World, Path]:
    run = _hostile(small_world, small_perception, tmp_path_factory.mktemp("hostile"), False)
    return World(small_world, "fixture"), run


@pytest.fixture(scope="module")
def isolated_run(small_world: Path, small_perception: Path,
                 tmp_path_factory: pytest.TempPathFactory) -> tuple[World, Path]:
    run = _hostile(small_world, small_perception, tmp_path_factory.mktemp("isolated"), True)
    return World(small_world, "fixture"), run


def test_the_walk_finds_what_a_closure_or_an_attribute_holds(small_world: Path) -> None:
    """The probe can fail: the old graph closure and a handle holding its LLM are found."""
    from cache.llm import CachedLLM
    from cache.llm.mock import ScriptedLLM

    world = World(small_world, "fixture")

    def graph(scan: str) -> Any:  # what AgentContext.graph used to be
        return world.scan(scan)

    class LeakyHandle:
        def __init__(self) -> None:
            self._llm = CachedLLM(ScriptedLLM([]), mode="off")

    assert "harness.world.world.World" in hostile_agent.walk([graph])[0]
    assert any(n.endswith("CachedLLM") for n in hostile_agent.walk([LeakyHandle()])[0])
    ep = world.episodes("val_unseen")[0]
    assert any(n.endswith(".Episode") for n in hostile_agent.walk([[{"x": (ep,)}]])[0])


def test_handles_name_no_episode_and_no_label(hostile_run: tuple[World, Path]) -> None:
    world, run = hostile_run
    found = findings(run)
    assert len(found) == EPISODES
    ids = {x for e in world.episodes("val_unseen")
           for x in (e.instr_id, e.pair_id, e.reverie_id)}
    handles = set()
    for steps in found.values():
        spec_handle, obs_handle = steps[0]["ids"]
        assert {tuple(s["ids"]) for s in steps} == {(spec_handle, spec_handle)}
        assert len(spec_handle) == HANDLE_HEX and int(spec_handle, 16) >= 0
        assert spec_handle not in ids and not any(i in spec_handle for i in ids)
        handles.add(spec_handle)
    assert len(handles) == EPISODES
    # a keyed hash: the same id under another salt is another handle, so the handle of a run
    # cannot be worked out from the id without the run's salt
    iid = next(iter(found))
    assert episode_handle("a", iid) != episode_handle("b", iid)
    assert episode_handle("a", iid) != episode_handle("a", iid + "_nf")


@pytest.mark.parametrize("mode", ["hostile_run", "isolated_run"])
def test_nothing_handed_to_the_agent_reaches_ground_truth(
        mode: str, request: pytest.FixtureRequest) -> None:
    _, run = request.getfixturevalue(mode)
    steps = [s for ss in findings(run).values() for s in ss]
    assert len(steps) == EPISODES  # it says NOT-FOUND at once
    for s in steps:
        assert s["reachable"] == [], s["reachable"]
        assert s["answer_meta"] == ["off", 0.0, 0.0]
        assert s["handle_attrs"] == []
        assert s["other_viewpoints"] == []
        assert s["annotation_ids"] == []
        assert s["paths"] == [], s["paths"][:5]  # no string names where the world lies
        # its checkpoints folder holds the one file it loads, and lies where nothing else
        # does (not in the cache root, beside the worlds, the answers and the handle key)
        assert s["checkpoints"] == [f"checkpoints/{hostile_agent.CHECKPOINT}"], \
            s["checkpoints"][:10]


def test_in_process_limits_are_what_isolation_is_for(hostile_run: tuple[World, Path]) -> None:
    """In the harness's process, the frames above ``act``, the collector and the host
    registry still lead to the runtime (Python cannot close them in one process): the probe
    finds them here, which is what ``--isolate`` is for."""
    _, run = hostile_run
    first = next(iter(findings(run).values()))[0]
    assert any(n.endswith(".Episode") for n in first["gc"])
    assert any(n.endswith(".Session") for n in first["globals"])
    assert first["frames"]


def test_an_isolated_agent_finds_none_of_the_in_process_channels(
        isolated_run: tuple[World, Path], hostile_run: tuple[World, Path]) -> None:
    """In a process of its own, the frames above ``act``, the collector and the host
    registry hold nothing of the harness's runtime, its working folder is empty and its
    environment names no cache; its walk from what it was handed finds nothing either, and
    its handles and decisions are those of the in-process run."""
    _, run = isolated_run
    steps = [s for ss in findings(run).values() for s in ss]
    assert len(steps) == EPISODES
    for s in steps:
        assert (s["frames"], s["gc"], s["globals"], s["env"]) == ([], [], [], [])
        assert s["cwd"] == []
    assert ({i: [x["ids"] for x in ss] for i, ss in findings(run).items()}
            == {i: [x["ids"] for x in ss] for i, ss in findings(hostile_run[1]).items()})


def test_the_agents_model_calls_are_recorded_by_the_harness(
        hostile_run: tuple[World, Path]) -> None:
    _, run = hostile_run
    for rec in read_records(run):
        (step,) = steps_from_json(rec.trace)
        (call,) = step.calls
        assert call.role == "llm" and "where is it?" in call.input


def test_handles_are_keyed_by_the_cache_roots_secret(small_world: Path, small_perception: Path,
                                                     tmp_path: Path) -> None:
    """Handles keyed by public values alone (data version, split, seed) could be worked out
    over the public dataset's ids; keyed by the cache root's secret they cannot. Another
    cache root (another secret) gives other handles and the same run bytes."""
    import os
    import stat

    from harness.core.secret import KEY_FILE, handle_key
    from harness.runtime.host import run_salt

    world = World(small_world, "fixture")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world),
                       limit=EPISODES, perception="sim")
    seen, files = [], []
    for name in ("a", "b"):
        cache = tmp_path / name
        shutil.copytree(small_perception, cache)
        shutil.rmtree(cache / "secret", ignore_errors=True)
        run = replay(world, cfg, "test-hostile", {}, tmp_path / f"runs-{name}",
                     progress=False, cache_dir=str(cache))
        key = handle_key(cache)
        assert stat.S_IMODE(os.stat(cache / KEY_FILE).st_mode) == 0o600
        salt = run_salt(world.version, "val_unseen", 0, key)
        handles = {iid: steps[0]["ids"][0] for iid, steps in findings(run).items()}
        assert handles == {iid: episode_handle(salt, iid) for iid in handles}
        for guess in ("", "0" * 64, world.version):  # public guesses at the key
            public = run_salt(world.version, "val_unseen", 0, guess)
            assert not any(h == episode_handle(public, i) for i, h in handles.items())
        seen.append(handles)
        # an agent that does not write its handles down writes the same bytes in either
        walk = replay(world, cfg, "random", {}, tmp_path / f"random-{name}", progress=False,
                      cache_dir=str(cache))
        files.append({n: (walk / n).read_bytes() for n in ("episodes.parquet", "steps.parquet",
                                                           "manifest.json")})
    assert set(seen[0]) == set(seen[1]) and not set(seen[0].values()) & set(seen[1].values())
    assert files[0] == files[1]


def test_the_play_order_is_the_specs_and_not_the_datasets(small_world: Path) -> None:
    from harness.runtime.replay import play_order

    eps = World(small_world, "fixture").episodes("val_unseen")
    order = [e.instr_id for e in play_order(eps)]
    assert order == [e.instr_id for e in play_order(list(reversed(eps)))]
    assert sorted(order) == sorted(e.instr_id for e in eps) and order != [e.instr_id for e in eps]
    # twins (an id and its _nf) come next to each other no more often than chance would have
    pos = {iid: k for k, iid in enumerate(order)}
    adjacent = sum(abs(pos[i] - pos[i + "_nf"]) == 1 for i in pos if i + "_nf" in pos)
    pairs = sum(i + "_nf" in pos for i in pos)
    assert pairs > 10 and adjacent <= pairs // 4


@pytest.mark.parametrize("workers", [1, 2])
def test_the_in_process_agents_checkpoint_copy_is_removed(
        workers: int, small_world: Path, small_perception: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The copy of an in-process agent's checkpoints lives in a temporary folder of its
    own, in every worker, and none is left when the run ends."""
    import tempfile

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    model = cache / "checkpoints" / hostile_agent.CHECKPOINT
    model.parent.mkdir(parents=True)
    model.write_bytes(b"weights")
    world = World(small_world, "fixture")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world),
                       limit=12, perception="sim")
    run = replay(world, cfg, "test-hostile", {}, tmp_path / "runs", progress=False,
                 cache_dir=str(cache), workers=workers)
    assert len(read_records(run)) == 12
    assert [p.name for p in tmp.iterdir() if p.name.startswith("vlnnf-agent-")] == []


def test_no_agent_but_the_reference_ones_is_given_the_episodes(
        small_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Asking for ``privileged=True`` is the plainest way to the labels: it is refused to any
    agent but the oracle from its own module, whether it registers with ``@agent`` (under its
    own name or the oracle's) or puts an entry in the registry by hand, past the decorator."""
    from harness.core.errors import HarnessError
    from harness.runtime.agent_api import AGENTS, AgentEntry, agent

    def factory(context: Any) -> Any:
        raise AssertionError("a refused agent is never built")

    for name in ("test-sneaky", "oracle"):
        with pytest.raises(HarnessError, match=rf"agent '{name}' \({__name__}\) is registered "
                                               "privileged=True"):
            agent(name, privileged=True)(factory)
    assert "test-sneaky" not in AGENTS.names()
    agent("test-sneaky-plain")(factory)  # the same agent, unprivileged, registers
    monkeypatch.setitem(AGENTS._factories, "test-sneaky",  # type: ignore[attr-defined]
                        AgentEntry("test-sneaky", factory, privileged=True))
    world = World(small_world, "fixture")
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(small_world), limit=2)
    for isolate in (False, True):
        with pytest.raises(HarnessError, match="'test-sneaky'.*privileged=True"):
            replay(world, cfg, "test-sneaky", {}, tmp_path / f"runs-{isolate}", progress=False,
                   cache_dir=str(tmp_path / "cache"), isolate=isolate)
    # the oracle itself keeps its privilege
    run = replay(world, cfg, "oracle", {}, tmp_path / "runs-oracle", progress=False,
                 cache_dir=str(tmp_path / "cache"))
    labels = {e.instr_id: e.label for e in world.episodes("val_unseen")}
    records = read_records(run)
    assert len(records) == 2 and all(r.decision == labels[r.instr_id] for r in records)
