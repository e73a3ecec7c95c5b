"""Shared set-up of the perception-cache tests (imported by the other test_perception_* files).

One small fixture world per test session, built into pytest's temporary folder; tests use its
smallest scans so the whole perception suite stays fast on two cores.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_MEMO: dict[str, object] = {}

REAL_DATA = Path(os.environ.get("HARNESS_REAL_DATA",
                                Path(__file__).resolve().parents[2] / "shared" / "data"))


def fixture_world_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if "root" not in _MEMO:
        from fixtures.generate import build_fixture_world

        _MEMO["root"] = build_fixture_world(tmp_path_factory.mktemp("perception-world") / "w",
                                            "small", 0)
    return _MEMO["root"]  # type: ignore[return-value]


def fixture_world(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    from harness.world import World

    if "world" not in _MEMO:
        _MEMO["world"] = World(fixture_world_root(tmp_path_factory), "fixture")
    return _MEMO["world"]


def smallest_scans(world, n: int = 1) -> list[str]:  # type: ignore[no-untyped-def]
    """The n scans with the fewest included viewpoints (ties by id)."""
    return sorted(world.scan_ids, key=lambda s: (world.scan(s).graph.number_of_nodes(), s))[:n]


def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "models" not in _MEMO:
        from cache.perception.hf_tiny import build_tiny_models

        _MEMO["models"] = build_tiny_models(tmp_path_factory.mktemp("tiny-models"))
    return _MEMO["models"]  # type: ignore[return-value]


def real_world():  # type: ignore[no-untyped-def]
    if not (REAL_DATA / "mp3d" / "connectivity").is_dir():
        pytest.skip(f"real REVERIE/MP3D data not found at {REAL_DATA}")
    from harness.world import World

    if "real" not in _MEMO:
        _MEMO["real"] = World(REAL_DATA, "reverie")
    return _MEMO["real"]


def test_support_world_builds(tmp_path_factory: pytest.TempPathFactory) -> None:
    w = fixture_world(tmp_path_factory)
    assert (Path(w.root) / "geometry").is_dir()
    assert len(smallest_scans(w, 2)) == 2
