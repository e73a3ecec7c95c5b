"""Fixtures shared by the agent tests: the small fixture world (its folder, once per session;
loaded as a ``World``, once per module) and its perception.

Computing the sim perception of a scan takes seconds, so the suite does it once: every test
that replays a perception-reading agent on the small fixture world uses ``small_perception``
(the scan of the first evaluable val_unseen episodes, every kind, images included)."""

from __future__ import annotations

from pathlib import Path

import pytest

from fixtures import build_fixture_world
from fixtures.golden import GOLDEN_SEED, GOLDEN_SIZE, golden_scans
from harness.world import World


@pytest.fixture(scope="session")
def small_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small fixture world of seed 0 (the golden world)."""
    return build_fixture_world(tmp_path_factory.mktemp("small") / "world", GOLDEN_SIZE,
                               GOLDEN_SEED)


@pytest.fixture(scope="module")
def world(small_world: Path) -> World:
    """The small fixture world loaded, once per test module (a module may override it)."""
    return World(small_world, "fixture")


@pytest.fixture(scope="session")
def small_perception(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache root holding the sim perception of the golden episodes' scans."""
    from cache.perception import PrecomputeConfig, precompute

    cache = tmp_path_factory.mktemp("small-cache")
    precompute(World(small_world, "fixture"), cache,
               PrecomputeConfig(scans=golden_scans(small_world), progress=False))
    return cache


#: Fixtures that build what a unit test does not need: the sim perception of the golden scans
#: (tens of seconds once a session). A test using one is in the ``heavy`` tier.
HEAVY_FIXTURES = frozenset({"small_perception"})


#: Test modules whose module-scoped fixtures take seconds to build (a trained checkpoint, a
#: dataset, a perception cache of their own): each runs in one pytest process under ``make
#: test``'s ``--dist loadgroup``, so its fixtures are built once, not once per process that
#: happens to get one of its tests (measured with ``--durations=0``: the DUET agent's 28 s
#: and the dataset fixture's 19 s setups were built twice).
SHARED_FIXTURE_MODULES = frozenset({
    "tests/agents/duet/test_duet_agent.py", "tests/agents/roam/test_roam_e2e.py",
    "tests/fixtures/test_dataset_fixture.py", "tests/fixtures/test_golden.py",
    "tests/cache/perception/test_perception_precompute.py",
    "tests/cache/perception/test_perception_images.py",
    "tests/cache/perception/test_perception_features.py", "tests/engine/test_engine.py",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tiers: ``make test`` runs everything; ``make test-fast`` (the edit loop) leaves out the
    ``slow`` tests and the ``heavy`` ones, those that need the session's perception cache.
    The modules of ``SHARED_FIXTURE_MODULES`` are each one xdist group."""
    for item in items:
        if HEAVY_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.heavy)
        module = item.nodeid.split("::", 1)[0]
        if module in SHARED_FIXTURE_MODULES:
            item.add_marker(pytest.mark.xdist_group(module))
