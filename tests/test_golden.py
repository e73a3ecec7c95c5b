"""Regression over golden trajectories (fixtures/golden/<agent>-v<N>/; `make golden` rewrites)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from fixtures import build_fixture_world
from fixtures.golden import GOLDEN_AGENTS, GOLDEN_SEED, GOLDEN_SIZE, golden_path, replay_golden


@pytest.fixture(scope="module")
def world_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_fixture_world(tmp_path_factory.mktemp("golden") / "world", GOLDEN_SIZE,
                               GOLDEN_SEED)


@pytest.mark.parametrize("agent", sorted(GOLDEN_AGENTS))
def test_replay_matches_golden(agent: str, world_root: Path, tmp_path: Path) -> None:
    path = golden_path(agent)
    assert path.exists(), f"{path} missing: run `make golden`"
    want = json.loads(path.read_text())
    got = replay_golden(world_root, agent, tmp_path)
    assert got["inputs"] == want["inputs"], "inputs changed (world or config): `make golden`"
    assert len(got["episodes"]) == len(want["episodes"])
    for g, w in zip(got["episodes"], want["episodes"], strict=True):
        assert g == w, f"episode {w['instr_id']} differs from the golden record"
    for key, w in want["summary"].items():
        g = got["summary"][key]
        assert (math.isnan(g) and math.isnan(w)) or g == pytest.approx(w, rel=0, abs=1e-9), key
