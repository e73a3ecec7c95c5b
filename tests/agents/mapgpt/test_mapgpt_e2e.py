"""End to end: MapGPT replayed on the small fixture world with sim perception (the session's
shared cache, tests/conftest.py) and every mock profile, in image (the default here, where the
images are cached), text and choice-constrained modes; no ERROR outcome, every step a legal
action with its events, and a replay from the LLM cache writes the same run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cache.llm.mock_kit import PROFILES
from harness.runtime.records import read_manifest, read_records
from harness.runtime.replay import ReplayConfig, replay
from harness.runtime.trace import steps_from_json
from harness.world import World

LIMIT = 8


@pytest.fixture(scope="module")
def setup(small_world: Path, small_perception: Path) -> tuple[World, Path]:
    # The shared cache covers the scans of the first 24 evaluable episodes (LIMIT <= 24).
    return World(small_world, "fixture"), small_perception


def _replay(setup: tuple[World, Path], runs: Path, model: str, args: dict[str, Any] | None = None,
            mode: str = "read-write") -> Path:
    world, cache = setup
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=LIMIT,
                       perception="sim", llm_backend="mock", llm_model=model)
    return replay(world, cfg, "mapgpt", args or {}, runs, progress=False,
                  llm_cache_mode=mode, cache_dir=str(cache))


def _check(run: Path, world: World) -> list[Any]:
    records = read_records(run)
    assert len(records) == LIMIT
    scans = {e.instr_id: e.scan for e in world.episodes("val_unseen")}
    for r in records:
        assert r.outcome != "ERROR", r.error
        scan = world.scan(scans[r.instr_id])
        steps = steps_from_json(r.trace)
        assert [s.viewpoint for s in steps] == list(r.trajectory)[:len(steps)]
        for s in steps:
            assert s.calls or s.kind == "iteration_cap"
            kind = s.action.split()[0]
            assert kind in ("move", "found", "not_found", "give_up"), s.action
            # an unusable answer read as option 0 (MapGPT's parser) says so, never silently
            fallback = (s.events[-1].kind in ("parse_error", "invalid_viewpoint")
                        and "the unusable answer read as MapGPT's parser reads it" in s.parsed)
            if kind == "move":
                assert scan.graph.has_edge(s.viewpoint, s.action.split()[1])
                assert s.kind == "ok" or any(e.kind == "ok" for e in s.events) or fallback
            if kind == "give_up":  # never silent: the step says why
                assert s.kind in ("parse_error", "invalid_viewpoint", "iteration_cap")
            if kind in ("found", "not_found"):
                assert s.events[-1].kind == "ok" or fallback
    return records


@pytest.mark.parametrize("model", sorted(PROFILES))
def test_every_profile_finishes_without_errors(setup: tuple[World, Path], tmp_path: Path,
                                               model: str) -> None:
    run = _replay(setup, tmp_path / "runs", model)
    records = _check(run, setup[0])
    assert read_manifest(run).outcomes.get("ERROR", 0) == 0
    if PROFILES[model].error_rate == 0.0:
        assert all(r.outcome in ("FOUND", "NOT_FOUND") for r in records)
    else:
        kinds = {e.kind for r in records for s in steps_from_json(r.trace) for e in s.events}
        # MapGPT's rule: an unusable answer is option 0, never asked again
        assert model != "mock-noisy" or ("parse_error" in kinds and "retry" not in kinds)


def test_the_former_rule_asks_again(setup: tuple[World, Path], tmp_path: Path) -> None:
    run = _replay(setup, tmp_path / "runs", "mock-noisy", {"on_unusable": "retry"})
    records = _check(run, setup[0])
    kinds = {e.kind for r in records for s in steps_from_json(r.trace) for e in s.events}
    assert {"parse_error", "retry"} <= kinds
    assert not any("unusable answer" in s.parsed for r in records
                   for s in steps_from_json(r.trace))


def test_replay_from_the_llm_cache_is_identical(setup: tuple[World, Path],
                                                tmp_path: Path) -> None:
    first = _replay(setup, tmp_path / "a", "mock-hasty")
    again = _replay(setup, tmp_path / "b", "mock-hasty", mode="replay")
    assert (first / "episodes.parquet").read_bytes() == (again / "episodes.parquet").read_bytes()


@pytest.mark.parametrize("args", [{"constrained": True}, {"mode": "text"}, {}])
def test_other_modes(setup: tuple[World, Path], tmp_path: Path, args: dict[str, Any]) -> None:
    run = _replay(setup, tmp_path / "runs", "mock-llm-v1", args)
    records = _check(run, setup[0])
    steps = [s for r in records for s in steps_from_json(r.trace)]
    if args.get("constrained"):
        assert all(c.choices and c.output in c.choices for s in steps for c in s.calls)
    elif args.get("mode") == "text":
        assert not any("<image sha256=" in c.input for s in steps for c in s.calls)
        assert not any("which is corresponding to Image" in s.observation for s in steps)
    else:
        # The replay loads the view images for image mode: every call carries them.
        assert all("<image sha256=" in c.input for s in steps for c in s.calls)
        assert all("which is corresponding to Image" in s.observation for s in steps)
        assert not any("instead of images" in s.observation for s in steps)


def test_auto_mode_is_settled_by_the_cached_images(setup: tuple[World, Path],
                                                   tmp_path: Path) -> None:
    """The default mode (auto) runs in image mode where the images are cached for the scans
    replayed, in text mode where they are not, and the manifest says the data chose it; an
    explicit mode is the user's and is not marked settled."""
    from harness.reports.tables import _changed_config
    from harness.runtime.replay import run_agent_config

    world, cache = setup
    cfg = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root), limit=LIMIT,
                       perception="sim", llm_backend="mock", llm_model="mock-llm-v1")
    assert run_agent_config("mapgpt", None, cfg, world, str(cache))[1] == {"mode": "image"}
    # Scans beyond the cached ones: not every scan has images, so captions.
    wide = ReplayConfig(split="val_unseen", source="fixture", root=str(world.root),
                        perception="sim", llm_backend="mock", llm_model="mock-llm-v1")
    empty = tmp_path / "empty-cache"
    assert run_agent_config("mapgpt", None, wide, world, str(empty))[1] == {"mode": "text"}
    assert run_agent_config("mapgpt", {"mode": "text"}, cfg, world, str(cache))[1] == {}
    run = _replay(setup, tmp_path / "runs", "mock-llm-v1")
    m = read_manifest(run)
    assert m.agent_config["mode"] == "image" and m.inputs["settled"] == {"mode": "image"}
    assert "mode" not in _changed_config(m)  # the default's own choice: no config note
    text = _replay(setup, tmp_path / "runs", "mock-llm-v1", {"mode": "text"})
    mt = read_manifest(text)
    assert "settled" not in mt.inputs and _changed_config(mt) == {"mode": "text"}
    assert mt.run_id != m.run_id
