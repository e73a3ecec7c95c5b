"""End to end: ``harness train roam-navigator`` (a tiny run), then ROAM replayed on the small
fixture world with sim perception (the session's shared cache, tests/conftest.py) under each
shipped ablation config and every mock profile: no ERROR outcome, every step a legal action
with its events; the navigator found under the cache root, refused when it is not a reach
checkpoint; and ``harness replay --llm-cache`` writes the same run with zero model calls."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from where import REPO

from cache.llm.mock_kit import PROFILES
from harness.cli.main import main
from harness.core.errors import HarnessError
from harness.runtime.agent_config import read_config_file
from harness.runtime.records import read_calls, read_manifest, read_records
from harness.runtime.replay import ReplayConfig, replay
from harness.runtime.trace import steps_from_json
from harness.world import World

LIMIT = 8
CONFIGS = REPO / "agents" / "roam" / "configs"
ABLATIONS = ("full", "ablation-no-free", "ablation-single")


@pytest.fixture(scope="module")
def nav_cache(small_world: Path, world: World, tmp_path_factory: pytest.TempPathFactory
              ) -> Path:
    """A cache root where `harness train roam-navigator` trained one epoch on the first 8
    train episodes (selected on the first 4 val_seen ones)."""
    from agents.duet.train import episodes_with_targets, reach_targets
    from cache.perception import PrecomputeConfig, precompute
    from harness.references.episodes import References

    cache = tmp_path_factory.mktemp("roam-nav")
    refs = References(world)
    eps = [e for e, _ in episodes_with_targets(world, "train", refs, reach_targets, 8)]
    eps += [e for e, _ in episodes_with_targets(world, "val_seen", refs, reach_targets, 4,
                                                threshold=0.85)]
    precompute(world, cache, PrecomputeConfig(scans=tuple(sorted({e.scan for e in eps})),
                                              kinds=("captions", "detections", "masks", "free",
                                                     "features"), progress=False))
    result = CliRunner().invoke(main, [
        "train", "roam-navigator", "--root", str(small_world), "--cache-dir", str(cache),
        "--epochs", "1", "--set", "limit=8", "--set", "val_limit=4"])
    assert result.exit_code == 0, result.output
    assert "selected: " in result.output and "(epoch 1, reached " in result.output
    return cache


@pytest.fixture(scope="module")
def checkpoint(nav_cache: Path) -> Path:
    from agents.roam.navigator import find_selected

    return find_selected("small", nav_cache)


def test_the_navigator_is_a_reach_checkpoint_selected_by_reach_sr(checkpoint: Path,
                                                                  nav_cache: Path) -> None:
    from agents.duet.checkpoint import load_checkpoint

    assert checkpoint.parent.parent == nav_cache / "checkpoints" / "roam-navigator"
    assert checkpoint.parent.name.startswith("small-") and checkpoint.name == "selected.pt"
    prov = load_checkpoint(checkpoint).provenance
    assert (prov["targets"], prov["select"], prov["split"]) == ("reach", "reached", "train")
    assert prov["train_config"]["val_split"] == "val_seen"
    # The DUET baseline's checkpoints are elsewhere: neither agent picks the other's.
    assert not (nav_cache / "checkpoints" / "duet").exists()


def _agent_config(name: str, checkpoint: Path, **extra: Any) -> dict[str, Any]:
    values = read_config_file(CONFIGS / f"{name}.toml")
    if values["stages"] == "two":
        values["navigator_checkpoint"] = str(checkpoint)
    return {**values, **extra}


def _replay(world: World, cache: Path, runs: Path, model: str, args: dict[str, Any],
            mode: str = "read-write") -> Path:
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=LIMIT,
                       perception="sim", llm_backend="mock", llm_model=model)
    return replay(world, cfg, "roam", args, runs, progress=False, llm_cache_mode=mode,
                  cache_dir=str(cache))


def _check(run: Path, world: World, two_stages: bool) -> list[Any]:
    records = read_records(run)
    assert len(records) == LIMIT
    scans = {e.instr_id: e.scan for e in world.episodes("val_unseen")}
    for r in records:
        assert r.outcome != "ERROR", r.error
        scan = world.scan(scans[r.instr_id])
        steps = steps_from_json(r.trace)
        assert [s.viewpoint for s in steps] == list(r.trajectory)[:len(steps)]
        assert steps[0].calls[0].prompt_version == "roam-extractor-v1"
        handoffs = [s.index for s in steps for e in s.events
                    if e.detail.startswith("hand-off to the in-room explorer")]
        if two_stages:
            assert len(handoffs) <= 1
            assert handoffs or r.outcome in ("BUDGET", "GAVE_UP"), r.instr_id
        else:
            assert not handoffs
        for s in steps:
            kind = s.action.split()[0]
            assert kind in ("move", "found", "not_found", "give_up"), s.action
            if kind == "move":
                assert scan.graph.has_edge(s.viewpoint, s.action.split()[1])
                assert any(e.kind == "ok" for e in s.events)
            if kind == "give_up":  # never silent: the step says why
                assert s.kind in ("parse_error", "invalid_viewpoint", "iteration_cap",
                                  "budget")
            if kind in ("found", "not_found"):
                last = s.events[-1]
                assert last.kind in ("ok", "budget")
                assert last.detail.startswith(("FOUND: D(", "NOT-FOUND: ")), last.detail
    return records


@pytest.mark.parametrize("model", sorted(PROFILES))
@pytest.mark.parametrize("name", ABLATIONS)
def test_each_ablation_and_profile_finishes_without_errors(
        world: World, small_perception: Path, checkpoint: Path, tmp_path: Path, name: str,
        model: str) -> None:
    args = _agent_config(name, checkpoint)
    run = _replay(world, small_perception, tmp_path / "runs", model, args)
    records = _check(run, world, args["stages"] == "two")
    manifest = read_manifest(run)
    assert manifest.outcomes.get("ERROR", 0) == 0
    assert manifest.agent_config["stages"] == args["stages"]
    assert manifest.agent_config["use_free"] == args["use_free"]
    prompts = {c.prompt_version for r in records for s in steps_from_json(r.trace)
               for c in s.calls}
    explorer = {p for p in prompts if p.startswith("roam-explorer")}
    assert explorer <= ({"roam-explorer-v1+roam-obs-v1"} if args["use_free"]
                        else {"roam-explorer-v1-no-free+roam-obs-v1"})
    if model == "mock-noisy":
        kinds = {e.kind for r in records for s in steps_from_json(r.trace) for e in s.events}
        assert {"parse_error", "retry"} <= kinds


def test_the_selected_navigator_is_found_under_the_cache_root(
        world: World, small_perception: Path, nav_cache: Path, tmp_path: Path) -> None:
    import shutil

    from agents.duet.checkpoint import file_sha256
    from agents.roam.navigator import find_selected

    # The replay's --cache-dir is where the agent looks: perception and the trained navigator.
    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    shutil.copytree(nav_cache / "checkpoints", cache / "checkpoints")
    run = _replay(world, cache, tmp_path / "runs", "mock-llm-v1", {})
    first = steps_from_json(read_records(run)[0].trace)[0]
    selected = find_selected("small", cache)
    sha = file_sha256(selected)[:12]
    assert any(e.detail.startswith("duet checkpoint ") and f"sha256 {sha}" in e.detail
               for e in first.events)
    # The navigator's content is part of the run's identity (a retrained one is another run).
    from agents.duet.checkpoint import weights_sha256

    assert read_manifest(run).models["artifacts"] == {
        "navigator_checkpoint": weights_sha256(selected)}
    with pytest.raises(HarnessError, match="harness train roam-navigator --config small"):
        _replay(world, small_perception, tmp_path / "runs2", "mock-llm-v1", {})


def test_a_full_target_checkpoint_is_refused(world: World, small_perception: Path,
                                             checkpoint: Path, tmp_path: Path) -> None:
    from agents.duet.checkpoint import load_checkpoint, save_checkpoint

    loaded = load_checkpoint(checkpoint)
    other = save_checkpoint(tmp_path / "duet.pt", loaded.model,
                            {**loaded.provenance, "targets": "full"})
    with pytest.raises(HarnessError, match="trained on 'full' targets"):
        _replay(world, small_perception, tmp_path / "runs", "mock-llm-v1",
                {"navigator_checkpoint": str(other)})


def test_llm_cache_replay_is_byte_identical_with_zero_model_calls(
        small_world: Path, small_perception: Path, checkpoint: Path, tmp_path: Path) -> None:
    def cli(runs: Path, *extra: str) -> Path:
        result = CliRunner().invoke(main, [
            "replay", "--agent", "roam", "--config", str(CONFIGS / "full.toml"),
            "--set", f"navigator_checkpoint={checkpoint}", "--root", str(small_world),
            "--cache-dir", str(small_perception), "--runs-dir", str(runs), "--perception",
            "sim", "--llm-model", "mock-noisy", "--limit", str(LIMIT), *extra])
        assert result.exit_code == 0, result.output
        return Path(result.output.strip().splitlines()[-1])

    first = cli(tmp_path / "a")
    again = cli(tmp_path / "b", "--llm-cache")
    for name in ("manifest.json", "episodes.parquet"):
        assert (first / name).read_bytes() == (again / name).read_bytes(), name
    calls = read_calls(again)
    assert calls and set(calls.values()) == {"hit"}
    assert len(calls) == len(read_calls(first))


def test_flipping_every_label_changes_nothing(small_world: Path, small_perception: Path,
                                             checkpoint: Path, tmp_path: Path) -> None:
    flipped = tmp_path / "flipped"
    shutil.copytree(small_world, flipped)
    for p in (flipped / "vlnnf").glob("VLNNF_*.json"):
        eps = json.loads(p.read_text())
        for e in eps:
            e["label"] = "NOT_FOUND" if e["label"] == "FOUND" else "FOUND"
        p.write_text(json.dumps(eps))
    cache = tmp_path / "cache"  # a copy: the LLM answers are cached beside the perception
    shutil.copytree(small_perception, cache)
    walks = []
    for root in (small_world, flipped):
        w = World(root, "fixture")
        run = _replay(w, cache, tmp_path / "runs", "mock-careful",
                      _agent_config("full", checkpoint))
        walks.append([(r.instr_id, r.trajectory, r.decision, r.pred_obj_id, r.outcome)
                      for r in read_records(run)])
    assert walks[0] == walks[1]


def test_tiny_navigator_is_deterministic_and_found_by_the_default_lookup(
        world: World, small_perception: Path, tmp_path: Path) -> None:
    from agents.duet.checkpoint import file_sha256, load_checkpoint
    from agents.roam.navigator import find_selected
    from agents.roam.train import tiny_navigator

    caches = []
    for name in ("a", "b"):
        cache = tmp_path / name
        shutil.copytree(small_perception / "perception", cache / "perception")
        caches.append(cache)
    one, two = (tiny_navigator(world, c) for c in caches)
    assert one == caches[0] / "checkpoints" / "roam-navigator" / "small-tiny" / "selected.pt"
    assert find_selected("small", caches[0]) == one
    a, b = load_checkpoint(one), load_checkpoint(two)
    assert a.provenance["targets"] == "reach" and a.provenance["select"] == "reached"
    assert all((a.model.state_dict()[k] == v).all() for k, v in b.model.state_dict().items())
    assert tiny_navigator(world, caches[0]) == one and file_sha256(one) == a.sha256
