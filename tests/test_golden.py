"""Regression over golden trajectories (fixtures/golden/<name>-v<N>/; `make golden` rewrites).

Every agent the registry knows is covered: the sanity agents once, each LLM agent under every
mock profile, on the sim perception of the small fixture world."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from fixtures.golden import GOLDEN, golden_path, replay_golden
from harness.runtime.agent_api import agent_folders


@pytest.fixture(scope="module")
def world_root(small_world: Path) -> Path:
    return small_world


@pytest.fixture(scope="module")
def cache_dir(small_perception: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    # A copy: the entries' setups install the shipped checkpoints into it, which other tests
    # must not find.
    cache = tmp_path_factory.mktemp("golden-cache") / "cache"
    shutil.copytree(small_perception, cache)
    return cache


def test_every_registered_agent_has_a_golden_entry() -> None:
    assert set(agent_folders()) <= {e.agent for e in GOLDEN.values()}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_replay_matches_golden(name: str, world_root: Path, cache_dir: Path,
                               tmp_path: Path) -> None:
    path = golden_path(name)
    assert path.exists(), f"{path} missing: run `make golden`"
    want = json.loads(path.read_text())
    got = replay_golden(world_root, name, tmp_path, cache_dir)
    assert got["inputs"] == want["inputs"], "inputs changed (world or config): `make golden`"
    assert len(got["episodes"]) == len(want["episodes"])
    for g, w in zip(got["episodes"], want["episodes"], strict=True):
        assert g == w, f"episode {w['instr_id']} differs from the golden record"
    for key, w in want["summary"].items():
        g = got["summary"][key]
        assert (math.isnan(g) and math.isnan(w)) or g == pytest.approx(w, rel=0, abs=1e-9), key


def test_golden_names_and_provenance() -> None:
    # <agent>-<config>[-<model>]-v<N>: config "default" or a config file's stem; each stored
    # entry records the command that regenerates it and the config file it read.
    import re

    from fixtures.golden import GOLDEN_DIR, GOLDEN_VERSION

    for name, entry in GOLDEN.items():
        config = "default" if entry.config_file is None else Path(entry.config_file).stem
        assert name == "-".join(x for x in (entry.agent, config, entry.model) if x), name
        doc = json.loads(golden_path(name).read_text())
        assert doc["inputs"]["command"] == f"python -m fixtures.golden {name}"
        assert doc["inputs"]["config_file"] == entry.config_file
        assert doc["inputs"]["setup"] == entry.setup
    stored = {p.name for p in GOLDEN_DIR.iterdir() if p.is_dir()}
    assert stored == {f"{n}-v{GOLDEN_VERSION}" for n in GOLDEN}
    assert all(re.fullmatch(r"[a-z]+-[a-z0-9-]+-v\d+", s) for s in stored)


def _one_entry_per_agent() -> list[str]:
    first: dict[str, str] = {}
    for name in sorted(GOLDEN):
        first.setdefault(GOLDEN[name].agent, name)
    return sorted(first.values())


@pytest.mark.slow
@pytest.mark.parametrize("name", _one_entry_per_agent())
def test_exported_predictions_score_as_the_run(name: str, world_root: Path, cache_dir: Path,
                                               tmp_path: Path) -> None:
    """``harness export`` writes the run as REVERIE-format predictions: read back by
    ``score --predictions``'s reader, every episode is the run's, and so is every number."""
    from click.testing import CliRunner

    from harness.cli.main import main
    from harness.runtime.records import read_records
    from harness.scoring.score import from_record, load_predictions, score_trajectories
    from harness.world import World

    replay_golden(world_root, name, tmp_path / "runs", cache_dir)
    (run,) = (tmp_path / "runs").iterdir()
    out = tmp_path / "preds.json"
    res = CliRunner().invoke(main, ["export", str(run), "--out", str(out)])
    assert res.exit_code == 0, res.output
    records = read_records(run)
    assert json.loads(out.read_text())[0]["trajectory"][0][0] == records[0].trajectory[0]
    from_file = load_predictions(out)
    from_run = [from_record(r) for r in records]
    assert from_file == from_run
    world = World(world_root, "fixture")
    eps = [e for e in world.episodes("val_unseen") if e.instr_id in {r.instr_id
                                                                     for r in records}]
    a = score_trajectories(world, eps, from_file).summary
    b = score_trajectories(world, eps, from_run).summary
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
