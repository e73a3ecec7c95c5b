"""The agent seam: no ground truth reaches a non-oracle agent, configs are typed, runs resume,
workers do not change the output, runs are portable and explain themselves."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import networkx as nx
import pytest
import seam_agents
from click.testing import CliRunner
from where import REPO, TESTS

from fixtures.checkpoints import AGENT_CONFIG
from harness.cli.main import main
from harness.core.errors import HarnessError
from harness.references.episodes import References
from harness.runtime.agent_api import (
    AgentContext,
    EpisodeSpec,
    NavGraphView,
    PrivilegedContext,
    agent_folders,
)
from harness.runtime.env import Candidate, Observation
from harness.runtime.records import list_runs, read_manifest, read_records
from harness.runtime.replay import ReplayConfig, partial_dir, replay, resume_replay, select_episodes
from harness.world import World

#: Words that name ground truth: none may be a field of what a non-oracle agent gets.
GROUND_TRUTH = {"label", "obj_id", "target", "gt_path", "path", "reference", "room", "rooms",
                "room_of", "sightings", "visibility", "protocol", "pair_id", "goal",
                "has_landmark", "provenance", "episode", "reverie_id"}

#: Agents whose observations need no perception cache.
NO_PERCEPTION = {"random", "test-slow-random", "test-context-probe"}


@pytest.fixture(autouse=True)
def fixed_code_version(monkeypatch: pytest.MonkeyPatch) -> None:
    # The sources' hash is in every manifest; pin it so that an edit of a source file while
    # the suite runs cannot make two runs of one test differ.
    monkeypatch.setattr("harness.runtime.replay.code_version", lambda: "c" * 16)


@pytest.fixture(scope="module")
def root(small_world: Path) -> Path:
    return small_world


def _cfg(root: Path, **kw: object) -> ReplayConfig:
    base = dict(split="val_unseen", source="fixture", root=str(root))
    base.update(kw)
    return ReplayConfig(**base)  # type: ignore[arg-type]


# ---- what an agent can reach -----------------------------------------------------------------

def test_spec_observation_and_candidate_carry_no_ground_truth() -> None:
    assert [f.name for f in dataclasses.fields(EpisodeSpec)] == [
        "handle", "scan", "start", "heading", "instruction"]
    for cls in (EpisodeSpec, Observation, Candidate, AgentContext):
        assert not GROUND_TRUTH & {f.name for f in dataclasses.fields(cls)}, cls
    # Only the privileged context adds the episodes and references.
    extra = ({f.name for f in dataclasses.fields(PrivilegedContext)}
             - {f.name for f in dataclasses.fields(AgentContext)})
    assert extra == {"episode", "reference"}


def test_nav_graph_view_has_no_sightings_or_rooms(root: Path) -> None:
    w = World(root)
    scan = w.scan(w.episodes("val_unseen")[0].scan)
    view = NavGraphView.of(scan)
    public = {n for n in dir(view) if not n.startswith("_")}
    assert not GROUND_TRUTH & public
    assert public == {"graph", "id", "viewpoints", "neighbours", "position", "height",
                      "distance", "of", "to_dict", "from_dict"}
    assert NavGraphView.from_dict(view.to_dict()).to_dict() == view.to_dict()
    assert all(attrs == {} for _, attrs in view.graph.nodes(data=True))
    assert all(set(attrs) == {"weight"} for _, _, attrs in view.graph.edges(data=True))
    assert ({frozenset(e) for e in view.graph.edges()}
            == {frozenset(e) for e in scan.graph.edges()})
    with pytest.raises(nx.NetworkXError, match="Frozen"):  # an agent cannot annotate it
        view.graph.add_node("x")


def test_a_non_oracle_agent_gets_a_plain_context_spec_and_observations(root: Path,
                                                                       tmp_path: Path) -> None:
    seam_agents.CONTEXTS.clear()
    replay(World(root), _cfg(root, limit=2), "test-context-probe", {}, tmp_path, progress=False)
    ctx, *rest = seam_agents.CONTEXTS
    assert type(ctx) is AgentContext
    assert {type(x) for x in rest} == {EpisodeSpec, Observation}


FLIP_EPISODES = 12


def _renamed(instr_id: str) -> str:
    """The flipped world's name for an episode: nothing of the original id (no ``_nf``)."""
    return "ep" + hashlib.sha256(instr_id.encode()).hexdigest()[:12]


def _variant(root: Path, dest: Path, keep: list[str], flip: bool) -> Path:
    """A copy of the world whose val_unseen holds only the episodes ``keep``; with ``flip``,
    every label flipped, every id (and pair id) renamed and the episodes in reverse order."""
    shutil.copytree(root, dest)
    p = dest / "vlnnf" / "VLNNF_val_unseen.json"
    by_id = {e["instr_id"]: e for e in json.loads(p.read_text())}
    eps = [by_id[i] for i in keep]
    if flip:
        for e in eps:
            e["label"] = "NOT_FOUND" if e["label"] == "FOUND" else "FOUND"
            e["instr_id"], e["pair_id"] = _renamed(e["instr_id"]), _renamed(e["pair_id"])
        eps.reverse()
    p.write_text(json.dumps(eps))
    return dest


def _walks(run: Path, rename: bool = False
           ) -> list[tuple[str, tuple[str, ...], str | None, str | None, str]]:
    """Each episode's walk and decision, by its id in the unflipped world."""
    back = {_renamed(i): i for i in FLIPPED_IDS} if rename else None
    return sorted(((back[r.instr_id] if back else r.instr_id), r.trajectory, r.decision,
                   r.pred_obj_id, r.outcome) for r in read_records(run))


#: the original ids of the label-flip test's episodes (set by the ``trimmed`` fixture)
FLIPPED_IDS: list[str] = []


@pytest.fixture(scope="module")
def trimmed(root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    w = World(root)
    keep = [e.instr_id for e in select_episodes(w, _cfg(root, limit=FLIP_EPISODES),
                                                References(w))]
    FLIPPED_IDS[:] = keep
    return _variant(root, tmp_path_factory.mktemp("trimmed") / "world", keep, flip=False)


@pytest.fixture(scope="module")
def flipped(root: Path, trimmed: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _variant(root, tmp_path_factory.mktemp("flipped") / "world", FLIPPED_IDS, flip=True)


@pytest.fixture(scope="module")
def perception_cache(small_world: Path, small_perception: Path,
                     tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the session's sim perception (it does not depend on labels); a copy, since
    the LLM agents' answers are cached beside it."""
    cache = tmp_path_factory.mktemp("perception") / "cache"
    shutil.copytree(small_perception, cache)
    # The trained agents need a checkpoint: trained on the true labels (training may see them),
    # then replayed on both worlds from the same file.
    from fixtures.golden import GOLDEN, run_setup

    for entry in GOLDEN.values():
        run_setup(entry, small_world, cache)
    return cache


@pytest.mark.parametrize("name", sorted(set(agent_folders()) - {"oracle"}))
def test_flipping_every_label_changes_no_non_oracle_agent(name: str, trimmed: Path,
                                                          flipped: Path,
                                                          perception_cache: Path,
                                                          tmp_path: Path) -> None:
    """Every label flipped, every id renamed (no ``_nf`` left to read) and the dataset in
    reverse order: a non-oracle agent walks and decides exactly as before."""
    perception = None if name in NO_PERCEPTION else "sim"
    runs = []
    for world_root in (trimmed, flipped):
        w = World(world_root)
        runs.append(replay(w, _cfg(world_root, perception=perception),
                           name, AGENT_CONFIG.get(name, {}), tmp_path / "runs", progress=False,
                           cache_dir=str(perception_cache)))
    a, b = runs
    assert a != b  # other files, so another run
    assert len(_walks(a)) == FLIP_EPISODES
    assert _walks(a) == _walks(b, rename=True)


def test_flipping_labels_does_change_the_oracle(trimmed: Path, flipped: Path,
                                               tmp_path: Path) -> None:
    # The check above can fail: the privileged oracle reads the labels and its decisions flip.
    a = _walks(replay(World(trimmed), _cfg(trimmed), "oracle", {}, tmp_path / "r",
                      progress=False))
    b = _walks(replay(World(flipped), _cfg(flipped), "oracle", {}, tmp_path / "r",
                      progress=False), rename=True)
    assert [x[:2] for x in a] == [x[:2] for x in b]
    assert all(x[2] != y[2] for x, y in zip(a, b, strict=True))


# ---- typed configs ---------------------------------------------------------------------------

def _cli(*args: str) -> object:
    return CliRunner().invoke(main, list(args))


def test_config_errors_name_the_key(root: Path, tmp_path: Path) -> None:
    base = ["replay", "--root", str(root), "--agent", "random", "--runs-dir",
            str(tmp_path / "r")]
    res = _cli(*base, "--set", "stop_probability=0.5")
    assert res.exit_code == 1  # type: ignore[attr-defined]
    out = res.output  # type: ignore[attr-defined]
    assert "unknown config key 'stop_probability' for RandomConfig (known: stop_prob)" in out
    assert len(out.strip().splitlines()) == 1
    res = _cli(*base, "--set", "stop_prob=often")
    assert "config key 'stop_prob': expected a finite number, got 'often'" in res.output  # type: ignore[attr-defined]
    res = _cli(*base, "--set", "stop_prob=2")
    assert res.exit_code == 1 and "stop_prob must be in (0, 1]" in res.output  # type: ignore[attr-defined]
    bad = tmp_path / "bad.json"
    bad.write_text('{"stop_prob": "0.5"}')  # a file's values are typed: a string is wrong
    res = _cli(*base, "--config", str(bad))
    assert res.exit_code == 1 and "expected a finite number, got '0.5'" in res.output  # type: ignore[attr-defined]


def test_config_file_and_set_resolve_into_the_manifest(root: Path, tmp_path: Path) -> None:
    toml = tmp_path / "random.toml"
    toml.write_text("stop_prob = 0.5\n")
    res = _cli("replay", "--root", str(root), "--agent", "random", "--config", str(toml),
               "--runs-dir", str(tmp_path / "r"), "--limit", "2")
    assert res.exit_code == 0, res.output  # type: ignore[attr-defined]
    m = read_manifest(Path(res.output.strip().splitlines()[-1]))  # type: ignore[attr-defined]
    assert m.agent_config == {"stop_prob": 0.5}
    res2 = _cli("replay", "--root", str(root), "--agent", "random", "--config", str(toml),
                "--set", "stop_prob=0.25", "--runs-dir", str(tmp_path / "r"), "--limit", "2")
    m2 = read_manifest(Path(res2.output.strip().splitlines()[-1]))  # type: ignore[attr-defined]
    assert m2.agent_config == {"stop_prob": 0.25} and m2.config_hash != m.config_hash


# ---- replay at scale -------------------------------------------------------------------------

def _files(run: Path) -> dict[str, bytes]:
    return {n: (run / n).read_bytes()
            for n in ("manifest.json", "episodes.parquet", "steps.parquet")}


def test_two_workers_write_the_same_run_as_one(root: Path, tmp_path: Path) -> None:
    w = World(root)
    one = replay(w, _cfg(root, seed=5), "random", {}, tmp_path / "one", progress=False)
    two = replay(w, _cfg(root, seed=5), "random", {}, tmp_path / "two", progress=False,
                 workers=2)
    assert len({e.scan for e in w.episodes("val_unseen")}) >= 2
    assert one.name == two.name and _files(one) == _files(two)
    # the command starts its helper before it loads the world, and hands it to the replay
    res = _cli("replay", "--root", str(root), "--agent", "random", "--seed", "5",
               "--runs-dir", str(tmp_path / "cli"), "--workers", "2")
    assert res.exit_code == 0, res.output  # type: ignore[attr-defined]
    assert _files(Path(res.output.strip().splitlines()[-1])) == _files(one)  # type: ignore[attr-defined]


@pytest.mark.slow
def test_resume_after_sigkill_gives_the_uninterrupted_run(root: Path, tmp_path: Path) -> None:
    w = World(root)
    cfg = _cfg(root, seed=2)
    whole = replay(w, cfg, "test-slow-random", {}, tmp_path / "whole", progress=False)
    n = len(read_records(whole))
    runs = tmp_path / "killed"
    code = ("import seam_agents, sys; from pathlib import Path; from harness.world import World;"
            "from harness.runtime.replay import ReplayConfig, replay;"
            f"replay(World({str(root)!r}), ReplayConfig(split='val_unseen', source='fixture', "
            f"root={str(root)!r}, seed=2), 'test-slow-random', {{}}, Path({str(runs)!r}), "
            "progress=False)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(TESTS), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    part = partial_dir(runs, whole.name) / "episodes.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if part.exists() and len(part.read_text().splitlines()) >= n // 3:
            break
        if proc.poll() is not None:
            pytest.fail(f"the replay ended (status {proc.returncode}) before it could be killed")
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = len(part.read_text().splitlines())
    assert 0 < kept < n and list_runs(runs) == []
    with open(part, "a") as f:  # a line cut short by the kill is dropped on resume
        f.write('{"instr_id": "half-writ')
    done = resume_replay(runs, whole.name, progress=False)
    assert done.name == whole.name and _files(done) == _files(whole)
    assert not partial_dir(runs, whole.name).exists()
    with pytest.raises(HarnessError, match="no partial run"):
        resume_replay(runs, whole.name, progress=False)


# ---- portable, explained runs ----------------------------------------------------------------

def test_run_id_has_no_path_and_tables_rescore_a_moved_world(root: Path, tmp_path: Path) -> None:
    here = shutil.copytree(root, tmp_path / "a" / "world")
    run = replay(World(here), _cfg(here, limit=4), "oracle", {}, tmp_path / "runs",
                 progress=False)
    there = shutil.copytree(root, tmp_path / "b" / "elsewhere")
    again = replay(World(there), _cfg(there, limit=4), "oracle", {}, tmp_path / "runs2",
                   progress=False)
    assert run.name == again.name and str(tmp_path) not in run.name
    assert read_manifest(run).config_hash == read_manifest(again).config_hash
    shutil.rmtree(here)
    res = _cli("tables", "--runs-dir", str(tmp_path / "runs"), "--table", "main")
    assert res.exit_code != 0  # type: ignore[attr-defined]
    res = _cli("tables", "--runs-dir", str(tmp_path / "runs"), "--table", "main", "--root",
               str(there))
    assert res.exit_code == 0, res.output  # type: ignore[attr-defined]
    assert "Oracle" in res.output and "warning" not in res.output  # type: ignore[attr-defined]


def test_show_prints_every_step(root: Path, tmp_path: Path) -> None:
    run = replay(World(root), _cfg(root, limit=2), "oracle", {}, tmp_path, progress=False)
    rec = read_records(run)[0]
    res = _cli("show", str(run), "--episode", rec.instr_id)
    assert res.exit_code == 0, res.output  # type: ignore[attr-defined]
    out = res.output  # type: ignore[attr-defined]
    assert out.count("-- step ") == rec.steps + 1
    for a, b in zip(rec.trajectory, rec.trajectory[1:], strict=False):
        assert f"at {a}  [ok]" in out and f"action: move {b}" in out
    assert f"action: found {rec.pred_obj_id}" in out or "action: not_found" in out
    res = _cli("show", str(run), "--episode", "nope")
    assert res.exit_code == 1 and "has no episode 'nope'" in res.output  # type: ignore[attr-defined]
    listing = _cli("show", str(run)).output  # type: ignore[attr-defined]
    assert rec.instr_id in listing


def test_imports_go_one_way() -> None:
    # harness/ and cache/ reach agents only through the registry, by name (no import).
    import ast

    top = REPO
    offenders = []
    for pkg in ("harness", "cache"):
        for p in sorted((top / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(p.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                offenders += [f"{p.relative_to(top)}: {n}" for n in names
                              if n == "agents" or n.startswith("agents.")]
    assert offenders == []


def test_replay_options_out_of_range_are_refused_up_front(root: Path, tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("")
    base = ["replay", "--root", str(root), "--agent", "random"]
    for extra, why in ((["--limit", "-1"], "--limit"), (["--max-steps", "-3"], "--max-steps"),
                       (["--workers", "0"], "--workers"),
                       (["--runs-dir", str(afile)], "is a file")):
        res = _cli(*base, *extra)
        assert res.exit_code == 2 and why in res.output, (extra, res.output)  # type: ignore[attr-defined]
    # A budget of 0 is a budget (decide at the start), not the default 40.
    res = _cli(*base, "--max-steps", "0", "--runs-dir", str(tmp_path / "r"), "--limit", "3")
    run = Path(res.output.strip().splitlines()[-1])  # type: ignore[attr-defined]
    assert read_manifest(run).config["max_steps"] == 0
    assert all(r.steps == 0 for r in read_records(run))


def test_setup_errors_and_cache_misses_in_workers_stop_the_run(root: Path, tmp_path: Path
                                                               ) -> None:
    # A worker that cannot build its agent, or misses the cache, must stop the run with the
    # harness's message, not hang a pool that respawns failing workers.
    w = World(root)
    with pytest.raises(HarnessError, match="reads the perception cache"):
        replay(w, _cfg(root), "navgpt", {}, tmp_path / "a", progress=False, workers=2)
    from harness.core.errors import CacheMiss

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CacheMiss, match="fill it with: harness precompute"):
        replay(w, _cfg(root, perception="sim"), "random", {}, tmp_path / "b", progress=False,
               cache_dir=str(empty), workers=2)

